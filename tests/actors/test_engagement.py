"""Every challenging episode meets its one risky agent early, whatever the ego does."""

import numpy as np
import pytest

from actors.adversary.encounter import ADVERSARY_DEFAULTS
from actors.driver import RouteFollower
from editor_service.backends import make_backend
from services.serial import LocalEditSource
from tests.conftest import make_env


@pytest.fixture(scope="module")
def source():
    with LocalEditSource(make_backend("scripted")) as s:
        yield s


def _episode(source, policy: str, seed: int, **config):
    env = make_env(map="town-a", **({"duration": 20.0} | config))
    world = env.unwrapped
    world.edit_source = source
    spec = world.random_episode(np.random.default_rng(seed), kind="challenging")
    env.reset(seed=seed, options={"episode": spec})
    driver = RouteFollower(world)
    rng = np.random.default_rng(seed)
    info = {}
    while True:
        action = driver.action() if policy == "reference" else rng.uniform(-1, 1, 2).astype(np.float32)
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return world, info


def test_one_encounter_per_episode_by_default(source):
    assert ADVERSARY_DEFAULTS["max_encounters"] == 1
    # a short cooldown: a second encounter would come if more were allowed
    world, info = _episode(source, "reference", 5, encounter_cooldown_s=0.5)
    assert len(info["adversary_events"]) == 1
    assert info["adversary_events"][0]["planned_mode"] is not None  # the placed risky agent
    assert world.adversary.placement is not None


def test_a_random_policy_meets_its_risky_agent_early(source):
    met = []
    for seed in range(3):
        _, info = _episode(source, "random", seed, duration=30.0)
        events = info["adversary_events"]
        met.append(bool(events) and events[0]["status"] == "edited")
        if events:
            assert events[0]["time_s"] < 25.0
    assert all(met), met


def test_placement_can_be_switched_off(source):
    world, _ = _episode(source, "reference", 5, place_risky_agent=False)
    assert world.adversary.placement is None


def test_bad_adversary_config_names_the_key():
    with pytest.raises(ValueError, match=r"max_encounters.*allowed: an integer >= 1"):
        make_env(map="town-a", max_encounters=0)  # highway-env resets on construction


def test_without_an_editor_the_dose_is_still_one_encounter():
    _, info = _episode(None, "reference", 5, encounter_cooldown_s=0.5)
    assert [e["reason"] for e in info["adversary_events"]] == ["no_editor"]


def test_an_oncoming_risky_agent_meets_the_ego_after_the_fusion_hands_over():
    """Placed far and slow enough that, triggered as it enters the hazard circle, it meets the ego
    2.5 s or more later: earlier, the sigmoid fusion still hands the trajectory to T_base (a fast
    car placed 28-36 m ahead met the ego within 1.5-2.5 s of the trigger, and its edits missed)."""
    from actors.adversary.risky import _place

    env = make_env(map="town-a")
    world = env.unwrapped
    rng = np.random.default_rng(0)
    placed = 0
    for seed in range(12):
        env.reset(seed=seed, options={"episode": world.random_episode(rng, kind="normal")})
        network, route = world.road.network, world.route
        placement = _place("opposite", network, route, np.random.default_rng(seed))
        if placement is None:
            continue
        placed += 1
        assert placement.cruise and 3.0 <= placement.speed <= 4.0
        lane = network.get_lane(route.lanes[0])
        room = lane.length - float(lane.local_coordinates(route.points[0])[0])
        ahead = np.linalg.norm(network.get_lane(placement.lane).position(placement.s, 0) - route.points[0])
        assert ahead >= min(34.0, room - 1.0) - 0.5
        # entering a 25 m circle at its speed, against an ego at town speed: time to meet
        assert ADVERSARY_DEFAULTS["hazard_radius_m"] / (placement.speed + 25 / 3.6) >= 2.2
    assert placed >= 6
