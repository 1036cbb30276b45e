"""Roads of the town: stock ``RegulatedRoad`` with an intersection manager, and a fast version.

:class:`TownRoad` keeps stock ``RegulatedRoad``'s rhythm (right-of-way decided a few times a
second, yielding cars held) with the rule a town needs. Stock's rule (predict each pair 3 s ahead
at constant speed; the lower-priority car brakes) crashes and gridlocks in a grid of 4-way
intersections, so each intersection runs first-come-first-served reservations:

- a car claims an intersection when it comes within :attr:`TownRoad.CLAIM_DISTANCE` of it, naming
  the connector lane it will take;
- it is granted the intersection when no car inside or already granted takes a conflicting
  connector (one whose centre line comes within 3.2 m of its own: crossings and merges; see
  :func:`actors.town.network._connector_conflicts`), and no conflicting car has claimed it
  :attr:`TownRoad.PRIORITY_AFTER_S` earlier (first come, first served for those who wait long);
  until then it stops at the line. A grant is never taken back, so a car never has to brake
  after it was told to go;
- a car inside never waits for the manager (it clears the box); the claim ends when it leaves;
- vehicles that obey no rule (the ego, a risky car driving an edited trajectory) hold the box while
  they are in it (or about to enter it) and conflict with every connector.

:class:`FastTownRoad` computes exactly the same thing faster: numpy pre-checks before the exact
pairwise tests of stock (neighbours, collisions), with positions computed once per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex
from highway_env.vehicle.objects import Landmark, RoadObject

from actors.town.layout import HALF_BOX
from actors.town.network import TownNetwork


@dataclass
class Claim:
    """A vehicle's reservation of an intersection."""

    order: int
    since: int  # road step of the claim
    connector: LaneIndex | None  # None: a vehicle that obeys no rule, conflicting with every connector
    inside: bool = False
    granted: bool = False


