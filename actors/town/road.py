"""Roads of the town: right-of-way rules on stock ``RegulatedRoad``, and a fast, exact version.

:class:`TownRoad` keeps stock ``RegulatedRoad``'s mechanics (every half second, predict each pair
of vehicles 3 s ahead at constant speed; if their boxes meet, one yields) and replaces only the
rule that picks who yields, so that a town's intersections flow without crashes:

1. stuck: a car whose IDM leader (within 10 m) is the other car yields: it cannot go anyway;
1. in the way: if one vehicle stands, now, on the path the other is predicted to take, the other
   yields (a car that has stopped inside a crossing cannot get out of the way);
2. impatience: a car that has stood still for more than 5 s goes first (this breaks gridlock,
   where every car in an intersection waits for another);
3. following: if one vehicle is behind the other (it sees the other ahead, the other sees it
   behind), the one behind yields;
4. crossing: a vehicle already inside an intersection goes before one that is not;
5. then the lane priority (straight and right turns before left turns);
6. then stock's tie-break: the one farther from the meeting point yields.

:class:`FastTownRoad` computes exactly the same thing faster: numpy pre-checks before every exact
pairwise test (neighbours, collisions, conflicts) and each vehicle's prediction computed once per
pass instead of once per pair.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, RoadObject

from actors.town.network import TownNetwork


class TownRoad(RegulatedRoad):
    """A town road: stock regulation mechanics with the town's right-of-way rule."""

    network: TownNetwork
    REGULATION_FREQUENCY = 5
    """Right-of-way passes per second [Hz] (stock: 2)."""
    CONFLICT_WIDTH = 1.1
    """Conflict boxes are this many car widths wide (stock: 0.9), a margin for tracking errors."""

    def is_conflict_possible(
        self, v1: Vehicle, v2: Vehicle, horizon: int = 3, step: float = 0.25
    ) -> bool:
        """Stock ``is_conflict_possible`` with :attr:`CONFLICT_WIDTH` wide boxes."""
        times = np.arange(step, horizon, step)
        return self._conflict(
            v1,
            v2,
            v1.predict_trajectory_constant_speed(times),
            v2.predict_trajectory_constant_speed(times),
        )

    @classmethod
    def _conflict(cls, v1: Vehicle, v2: Vehicle, pred1: tuple, pred2: tuple) -> bool:
        """Do the two predicted trajectories meet (same time, overlapping boxes)?"""
        width = cls.CONFLICT_WIDTH
        for p1, h1, p2, h2 in zip(pred1[0], pred1[1], pred2[0], pred2[1], strict=False):
            if np.linalg.norm(p2 - p1) > v1.LENGTH:
                continue
            if utils.rotated_rectangles_intersect(
                (p1, 1.5 * v1.LENGTH, width * v1.WIDTH, h1),
                (p2, 1.5 * v2.LENGTH, width * v2.WIDTH, h2),
            ):
                return True
        return False

    def __init__(self, network: TownNetwork, np_random: np.random.Generator) -> None:
        super().__init__(
            network=network, np_random=np_random, neighbour_vehicles_connected_lanes=True
        )

    def is_inside_intersection(self, vehicle: RoadObject) -> bool:
        index = vehicle.lane_index
        return index is not None and (index[0], index[1]) in self.network.connectors

    def respect_priorities(self, v1: Vehicle, v2: Vehicle) -> Vehicle:
        """Return the vehicle that yields (see the module docstring for the rule)."""
        times = np.arange(0.25, 3, 0.25)
        return self.who_yields(
            v1,
            v2,
            v1.predict_trajectory_constant_speed(times),
            v2.predict_trajectory_constant_speed(times),
        )

    def who_yields(self, v1: Vehicle, v2: Vehicle, pred1: tuple, pred2: tuple) -> Vehicle:
        stuck_1, stuck_2 = self._stuck_behind(v1, v2), self._stuck_behind(v2, v1)
        if stuck_1 != stuck_2:
            return v1 if stuck_1 else v2
        in_way_1 = self._in_the_way(v1, v2, pred2)
        in_way_2 = self._in_the_way(v2, v1, pred1)
        if in_way_1 != in_way_2:
            return v2 if in_way_1 else v1
        impatient_1, impatient_2 = self._impatient(v1), self._impatient(v2)
        if impatient_1 != impatient_2:
            return v2 if impatient_1 else v1
        d12, d21 = v1.front_distance_to(v2), v2.front_distance_to(v1)
        if d12 > 0 > d21:
            return v1
        if d21 > 0 > d12:
            return v2
        in1, in2 = self.is_inside_intersection(v1), self.is_inside_intersection(v2)
        if in1 != in2:
            return v2 if in1 else v1
        if v1.lane.priority != v2.lane.priority:
            return v2 if v1.lane.priority > v2.lane.priority else v1
        return v1 if d12 > d21 else v2

    IMPATIENCE_S = 5.0
    """A car that has stood still this long goes before cars that have not [s] (breaks gridlock)."""

    @classmethod
    def _impatient(cls, vehicle: Vehicle) -> bool:
        return getattr(vehicle, "waited_s", 0.0) > cls.IMPATIENCE_S

    STUCK_DISTANCE = 10.0
    """[m] A car whose IDM leader is the other car, this close, cannot go first."""

    def _stuck_behind(self, mover: Vehicle, blocker: Vehicle) -> bool:
        """Is ``blocker`` the car ``mover``'s IDM follows, within :attr:`STUCK_DISTANCE`?"""
        if not isinstance(mover, ControlledVehicle):
            return False
        front, _ = self.neighbour_vehicles(mover, mover.lane_index)
        return front is blocker and mover.lane_distance_to(blocker) < self.STUCK_DISTANCE

    @staticmethod
    def _in_the_way(blocker: Vehicle, mover: Vehicle, mover_pred: tuple) -> bool:
        """Does ``blocker``, where it is now, stand on the path ``mover`` is predicted to take?"""
        box = (blocker.position, blocker.LENGTH, blocker.WIDTH, blocker.heading)
        reach = blocker.LENGTH + mover.LENGTH
        for p, h in zip(mover_pred[0], mover_pred[1], strict=False):
            if np.linalg.norm(p - blocker.position) > reach:
                continue
            if utils.rotated_rectangles_intersect(box, (p, mover.LENGTH, mover.WIDTH, h)):
                return True
        return False


