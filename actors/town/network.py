"""Road networks of a town: the reference one on stock highway-env, and a fast, exact one.

:class:`TownNetwork` adds what a town needs to highway-env's ``RoadNetwork`` (routes by length) and
nothing else. :class:`FastTownNetwork` answers the closest-lane query from a grid index of lanes,
giving exactly the stock answer (same lane, same tie-breaking) at a fraction of the cost.
"""

from __future__ import annotations

import heapq
import math
from functools import lru_cache

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork

from actors.town.layout import TownLayout

LANE_MOVES: dict[int, frozenset[str]] = {
    0: frozenset({"straight", "left"}),
    1: frozenset({"straight", "right"}),
}
"""Lane discipline: the centre lane (0) goes straight or left, the kerb lane (1) straight or right;
where an approach does not offer the lane's own turn (T-junctions, corners), any move, so that no
lane is trapped on the border. Same-approach cars then cross paths only at the border."""


class TownNetwork(RoadNetwork):
    """A town's lanes in the map's order, plus shortest routes by length."""

    def __init__(self, layout: TownLayout) -> None:
        super().__init__()
        self.layout = layout
        for spec in layout.lanes:
            self.add_lane(spec.start, spec.end, spec.lane)
        self.road_lane_keys: list[LaneIndex] = [
            (spec.start, spec.end, spec.index) for spec in layout.lanes if spec.kind == "road"
        ]
        self.connectors: frozenset[tuple[str, str]] = frozenset(
            (spec.start, spec.end) for spec in layout.lanes if spec.kind != "road"
        )
        kinds = {(spec.start, spec.end): spec.kind for spec in layout.lanes}
        # Moves a car in lane k may make through an intersection (see lane_moves).
        self._allowed: dict[int | None, frozenset[tuple[str, str]]] = {None: frozenset(kinds)}
        for lane_id, moves in LANE_MOVES.items():
            allowed = set()
            for here, exits in self.graph.items():
                options = {kinds[(here, there)] for there in exits}
                own_turn = moves - {"straight"}
                for there in exits:
                    kind = kinds[(here, there)]
                    if kind == "road" or kind in moves or not (options & own_turn):
                        allowed.add((here, there))
            self._allowed[lane_id] = frozenset(allowed)
        self._route_cache = lru_cache(maxsize=8192)(self._shortest_nodes)
        self.conflicts = _connector_conflicts(layout)

    def _shortest_nodes(self, start: str, goal: str, lane_id: int | None) -> tuple[str, ...]:
        """Dijkstra over nodes, weighted by lane length; ties broken by node name."""
        allowed = self._allowed[lane_id]
        best = {start: 0.0}
        previous: dict[str, str] = {}
        queue = [(0.0, start)]
        while queue:
            cost, here = heapq.heappop(queue)
            if here == goal:
                break
            if cost > best.get(here, math.inf):
                continue
            for there, lanes in sorted(self.graph.get(here, {}).items()):
                if (here, there) not in allowed:
                    continue
                new_cost = cost + lanes[0].length
                if new_cost < best.get(there, math.inf):
                    best[there] = new_cost
                    previous[there] = here
                    heapq.heappush(queue, (new_cost, there))
        if goal != start and goal not in previous:
            return ()
        path = [goal]
        while path[-1] != start:
            path.append(previous[path[-1]])
        return tuple(reversed(path))

    def shortest_route(self, start_node: str, goal_node: str, lane_id: int | None = None) -> list[str]:
        """Nodes of the shortest path by length from ``start_node`` to ``goal_node`` (both included).

        With ``lane_id``, only the moves :data:`LANE_MOVES` allows a car in that lane (the path of
        a car that keeps its lane); ``[]`` if there is none.
        """
        return list(self._route_cache(start_node, goal_node, lane_id))


CONFLICT_DISTANCE = 3.2
"""[m] Two connectors conflict where their centre lines come closer than this (cars 2 m wide)."""


def _connector_conflicts(layout: TownLayout) -> dict[LaneIndex, frozenset[LaneIndex]]:
    """For every connector lane, the connector lanes of the same intersection it crosses or merges
    with. Lanes leaving the same lane of the same approach are not conflicts: their cars follow
    each other there, which IDM handles."""
    by_box: dict[str, list[tuple[LaneIndex, np.ndarray]]] = {}
    for spec in layout.lanes:
        if spec.kind == "road":
            continue
        lane = spec.lane
        s = np.linspace(0.0, lane.length, max(2, int(lane.length / 0.5) + 1))
        points = np.array([lane.position(float(x), 0) for x in s])
        by_box.setdefault(spec.start.split(".", 1)[0], []).append(
            ((spec.start, spec.end, spec.index), points)
        )
    conflicts: dict[LaneIndex, frozenset[LaneIndex]] = {}
    for entries in by_box.values():
        for a, pa in entries:
            hits = set()
            for b, pb in entries:
                if a == b or (a[0] == b[0] and a[2] == b[2]):
                    continue
                d = np.min(np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=-1))
                if d < CONFLICT_DISTANCE:
                    hits.add(b)
            conflicts[a] = frozenset(hits)
    return conflicts


