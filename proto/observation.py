"""The observation layout of ``vilta/Town-v0``: the contract between the env (actors) and the networks.

The env builds its observation space from these, and the learner sizes its networks from them, so
neither room imports the other. Layout of the ``vector`` observation::

    [steer, throttle, speed] + route_waypoints * (x, y) + [lateral, heading_error]
    + neighbours_count * (presence, x, y, vx, vy, cos dh, sin dh)

``bev`` adds a raster ``(len(BEV_CHANNELS), rows, cols)`` uint8 with values 0 or 255.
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


def vector_size(route_waypoints: int, neighbours_count: int) -> int:
    return 3 + 2 * int(route_waypoints) + 2 + NEIGHBOUR_FEATURES * int(neighbours_count)


def observation_shapes(env_config: dict[str, Any] | None = None) -> tuple[int, tuple[int, int, int]]:
    """``(vector_dim, bev_shape)`` for an env config (overrides of the defaults)."""
    c = OBSERVATION_DEFAULTS | (env_config or {})
    rows, cols = (int(v) for v in c["bev_size"])
    return vector_size(c["route_waypoints"], c["neighbours_count"]), (len(BEV_CHANNELS), rows, cols)