def _reach_boxes(lanes: list[AbstractLane], margin: float) -> np.ndarray:
    """For each lane, a box containing every point that ``lane.on_lane(point, margin=...)`` accepts."""
    from actors.town.network import _lane_bbox

    boxes = np.array([_lane_bbox(lane) for lane in lanes])
    # on_lane: |lateral| <= width/2 + margin and -VEHICLE_LENGTH <= s < length + VEHICLE_LENGTH.
    pad = np.array([lane.width_at(0) / 2 + margin + lane.VEHICLE_LENGTH + 0.5 for lane in lanes])
    boxes[:, 0] -= pad
    boxes[:, 1] -= pad
    boxes[:, 2] += pad
    boxes[:, 3] += pad
    return boxes


class FastTownRoad(TownRoad):
    """:class:`TownRoad` with the same results in less time."""

    def __init__(self, network: TownNetwork, np_random: np.random.Generator) -> None:
        super().__init__(network, np_random)
        self._positions: np.ndarray | None = None
        self._lane_reach: dict[int, np.ndarray] = {}
        self._prev_lanes: dict[str, list[list[AbstractLane]]] = {}
        for to_dict in network.graph.values():
            for _to, lanes in to_dict.items():
                self._prev_lanes.setdefault(_to, []).append(lanes)
        lanes = network.lanes_list()
        for lane, box in zip(lanes, _reach_boxes(lanes, margin=1.0), strict=True):
            self._lane_reach[id(lane)] = box

    # -- positions, computed once per simulation frame --------------------------------------
    def positions(self) -> np.ndarray:
        """Positions of ``vehicles + objects`` (rows in that order), cached until the next step."""
        if self._positions is None or len(self._positions) != len(self.vehicles) + len(
            self.objects
        ):
            items = self.vehicles + self.objects
            self._positions = (
                np.array([o.position for o in items]) if items else np.zeros((0, 2))
            )
        return self._positions

    def act(self) -> None:
        self._positions = None
        super().act()

    # -- neighbours ----------------------------------------------------------------------------
    def neighbour_vehicles(
        self, vehicle: RoadObject, lane_index=None
    ) -> tuple[RoadObject | None, RoadObject | None]:
        """Stock ``Road.neighbour_vehicles``, testing only objects that can be on the lanes."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        lanes_offsets: list[tuple[AbstractLane, float]] = [(lane, 0)]
        _from, _to, _id = lane_index
        for next_lanes in self.network.graph.get(_to, {}).values():
            if _id < len(next_lanes):
                lanes_offsets.append((next_lanes[_id], lane.length))
            elif next_lanes:
                lanes_offsets.append((next_lanes[0], lane.length))
        for prev_lanes in self._prev_lanes.get(_from, []):
            if _id < len(prev_lanes):
                prev_lane = prev_lanes[_id]
            elif prev_lanes:
                prev_lane = prev_lanes[0]
            else:
                continue
            lanes_offsets.append((prev_lane, -prev_lane.length))

        items = self.vehicles + self.objects
        pos = self.positions()
        boxes = np.array([self._lane_reach[id(lane_)] for lane_, _ in lanes_offsets])
        inside = (
            (pos[:, None, 0] >= boxes[None, :, 0])
            & (pos[:, None, 0] <= boxes[None, :, 2])
            & (pos[:, None, 1] >= boxes[None, :, 1])
            & (pos[:, None, 1] <= boxes[None, :, 3])
        )
        for k in np.flatnonzero(inside.any(axis=1)):
            v = items[k]
            if v is vehicle or isinstance(v, Landmark):
                continue
            row = inside[k]
            for m, (search_lane, offset) in enumerate(lanes_offsets):
                if not row[m]:
                    continue
                s_v, lat_v = search_lane.local_coordinates(v.position)
                if not search_lane.on_lane(v.position, s_v, lat_v, margin=1):
                    continue
                s_v += offset
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front = s_v
                    v_front = v
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear = s_v
                    v_rear = v
                break
        return v_front, v_rear

    # -- dynamics and collisions --------------------------------------------------------------
    def step(self, dt: float) -> None:
        self.steps += 1
        if self.steps % int(1 / dt / self.REGULATION_FREQUENCY) == 0:
            self.enforce_road_rules()
        for vehicle in self.vehicles:
            vehicle.step(dt)
        self._positions = None
        vehicles = self.vehicles
        n = len(vehicles)
        if n > 1:
            pos = self.positions()[:n]
            reach = np.array([(v.diagonal / 2, v.speed * dt) for v in vehicles])
            dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
            # Stock's spherical pre-check for the pair (i, j), i < j, plus a little slack: the
            # exact test below decides.
            bound = reach[:, None, 0] + reach[None, :, 0] + reach[:, None, 1] + 1e-6
            candidates = np.argwhere(np.triu(dist <= bound, k=1))
            for i, j in candidates:
                vehicles[i].handle_collisions(vehicles[j], dt)
        if self.objects:
            for vehicle in vehicles:
                for other in self.objects:
                    vehicle.handle_collisions(other, dt)

    # -- right of way -------------------------------------------------------------------------
    HORIZON_TIMES = np.arange(0.25, 3, 0.25)
    """Stock ``is_conflict_possible`` sample times [s]."""

    def enforce_road_rules(self) -> None:
        for v in self.vehicles:
            if getattr(v, "is_yielding", False):
                if v.yield_timer >= self.YIELD_DURATION * self.REGULATION_FREQUENCY:
                    v.target_speed = v.lane.speed_limit
                    delattr(v, "color")
                    v.is_yielding = False
                else:
                    v.yield_timer += 1
        vehicles = self.vehicles
        n = len(vehicles)
        if n < 2:
            return
        predictions = [v.predict_trajectory_constant_speed(self.HORIZON_TIMES) for v in vehicles]
        points = np.array([np.array(p[0]) for p in predictions])  # (n, T, 2)
        dist = np.linalg.norm(points[:, None] - points[None, :], axis=-1)  # (n, n, T)
        lengths = np.array([v.LENGTH for v in vehicles])
        close = (dist <= lengths[:, None, None] + 1e-6).any(axis=-1)
        for i, j in np.argwhere(np.triu(close, k=1)):
            v1, v2 = vehicles[i], vehicles[j]
            if not self._conflict(v1, v2, predictions[i], predictions[j]):
                continue
            yielding = self.who_yields(v1, v2, predictions[i], predictions[j])
            if (
                yielding is not None
                and isinstance(yielding, ControlledVehicle)
                and not isinstance(yielding, MDPVehicle)
            ):
                yielding.color = self.YIELDING_COLOR
                yielding.target_speed = 0
                yielding.is_yielding = True
                yielding.yield_timer = 0
