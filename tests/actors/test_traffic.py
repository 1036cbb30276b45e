"""Town traffic flows without crashes: 5 simulated minutes per map, the ego kept out of the way."""

import numpy as np
import pytest

from actors.town.layout import MAPS
from tests.conftest import make_env


@pytest.mark.slow
@pytest.mark.parametrize("map_name", sorted(MAPS))
def test_five_minutes_of_traffic(map_name):
    env = make_env(map=map_name, duration=1e9)
    env.reset(seed=0)
    world = env.unwrapped
    ego = world.vehicle
    ego.position[:] = [-1000.0, -1000.0]  # parked far off the map
    ego.collidable = False
    cars = world.others()
    assert len(cars) == 20
    dt = 1 / world.config["simulation_frequency"]
    travelled = np.zeros(len(cars))
    still = np.zeros(len(cars))
    longest_still = np.zeros(len(cars))
    for _ in range(int(300 / dt)):
        before = np.array([c.position for c in cars])
        world.road.act()
        world.road.step(dt)
        after = np.array([c.position for c in cars])
        travelled += np.linalg.norm(after - before, axis=1)
        speeds = np.array([c.speed for c in cars])
        still = np.where(speeds < 0.1, still + dt, 0.0)
        longest_still = np.maximum(longest_still, still)
    crashed = [(c.vehicle_id, c.crashed_with) for c in cars if c.crashed]
    assert crashed == []
    assert travelled.min() >= 100.0, travelled.round()
    assert longest_still.max() <= 30.0, longest_still.round(1)
