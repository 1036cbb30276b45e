"""T_final is a car's motion: the LQR keeps every MotionLimit on adversarial references, holds the
wheels at standstill, and motion_limit_report measures the limits against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from editor_service.postprocess import (
    LIMIT_NAMES,
    MOTION_LIMITS,
    MotionLimits,
    bicycle_step,
    lqr_track,
    motion_limit_report,
    postprocess,
    steering_now,
    to_trajectory,
)
from proto.edit import PostprocessStages, Trajectory, VehicleSpec, VehicleState
from tests.editor_service.test_postprocess import coordinate, specs

FPS = 15.0
N = 60
SPEC = VehicleSpec()
L = SPEC.wheelbase


def lateral_acceleration(speed: np.ndarray, steering: np.ndarray) -> np.ndarray:
    """``v^2 kappa`` of highway-env's bicycle, ``kappa = 2 sin(atan(tan(delta) / 2)) / L``."""
    return speed**2 * 2.0 * np.sin(np.arctan(0.5 * np.tan(steering))) / L


def assert_within_limits(out: dict[str, np.ndarray], spec: VehicleSpec = SPEC, fps: float = FPS) -> None:
    """Every limit, checked on the arrays directly (not through the report)."""
    steer_max = min(MOTION_LIMITS.max_steering_rad, spec.max_steering_rad)
    eps = 1e-9
    assert np.all(np.abs(out["steering"]) <= steer_max + eps), np.abs(out["steering"]).max()
    rate = np.abs(np.diff(out["steering"])) * fps
    assert np.all(rate <= MOTION_LIMITS.max_steering_rate + 1e-6), rate.max()
    lat = np.abs(lateral_acceleration(out["speed"][:-1], out["steering"][:-1]))
    assert np.all(lat <= MOTION_LIMITS.max_lateral_acceleration + 1e-6), lat.max()
    accel = np.diff(out["speed"]) * fps
    assert np.all(accel <= spec.max_acceleration + 1e-6) and np.all(accel >= -spec.max_deceleration - 1e-6)
    assert np.all(out["speed"] >= 0.0) and np.all(out["speed"] <= spec.max_speed + eps)
    for name in ("x", "y", "heading", "speed", "steering", "acceleration"):
        assert np.all(np.isfinite(out[name])), name


def zigzag(speed: float, amplitude: float, period_frames: int) -> np.ndarray:
    s = speed * np.arange(N) / FPS
    return np.c_[s, amplitude * np.sign(np.sin(2 * math.pi * np.arange(N) / period_frames))]


def reversal(speed: float) -> np.ndarray:
    """Forward for half the horizon, then straight back along the same line."""
    half = N // 2
    forward = speed * np.arange(half) / FPS
    back = forward[-1] - speed * np.arange(1, N - half + 1) / FPS
    return np.c_[np.r_[forward, back], np.zeros(N)]


def jump(speed: float, metres: float = 20.0, at: int = 10) -> np.ndarray:
    path = np.c_[speed * np.arange(N) / FPS, np.zeros(N)]
    path[at:, 1] += metres  # teleports 20 m sideways
    return path


def stop(speed: float, at: int = 5) -> np.ndarray:
    """Drives, then stands still from frame ``at`` (an impossible instant stop)."""
    s = speed * np.minimum(np.arange(N), at) / FPS
    return np.c_[s, np.zeros(N)]


def speeding_circle(speed: float) -> np.ndarray:
    """A 10 m circle driven ever faster (to 4x): the lateral limit tightens the steering as it goes."""
    v = np.linspace(speed, 4.0 * speed, N)
    angle = np.r_[0.0, np.cumsum(v[:-1]) / FPS] / 10.0
    return np.c_[10.0 * np.sin(angle), 10.0 * (1.0 - np.cos(angle))]


ADVERSARIAL = {
    "speeding-circle": speeding_circle,
    "zigzag-3m": lambda v: zigzag(v, 3.0, 6),
    "zigzag-30m": lambda v: zigzag(v, 30.0, 2),
    "reversal": reversal,
    "jump-20m": jump,
    "jump-20m-ahead": lambda v: jump(v, 0.0) + np.c_[np.r_[np.zeros(10), np.full(N - 10, 20.0)], np.zeros(N)],
    "stop": stop,
}


