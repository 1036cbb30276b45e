"""Who joins an encounter by the paper's closest-car rule: the closest car inside the hazard circle
whose maneuver fits the scene (:func:`closest_fitting`), its lane path checked against the ego's route
(:func:`path_fits`).

>>> choice = closest_fitting(env, hazard_radius_m=25.0, edit_horizon=60, rng=rng, excluded=())
>>> choice.vehicle_index, choice.maneuver          # an index into env.others()
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from actors.adversary.risky import RiskyChoice, choose_risky
from actors.adversary.tbase import lane_path, route_lanes
from actors.worldview import WorldView

CROSSING_DISTANCE = 3.0
"""[m] A crossing agent's lane path must come this close to the ego's route ahead."""
ROUTE_OFFSET = 10.0
"""[m] An oncoming or adjacent agent's lane path must stay this close to the ego's route."""
ROUTE_BEHIND = 30.0
"""[m] The route the fit is measured against starts this far behind the ego."""


def closest_fitting(
    env: WorldView,
    hazard_radius_m: float,
    edit_horizon: int,
    rng: np.random.Generator,
    excluded: Sequence[int],
) -> RiskyChoice | None:
    """The paper's rule over the cars that can drive a script, are not crashed and not in
    ``excluded`` (indices into ``env.others()``): the closest inside the hazard circle whose
    maneuver fits, or None."""
    others = env.others()
    candidates = [
        i for i, v in enumerate(others) if hasattr(v, "drive_script") and not v.crashed and i not in excluded
    ]
    if not candidates:
        return None
    choice = choose_risky(
        env.raster.layout,
        env.vehicle.position,
        env.vehicle.heading,
        np.array([others[i].position for i in candidates]),
        np.array([others[i].heading for i in candidates]),
        hazard_radius_m,
        rng,
        ego_speed=float(env.vehicle.speed),
        others_speed=np.array([others[i].speed for i in candidates]),
        fits=lambda k, mode: path_fits(env, others[candidates[k]], mode, edit_horizon),
    )
    if choice is None:
        return None
    return replace(choice, vehicle_index=candidates[choice.vehicle_index])


def path_fits(env: WorldView, agent, mode: str, edit_horizon: int) -> bool:
    """Does the agent's lane path ahead meet (crossing) or run along (others) the ego's route?"""
    if mode in ("same_ahead", "same_behind"):
        return True
    horizon_s = edit_horizon / env.config["simulation_frequency"]
    length = max(agent.speed, 3.0) * horizon_s + 10.0
    lanes = route_lanes(env.road.network, agent.lane_index, getattr(agent, "route", None))
    path = lane_path(env.road.network, lanes, agent.position, length)
    # the route from a little behind the ego: an oncoming car's path runs on past it
    lo = int(np.searchsorted(env.route.arc, env.route.progress - ROUTE_BEHIND))
    hi = int(np.searchsorted(env.route.arc, env.route.progress + 60.0)) + 1
    route = env.route.points[lo:hi]
    d = np.sqrt(np.min(np.sum((path[:, None, :] - route[None, :, :]) ** 2, axis=-1), axis=1))
    if mode == "crossing":
        return bool(d.min() <= CROSSING_DISTANCE)
    return bool(d.max() <= ROUTE_OFFSET)
