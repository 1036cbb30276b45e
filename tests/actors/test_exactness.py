"""The fast classes compute exactly what the reference (stock highway-env mechanics) classes do."""

import numpy as np
import pytest

from actors.driver import RouteFollower
from tests.conftest import make_env


@pytest.mark.slow
def test_fast_classes_match_the_reference_for_500_steps():
    envs = [make_env(map="town-a", implementation=impl) for impl in ("fast", "reference")]
    worlds = [env.unwrapped for env in envs]
    drivers = [RouteFollower(world) for world in worlds]
    seed = 0
    for env in envs:
        env.reset(seed=seed)
    worst = 0.0
    for _ in range(500):
        actions = [driver.action() for driver in drivers]
        assert np.array_equal(actions[0], actions[1])
        results = [env.step(a) for env, a in zip(envs, actions, strict=True)]
        states = [
            np.array([[*v.position, v.heading, v.speed] for v in world.road.vehicles]) for world in worlds
        ]
        assert states[0].shape == states[1].shape
        worst = max(worst, float(np.max(np.abs(states[0] - states[1]))))
        assert worst <= 1e-9
        assert [v.lane_index for v in worlds[0].road.vehicles] == [
            v.lane_index for v in worlds[1].road.vehicles
        ]
        assert results[0][1] == pytest.approx(results[1][1], abs=1e-9)
        if results[0][2] or results[0][3]:
            assert results[1][2] or results[1][3]
            seed += 1
            for env in envs:
                env.reset(seed=seed)