@pytest.mark.parametrize("name", sorted(ADVERSARIAL))
@pytest.mark.parametrize("speed", [0.0, 3.0, 8.0, 14.0])
@pytest.mark.parametrize("initial_steering", [0.0, 0.5, -1.0])
def test_the_lqr_keeps_every_limit_on_adversarial_references(name, speed, initial_steering):
    ref = ADVERSARIAL[name](max(speed, 4.0))
    start = VehicleState(x=0.0, y=0.0, heading=0.0, speed=speed)
    out = lqr_track(ref, start, SPEC, FPS, initial_steering=initial_steering)
    assert_within_limits(out)
    report = motion_limit_report(to_trajectory(out, FPS), spec=SPEC)
    assert not report.exceeds_any, report.peaks
    assert abs(out["steering"][0]) <= abs(initial_steering)  # starts from the car's steering (clipped)


def test_a_car_at_full_lock_accelerating_hard_slows_its_acceleration_not_its_steering_rate():
    """Hard acceleration round a tight circle: the lateral bound on the steering falls faster than the
    wheels may turn back, so the acceleration must give way (else the steering rate breaks)."""
    spec = VehicleSpec(max_acceleration=10.0, max_speed=25.0)
    v = np.linspace(5.0, 25.0, N)
    angle = np.r_[0.0, np.cumsum(v[:-1]) / FPS] / 8.0
    ref = np.c_[8.0 * np.sin(angle), 8.0 * (1.0 - np.cos(angle))]
    start = VehicleState(x=0.0, y=0.0, heading=0.0, speed=5.0)
    out = lqr_track(ref, start, spec, FPS, initial_steering=0.6)
    assert_within_limits(out, spec)
    assert motion_limit_report(to_trajectory(out, FPS), spec=spec).touched["lat_acc"]


def test_a_sharp_zigzag_does_touch_the_limits_it_cannot_follow():
    """The limits are active, not merely unreached: a 30 m zig-zag saturates steering and its rate."""
    out = lqr_track(zigzag(8.0, 30.0, 2), VehicleState(x=0.0, y=0.0, heading=0.0, speed=8.0), SPEC, FPS)
    report = motion_limit_report(to_trajectory(out, FPS), spec=SPEC)
    assert report.touched["steer_rate"] or report.touched["lat_acc"]
    assert not report.exceeds_any


@settings(deadline=None, max_examples=100)
@given(
    arrays(np.float64, (40, 2), elements=coordinate),
    st.floats(0.0, 1.0),
    st.floats(-2.0, 2.0),
    specs,
    st.sampled_from([5.0, 10.0, 15.0, 30.0]),
)
def test_any_reference_gives_a_trajectory_within_the_limits(ref, speed_share, steering, spec, fps):
    start = VehicleState(x=0.0, y=0.0, heading=0.3, speed=speed_share * spec.max_speed)
    out = lqr_track(ref, start, spec, fps, initial_steering=steering)
    steer_max = min(MOTION_LIMITS.max_steering_rad, spec.max_steering_rad)
    assert np.all(np.abs(out["steering"]) <= steer_max + 1e-9)
    assert np.all(np.abs(np.diff(out["steering"])) * fps <= MOTION_LIMITS.max_steering_rate + 1e-6)
    kappa = 2.0 * np.sin(np.arctan(0.5 * np.tan(out["steering"][:-1]))) / spec.wheelbase
    assert np.all(np.abs(out["speed"][:-1] ** 2 * kappa) <= MOTION_LIMITS.max_lateral_acceleration + 1e-6)
    accel = np.diff(out["speed"]) * fps
    assert np.all(accel <= spec.max_acceleration + 1e-6) and np.all(accel >= -spec.max_deceleration - 1e-6)


def test_other_limits_are_obeyed_when_configured():
    tight = MotionLimits(max_steering_rad=0.2, max_steering_rate=0.3, max_lateral_acceleration=2.0)
    out = lqr_track(zigzag(8.0, 3.0, 6), VehicleState(x=0.0, y=0.0, heading=0.0, speed=8.0), SPEC, FPS, tight)
    assert np.abs(out["steering"]).max() <= 0.2 + 1e-9
    assert (np.abs(np.diff(out["steering"])) * FPS).max() <= 0.3 + 1e-6
    assert np.abs(lateral_acceleration(out["speed"][:-1], out["steering"][:-1])).max() <= 2.0 + 1e-6
    report = motion_limit_report(to_trajectory(out, FPS), spec=SPEC, limits=tight)
    assert not report.exceeds_any and report.touched["steer_rate"]
    with pytest.raises(ValueError, match="max_steering_rate must be positive"):
        MotionLimits(max_steering_rate=0.0)


# --- standstill ------------------------------------------------------------------------------------


