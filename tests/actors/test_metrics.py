"""Episode metrics on scripted drives."""

import numpy as np
import pytest

from actors.driver import RouteFollower
from tests.conftest import make_env, straight_episode


def test_route_follower_completes_its_route():
    env = make_env(map="town-a", vehicles_count=0, duration=300.0)
    env.reset(seed=0, options={"episode": straight_episode()})
    world = env.unwrapped
    driver = RouteFollower(world)
    for _ in range(2000):
        _, _, terminated, truncated, info = env.step(driver.action())
        if terminated or truncated:
            break
    assert info["end_reason"] == "arrived" and terminated
    assert info["route_completion"] == pytest.approx(1.0, abs=0.01)
    # Distance driven is the route's length, less what pure pursuit cuts off the corners.
    assert info["distance_m"] == pytest.approx(world.route.length, rel=0.02)
    assert 10.0 < info["avg_speed_kmh"] < 25.0
    assert info["collided"] is False and info["collision_speed_kmh"] == 0.0
    assert info["collided_with"] is None


def test_driving_into_a_parked_car_records_partner_and_speed():
    spec = straight_episode(min_length=60.0)
    env = make_env(map="town-a", vehicles_count=0)
    env.reset(seed=0, options={"episode": spec})
    world = env.unwrapped
    parked = world.add_parked_car(tuple(spec.start), spec.start_s + 40.0)
    speeds = []
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 0.6], dtype=np.float32))
        if terminated or truncated:
            break
        speeds.append(info["speed_kmh"])
    assert terminated and info["end_reason"] == "collision"
    assert info["collided"] is True and info["collided_with"] == parked
    # The speed at impact: between the speed one policy step earlier and that plus 0.2 s of throttle.
    assert speeds[-1] - 1.0 <= info["collision_speed_kmh"] <= speeds[-1] + 3.6 * 0.2 * 3.0
    assert info["collision_speed_kmh"] > 15.0
    assert reward < -5.0  # the terminal collision penalty
    # 40 m to the parked car's centre, minus the two half-lengths.
    assert info["distance_m"] == pytest.approx(35.0, abs=1.5)


@pytest.mark.parametrize(("offroute_max_m", "reason"), [(0.0, "off_road"), (3.0, "off_route")])
def test_leaving_the_road_or_the_route_ends_the_episode(offroute_max_m: float, reason: str) -> None:
    """Steering hard left: 3 m off the route lane's centre ends it first (VLM-RL's off-track
    rule, the default); with that rule off, leaving the drivable area does."""
    env = make_env(map="town-a", vehicles_count=0, offroute_max_m=offroute_max_m)
    env.reset(seed=0, options={"episode": straight_episode()})
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(np.array([1.0, 0.5], dtype=np.float32))
        if terminated or truncated:
            break
    assert terminated and info["end_reason"] == reason
    assert reward < -5.0  # the terminal penalty
    if reason == "off_route":
        assert abs(env.unwrapped.lateral) > 3.0
