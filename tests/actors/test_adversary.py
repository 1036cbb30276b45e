"""Risky-agent choice (the rule table), T_base, and the scene sent to the editor."""

import base64
import math

import cv2
import numpy as np
import pytest

from actors.adversary.risky import choose_risky, relative_mode
from actors.adversary.scene import build_request
from actors.adversary.tbase import along, ctrv, estimate_yaw_rate, fuse, t_base
from actors.driver import RouteFollower
from actors.town.world import layout_of
from tests.conftest import make_env

EAST = 0.0


@pytest.mark.parametrize(
    ("agent_xy", "agent_heading", "at_intersection", "expected"),
    [
        ((20.0, 0.3), EAST, False, "same_ahead"),
        ((-15.0, -0.5), EAST, False, "same_behind"),
        ((5.0, 4.0), EAST, False, "adjacent_left"),
        ((5.0, -4.0), EAST, False, "adjacent_right"),
        ((30.0, 4.0), math.pi, False, "opposite"),
        ((20.0, -10.0), math.pi / 2, True, "crossing"),
        ((20.0, -10.0), math.pi / 2, False, "adjacent_right"),
    ],
)
def test_relative_mode_rule_table(agent_xy, agent_heading, at_intersection, expected):
    mode = relative_mode(np.zeros(2), EAST, np.array(agent_xy), agent_heading, at_intersection)
    assert mode == expected


def test_choose_risky_takes_the_closest_car_inside_the_circle():
    layout = layout_of("town-a")
    ego = np.array([45.0, -2.0])  # mid-block on the bottom road of town-a
    others = np.array([[75.0, -2.0], [60.0, -2.0], [45.0, 30.0]])
    headings = np.zeros(3)
    choice = choose_risky(layout, ego, EAST, others, headings, 25.0, np.random.default_rng(0))
    assert choice.vehicle_index == 1 and choice.maneuver == "sudden_brake"
    assert choice.is_intersection is False
    assert choose_risky(layout, ego, EAST, others, headings, 10.0, np.random.default_rng(0)) is None
    # Oncoming: either of the paper's two maneuvers, by the seed.
    seen = {
        choose_risky(
            layout, ego, EAST, np.array([[60.0, 2.0]]), np.array([math.pi]), 25.0, np.random.default_rng(s)
        ).maneuver
        for s in range(20)
    }
    assert seen == {"lane_encroachment", "u_turn"}


def test_ctrv_straight_and_turning():
    straight = ctrv(0.0, 0.0, EAST, 6.0, 0.0, 16, 15.0)
    assert np.allclose(straight[-1], [6.0, 0.0])  # 15 frames = 1 s at 6 m/s
    turning = ctrv(0.0, 0.0, EAST, 6.0, 0.5, 16, 15.0)
    radius = 6.0 / 0.5
    assert np.allclose(np.linalg.norm(turning - [0.0, radius], axis=1), radius)  # on the circle
    assert estimate_yaw_rate(np.linspace(0, 0.5, 16), 15.0) == pytest.approx(0.5)


def test_t_base_fuses_model_into_map():
    n, fps = 40, 15.0
    # The car drives east but its lane bends north: T_base starts on the CTRV line, ends on the lane.
    lane = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 40.0]])
    base = t_base(0.0, 0.0, EAST, 6.0, np.zeros(8), lane, n, fps)
    model = ctrv(0.0, 0.0, EAST, 6.0, 0.0, n, fps)
    on_lane = along(lane, 6.0, n, fps)
    assert np.allclose(base[0], [0.0, 0.0])
    assert np.allclose(base, fuse(model, on_lane))
    k = n - 1
    assert np.allclose(base[k], (1 - k / n) * model[k] + (k / n) * on_lane[k])
    assert np.linalg.norm(base[-1] - on_lane[-1]) < np.linalg.norm(base[-1] - model[-1])


def _env_with_risky_car(seed: int = 3):
    env = make_env(map="town-a")
    env.reset(seed=seed)
    world = env.unwrapped
    driver = RouteFollower(world)
    for _ in range(1500):
        choice = world.adversary.choose()
        if choice is not None:
            return world, choice
        _, _, terminated, truncated, _ = env.step(driver.action())
        if terminated or truncated:
            seed += 1
            env.reset(seed=seed)
    pytest.fail("no risky agent in 1500 steps")  # pragma: no cover


def test_scene_request_is_complete_and_valid():
    world, choice = _env_with_risky_car()
    others = world.others()
    request, base = build_request(world, choice, request_id="r-1", horizon=40)
    agent = others[choice.vehicle_index]
    assert request.horizon == 40 and len(request.t_base) == 40
    assert np.allclose(base[0], agent.position)
    assert request.risky.x == pytest.approx(agent.position[0])
    assert len(request.risky_past) >= 2 and request.risky_past.x[-1] == pytest.approx(agent.position[0])
    assert request.candidate_lanes and all(len(p) >= 2 for p in request.candidate_lanes)
    assert request.ego_route[0] == pytest.approx(world.route.points_ahead(1)[0].round(3).tolist())
    image = cv2.imdecode(np.frombuffer(base64.b64decode(request.bev.png_base64), np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (request.bev.height_px, request.bev.width_px, 3)
    assert tuple(image[image.shape[0] // 2, image.shape[1] // 2]) == (255, 255, 255)  # the ego, centred
    assert type(request).model_validate_json(request.model_dump_json()) == request