def test_a_stopped_car_does_not_swing_its_wheels_to_fix_a_position_error():
    """Standing still 1.5 m beside its reference (which stands still too): the wheels stay put."""
    ref = np.tile([0.0, 1.5], (N, 1))
    out = lqr_track(ref, VehicleState(x=0.0, y=0.0, heading=0.0, speed=0.0), SPEC, FPS, initial_steering=0.2)
    slow = out["speed"][:-1] <= MOTION_LIMITS.standstill_speed
    assert slow.any()
    assert np.all(np.diff(out["steering"])[slow] == 0.0)
    assert np.allclose(out["steering"], 0.2)


@pytest.mark.parametrize("fused", [True, False], ids=["edit", "generate"])
def test_braking_to_a_stop_on_a_jittery_edit_holds_the_wheels(fused):
    """A VLM's stop: waypoints that keep wobbling +-0.4 m sideways once the car should stand still,
    through the whole post-processing (with T_base = the clean stop, or without it)."""
    rng = np.random.default_rng(0)
    speeds = np.maximum(8.0 - 6.0 * np.arange(N) / FPS, 0.0)
    s = np.r_[0.0, np.cumsum(speeds[:-1]) / FPS]
    t_edit = np.c_[s, np.where(speeds <= 0.0, rng.uniform(-0.4, 0.4, N), 0.0)]
    t_base = np.c_[s, np.zeros(N)] if fused else None
    start = VehicleState(x=0.0, y=0.0, heading=0.0, speed=8.0)
    out = postprocess(t_edit, t_base, start, SPEC, FPS, PostprocessStages()).t_final
    assert_within_limits(out)
    slow = out["speed"][:-1] <= MOTION_LIMITS.standstill_speed
    assert slow.sum() >= 10  # it does (nearly) stop
    assert np.all(np.diff(out["steering"])[slow] == 0.0)
    crawling = out["speed"][:-1] < MOTION_LIMITS.full_steering_speed
    assert np.abs(np.diff(out["steering"])[crawling]).sum() < 0.1  # no swinging on the way down either


# --- the report against hand-computed cases --------------------------------------------------------


def roll(speed: float, steering: np.ndarray, accel: float = 0.0, heading: float = 0.0) -> Trajectory:
    """Highway-env's bicycle driven by ``steering`` (one per frame) and a constant acceleration."""
    state = (0.0, 0.0, heading, speed)
    rows = []
    for delta in steering:
        rows.append(state)
        state = bicycle_step(*state, float(delta), accel, 1.0 / FPS, L)
        state = (*state[:3], max(state[3], 0.0))
    x, y, h, v = (list(c) for c in zip(*rows, strict=True))
    return Trajectory(fps=FPS, x=x, y=y, heading=h, speed=v)


def test_report_of_a_straight_line_touches_nothing():
    report = motion_limit_report(roll(10.0, np.zeros(N)))
    assert report.touched == dict.fromkeys(LIMIT_NAMES, False)
    assert report.peaks["max_abs_steer"] == pytest.approx(0.0, abs=1e-9)
    assert report.peaks["max_abs_lat_acc"] == pytest.approx(0.0, abs=1e-9)


def test_report_of_a_constant_steering_circle():
    # delta = 0.3 rad: beta = atan(tan(0.3) / 2) = atan(0.154668) = 0.153452 rad, sin(beta) = 0.152851,
    # kappa = 2 sin(beta) / 5 m = 0.061140 / m. At 8 m/s: 64 * 0.061140 = 3.9130 m/s^2.
    report = motion_limit_report(roll(8.0, np.full(N, 0.3)))
    assert np.allclose(report.steering, 0.3, atol=1e-9)
    assert report.peaks["max_abs_lat_acc"] == pytest.approx(3.9130, abs=1e-3)
    assert not report.touches_any
    # At 10 m/s: 100 * 0.061140 = 6.114 m/s^2 > 6: over the lateral limit, and only that one.
    fast = motion_limit_report(roll(10.0, np.full(N, 0.3)))
    assert fast.peaks["max_abs_lat_acc"] == pytest.approx(6.114, abs=1e-3)
    assert fast.exceeded == {"steer": False, "steer_rate": False, "lat_acc": True, "long_acc": False}
    # A right turn is as far over (the sign does not matter).
    assert motion_limit_report(roll(10.0, np.full(N, -0.3))).exceeded["lat_acc"]


