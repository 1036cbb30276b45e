"""Putting a town together: network, road and traffic, in the fast or the reference classes."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from highway_env.road.road import LaneIndex

from actors.town.layout import ROAD_SPEED_LIMIT, TownLayout, make_layout
from actors.town.network import FastTownNetwork, TownNetwork
from actors.town.road import FastTownRoad, TownRoad
from actors.town.vehicles import EgoVehicle, FastTownCar, TownCar


@dataclass(frozen=True)
class ClassSet:
    """Which implementation builds the world: ``fast`` (default) or ``reference`` (stock mechanics)."""

    network: type[TownNetwork]
    road: type[TownRoad]
    car: type[TownCar]
    ego: type[EgoVehicle]


CLASS_SETS = {
    "fast": ClassSet(FastTownNetwork, FastTownRoad, FastTownCar, EgoVehicle),
    "reference": ClassSet(TownNetwork, TownRoad, TownCar, EgoVehicle),
}


@lru_cache(maxsize=16)
def layout_of(map_name: str) -> TownLayout:
    return make_layout(map_name)


@lru_cache(maxsize=16)
def network_of(map_name: str, implementation: str = "fast") -> TownNetwork:
    """The road network of a map; built once per process (lanes are immutable)."""
    return CLASS_SETS[implementation].network(layout_of(map_name))


SPAWN_GAP = 14.0
"""Minimum distance between spawned cars [m]."""
SPAWN_CLEARANCE = 25.0
"""Minimum distance between a spawned car and the ego's start [m]."""


def spawn_traffic(
    road: TownRoad,
    car_class: type[TownCar],
    count: int,
    rng: np.random.Generator,
    keep_clear: list[np.ndarray] | None = None,
) -> list[TownCar]:
    """Place ``count`` IDM cars on random road lanes, apart from each other and from ``keep_clear``."""
    network = road.network
    roads = network.road_lane_keys
    clear = list(keep_clear or [])
    cars: list[TownCar] = []
    attempts = 0
    while len(cars) < count:
        attempts += 1
        if attempts > 200 * (count + 1):
            raise ValueError(
                f"vehicles_count={count}: could not place that many cars on this map with "
                f"{SPAWN_GAP} m between them; use fewer vehicles"
            )
        index: LaneIndex = roads[int(rng.integers(len(roads)))]
        lane = network.get_lane(index)
        # Outside the intersection manager's claim zone, so that nobody starts inside a decision.
        s = float(rng.uniform(5.0, max(6.0, lane.length - TownRoad.CLAIM_DISTANCE - 5.0)))
        position = lane.position(s, 0)
        if any(np.linalg.norm(position - p) < SPAWN_CLEARANCE for p in clear):
            continue
        if any(np.linalg.norm(position - c.position) < SPAWN_GAP for c in cars):
            continue
        speed = float(rng.uniform(0.5, 1.0) * ROAD_SPEED_LIMIT)
        car = car_class(
            road,
            position,
            heading=lane.heading_at(s),
            speed=speed,
            target_lane_index=index,
            target_speed=ROAD_SPEED_LIMIT,
            route=[index],
        )
        car.randomize_behavior()
        car.vehicle_id = len(cars) + 1
        car.extend_route()
        cars.append(car)
        road.vehicles.append(car)
    return cars
