"""Choosing the risky agent and its maneuver (paper Tab. hm).

| relative mode (agent vs ego)            | maneuver                              |
|-----------------------------------------|---------------------------------------|
| same direction, same lane, ahead        | ``sudden_brake``                      |
| same direction, same lane, behind       | ``aggressive_overtake``               |
| same direction, lane on the ego's left  | ``cut_in_left`` (it cuts in rightward) |
| same direction, lane on the ego's right | ``cut_in_right``                      |
| opposite direction                      | ``lane_encroachment`` or ``u_turn``   |
| crossing, at an intersection            | ``crossing_conflict`` (our addition)  |

The paper's table has no row for crossing traffic; at a 4-way intersection that is the most common
conflict, so we add ``crossing_conflict``: the agent times its arrival at the point where its path
meets the ego's route to the ego's arrival.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from actors.town.layout import HALF_BOX, LANE_WIDTH, TownLayout
from proto.edit import Maneuver, RelativeMode

SAME_LANE_HALF_WIDTH = LANE_WIDTH / 2
"""[m] Lateral offset under which a same-direction car counts as in the ego's lane."""
INTERSECTION_MARGIN = 12.0
"""[m] The ego counts as at an intersection this far outside its box."""

MANEUVERS: dict[RelativeMode, tuple[Maneuver, ...]] = {
    "same_ahead": ("sudden_brake",),
    "same_behind": ("aggressive_overtake",),
    "adjacent_left": ("cut_in_left",),
    "adjacent_right": ("cut_in_right",),
    "opposite": ("lane_encroachment", "u_turn"),
    "crossing": ("crossing_conflict",),
}


@dataclass(frozen=True)
class RiskyChoice:
    """The risky agent of an encounter and what it is to do."""

    vehicle_index: int
    relative_mode: RelativeMode
    maneuver: Maneuver
    is_intersection: bool
    distance: float


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def is_at_intersection(layout: TownLayout, x: float, y: float, margin: float = INTERSECTION_MARGIN) -> bool:
    reach = HALF_BOX + margin
    return any(abs(x - c[0]) <= reach and abs(y - c[1]) <= reach for c in layout.centres.values())


def relative_mode(
    ego_xy: np.ndarray, ego_heading: float, agent_xy: np.ndarray, agent_heading: float, at_intersection: bool
) -> RelativeMode:
    """Where the agent is relative to the ego, from their poses."""
    c, s = math.cos(ego_heading), math.sin(ego_heading)
    dx, dy = agent_xy[0] - ego_xy[0], agent_xy[1] - ego_xy[1]
    ahead, left = c * dx + s * dy, -s * dx + c * dy
    dh = abs(wrap(agent_heading - ego_heading))
    if dh > 3 * math.pi / 4:
        return "opposite"
    if dh > math.pi / 4:
        return "crossing" if at_intersection else ("adjacent_left" if left > 0 else "adjacent_right")
    if abs(left) < SAME_LANE_HALF_WIDTH:
        return "same_ahead" if ahead >= 0 else "same_behind"
    return "adjacent_left" if left > 0 else "adjacent_right"


MAX_LATERAL: dict[RelativeMode, float] = {
    "same_ahead": SAME_LANE_HALF_WIDTH,
    "same_behind": SAME_LANE_HALF_WIDTH,
    "adjacent_left": 1.5 * LANE_WIDTH,
    "adjacent_right": 1.5 * LANE_WIDTH,
    "opposite": 2.5 * LANE_WIDTH,
    "crossing": math.inf,
}
"""[m] A car farther to the side than this is on another road: its maneuver would not fit."""


def lateral_offset(ego_xy: np.ndarray, ego_heading: float, agent_xy: np.ndarray) -> float:
    c, s = math.cos(ego_heading), math.sin(ego_heading)
    return float(-s * (agent_xy[0] - ego_xy[0]) + c * (agent_xy[1] - ego_xy[1]))


NEEDS_CLOSING = frozenset({"opposite", "crossing", "adjacent_left", "adjacent_right"})
"""Modes whose maneuver needs the agent to be coming closer (a car driving away cannot cut in,
encroach or cross the ego's path in time)."""


def choose_risky(
    layout: TownLayout,
    ego_xy: np.ndarray,
    ego_heading: float,
    others_xy: np.ndarray,
    others_heading: np.ndarray,
    radius: float,
    rng: np.random.Generator,
    ego_speed: float = 0.0,
    others_speed: np.ndarray | None = None,
    fits: Callable[[int, RelativeMode], bool] | None = None,
) -> RiskyChoice | None:
    """The closest car inside the hazard circle whose maneuver fits (see :data:`MAX_LATERAL`, and
    ``fits(k, mode)``, a check of the scene), with its relative mode and maneuver; None if none."""
    if len(others_xy) == 0:
        return None
    d = np.linalg.norm(others_xy - ego_xy, axis=1)
    at_intersection = is_at_intersection(layout, float(ego_xy[0]), float(ego_xy[1]))
    for k in np.argsort(d, kind="stable"):
        if d[k] > radius:
            return None
        mode = relative_mode(ego_xy, ego_heading, others_xy[k], float(others_heading[k]), at_intersection)
        if abs(lateral_offset(ego_xy, ego_heading, others_xy[k])) > MAX_LATERAL[mode]:
            continue
        if mode in NEEDS_CLOSING and others_speed is not None:
            h = float(others_heading[k])
            relative_velocity = others_speed[k] * np.array([math.cos(h), math.sin(h)]) - ego_speed * np.array(
                [math.cos(ego_heading), math.sin(ego_heading)]
            )
            if float(relative_velocity @ (others_xy[k] - ego_xy)) >= 0:  # not coming closer
                continue
        if fits is not None and not fits(int(k), mode):
            continue
        options = MANEUVERS[mode]
        maneuver = options[int(rng.integers(len(options)))] if len(options) > 1 else options[0]
        return RiskyChoice(int(k), mode, maneuver, at_intersection, float(d[k]))
    return None
