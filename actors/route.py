"""The ego's route: a lane sequence, its centre line sampled every metre, and progress along it."""

from __future__ import annotations

import itertools
import math

import numpy as np
from highway_env.road.road import LaneIndex

from actors.town.network import TownNetwork

SAMPLE_STEP = 1.0
"""Spacing of the route's centre-line samples [m]."""


class Route:
    """A shortest-by-length lane sequence from a start lane to the end of a destination lane.

    The ego keeps the lane number of its start lane throughout (every edge of a town has lanes 0
    and 1) and the lane discipline of :data:`~actors.town.network.LANE_MOVES` (centre lane: straight
    or left; kerb lane: straight or right), as the background cars do. Progress is the arc length
    of the closest centre-line sample, searched in a window around the last progress so that the
    route may cross itself.
    """

    SEARCH_BACK = 5.0
    SEARCH_AHEAD = 25.0

    def __init__(
        self, network: TownNetwork, start: LaneIndex, start_s: float, destination: LaneIndex
    ) -> None:
        lane_id = start[2]
        if start[:2] == destination[:2]:
            nodes = [start[0], start[1]]
        else:
            between = network.shortest_route(start[1], destination[0], lane_id)
            if not between:
                raise ValueError(f"no route from {start} to {destination}")
            nodes = [start[0], *between, destination[1]]
        self.lanes: list[LaneIndex] = [(a, b, lane_id) for a, b in itertools.pairwise(nodes)]
        points, headings, lane_of = [], [], []
        offset = start_s
        for k, index in enumerate(self.lanes):
            lane = network.get_lane(index)
            s_values = np.arange(offset, lane.length, SAMPLE_STEP)
            offset = 0.0
            if k == len(self.lanes) - 1 or len(s_values) == 0:
                s_values = np.append(s_values, lane.length)
            for s in s_values:
                points.append(lane.position(float(s), 0))
                headings.append(lane.heading_at(float(s)))
                lane_of.append(k)
        self.points = np.array(points)
        self.headings = np.array(headings)
        self.lane_of = np.array(lane_of)
        steps = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.arc = np.concatenate([[0.0], np.cumsum(steps)])
        self.length = float(self.arc[-1])
        self.progress = 0.0
        self._cursor = 0

    def update(self, position: np.ndarray) -> tuple[float, float, float]:
        """Advance progress to the closest sample near the last one.

        Returns (progress [m], signed lateral offset [m] (positive left), route heading [rad]).
        """
        lo = int(np.searchsorted(self.arc, self.arc[self._cursor] - self.SEARCH_BACK))
        hi = int(np.searchsorted(self.arc, self.arc[self._cursor] + self.SEARCH_AHEAD)) + 1
        window = self.points[lo:hi]
        k = lo + int(np.argmin(np.sum((window - position) ** 2, axis=1)))
        self._cursor = max(self._cursor, k)
        self.progress = float(self.arc[self._cursor])
        return self.progress, *self.offset_at(position, k)

    def offset_at(self, position: np.ndarray, k: int) -> tuple[float, float]:
        heading = float(self.headings[k])
        delta = position - self.points[k]
        lateral = -math.sin(heading) * delta[0] + math.cos(heading) * delta[1]
        return float(lateral), heading

    def points_ahead(self, count: int) -> np.ndarray:
        """The next ``count`` centre-line samples (1 m apart) from the current progress on."""
        return self.points[self._cursor : self._cursor + count]

    def waypoints_ahead(self, count: int, spacing: float) -> np.ndarray:
        """``count`` centre-line points every ``spacing`` m ahead of the progress (clamped at the end)."""
        targets = self.progress + spacing * np.arange(1, count + 1)
        idx = np.minimum(np.searchsorted(self.arc, targets), len(self.arc) - 1)
        return self.points[idx]

    def locate(self, points: np.ndarray, ahead: float) -> tuple[np.ndarray, np.ndarray]:
        """For each point: its arc position on the route within ``ahead`` m of the progress, and its
        distance to the route's centre line there (inf if not near that stretch)."""
        lo = self._cursor
        hi = int(np.searchsorted(self.arc, self.progress + ahead)) + 1
        if len(points) == 0 or hi <= lo:
            return np.zeros(len(points)), np.full(len(points), np.inf)
        stretch = self.points[lo:hi]
        d2 = np.sum((points[:, None, :] - stretch[None, :, :]) ** 2, axis=-1)
        k = np.argmin(d2, axis=1)
        return self.arc[lo + k], np.sqrt(d2[np.arange(len(points)), k])

    @property
    def completed(self) -> float:
        return min(1.0, self.progress / self.length) if self.length > 0 else 1.0
