"""The post-processing's fast paths against the straightforward computations they replace.

:func:`~editor_service.postprocess.lqr_track` sweeps the Riccati recursion in scalars on the
Jacobians' 8 entries and writes the bicycle and the envelope out in its rollout;
:func:`~editor_service.postprocess.bspline_smooth` counts distinct points with a set. Here the first
versions (numpy 5x5 products, helper calls, ``np.unique``) are kept as references, and the results
must agree to rounding on random trajectories of every kind (stops, tight turns, fast, off-start).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from editor_service.postprocess import (
    LQR_MAX_ALONG_ERROR_M,
    LQR_MAX_POSITION_ERROR_M,
    LQR_Q,
    LQR_R,
    MOTION_LIMITS,
    MotionLimits,
    bicycle_step,
    bspline_smooth,
    lqr_track,
    postprocess,
)
from editor_service.postprocess.lqr import _reference_profile, _riccati_gains
from proto.edit import PostprocessStages, VehicleSpec, VehicleState

FIELDS = ("x", "y", "heading", "speed", "steering", "acceleration")


def reference_riccati_gains(a: np.ndarray, dt: float, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The Riccati sweep as first written, in 5x5 numpy products: gains (T, 2, 5) for ``A`` (T, 5, 5)."""
    steps = a.shape[0]
    gains = np.empty((steps, 2, 5))
    at = a.transpose(0, 2, 1)
    dt2 = dt * dt
    (r00, r01), (r10, r11) = r.tolist()
    p = q
    for k in range(steps - 1, -1, -1):
        pa = p @ a[k]
        g = dt * pa[[4, 3]]  # B' P A
        s00, s01 = r00 + dt2 * p[4, 4], r01 + dt2 * p[4, 3]  # R + B' P B
        s10, s11 = r10 + dt2 * p[3, 4], r11 + dt2 * p[3, 3]
        det = s00 * s11 - s01 * s10
        gain = np.array([[s11, -s01], [-s10, s00]]) @ g / det
        p = q + at[k] @ pa - g.T @ gain
        p = 0.5 * (p + p.T)
        gains[k] = gain
    return gains


def reference_lqr_track(
    xy: np.ndarray, start: VehicleState, spec: VehicleSpec, fps: float, limits: MotionLimits, steering: float
) -> dict[str, np.ndarray]:
    """:func:`lqr_track` as first written, from the same :func:`_reference_profile`: (N-1, 5, 5)
    Jacobians, numpy Riccati, helpers called; ``steering`` is the initial steering."""
    ref = _reference_profile(xy, start, spec, fps, limits)
    n, dt, half, envelope, rate_step = len(ref.xy), ref.dt, spec.wheelbase / 2.0, ref.envelope, ref.rate_step
    v_max, a_max, d_max = spec.max_speed, spec.max_acceleration, spec.max_deceleration

    # Jacobians of the bicycle step (with steering as a state) at the reference, all N-1 steps at once.
    v, psi, beta_r, dbeta = ref.speed[:-1], ref.heading[:-1], ref.beta, ref.dbeta
    c, s = np.cos(psi + beta_r) * dt, np.sin(psi + beta_r) * dt
    a = np.broadcast_to(np.eye(5), (n - 1, 5, 5)).copy()
    a[:, 0, 2], a[:, 0, 3], a[:, 0, 4] = -v * s, c, -v * s * dbeta
    a[:, 1, 2], a[:, 1, 3], a[:, 1, 4] = v * c, s, v * c * dbeta
    a[:, 2, 3] = np.sin(beta_r) / half * dt
    a[:, 2, 4] = v * np.cos(beta_r) / half * dt * dbeta
    gains = reference_riccati_gains(a, dt, LQR_Q, LQR_R).tolist()

    xr, yr, pr, vr = ref.xy[:, 0].tolist(), ref.xy[:, 1].tolist(), ref.heading.tolist(), ref.speed.tolist()
    dr, wr, ar = ref.steering.tolist(), ref.steering_rate.tolist(), ref.acceleration.tolist()
    out = np.empty((6, n))
    x, y, heading, speed = start.x, start.y, start.heading, start.speed
    bound = envelope.steering_at(speed)
    delta = min(max(float(steering), -bound), bound)
    two_pi, cap, cap_along = 2.0 * math.pi, LQR_MAX_POSITION_ERROR_M, LQR_MAX_ALONG_ERROR_M
    cr, sr = np.cos(ref.heading).tolist(), np.sin(ref.heading).tolist()
    for k in range(n - 1):
        ex, ey, ev, ed = x - xr[k], y - yr[k], speed - vr[k], delta - dr[k]
        epsi = (heading - pr[k] + math.pi) % two_pi - math.pi
        along, across = ex * cr[k] + ey * sr[k], ey * cr[k] - ex * sr[k]
        reach = cap_along if abs(epsi) < 0.5 else cap  # catch up only when facing the right way
        if abs(along) > reach or abs(across) > cap:
            along = min(max(along, -reach), reach)
            across = min(max(across, -cap), cap)
            ex, ey = along * cr[k] - across * sr[k], along * sr[k] + across * cr[k]
        (k0, k1) = gains[k]
        rate = wr[k] - (k0[0] * ex + k0[1] * ey + k0[2] * epsi + k0[3] * ev + k0[4] * ed)
        accel = ar[k] - (k1[0] * ex + k1[1] * ey + k1[2] * epsi + k1[3] * ev + k1[4] * ed)
        lo = max(-d_max, -speed * fps)
        hi = max(
            lo,
            min(
                a_max,
                (v_max - speed) * fps,
                (envelope.speed_at(max(abs(delta) - rate_step, 0.0)) - speed) * fps,
            ),
        )
        accel = min(max(accel, lo), hi)
        out[:, k] = (x, y, heading, speed, delta, accel)
        x, y, heading, next_speed = bicycle_step(x, y, heading, speed, delta, accel, dt, spec.wheelbase)
        if speed <= v_max:  # only rounding can take it out of range
            next_speed = min(max(next_speed, 0.0), v_max)
        step = rate * dt * limits.steering_authority(speed)
        step = min(max(step, -rate_step), rate_step)
        lo, hi = envelope.course_window(speed, delta, dt)
        speed = max(next_speed, 0.0)
        bound = envelope.steering_at(speed)
        delta = min(max(min(max(delta + step, lo), hi), -bound), bound)
    out[:, n - 1] = (x, y, heading, speed, delta, out[5, n - 2])
    return dict(zip(("x", "y", "heading", "speed", "steering", "acceleration"), out, strict=True))


