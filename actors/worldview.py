"""``WorldView``: the part of a :class:`~actors.env.TownEnv` that its helpers read and write.

The ego's perception (``actors.perception``), the adversary (``actors.adversary``) and the scripted
driver (``actors.driver``) are handed the env they serve; this protocol names what they may use of
it, so that the coupling is in the types rather than hidden behind an unannotated ``env``::

    perception = Perception(env)        # env: WorldView (a TownEnv is one)
    adversary = Adversary(env, source)
    driver = RouteFollower(env)

The attributes are a scene's: ``TownEnv`` sets them anew at every reset.
"""

from __future__ import annotations

from collections import deque
from typing import Any, Protocol

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from actors.bev import Box, TownRaster
from actors.route import Route
from actors.town.road import TownRoad
from actors.town.vehicles import EgoVehicle
from proto.episode import EpisodeSpec


class WorldView(Protocol):
    """What the env's perception, adversary and scripted driver use of it."""

    config: dict[str, Any]
    """The env's configuration (``TownEnv.default_config()``)."""
    episode: EpisodeSpec
    """The episode being driven."""
    road: TownRoad
    """The road: its network and every vehicle on it, the ego included."""
    vehicle: EgoVehicle
    """The ego."""
    route: Route
    """The ego's route, with its progress along it."""
    raster: TownRaster
    """The map drawn at the policy's BEV scale."""
    steps: int
    """Simulation frames since the reset."""
    applied_action: np.ndarray
    """The (steer, throttle) applied at the last step, steering smoothed."""
    lateral: float
    """[m] The ego's offset to the left of its route."""
    heading_error: float
    """[rad] The ego's heading less its route's."""
    risky_vehicle: Vehicle | None
    """The encounter's risky car, set by the adversary; None outside an encounter."""
    history: dict[int, deque[tuple[float, float, float, float]]]
    """Each vehicle's recent (x, y, heading, speed), by vehicle id, oldest first."""

    def others(self) -> list:
        """Every vehicle on the road but the ego."""
        ...

    def past(self, vehicle: Vehicle) -> np.ndarray:
        """(T, 4) recent (x, y, heading, speed) of ``vehicle``, oldest first, the last row now."""
        ...

    def boxes(self, risky_vehicle: Vehicle | None = None) -> tuple[Box, list[Box], Box | None]:
        """Footprints of the ego, the other cars and the risky car."""
        ...

    def leader_gap(self) -> float | None:
        """Bumper gap to the nearest car ahead on the route, if one is within range."""
        ...

    def vlm_raster(self, scale: float = 0.25) -> TownRaster:
        """The map drawn at the VLM picture's resolution."""
        ...