class TownRoad(RegulatedRoad):
    """A town road: stock regulation rhythm, the town's intersection manager."""

    network: TownNetwork
    REGULATION_FREQUENCY = 5
    """Right-of-way passes per second [Hz] (stock: 2)."""
    CLAIM_DISTANCE = 22.0
    """[m] Cars claim an intersection this far (centre to the stop line) before it."""
    ENTER_DISTANCE = 3.0
    """[m] Vehicles that obey no rule hold an intersection from this far before it."""
    PRIORITY_AFTER_S = 4.0
    """[s] A claim this much older than a conflicting one goes first (no starvation)."""

    def __init__(self, network: TownNetwork, np_random: np.random.Generator) -> None:
        super().__init__(network=network, np_random=np_random, neighbour_vehicles_connected_lanes=True)
        self.claims: dict[str, dict[int, Claim]] = {}
        self._claim_counter = 0
        self._dt = 1 / 15

    def step(self, dt: float) -> None:
        self._dt = dt
        super().step(dt)

    def search_lanes(self, vehicle: RoadObject, lane_index: LaneIndex) -> list[tuple[AbstractLane, float]]:
        """The lanes IDM looks for a leader or a follower on, with their offset along the lane.

        Stock (with connected lanes) searches every lane leaving the end of this one; a town car
        searches only the next lane of its route, so that cars on connectors it will not take (the
        intersection manager keeps those apart) do not hold it up.
        """
        return self._search_lanes(lane_index, self._route_next(vehicle, lane_index))

    @staticmethod
    def _route_next(vehicle: RoadObject, lane_index: LaneIndex) -> str | None:
        """The node a town car's route takes after ``lane_index`` (None: search every next lane)."""
        if getattr(vehicle, "obeys_rules", False) and vehicle.route:
            return next((r[1] for r in vehicle.route if r[0] == lane_index[1]), None)
        return None

    def _search_lanes(self, lane_index: LaneIndex, chosen: str | None) -> list[tuple[AbstractLane, float]]:
        lane = self.network.get_lane(lane_index)
        lanes_offsets: list[tuple[AbstractLane, float]] = [(lane, 0)]
        _from, _to, _id = lane_index
        nexts = self.network.graph.get(_to, {})
        if chosen in nexts:
            nexts = {chosen: nexts[chosen]}
        for next_lanes in nexts.values():
            if _id < len(next_lanes):
                lanes_offsets.append((next_lanes[_id], lane.length))
            elif next_lanes:
                lanes_offsets.append((next_lanes[0], lane.length))
        for prev_lanes in self._previous_lanes(_from):
            if _id < len(prev_lanes):
                prev_lane = prev_lanes[_id]
            elif prev_lanes:
                prev_lane = prev_lanes[0]
            else:
                continue
            lanes_offsets.append((prev_lane, -prev_lane.length))
        return lanes_offsets

    def _previous_lanes(self, node: str) -> list[list[AbstractLane]]:
        return [to_dict[node] for to_dict in self.network.graph.values() if node in to_dict]

    def _candidates(
        self, lanes_offsets: list[tuple[AbstractLane, float]]
    ) -> tuple[list[RoadObject], list[list[bool]] | np.ndarray]:
        """Objects that may be on the search lanes, and per lane whether to test them (all here)."""
        items = self.vehicles + self.objects
        return items, [[True] * len(lanes_offsets)] * len(items)

    def neighbour_vehicles(
        self, vehicle: RoadObject, lane_index: LaneIndex | None = None
    ) -> tuple[RoadObject | None, RoadObject | None]:
        """Stock ``Road.neighbour_vehicles`` over :meth:`search_lanes`."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        lanes_offsets = self.search_lanes(vehicle, lane_index)
        items, tests = self._candidates(lanes_offsets)
        for v, row in zip(items, tests, strict=True):
            if v is vehicle or isinstance(v, Landmark):
                continue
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

    def _intersection_state(self, v: RoadObject) -> tuple[str, LaneIndex | None, bool] | None:
        """(intersection, connector or None, inside?) for a vehicle at or near an intersection."""
        obeys = getattr(v, "obeys_rules", False)
        if not obeys:  # where it physically is: inside a box, or about to enter one
            reach = HALF_BOX + self.ENTER_DISTANCE
            for box, centre in self.network.layout.centres.items():
                dx, dy = v.position[0] - centre[0], v.position[1] - centre[1]
                if abs(dx) <= reach and abs(dy) <= reach:
                    return box, None, abs(dx) <= HALF_BOX and abs(dy) <= HALF_BOX
            return None
        index = v.target_lane_index
        if index is None:
            return None
        key = (index[0], index[1])
        if key in self.network.connectors:
            return index[0].split(".", 1)[0], (index if obeys else None), True
        if not index[1].endswith(".in"):
            return None
        lane = self.network.get_lane(index)
        remaining = lane.length - lane.local_coordinates(v.position)[0]
        if remaining > self.CLAIM_DISTANCE:
            return None
        nxt = next((r for r in v.route or [] if r[0] == index[1]), None)
        if nxt is None:
            return None
        return index[1].split(".", 1)[0], (nxt[0], nxt[1], index[2]), False

    def enforce_road_rules(self) -> None:
        """Update claims in vehicle order, then tell each approaching car whether it must wait."""
        present: dict[int, tuple[str, LaneIndex | None, bool]] = {}
        for v in self.vehicles:
            state = self._intersection_state(v)
            if state is not None:
                present[id(v)] = state
        for box, claims in self.claims.items():
            for key in [k for k in claims if present.get(k, (None,))[0] != box]:
                del claims[key]
        for v in self.vehicles:
            state = present.get(id(v))
            if state is None:
                if getattr(v, "obeys_rules", False):
                    v.must_wait = False
                continue
            box, connector, inside = state
            claims = self.claims.setdefault(box, {})
            claim = claims.get(id(v))
            if claim is None:
                self._claim_counter += 1
                claim = claims[id(v)] = Claim(self._claim_counter, self.steps, connector)
            claim.connector, claim.inside = connector, inside
            if inside or not getattr(v, "obeys_rules", False):
                claim.granted = True
        priority_steps = self.PRIORITY_AFTER_S / self._dt
        for claims in self.claims.values():
            for key, claim in sorted(claims.items(), key=lambda item: item[1].order):
                if claim.granted:
                    continue
                conflicting = self.network.conflicts.get(claim.connector, frozenset())
                claim.granted = not any(
                    (other.granted or other.since + priority_steps < claim.since)
                    and (other.connector is None or other.connector in conflicting)
                    for other_key, other in claims.items()
                    if other_key != key
                )
        for v in self.vehicles:
            if getattr(v, "obeys_rules", False):
                state = present.get(id(v))
                v.must_wait = state is not None and not self.claims[state[0]][id(v)].granted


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
        self._search_cache: dict[tuple, tuple[list, np.ndarray]] = {}
        self._boxes_of: dict[int, np.ndarray] = {}
        self._lane_reach: dict[int, np.ndarray] = {}
        self._prev_lanes: dict[str, list[list[AbstractLane]]] = {}
        for to_dict in network.graph.values():
            for _to, lanes in to_dict.items():
                self._prev_lanes.setdefault(_to, []).append(lanes)
        lanes = network.lanes_list()
        for lane, box in zip(lanes, _reach_boxes(lanes, margin=1.0), strict=True):
            self._lane_reach[id(lane)] = box

    def _previous_lanes(self, node: str) -> list[list[AbstractLane]]:
        return self._prev_lanes.get(node, [])

    # -- positions, computed once per simulation frame --------------------------------------
    def positions(self) -> np.ndarray:
        """Positions of ``vehicles + objects`` (rows in that order), cached until the next step."""
        if self._positions is None or len(self._positions) != len(self.vehicles) + len(self.objects):
            items = self.vehicles + self.objects
            self._positions = np.array([o.position for o in items]) if items else np.zeros((0, 2))
        return self._positions

    def act(self) -> None:
        self._positions = None
        super().act()

    # -- neighbours ----------------------------------------------------------------------------
    def search_lanes(self, vehicle: RoadObject, lane_index: LaneIndex) -> list[tuple[AbstractLane, float]]:
        key = (lane_index, self._route_next(vehicle, lane_index))
        cached = self._search_cache.get(key)
        if cached is None:
            lanes_offsets = self._search_lanes(*key)
            boxes = np.array([self._lane_reach[id(lane_)] for lane_, _ in lanes_offsets])
            cached = self._search_cache[key] = (lanes_offsets, boxes)
            self._boxes_of[id(lanes_offsets)] = boxes
        return cached[0]

    def _candidates(
        self, lanes_offsets: list[tuple[AbstractLane, float]]
    ) -> tuple[list[RoadObject], list[list[bool]] | np.ndarray]:
        """Only the objects inside some search lane's reach box, with the box test per lane."""
        items = self.vehicles + self.objects
        pos = self.positions()
        boxes = self._boxes_of[id(lanes_offsets)]
        inside = (
            (pos[:, None, 0] >= boxes[None, :, 0])
            & (pos[:, None, 0] <= boxes[None, :, 2])
            & (pos[:, None, 1] >= boxes[None, :, 1])
            & (pos[:, None, 1] <= boxes[None, :, 3])
        )
        keep = np.flatnonzero(inside.any(axis=1))
        return [items[k] for k in keep], inside[keep]

    # -- dynamics and collisions --------------------------------------------------------------
    def step(self, dt: float) -> None:
        self._dt = dt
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