def random_jacobians(rng: np.random.Generator, steps: int, scale: float) -> np.ndarray:
    """(steps, 8) entries of ``A_k - I`` at (0, 2..4), (1, 2..4), (2, 3..4)."""
    return rng.normal(0.0, scale, size=(steps, 8))


def full_matrices(entries: np.ndarray) -> np.ndarray:
    """The (T, 5, 5) matrices ``A_k = I + N_k`` whose 8 entries ``entries`` holds."""
    a = np.broadcast_to(np.eye(5), (len(entries), 5, 5)).copy()
    a[:, [0, 0, 0, 1, 1, 1, 2, 2], [2, 3, 4, 2, 3, 4, 3, 4]] = entries
    return a


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("scale", [0.01, 0.3, 3.0])
def test_scalar_riccati_matches_the_matrix_recursion(seed, scale):
    rng = np.random.default_rng(seed)
    entries = random_jacobians(rng, int(rng.integers(1, 80)), scale)
    dt = float(rng.choice([0.05, 1.0 / 15.0, 0.1]))
    expected = reference_riccati_gains(full_matrices(entries), dt, LQR_Q, LQR_R)
    got = np.array(_riccati_gains(entries, dt, LQR_Q, LQR_R))
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


def random_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, VehicleState, float, float]:
    """A random reference path (a noisy drive, with stops and turns), a base path, a start state, fps
    and the initial steering."""
    n = int(rng.integers(2, 90))
    fps = float(rng.choice([10.0, 15.0, 20.0]))
    speed, heading = rng.uniform(0.0, 25.0), rng.uniform(-math.pi, math.pi)
    turn = np.cumsum(rng.normal(0.0, rng.uniform(0.0, 0.3), n))
    step = np.abs(rng.normal(speed, rng.uniform(0.0, 8.0), n)) / fps
    step[rng.random(n) < 0.1] = 0.0  # stops
    base = np.cumsum(np.c_[step * np.cos(heading + turn), step * np.sin(heading + turn)], axis=0)
    edit = base + rng.normal(0.0, rng.uniform(0.0, 1.5), (n, 2))
    off = rng.normal(0.0, rng.choice([0.0, 0.5, 5.0]), 2)
    start = VehicleState(
        x=float(base[0, 0] + off[0]),
        y=float(base[0, 1] + off[1]),
        heading=float(heading + rng.normal(0.0, 0.5)),
        speed=float(max(speed + rng.normal(0.0, 3.0), 0.0)),
    )
    return edit, base, start, fps, float(rng.uniform(-0.7, 0.7))


def assert_same_motion(got: dict[str, np.ndarray], expected: dict[str, np.ndarray]) -> None:
    for name in FIELDS:
        np.testing.assert_allclose(got[name], expected[name], rtol=0, atol=1e-8, err_msg=name)


@pytest.mark.parametrize("seed", range(40))
def test_lqr_track_matches_the_straightforward_rollout(seed):
    rng = np.random.default_rng(seed)
    edit, base, start, fps, steering = random_scene(rng)
    spec = VehicleSpec(max_speed=float(rng.choice([15.0, 30.0, 40.0])))
    limits = MotionLimits() if seed % 2 else MotionLimits(max_steering_rate=0.5, max_lateral_acceleration=3.0)
    for reference in (base, edit):
        expected = reference_lqr_track(reference, start, spec, fps, limits, steering)
        got = lqr_track(reference, start, spec, fps, limits=limits, initial_steering=steering)
        assert_same_motion(got, expected)


@pytest.mark.parametrize("seed", range(20))
def test_postprocess_matches_the_straightforward_stages(seed):
    rng = np.random.default_rng(100 + seed)
    edit, base, start, fps, steering = random_scene(rng)
    result = postprocess(
        edit, base, start, VehicleSpec(), fps, PostprocessStages(), initial_steering=steering
    )
    expected = reference_lqr_track(result.t_curve, start, VehicleSpec(), fps, MOTION_LIMITS, steering)
    assert_same_motion(result.t_final, expected)


@pytest.mark.parametrize(
    "points",
    [
        [[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [1.0, 0.0]],  # 2 distinct, 6 moves
        [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 0.0], [1.0, 0.0], [1.0, 1.0]],  # 3 distinct
        [[0.0, 0.0], [-0.0, 1.0], [0.0, 2.0], [-0.0, 0.0], [0.0, 1.0]],  # signed zeros are equal
    ],
)
def test_bspline_counts_distinct_points_as_np_unique_does(points):
    pts = np.array(points)
    assert len(np.unique(pts, axis=0)) < 4
    np.testing.assert_array_equal(bspline_smooth(pts), pts)
