"""Challenging episodes with edit sources that are absent, slow, or answering."""

from concurrent.futures import Future

import numpy as np

from actors.adversary.encounter import fallback_trajectory
from actors.driver import RouteFollower
from editor_service.postprocess import motion_limit_report
from proto.edit import EditRequest, EditResponse, PostprocessStages, Trajectory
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


def test_slow_editor_falls_back_to_t_base_as_late():
    source = NeverAnswers()
    env, world = _challenging_env(source)
    info = _drive(env, world)
    assert info["adversary_events"], "no risky agent came inside the hazard circle"
    event = info["adversary_events"][0]
    assert event["status"] == "fallback" and event["reason"] == "late"
    request = source.requests[0]
    risky = next(v for v in world.road.vehicles if v.vehicle_id == event["risky_id"])
    assert world.risky_vehicle is risky and risky.scripted is not None
    # It drives T_base through the LQR (the editor's fallback), frame by frame: frame 1 of that
    # trajectory is where it is after the first frame.
    driven = fallback_trajectory(request)
    assert driven.heading is not None and driven is not request.t_base
    assert len(risky.scripted) < request.horizon - 1
    k = request.horizon - 1 - len(risky.scripted)
    assert np.allclose(risky.position, [driven.x[k], driven.y[k]], atol=1e-6)
    assert not risky.obeys_rules


def _zigzag_request(lqr: bool) -> EditRequest:
    """A request whose T_base zig-zags 1.5 m either side every 0.4 s at 6 m/s: no car drives that."""
    from tests.editor_service.test_backends import make_request

    request = make_request("same_ahead", horizon=60)
    t = np.arange(60) / request.fps
    x = request.risky.x + 6.0 * t
    y = request.risky.y + 1.5 * np.sign(np.sin(2 * np.pi * t / 0.8)) * (t > 0)
    zigzag = Trajectory(fps=request.fps, x=x.tolist(), y=y.tolist())
    return request.model_copy(
        update={"t_base": zigzag, "postprocess": PostprocessStages(bspline=True, fusion=True, lqr=lqr)}
    )


def test_a_fallback_without_an_answer_drives_t_base_inside_the_motion_limits():
    request = _zigzag_request(lqr=True)
    raw = motion_limit_report(request.t_base, initial_heading=request.risky.heading, spec=request.risky_spec)
    assert raw.exceeds_any  # replaying T_base as it is (the old fallback) is no car's motion
    driven = fallback_trajectory(request)
    report = motion_limit_report(driven, initial_steering=0.0, spec=request.risky_spec)
    assert not report.exceeds_any
    assert len(driven) == request.horizon and driven.x[0] == request.risky.x
    # w/o PP (the LQR stage off) there is nothing to drive it with: T_base as it is
    assert fallback_trajectory(_zigzag_request(lqr=False)) == request.t_base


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
