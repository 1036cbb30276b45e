"""The world (a highway-env town), the adversary's front half and the actor process.

Importing ``actors`` registers the gymnasium environment ``vilta/Town-v0`` (idempotently).
"""

import gymnasium

ENV_ID = "vilta/Town-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="actors.env:TownEnv")

__all__ = ["ENV_ID"]
