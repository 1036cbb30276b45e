"""Post-processing: feasibility for any input (properties), and each stage doing what it claims."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from editor_service.postprocess import (
    MOTION_LIMITS,
    bicycle_step,
    bspline_smooth,
    derive_kinematics,
    lqr_track,
    postprocess,
    sigmoid_fusion,
    sigmoid_weights,
    to_trajectory,
)
from proto.edit import PostprocessStages, Trajectory, VehicleSpec, VehicleState

N = 40
FPS = 15.0
SPEC = VehicleSpec()
ALL_ON = PostprocessStages()
ALL_OFF = PostprocessStages(bspline=False, fusion=False, lqr=False)
FIELDS = ("x", "y", "heading", "speed", "steering", "acceleration")


def arc(radius: float, speed: float, n: int = N, fps: float = FPS) -> np.ndarray:
    """Positions on a left-turning circle from the origin, heading +x, at constant speed."""
    angle = speed * np.arange(n) / fps / radius
    return np.c_[radius * np.sin(angle), radius * (1.0 - np.cos(angle))]


def straight(speed: float, n: int = N, fps: float = FPS, heading: float = 0.0) -> np.ndarray:
    s = speed * np.arange(n) / fps
    return np.c_[s * math.cos(heading), s * math.sin(heading)]


def turning(xy: np.ndarray) -> float:
    """Total absolute change of direction along a polyline [rad]."""
    seg = np.diff(xy, axis=0)
    theta = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    return float(np.abs(np.diff(theta)).sum())


# --- properties: T_final is feasible whatever the VLM wrote ------------------------------------------

coordinate = st.floats(-150.0, 150.0, allow_nan=False, allow_infinity=False)

# On wild input (metre-scale smoothing of 100 m zig-zags) FITPACK warns that its search for the
# smoothing factor did not converge and returns its best approximation: expected, and harmless here.
fitpack_not_converged = pytest.mark.filterwarnings(
    "ignore:error. the maximal number of iterations:RuntimeWarning"
)


@st.composite
def offsets(draw: st.DrawFn) -> np.ndarray:
    """(N, 2) offsets from the start: arbitrary, constant, zig-zag, or a jump."""
    kind = draw(st.sampled_from(["random", "constant", "zigzag", "jump"]))
    if kind == "random":
        return draw(arrays(np.float64, (N, 2), elements=coordinate))
    if kind == "constant":
        return np.tile([draw(coordinate), draw(coordinate)], (N, 1))
    if kind == "zigzag":
        amplitude = draw(st.floats(0.0, 150.0))
        step = draw(st.floats(0.0, 7.0))
        angle = draw(st.floats(-math.pi, math.pi))
        along = np.clip(step * np.arange(N), -150.0, 150.0)
        across = amplitude * (-1.0) ** np.arange(N)
        c, s = math.cos(angle), math.sin(angle)
        return np.c_[along * c - across * s, along * s + across * c].clip(-150.0, 150.0)
    at = draw(st.integers(1, N - 1))
    out = np.zeros((N, 2))
    out[at:] = [draw(coordinate), draw(coordinate)]
    return out


specs = st.builds(
    VehicleSpec,
    max_steering_rad=st.floats(0.05, math.pi / 2),
    max_acceleration=st.floats(0.5, 10.0),
    max_deceleration=st.floats(0.5, 10.0),
    max_speed=st.floats(1.0, 40.0),
    wheelbase=st.floats(2.0, 6.0),
)


@st.composite
def scenes(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, VehicleState, VehicleSpec, float]:
    spec = draw(st.one_of(st.just(SPEC), specs))
    start = VehicleState(
        x=draw(st.floats(-1000.0, 1000.0)),
        y=draw(st.floats(-1000.0, 1000.0)),
        heading=draw(st.floats(-10.0, 10.0)),
        speed=draw(st.floats(0.0, spec.max_speed)),
    )
    fps = draw(st.sampled_from([5.0, 10.0, 15.0, 30.0]))
    origin = np.array([start.x, start.y])
    t_edit = origin + draw(offsets())
    if draw(st.booleans()):  # a plausible T_base: straight on at the current speed
        t_base = origin + straight(start.speed, fps=fps, heading=start.heading)
    else:
        t_base = origin + draw(offsets())
    return t_edit, t_base, start, spec, fps


@fitpack_not_converged
@settings(deadline=None, max_examples=150)
@given(scenes())
def test_t_final_is_feasible_for_any_edit(scene):
    t_edit, t_base, start, spec, fps = scene
    out = postprocess(t_edit, t_base, start, spec, fps, ALL_ON).t_final
    for name in FIELDS:
        assert out[name].shape == (N,), name
        assert np.all(np.isfinite(out[name])), name
    assert math.hypot(out["x"][0] - start.x, out["y"][0] - start.y) <= 0.1
    assert abs(out["heading"][0] - start.heading) <= 1e-9
    # (the steering rate and lateral acceleration limits: test_motion_limits.py)
    assert np.all(np.abs(out["steering"]) <= MOTION_LIMITS.steering_limit(spec) + 1e-9)
    assert np.all(out["acceleration"] >= -spec.max_deceleration - 1e-9)
    assert np.all(out["acceleration"] <= spec.max_acceleration + 1e-9)
    assert np.all(out["speed"] >= 0.0)
    assert np.all(out["speed"] <= spec.max_speed + 1e-9)
    jumps = np.hypot(np.diff(out["x"]), np.diff(out["y"]))
    assert np.all(jumps <= spec.max_speed / fps + 1e-6)


@fitpack_not_converged
@settings(deadline=None, max_examples=150)
@given(scenes())
def test_t_final_is_what_the_bicycle_does_with_its_controls(scene):
    """Replaying the stored controls (frame k's, applied from k to k+1) reproduces T_final."""
    t_edit, t_base, start, spec, fps = scene
    out = postprocess(t_edit, t_base, start, spec, fps, ALL_ON).t_final
    state = (start.x, start.y, start.heading, start.speed)
    for k in range(N - 1):
        assert np.allclose(state, [out[f][k] for f in ("x", "y", "heading", "speed")], atol=1e-6)
        state = bicycle_step(*state, out["steering"][k], out["acceleration"][k], 1.0 / fps, spec.wheelbase)


@fitpack_not_converged
@settings(deadline=None, max_examples=150)
@given(arrays(np.float64, (N, 2), elements=coordinate))
def test_bspline_keeps_frame_count_and_frame_zero_for_any_input(points):
    smooth = bspline_smooth(points)
    assert smooth.shape == points.shape
    assert np.all(np.isfinite(smooth))
    assert np.array_equal(smooth[0], points[0])


# --- sigmoid fusion ---------------------------------------------------------------------------------


def test_sigmoid_weights_fall_monotonically_from_one_to_zero():
    w = sigmoid_weights(N, 6.0)
    assert w.shape == (N,)
    assert w[0] > 0.99 and w[-1] < 0.01
    assert np.all(np.diff(w) < 0)
    assert w[N // 2] == pytest.approx(0.5)  # the paper's midpoint: 2i = N


def test_sigmoid_weights_follow_the_papers_formula():
    n, m = 10, 3.0
    expected = [1.0 / (1.0 + math.exp(m * (2 * i - n) / n)) for i in range(n)]
    assert np.allclose(sigmoid_weights(n, m), expected)


def test_fusion_of_identical_inputs_is_the_identity_and_ends_near_each_input():
    path = arc(30.0, 6.0)
    assert np.allclose(sigmoid_fusion(path, path, 6.0), path)
    base, smooth = np.zeros((N, 2)), np.ones((N, 2))
    fused = sigmoid_fusion(base, smooth, 6.0)
    assert np.allclose(fused[0], 0.0, atol=0.01) and np.allclose(fused[-1], 1.0, atol=0.01)


# --- B-spline smoothing -----------------------------------------------------------------------------


def test_bspline_of_a_straight_line_is_that_line():
    s = np.cumsum(np.r_[0.0, np.linspace(0.6, 0.1, N - 1)])  # decelerating: uneven spacing
    direction = np.array([0.8, 0.6])
    line = np.array([100.0, -20.0]) + s[:, None] * direction
    assert np.allclose(bspline_smooth(line, retime_sigma=None), line, atol=1e-6)
    smooth = bspline_smooth(line)  # retimed: still on the line, at nearly the same places
    offset = smooth - line[0]
    assert np.allclose(offset[:, 0] * direction[1] - offset[:, 1] * direction[0], 0.0, atol=1e-6)
    assert np.abs(smooth - line).max() < 0.05
    assert np.array_equal(smooth[0], line[0]) and np.allclose(smooth[-1], line[-1], atol=1e-6)


def test_bspline_removes_zigzag_noise_but_keeps_the_path():
    clean = straight(6.0)
    noisy = clean + np.c_[np.zeros(N), 0.3 * (-1.0) ** np.arange(N)]
    noisy[0] = clean[0]
    smooth = bspline_smooth(noisy)
    assert turning(smooth) < 0.1 * turning(noisy)
    assert np.abs(smooth - clean).max() < 0.35
    assert np.array_equal(smooth[0], noisy[0])


def frame_speeds(xy: np.ndarray) -> np.ndarray:
    return np.hypot(*np.diff(xy, axis=0).T) * FPS


def test_bspline_removes_speed_jitter_along_the_path():
    clean = straight(6.0)
    jittery = clean + np.c_[0.1 * (-1.0) ** np.arange(N), np.zeros(N)]  # +-0.1 m along the path
    jittery[0] = clean[0]
    assert np.std(frame_speeds(jittery)) > 2.5
    assert np.std(frame_speeds(bspline_smooth(jittery))) < 0.1 * np.std(frame_speeds(jittery))
    assert np.std(frame_speeds(bspline_smooth(jittery, retime_sigma=None))) > 2.0  # the raw parameters
    # Retiming moves frames along the spline, not its end: both evaluate it at parameter 1.
    assert np.allclose(bspline_smooth(jittery)[-1], bspline_smooth(jittery, retime_sigma=None)[-1], atol=1e-9)


def test_bspline_keeps_a_deliberate_speed_change():
    speeds = np.linspace(8.0, 2.0, N - 1)  # braking at ~2.3 m/s^2
    braking = np.c_[np.r_[0.0, np.cumsum(speeds) / FPS], np.zeros(N)] @ np.array([[0.6, 0.8], [-0.8, 0.6]])
    kept = frame_speeds(bspline_smooth(braking))
    assert np.abs(kept[3:-3] - speeds[3:-3]).max() < 0.05
    assert np.abs(kept - speeds).max() < 0.5


def test_bspline_keeps_the_timing_of_a_smooth_path():
    path = arc(40.0, 6.0) + np.array([500.0, 300.0])
    smooth = bspline_smooth(path)
    assert np.abs(smooth - path).max() < 0.05


@pytest.mark.parametrize(
    "points",
    [
        np.full((N, 2), 3.0),
        np.repeat([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]], [10, 10, 20], axis=0),
        np.zeros((3, 2)),
    ],
    ids=["constant", "three-distinct", "too-short"],
)
def test_bspline_returns_degenerate_input_unchanged(points):
    assert np.array_equal(bspline_smooth(points), points)


def test_bspline_keeps_a_stop_and_never_runs_backwards():
    path = np.r_[straight(6.0, n=20), np.tile(straight(6.0, n=20)[-1], (20, 1))]
    assert np.ptp(bspline_smooth(path, retime_sigma=None)[19:], axis=0).max() < 1e-9
    smooth = bspline_smooth(path)
    assert np.all(np.diff(smooth[:, 0]) >= -1e-12)  # progress along +x only
    assert np.ptp(smooth[25:], axis=0).max() < 1e-3  # the stop, after a few frames of braking
    assert np.allclose(smooth[-1], path[-1], atol=1e-6)


# --- the bicycle and the LQR ------------------------------------------------------------------------


def test_bicycle_step_matches_highway_env():
    from highway_env.vehicle.kinematics import Vehicle

    vehicle = Vehicle(None, [3.0, -4.0], heading=0.7, speed=8.0)
    state = (3.0, -4.0, 0.7, 8.0)
    for steering, acceleration in [(0.3, 1.5), (-0.9, -4.0), (0.0, 0.0), (1.0, 2.0)]:
        vehicle.act({"steering": steering, "acceleration": acceleration})
        vehicle.step(0.1)
        state = bicycle_step(*state, steering, acceleration, 0.1, Vehicle.LENGTH)
        assert np.allclose(state, [*vehicle.position, vehicle.heading, vehicle.speed], atol=1e-12)


def test_lqr_tracks_a_straight_line_at_constant_speed():
    heading = 0.4
    ref = straight(6.0, heading=heading) + np.array([20.0, 30.0])
    start = VehicleState(x=20.0, y=30.0, heading=heading, speed=6.0)
    out = lqr_track(ref, start, SPEC, FPS)
    assert np.hypot(out["x"] - ref[:, 0], out["y"] - ref[:, 1]).max() < 0.1
    assert np.allclose(out["speed"], 6.0, atol=0.05)


@pytest.mark.parametrize("start_heading", [0.0, -math.asin(SPEC.wheelbase / 60.0)], ids=["tangent", "slip"])
def test_lqr_tracks_a_30m_arc_at_6mps(start_heading):
    ref = arc(30.0, 6.0)
    out = lqr_track(ref, VehicleState(x=0.0, y=0.0, heading=start_heading, speed=6.0), SPEC, FPS)
    assert np.hypot(out["x"] - ref[:, 0], out["y"] - ref[:, 1]).max() < 0.7
    assert np.all(out["steering"][5:] > 0.0)  # a left turn


def test_lqr_recovers_from_a_start_off_the_reference():
    ref = straight(6.0)
    out = lqr_track(ref, VehicleState(x=0.0, y=1.5, heading=0.0, speed=4.0), SPEC, FPS)
    err = np.hypot(out["x"] - ref[:, 0], out["y"] - ref[:, 1])
    assert err[0] == pytest.approx(np.hypot(0.0, 1.5))
    assert err[-1] < 0.5 * err[0]


@pytest.mark.parametrize("offset", [-8.0, 3.0, 20.0])
def test_lqr_turns_round_for_a_reference_behind_it_instead_of_circling(offset):
    """The car cannot reverse: it must U-turn and then follow (10 s horizon)."""
    n = 150
    ref = np.c_[-5.0 * np.arange(n) / FPS, np.full(n, offset)]
    out = lqr_track(ref, VehicleState(x=0.0, y=0.0, heading=0.0, speed=5.0), SPEC, FPS)
    # The turn takes ~3 s at 0.6 rad of steering (a 7.7 m radius); then it catches up along the line.
    assert np.hypot(out["x"][-1] - ref[-1, 0], out["y"][-1] - ref[-1, 1]) < 3.0
    assert abs(abs(out["heading"][-1]) - math.pi) < 0.8  # turned round (and rejoining the line)
    assert np.abs(np.diff(out["heading"])).sum() < 1.5 * math.pi  # one half turn, not several loops


# within: along-track lag at the end (r=3: 2.65 m left of the 18 m its own 7.7 m loop cost; course <= 6 m/s^2)
@pytest.mark.parametrize(("radius", "loops", "within"), [(1.0, 1, 1.5), (3.0, 1, 3.0)])
def test_lqr_skips_loops_tighter_than_it_can_turn(radius, loops, within):
    """A reference that loops faster than the car can turn (its tightest radius is 7.7 m) gets ahead
    of it in heading by more than pi; the wrapped heading error lets the car cut the loop and rejoin,
    instead of looping to catch up."""
    speed = 4.0
    angle = speed * np.arange(int(loops * 2 * math.pi * radius / speed * FPS)) / FPS / radius
    loop = np.c_[radius * np.sin(angle), radius * (1.0 - np.cos(angle))]
    ref = np.r_[loop, loop[-1] + np.c_[speed * np.arange(1, 100) / FPS, np.zeros(99)]]
    out = lqr_track(ref, VehicleState(x=0.0, y=0.0, heading=0.0, speed=speed), SPEC, FPS)
    assert np.hypot(out["x"][-1] - ref[-1, 0], out["y"][-1] - ref[-1, 1]) < within


def test_lqr_frame_zero_is_the_start_state_exactly():
    start = VehicleState(x=7.25, y=-3.5, heading=9.0, speed=3.0)  # an unwrapped heading stays as given
    out = lqr_track(arc(50.0, 6.0) + np.array([7.0, -3.0]), start, SPEC, FPS)
    assert (out["x"][0], out["y"][0], out["heading"][0], out["speed"][0]) == (7.25, -3.5, 9.0, 3.0)


def test_lqr_limits_an_infeasible_reference_to_the_spec():
    ref = straight(60.0)  # four times the top speed
    out = lqr_track(ref, VehicleState(x=0.0, y=0.0, heading=0.0, speed=5.0), SPEC, FPS)
    assert out["speed"].max() == pytest.approx(SPEC.max_speed)
    assert out["acceleration"].max() == pytest.approx(SPEC.max_acceleration)


def test_derive_kinematics_reads_a_constant_speed_arc():
    radius = 30.0
    out = derive_kinematics(arc(radius, 6.0), FPS, wheelbase=5.0, initial_heading=0.0)
    beta = math.asin(2.5 / radius)
    assert np.allclose(out["speed"], 6.0, rtol=1e-3)
    assert np.allclose(out["acceleration"], 0.0, atol=1e-2)
    assert np.allclose(out["steering"], math.atan(2.0 * math.tan(beta)), rtol=1e-2)
    assert np.allclose(out["x"], arc(radius, 6.0)[:, 0])


def test_derive_kinematics_keeps_the_initial_heading_while_stopped():
    path = np.r_[np.zeros((5, 2)), straight(6.0, n=N - 5, heading=1.0)]
    out = derive_kinematics(path, FPS, initial_heading=2.0)
    assert np.allclose(out["heading"][:4], 2.0)
    assert np.allclose(out["heading"][6:], 1.0)
    assert np.allclose(out["speed"][:4], 0.0)


# --- the pipeline -----------------------------------------------------------------------------------


def _scene() -> tuple[np.ndarray, np.ndarray, VehicleState]:
    rng = np.random.default_rng(3)
    t_base = arc(60.0, 6.0)
    t_edit = t_base + np.c_[np.zeros(N), np.linspace(0.0, 3.5, N)] + 0.2 * rng.standard_normal((N, 2))
    t_edit[0] = t_base[0]
    return t_edit, t_base, VehicleState(x=0.0, y=0.0, heading=0.0, speed=6.0)


def test_all_stages_off_executes_t_edit_as_is():
    t_edit, t_base, start = _scene()
    result = postprocess(t_edit, t_base, start, SPEC, FPS, ALL_OFF)
    assert np.array_equal(result.t_b, t_edit) and np.array_equal(result.t_curve, t_edit)
    assert np.array_equal(np.c_[result.t_final["x"], result.t_final["y"]], t_edit)


def test_each_stage_off_does_what_it_says():
    t_edit, t_base, start = _scene()
    on = postprocess(t_edit, t_base, start, SPEC, FPS, ALL_ON)
    assert not np.allclose(on.t_b, t_edit) and not np.allclose(on.t_curve, on.t_b)

    no_spline = postprocess(t_edit, t_base, start, SPEC, FPS, ALL_ON.model_copy(update={"bspline": False}))
    assert np.array_equal(no_spline.t_b, t_edit)
    assert np.allclose(no_spline.t_curve, sigmoid_fusion(t_base, t_edit, ALL_ON.fusion_m))

    no_fusion = postprocess(t_edit, t_base, start, SPEC, FPS, ALL_ON.model_copy(update={"fusion": False}))
    assert np.array_equal(no_fusion.t_curve, on.t_b)

    no_lqr = postprocess(t_edit, t_base, start, SPEC, FPS, ALL_ON.model_copy(update={"lqr": False}))
    assert np.array_equal(no_lqr.t_curve, on.t_curve)
    derived = derive_kinematics(on.t_curve, FPS, initial_heading=start.heading)
    for name in FIELDS:
        assert np.array_equal(no_lqr.t_final[name], derived[name]), name


def test_the_full_pipeline_stays_close_to_a_gentle_edit():
    t_edit, t_base, start = _scene()
    out = postprocess(t_edit, t_base, start, SPEC, FPS, ALL_ON)
    final = np.c_[out.t_final["x"], out.t_final["y"]]
    assert np.abs(final - out.t_curve).max() < 0.5
    assert np.abs(final[-1] - t_edit[-1]).max() < 1.0  # the edit's intent (a lane change) survives


@pytest.mark.parametrize(
    ("t_edit", "t_base", "fps", "message"),
    [
        (np.zeros((N, 3)), np.zeros((N, 2)), FPS, r"t_edit must have shape \(N, 2\)"),
        (np.zeros((N, 2)), np.zeros((N - 1, 2)), FPS, "t_edit has 40 frames but t_base has 39"),
        (np.full((N, 2), np.nan), np.zeros((N, 2)), FPS, "t_edit has non-finite values"),
        (np.zeros((N, 2)), np.full((N, 2), np.inf), FPS, "t_base has non-finite values"),
        (np.zeros((N, 2)), np.zeros((N, 2)), 0.0, "fps must be positive"),
        ([["a", "b"]], np.zeros((1, 2)), FPS, "t_edit is not a numeric array"),
    ],
)
def test_malformed_input_is_a_clear_value_error(t_edit, t_base, fps, message):
    start = VehicleState(x=0.0, y=0.0, heading=0.0, speed=0.0)
    with pytest.raises(ValueError, match=message):
        postprocess(t_edit, t_base, start, SPEC, fps, ALL_ON)


def test_to_trajectory_carries_every_field():
    t_edit, t_base, start = _scene()
    arrays_out = postprocess(t_edit, t_base, start, SPEC, FPS, ALL_ON).t_final
    trajectory = to_trajectory(arrays_out, FPS)
    assert isinstance(trajectory, Trajectory) and len(trajectory) == N and trajectory.fps == FPS
    for name in FIELDS:
        assert getattr(trajectory, name) == pytest.approx(arrays_out[name].tolist())
    positions_only = to_trajectory({"x": arrays_out["x"], "y": arrays_out["y"]}, FPS)
    assert positions_only.heading is None and positions_only.x == trajectory.x