def test_report_of_steering_ramps_and_angles():
    ramp_at = lambda rate: np.clip(rate * np.arange(N) / FPS, -0.5, 0.5)  # noqa: E731
    at_limit = motion_limit_report(roll(3.0, ramp_at(1.0)))
    assert at_limit.peaks["max_abs_steer_rate"] == pytest.approx(1.0, abs=1e-6)
    assert at_limit.touched["steer_rate"] and not at_limit.exceeded["steer_rate"]
    too_fast = motion_limit_report(roll(3.0, ramp_at(1.5)))
    assert too_fast.peaks["max_abs_steer_rate"] == pytest.approx(1.5, abs=1e-6)
    assert too_fast.exceeded["steer_rate"]
    # 0.65 rad at 2 m/s: over the steering limit; beta = atan(tan(0.65) / 2) = atan(0.380100) = 0.363430,
    # lateral 4 * 2 sin(beta) / 5 = 4 * 2 * 0.355493 / 5 = 0.5688 m/s^2.
    wide = motion_limit_report(roll(2.0, np.full(N, 0.65)))
    assert wide.exceeded["steer"] and not wide.exceeded["lat_acc"]
    assert wide.peaks["max_abs_lat_acc"] == pytest.approx(0.5688, abs=1e-3)
    # The step into frame 0 from the car's steering before: 0 -> 0.3 rad in one frame is 4.5 rad/s.
    jump = motion_limit_report(roll(8.0, np.full(N, 0.3)), initial_steering=0.0)
    assert jump.peaks["max_abs_steer_rate"] == pytest.approx(0.3 * FPS, abs=1e-6)
    assert jump.exceeded["steer_rate"]


def test_report_of_braking():
    at_limit = motion_limit_report(roll(12.0, np.zeros(N), accel=-SPEC.max_deceleration))
    assert at_limit.peaks["max_dec"] == pytest.approx(SPEC.max_deceleration, abs=1e-6)
    assert at_limit.touched["long_acc"] and not at_limit.exceeded["long_acc"]
    harder = motion_limit_report(roll(12.0, np.zeros(N), accel=-9.0))
    assert harder.exceeded["long_acc"] and harder.peaks["max_dec"] == pytest.approx(9.0, abs=1e-6)
    gentle = motion_limit_report(roll(12.0, np.zeros(N), accel=-2.0))
    assert not gentle.touches_any and gentle.peaks["max_acc"] == 0.0


def test_report_holds_the_steering_while_stopped():
    """Stopped: the heading cannot change, so the steering is the last one read (here the given one)."""
    stopped = Trajectory(fps=FPS, x=[0.0] * 5, y=[0.0] * 5, heading=[1.0] * 5, speed=[0.0] * 5)
    assert np.allclose(motion_limit_report(stopped, initial_steering=0.4).steering, 0.4)
    assert not motion_limit_report(stopped, initial_steering=0.4).touches_any


def test_report_of_positions_only_needs_the_initial_heading():
    """Positions only (T_base, T_edit): heading, speed and steering are derived from the path, the
    heading from ``initial_heading`` until the path first moves. The 0.3 rad circle at 8 m/s again,
    as positions: the same steering and the same 3.913 m/s^2 (finite differences, to 1 %)."""
    circle = roll(8.0, np.full(N, 0.3))
    positions = Trajectory(fps=FPS, x=circle.x, y=circle.y)
    with pytest.raises(ValueError, match="initial_heading"):
        motion_limit_report(positions)
    report = motion_limit_report(positions, initial_heading=0.0)
    assert np.allclose(report.steering[1:-1], 0.3, rtol=0.01)
    assert report.peaks["max_abs_lat_acc"] == pytest.approx(3.9130, rel=0.01)
    assert not report.touches_any


def test_the_report_reads_the_lqrs_own_steering_back_exactly():
    out = lqr_track(zigzag(8.0, 3.0, 20), VehicleState(x=0.0, y=0.0, heading=0.0, speed=8.0), SPEC, FPS)
    report = motion_limit_report(to_trajectory(out, FPS), spec=SPEC)
    assert np.allclose(report.steering[:-1], out["steering"][:-1], atol=1e-9)


def test_steering_now_reads_a_turning_past():
    past = roll(6.0, np.full(10, 0.25))
    assert steering_now(past, L) == pytest.approx(0.25, abs=1e-9)
    assert steering_now(Trajectory(fps=FPS, x=[0.0, 1.0], y=[0.0, 0.0]), L) == 0.0


def test_postprocess_starts_from_the_cars_steering():
    ref = np.c_[8.0 * np.arange(N) / FPS, np.zeros(N)]
    start = VehicleState(x=0.0, y=0.0, heading=0.0, speed=8.0)
    result = postprocess(ref, ref, start, SPEC, FPS, PostprocessStages(), initial_steering=0.3)
    assert result.t_final["steering"][0] == pytest.approx(0.3)
    assert abs(result.t_final["steering"][1] - 0.3) <= MOTION_LIMITS.max_steering_rate / FPS + 1e-9
