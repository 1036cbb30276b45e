"""The runtime around the rooms: serial wiring, inspection tools, and (later) the scheduler,
the router and the launcher. The only folder that may import every other room."""
