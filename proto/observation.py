"""The observation layout of ``vilta/Town-v0``: the contract between the env (actors) and the networks.

The env builds its observation space from these, and the learner sizes its networks from them, so
neither room imports the other. Two observation types (the env config's ``obs``):

``vector``: one vector, the ego's state, its route and its neighbours::

    [steer, throttle, speed] + route_waypoints * (x, y) + [lateral, heading_error]
    + neighbours_count * (presence, x, y, vx, vy, cos dh, sin dh)

``bev``: the paper's input. A raster ``(len(BEV_CHANNELS), rows, cols)`` uint8 with values 0 or
255, and beside it the ego's own state only::

    [steer, throttle, speed] + route_waypoints * (x, y)

No neighbour state: the other cars are in the raster's ``vehicles`` channel, as the policy of the
paper (VLM-RL's observation) sees them, not their exact positions and velocities.
"""

from __future__ import annotations

from typing import Any

BEV_CHANNELS = ("drivable", "markings", "route", "vehicles")
"""The policy raster's channels. No ``risky`` channel: the policy is not told which car is the
adversary (the paper's policy sees VLM-RL's observation); only the VLM's picture marks it."""
NEIGHBOUR_FEATURES = 7
"""presence, x, y, vx, vy, cos(dh), sin(dh)"""
OBSERVATION_DEFAULTS: dict[str, Any] = {"route_waypoints": 15, "neighbours_count": 6, "bev_size": [120, 80]}
"""The env config keys that shape the observation, with the env's defaults."""


OBS_TYPES = ("vector", "bev")
"""The observation types (module docstring)."""
EGO_FEATURES = 3
"""steer, throttle, speed: the head of both observation types' vector."""


def vector_size(route_waypoints: int, neighbours_count: int, obs: str = "vector") -> int:
    """The length of ``obs``'s vector (the ``vector`` observation, or the vector beside ``bev``'s
    raster)."""
    if obs not in OBS_TYPES:
        raise ValueError(f"observation type {obs!r} is unknown; allowed: {list(OBS_TYPES)}")
    ego = EGO_FEATURES + 2 * int(route_waypoints)
    return ego if obs == "bev" else ego + 2 + NEIGHBOUR_FEATURES * int(neighbours_count)


def observation_shapes(
    env_config: dict[str, Any] | None = None, obs: str = "vector"
) -> tuple[int, tuple[int, int, int]]:
    """``(vector_dim, bev_shape)`` of observation type ``obs`` for an env config (overrides of the
    defaults)."""
    c = OBSERVATION_DEFAULTS | (env_config or {})
    rows, cols = (int(v) for v in c["bev_size"])
    return vector_size(c["route_waypoints"], c["neighbours_count"], obs), (len(BEV_CHANNELS), rows, cols)