def _lane_bbox(lane: AbstractLane) -> tuple[float, float, float, float]:
    """Axis-aligned box around a lane's centre line."""
    if isinstance(lane, StraightLane):
        pts = np.array([lane.start, lane.end])
    elif isinstance(lane, CircularLane):
        phases = np.linspace(lane.start_phase, lane.end_phase, 33)
        pts = lane.center + lane.radius * np.stack([np.cos(phases), np.sin(phases)], axis=1)
    else:  # pragma: no cover - towns only build straight and circular lanes
        s = np.linspace(0, lane.length, 64)
        pts = np.array([lane.position(x, 0) for x in s])
    # The pad keeps the box around the arc between samples too.
    lo, hi = pts.min(axis=0) - 0.05, pts.max(axis=0) + 0.05
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


class FastTownNetwork(TownNetwork):
    """Exact closest-lane query from a grid index.

    Stock ``get_closest_lane_index`` scores every lane with ``distance_with_heading``. That score is
    never below the Euclidean distance from the point to the lane's centre line, so a lane whose
    bounding box is farther than the best score found cannot win. Each cell of the grid lists every
    lane whose box lies within ``MARGIN`` of the cell; lanes are scored in order of their box
    distance until that exceeds the best score. When the best score is at most ``MARGIN`` the answer
    is provably the stock one (ties resolve to the first lane in network order, as ``argmin``
    does); otherwise we fall back to the full scan.
    """

    CELL = 10.0
    """Grid cell side [m]."""
    MARGIN = 8.0
    """Lanes within this distance of a cell are listed in it [m]."""

    def __init__(self, layout: TownLayout) -> None:
        super().__init__(layout)
        self._indexes: list[LaneIndex] = []
        self._lanes: list[AbstractLane] = []
        for _from, to_dict in self.graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    self._indexes.append((_from, _to, _id))
                    self._lanes.append(lane)
        boxes = np.array([_lane_bbox(lane) for lane in self._lanes])
        x0, y0 = boxes[:, 0].min() - self.MARGIN, boxes[:, 1].min() - self.MARGIN
        self._origin = (float(x0), float(y0))
        nx = math.ceil((boxes[:, 2].max() + self.MARGIN - x0) / self.CELL) + 1
        ny = math.ceil((boxes[:, 3].max() + self.MARGIN - y0) / self.CELL) + 1
        self._shape = (nx, ny)
        # Per cell: (lane number, box) for each lane near the cell, in network order.
        self._cells: list[list[tuple[tuple[int, float, float, float, float], ...]]] = [
            [() for _ in range(ny)] for _ in range(nx)
        ]
        for cx in range(nx):
            for cy in range(ny):
                lo_x, lo_y = x0 + cx * self.CELL, y0 + cy * self.CELL
                hi_x, hi_y = lo_x + self.CELL, lo_y + self.CELL
                # Distance between the cell and each lane box (0 when they overlap).
                dx = np.maximum(0.0, np.maximum(boxes[:, 0] - hi_x, lo_x - boxes[:, 2]))
                dy = np.maximum(0.0, np.maximum(boxes[:, 1] - hi_y, lo_y - boxes[:, 3]))
                near = np.flatnonzero(np.hypot(dx, dy) <= self.MARGIN)
                self._cells[cx][cy] = tuple((int(k), *(float(v) for v in boxes[k])) for k in near)

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        cx = int((position[0] - self._origin[0]) // self.CELL)
        cy = int((position[1] - self._origin[1]) // self.CELL)
        if 0 <= cx < self._shape[0] and 0 <= cy < self._shape[1]:
            candidates = self._cells[cx][cy]
            if candidates:
                px, py = float(position[0]), float(position[1])
                # A lower bound of each lane's score: the Chebyshev distance to its box.
                bounds = sorted(
                    (max(x0 - px, px - x1, y0 - py, py - y1, 0.0), k) for k, x0, y0, x1, y1 in candidates
                )
                lanes = self._lanes
                best_k, best_d = -1, math.inf
                for bound, k in bounds:
                    if bound > best_d:
                        break
                    d = lanes[k].distance_with_heading(position, heading)
                    if d < best_d or (d == best_d and k < best_k):
                        best_k, best_d = k, d
                if best_d <= self.MARGIN:
                    return self._indexes[best_k]
        return super().get_closest_lane_index(position, heading)
