"""The reward terms against values worked out by hand (defaults of REWARD_DEFAULTS)."""

import math

import pytest

from actors.reward import REWARD_DEFAULTS as C
from actors.reward import d_opt, p_safety, r_angle, r_center, r_follow, r_speed, r_stable, total_reward


def test_r_speed_band():
    """VLM-RL's band: up to 1 at 20 km/h, 1 to 25 km/h, through 0 at 35 km/h and negative past it."""
    assert r_speed(10.0, C) == pytest.approx(0.5)  # half of the 20 km/h lower edge
    assert r_speed(22.0, C) == 1.0
    assert r_speed(30.0, C) == pytest.approx(0.5)  # halfway from 25 to 35 km/h
    assert r_speed(45.0, C) == pytest.approx(-1.0)  # unclipped, as VLM-RL


def test_r_center_angle_stable():
    assert r_center(0.75, C) == pytest.approx(0.75)  # of a 3 m allowance
    assert r_center(-3.0, C) == 0.0
    assert r_angle(math.radians(30), C) == pytest.approx(2 / 3)  # of 90 degrees
    assert r_stable([0.0, 0.4], C) == pytest.approx(0.5)  # std 0.2 m of a 0.4 m allowance
    assert r_stable([0.2], C) == 1.0


def test_r_follow_piecewise():
    v = 5.0  # m/s -> d_opt = 6 + 1.5 * 5 = 13.5 m
    assert d_opt(v, C) == pytest.approx(13.5)
    assert r_follow(None, v, C) == 0.0  # no leader: the limit of opt / gap, nothing for idling
    assert r_follow(2.0, v, C) == 0.0  # below d_danger = 3 m
    assert r_follow(8.25, v, C) == pytest.approx((8.25 - 3) / (13.5 - 3))
    assert r_follow(27.0, v, C) == pytest.approx(0.5)


def test_p_safety_rises_sharply():
    assert p_safety(None, C) == 0.0
    assert p_safety(6.0, C) == 0.0
    assert p_safety(2.5, C) == pytest.approx(1.0)  # 5 / 2.5 - 1
    assert p_safety(0.5, C) == C["safety_max"]


def test_total_reward_combines_terms():
    reward, terms = total_reward(
        speed_ms=5.0,  # 18 km/h: inside the speed band; d_opt = 13.5 m
        lateral_m=0.5,
        heading_error_rad=0.0,
        recent_lateral_m=[0.5, 0.5],
        leader_gap_m=27.0,
        nearest_gap_m=2.5,
        collided=False,
        offroad=False,
        c=C,
    )
    assert terms["r_style"] == pytest.approx(0.75)
    assert reward == pytest.approx(1.0 * 0.75 + 0.5 * 0.5 - 0.5 * 1.0)
    crash, _ = total_reward(
        speed_ms=0,
        lateral_m=0,
        heading_error_rad=0,
        recent_lateral_m=[],
        leader_gap_m=None,
        nearest_gap_m=None,
        collided=True,
        offroad=False,
        c=C,
    )
    assert crash == pytest.approx(-C["collision_penalty"])


def test_standing_still_on_a_free_road_earns_nothing():
    """The idling optimum a 38k-step SAC run found: every term but the speed paid on a free road."""
    common = dict(lateral_m=0.0, heading_error_rad=0.0, recent_lateral_m=[0.0] * 10, nearest_gap_m=None)
    idle, _ = total_reward(speed_ms=0.0, leader_gap_m=None, collided=False, offroad=False, c=C, **common)
    drive, _ = total_reward(speed_ms=6.0, leader_gap_m=None, collided=False, offroad=False, c=C, **common)
    assert idle == 0.0
    assert drive == pytest.approx(1.0)  # 21.6 km/h: inside the speed band
