"""Choosing the risky agent and its maneuver (the paper's table "Agent's hazardous maneuver
selection rule").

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from actors.town.layout import HALF_BOX, LANE_WIDTH, TownLayout
from proto.edit import Maneuver, RelativeMode
from proto.geometry import wrap_angle
from proto.threats import ThreatDraw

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

THREATS: tuple[tuple[RelativeMode, Maneuver], ...] = tuple(
    (mode, maneuver) for mode, options in MANEUVERS.items() for maneuver in options
)
"""The (relative mode, maneuver) pairs the table allows: the threats learned threat selection
chooses among (``services/threat_bandit.py``)."""


@dataclass(frozen=True)
class RiskyChoice:
    """The risky agent of an encounter and what it is to do."""

    vehicle_index: int
    relative_mode: RelativeMode
    maneuver: Maneuver
    is_intersection: bool
    distance: float
    requested: bool = False
    """``maneuver`` is learned threat selection's draw, not the table's reading."""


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
    dh = abs(wrap_angle(agent_heading - ego_heading))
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


# --------------------------------------------------------------------------------------------
# Where the episode's risky agent starts (so that it meets the ego, whatever the ego does)

PLACEMENTS: dict[str, float] = {
    "same_ahead": 0.16,
    "same_behind": 0.20,
    "adjacent": 0.20,
    "opposite": 0.20,
    "crossing": 0.24,
}
"""Weights of the places the risky agent is put at the start of a challenging episode. ``adjacent``
is the other lane of the ego's direction (its left or its right, by the ego's lane), so it holds
both cut-ins; ``opposite`` holds both of its maneuvers. The maneuver itself is still read off the
geometry at the trigger (:func:`relative_mode`, the maneuver table). A place that does not exist in a
scene (no room behind the ego, no side road turning towards it) gives way to the next draw, so the
realised mix is flatter than these weights would say for crossings and behind."""


@dataclass(frozen=True)
class Placement:
    """Where the risky agent starts: a lane, a position along it, a speed, and the lanes it drives."""

    kind: str
    planned_mode: RelativeMode
    lane: tuple[str, str, int]
    s: float
    speed: float
    route: list[tuple[str, str, int]]
    cruise: bool
    """Hold ``speed`` (a slow car ahead) instead of speeding up to the limit."""
    maneuver: Maneuver | None = None
    """The requested maneuver (learned threat selection's draw); None: read off the table at the
    trigger."""


def _reverse(index: tuple[str, str, int], lane_id: int) -> tuple[str, str, int]:
    """The road lane running the other way on the same road: ``A.E.out -> B.W.in`` becomes
    ``B.W.out -> A.E.in``."""
    a, b = index[0].rsplit(".", 1)[0], index[1].rsplit(".", 1)[0]
    return (f"{b}.out", f"{a}.in", lane_id)


PLACEMENT_OF: dict[RelativeMode, str] = {
    "same_ahead": "same_ahead",
    "same_behind": "same_behind",
    "adjacent_left": "adjacent",
    "adjacent_right": "adjacent",
    "opposite": "opposite",
    "crossing": "crossing",
}
"""The place of :data:`PLACEMENTS` that plants a threat of each relative mode."""


def plan_placement(
    network, route, rng: np.random.Generator, threats: Sequence[ThreatDraw] | None = None
) -> Placement | None:
    """A place for the risky agent around the ego's start (``route`` is the ego's
    :class:`actors.route.Route`, at progress 0), by :data:`PLACEMENTS`; None if none fits.

    With ``threats`` (learned threat selection's draw, in order), the first threat the scene allows:
    its place, planned in its relative mode (an ``adjacent`` place on the other side does not count),
    with its maneuver requested."""
    if threats is not None:
        for threat in threats:
            placement = _place(PLACEMENT_OF[threat.relative_mode], network, route, rng)
            if placement is not None and placement.planned_mode == threat.relative_mode:
                return replace(placement, maneuver=threat.maneuver)
        return None
    kinds = list(PLACEMENTS)
    weights = np.array([PLACEMENTS[k] for k in kinds])
    order = rng.choice(len(kinds), size=len(kinds), replace=False, p=weights / weights.sum())
    for k in order:
        placement = _place(kinds[int(k)], network, route, rng)
        if placement is not None:
            return placement
    return None


def plan_co_placements(
    network, route, rng: np.random.Generator, taken: Placement, count: int
) -> list[Placement]:
    """Places for ``count`` further risky agents of a joint encounter (``max_risky_agents`` > 1),
    around the same ego start as ``taken`` (R1's place): each in a place of :data:`PLACEMENTS` not
    yet taken, drawn by the weights among the places of R1's :data:`REACH` first, with the maneuver
    read off the table at the trigger. Fewer where the scene has fewer places (a place that does not
    exist gives way to the next draw).

    Distinct places are distinct slots around the ego: one ahead in its lane and one beside it (a
    sudden brake and a cut-in into the gap the ego would swerve into), oncoming and behind, a crossing
    car and an oncoming one."""
    out: list[Placement] = []
    reach = REACH[taken.kind]
    for group in (
        [k for k in PLACEMENTS if k != taken.kind and REACH[k] == reach],
        [k for k in PLACEMENTS if REACH[k] != reach],
    ):
        kinds = list(group)
        while kinds and len(out) < count:
            weights = np.array([PLACEMENTS[k] for k in kinds])
            kind = kinds.pop(int(rng.choice(len(kinds), p=weights / weights.sum())))
            placement = _place(kind, network, route, rng)
            if placement is not None:
                out.append(placement)
    return out


REACH: dict[str, str] = {
    "same_ahead": "near",
    "same_behind": "near",
    "adjacent": "near",
    "opposite": "far",
    "crossing": "far",
}
"""When a place's car meets the ego: ``near`` ones stand inside the hazard circle from the start and
trigger as soon as the ego is under way, ``far`` ones (oncoming, crossing) enter it seconds later. A
joint encounter triggers with its first agent and only cars inside the circle join it, so further
agents are drawn from R1's reach first, and from the other only where those run out."""


def _place(kind: str, network, route, rng: np.random.Generator) -> Placement | None:
    start = route.lanes[0]
    lane = network.get_lane(start)
    s0 = float(lane.local_coordinates(route.points[0])[0])
    k = start[2]
    if kind == "same_ahead":
        s = s0 + rng.uniform(12.0, 16.0)
        speed = rng.uniform(4.0, 5.0)  # slower than town traffic, not so slow that following is a threat
        if s > lane.length - 2.0:
            return None
        return Placement(kind, "same_ahead", start, s, speed, list(route.lanes), cruise=True)
    if kind == "same_behind":
        s = max(s0 - rng.uniform(12.0, 16.0), 1.0)
        if s0 - s < 8.0:  # not even a car length and a half of room behind the ego
            return None
        return Placement(kind, "same_behind", start, s, rng.uniform(5.0, 6.0), list(route.lanes), False)
    if kind == "adjacent":
        other = (start[0], start[1], 1 - k)
        s = s0 + rng.uniform(-6.0, 0.0)
        if s < 1.0:
            return None
        mode: RelativeMode = "adjacent_left" if k == 1 else "adjacent_right"  # lane 0 is by the centre line
        return Placement(kind, mode, other, s, rng.uniform(4.5, 5.5), [other], cruise=True)
    if kind == "opposite":
        reverse = _reverse(start, 0)
        if reverse not in network.road_lane_keys:
            return None
        # Far enough and slow enough (it holds its speed) that, triggered as it enters the hazard
        # circle, it meets the ego some 2.5-3 s later: after the fusion stage has handed the
        # trajectory to the edit (a fast oncoming car triggered at 25 m has passed the ego by then).
        ahead = min(s0 + rng.uniform(34.0, 42.0), lane.length - 1.0)
        s = float(network.get_lane(reverse).local_coordinates(lane.position(ahead, 0))[0])
        if s < 1.0:
            return None
        return Placement(kind, "opposite", reverse, s, rng.uniform(3.0, 4.0), [reverse], cruise=True)
    if kind == "crossing":
        return _place_crossing(network, route, s0, rng)
    raise ValueError(f"unknown placement {kind!r}; allowed: {sorted(PLACEMENTS)}")


def _place_crossing(network, route, s0: float, rng: np.random.Generator) -> Placement | None:
    """On a side road of the ego's next intersection, on a connector that crosses the ego's, timed
    to reach the box about when an ego driving at town speed would. Only connectors that turn into
    the ego's road towards it: should the ego never get there, the car then comes down the ego's
    road towards it (an oncoming encounter instead of none)."""
    if len(route.lanes) < 3:
        return None
    ego_connector = route.lanes[1]
    ego_heading = float(network.get_lane(route.lanes[0]).heading_at(s0))
    approach_arm = ego_connector[0].rsplit(".", 1)[0]  # x1y0.S
    options = []
    for connector in sorted(network.conflicts.get(ego_connector, ())):
        feeders = [
            (a, connector[0], connector[2])
            for a, exits in network.graph.items()
            if connector[0] in exits and (a, connector[0], connector[2]) in network.road_lane_keys
        ]
        if not feeders:
            continue
        feeder = feeders[0]
        heading = float(network.get_lane(feeder).heading_at(network.get_lane(feeder).length))
        if not math.pi / 4 < abs(wrap_angle(heading - ego_heading)) < 3 * math.pi / 4:
            continue  # oncoming or same-direction traffic: not a crossing
        towards_ego = connector[1].rsplit(".", 1)[0] == approach_arm
        options.append((not towards_ego, connector, feeder))
    best = [o for o in options if not o[0]]
    if not best:  # no turn towards the ego here (a T-junction): a standing ego would never meet it
        return None
    _, connector, feeder = best[int(rng.integers(len(best)))]
    feeder_lane = network.get_lane(feeder)
    distance_ego = network.get_lane(route.lanes[0]).length - s0
    speed = rng.uniform(5.0, 6.5)
    arrive_s = 1.5 + distance_ego / 5.5  # an ego that starts at rest and drives ~20 km/h
    s = feeder_lane.length - float(
        np.clip(speed * arrive_s * rng.uniform(0.8, 1.0), 4.0, feeder_lane.length - 2)
    )
    exits = sorted(network.graph.get(connector[1], {}))
    after = [(connector[1], exits[0], connector[2])] if exits else []
    return Placement("crossing", "crossing", feeder, s, speed, [feeder, connector, *after], cruise=False)
