"""Challenging episodes with edit sources that are absent, slow, or answering."""

from concurrent.futures import Future

import numpy as np

from actors.driver import RouteFollower
from proto.edit import EditRequest, EditResponse
from tests.conftest import make_env


class NeverAnswers:
    """An edit source whose answer never comes (a hung editor)."""

    def __init__(self) -> None:
        self.requests: list[EditRequest] = []

    def submit(self, request: EditRequest) -> Future[EditResponse]:
        self.requests.append(request)
        return Future()


def _challenging_env(source, **config):
    env = make_env(map="town-a", edit_deadline_s=0.05, **config)
    world = env.unwrapped
    world.edit_source = source
    spec = world.random_episode(np.random.default_rng(11), kind="challenging")
    env.reset(seed=0, options={"episode": spec})
    return env, world


def _drive(env, world, steps=400):
    driver = RouteFollower(world)
    info = {}
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(driver.action())
        if info["adversary_events"] or terminated or truncated:
            break
    return info


def test_slow_editor_falls_back_as_late_and_the_risky_car_drives_itself_on():
    source = NeverAnswers()
    env, world = _challenging_env(source)
    info = _drive(env, world)
    assert info["adversary_events"], "no risky agent came inside the hazard circle"
    event = info["adversary_events"][0]
    assert event["status"] == "fallback" and event["reason"] == "late"
    assert source.requests, "the editor was asked"
    risky = next(v for v in world.road.vehicles if v.vehicle_id == event["risky_id"])
    # No answer, no T_final: nothing is replayed (a raw T_base need not be a car's motion); the
    # car keeps its own driving, and the encounter is over.
    assert risky.scripted is None and risky.obeys_rules
    assert world.risky_vehicle is None
    speed = risky.speed
    env.step(np.zeros(2))
    assert abs(risky.speed - speed) <= 0.2 * 6.0 + 1e-9  # its own driver: within its accel limits


def test_no_editor_is_counted_and_normal_episodes_have_no_encounters():
    env, world = _challenging_env(None)
    info = _drive(env, world)
    assert info["adversary_events"][0]["reason"] == "no_editor"
    normal = make_env(map="town-a")
    normal.unwrapped.edit_source = NeverAnswers()
    spec = normal.unwrapped.random_episode(np.random.default_rng(11), kind="normal")
    normal.reset(seed=0, options={"episode": spec})
    driver = RouteFollower(normal.unwrapped)
    for _ in range(100):
        _, _, _, _, info = normal.step(driver.action())
    assert info["adversary_events"] == [] and normal.unwrapped.edit_source.requests == []


def test_risky_car_returns_to_traffic_after_its_script():
    env, world = _challenging_env(None, encounter_cooldown_s=1000.0)
    info = _drive(env, world)
    risky = next(v for v in world.road.vehicles if v.vehicle_id == info["adversary_events"][0]["risky_id"])
    world.vehicle.collidable = False  # this test is about the script's end, not a crash
    for _ in range(25):  # 60 frames at 15 Hz last 4 s = 20 policy steps
        env.step(np.array([0.0, 0.0], dtype=np.float32))
    assert risky.scripted is None and risky.obeys_rules and world.risky_vehicle is None
    assert risky.route and len(risky.route) >= 2
