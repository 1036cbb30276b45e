"""Town maps: a grid of intersections joined by two-way roads with two lanes per direction.

World frame: x east, y north (right-handed, y up), metres; right-hand traffic. Every map is
generated deterministically from its name. Node names:

- ``x{i}y{j}.{arm}.in``: where lanes arriving at intersection (i, j) from ``arm`` end,
- ``x{i}y{j}.{arm}.out``: where lanes leaving it towards ``arm`` start,

with arms ``E N W S``. A road lane runs ``x0y0.E.out -> x1y0.W.in``; a connector (a lane inside an
intersection) runs ``x1y0.W.in -> x1y0.N.out``. Every edge has two lanes: lane 0 next to the centre
line, lane 1 next to the kerb. Turns are circular lanes, from both lanes (lane k turns into lane k).
Border intersections lack their outer arms: T-junctions on the sides, two-arm corners.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane

LANE_WIDTH = 4.0
"""Lane width [m]."""
KERB_RADIUS = 6.0
"""Radius of the kerb at intersection corners [m]; sets the intersection box size."""
HALF_BOX = 2 * LANE_WIDTH + KERB_RADIUS
"""Half the side of the square conflict area of an intersection [m]."""
ROAD_SPEED_LIMIT = 25 / 3.6
"""Speed limit on roads [m/s] (25 km/h, the pace of the paper's town traffic)."""
TURN_SPEED_LIMIT = 18 / 3.6
"""Speed limit inside intersections [m/s]."""

ARMS = ("E", "N", "W", "S")
"""Arm d points away from the intersection centre at angle d * 90 degrees."""
MOVES = {"straight": 2, "right": 1, "left": 3}
"""Exit arm = (approach arm + offset) mod 4, for an approach arm a (traffic heading towards the centre)."""


@dataclass(frozen=True)
class MapSpec:
    """Size of a map: a grid of ``columns x rows`` intersections, ``block`` metres apart (jittered)."""

    columns: int
    rows: int
    block: float
    jitter: float = 0.15


MAPS: dict[str, MapSpec] = {
    "town-a": MapSpec(columns=4, rows=3, block=90.0),
    "town-b": MapSpec(columns=3, rows=3, block=120.0),
    "town-c": MapSpec(columns=5, rows=3, block=70.0),
}
"""``town-a`` is the training map; ``town-b`` and ``town-c`` are held out (other sizes, block lengths)."""


def node(i: int, j: int, arm: str, way: str) -> str:
    return f"x{i}y{j}.{arm}.{way}"


@dataclass
class LaneSpec:
    """One lane of the map, with what the world and the raster need to know about it."""

    start: str
    end: str
    index: int
    lane: AbstractLane
    kind: str  # "road" or a move of MOVES


@dataclass
class TownLayout:
    """The geometry of one map: lanes in a fixed order, intersection centres, the bounds."""

    name: str
    spec: MapSpec
    xs: list[float]
    ys: list[float]
    lanes: list[LaneSpec] = field(default_factory=list)
    centres: dict[str, np.ndarray] = field(default_factory=dict)
    arms: dict[str, tuple[str, ...]] = field(default_factory=dict)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the drivable area [m]."""
        m = HALF_BOX
        return self.xs[0] - m, self.ys[0] - m, self.xs[-1] + m, self.ys[-1] + m

    def road_lanes(self) -> list[LaneSpec]:
        return [lane for lane in self.lanes if lane.kind == "road"]


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def _connector(centre: np.ndarray, approach_arm: int, move: str, k: int, priority: int) -> AbstractLane:
    """Lane k of a move through an intersection, built for the approach from the west and rotated.

    Canonical frame: traffic arrives from the west heading east, centred on the origin. Lane k of
    an eastbound road lies at y = -(k + 1/2) * LANE_WIDTH (right-hand traffic).
    """
    w, h = LANE_WIDTH, HALF_BOX
    theta = (approach_arm - 2) * np.pi / 2  # rotation from the canonical (west) approach
    rot = _rotation(theta)
    offset = (k + 0.5) * w
    line = (LineType.NONE, LineType.NONE)
    if move == "straight":
        start = centre + rot @ np.array([-h, -offset])
        end = centre + rot @ np.array([h, -offset])
        return StraightLane(
            start,
            end,
            width=w,
            line_types=line,
            speed_limit=ROAD_SPEED_LIMIT,
            priority=priority,
        )
    if move == "right":  # clockwise in a y-up frame: highway-env's clockwise=False
        arc_centre = centre + rot @ np.array([-h, -h])
        return CircularLane(
            arc_centre,
            h - offset,
            theta + np.pi / 2,
            theta,
            clockwise=False,
            width=w,
            line_types=line,
            speed_limit=TURN_SPEED_LIMIT,
            priority=priority,
        )
    arc_centre = centre + rot @ np.array([-h, h])  # left: counter-clockwise
    return CircularLane(
        arc_centre,
        h + offset,
        theta - np.pi / 2,
        theta,
        clockwise=True,
        width=w,
        line_types=line,
        speed_limit=TURN_SPEED_LIMIT,
        priority=priority,
    )


def _jittered_positions(n: int, block: float, jitter: float, rng: np.random.Generator) -> list[float]:
    gaps = block * (1 + rng.uniform(-jitter, jitter, size=n - 1))
    return [0.0, *np.cumsum(gaps).round(1).tolist()]


def make_layout(name: str) -> TownLayout:
    """Build the map ``name`` (one of :data:`MAPS`); the same name always gives the same map."""
    if name not in MAPS:
        raise ValueError(f"unknown map {name!r}; allowed: {sorted(MAPS)}")
    spec = MAPS[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    xs = _jittered_positions(spec.columns, spec.block, spec.jitter, rng)
    ys = _jittered_positions(spec.rows, spec.block, spec.jitter, rng)
    layout = TownLayout(name=name, spec=spec, xs=xs, ys=ys)
    w, h = LANE_WIDTH, HALF_BOX
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE

    def neighbour(i: int, j: int, arm: int) -> tuple[int, int] | None:
        di, dj = [(1, 0), (0, 1), (-1, 0), (0, -1)][arm]
        ii, jj = i + di, j + dj
        if 0 <= ii < spec.columns and 0 <= jj < spec.rows:
            return ii, jj
        return None

    for j in range(spec.rows):
        for i in range(spec.columns):
            key = f"x{i}y{j}"
            layout.centres[key] = np.array([xs[i], ys[j]])
            layout.arms[key] = tuple(ARMS[a] for a in range(4) if neighbour(i, j, a))

    # Road lanes: for every intersection and every arm that has a neighbour, the lanes leaving.
    for j in range(spec.rows):
        for i in range(spec.columns):
            for arm in range(4):
                nb = neighbour(i, j, arm)
                if nb is None:
                    continue
                a = layout.centres[f"x{i}y{j}"]
                b = layout.centres[f"x{nb[0]}y{nb[1]}"]
                direction = (b - a) / np.linalg.norm(b - a)
                right = np.array([direction[1], -direction[0]])
                for k in range(2):
                    offset = (k + 0.5) * w
                    start = a + direction * h + right * offset
                    end = b - direction * h + right * offset
                    lines = (c, s) if k == 0 else (n, c)
                    lane = StraightLane(start, end, width=w, line_types=lines, speed_limit=ROAD_SPEED_LIMIT)
                    layout.lanes.append(
                        LaneSpec(
                            node(i, j, ARMS[arm], "out"),
                            node(*nb, ARMS[(arm + 2) % 4], "in"),
                            k,
                            lane,
                            "road",
                        )
                    )

    # Connectors: every move from every approach to every existing exit arm.
    priorities = {"straight": 1, "right": 1, "left": 0}
    for j in range(spec.rows):
        for i in range(spec.columns):
            key = f"x{i}y{j}"
            present = [a for a in range(4) if neighbour(i, j, a)]
            for arm in present:
                for move, shift in MOVES.items():
                    exit_arm = (arm + shift) % 4
                    if exit_arm not in present:
                        continue
                    for k in range(2):
                        lane = _connector(layout.centres[key], arm, move, k, priorities[move])
                        layout.lanes.append(
                            LaneSpec(
                                node(i, j, ARMS[arm], "in"),
                                node(i, j, ARMS[exit_arm], "out"),
                                k,
                                lane,
                                move,
                            )
                        )
    return layout
