"""Trajectory post-processing (paper Sec. "Trajectory Post-processing"): T_edit -> T_B -> T_curve -> T_final.

The VLM's edited trajectory ``T_edit`` is a list of positions with no guarantee of being drivable.
Three stages, each switchable for the ablations (:class:`proto.edit.PostprocessStages`):

1. **B-spline smoothing** (:func:`bspline_smooth`): a cubic smoothing spline through ``T_edit``,
   parameterised by cumulative chord length and evaluated back at the frames' parameter values
   (smoothed over time, so that waypoint jitter along the path does not become speed noise): the
   frame count and the timing are kept. Frame 0 is pinned. -> ``T_B``.
2. **Sigmoid fusion** (:func:`sigmoid_fusion`): ``T_curve[i] = w_i T_base[i] + (1 - w_i) T_B[i]`` with
   ``w_i = 1 / (1 + exp(M (2i - N) / N))``, ``i = 0 .. N-1``: the rule-based ``T_base`` dominates the
   first frames (continuity with what the car is doing now), ``T_B`` the last ones.
3. **LQR tracking** (:func:`lqr_track`): a finite-horizon, time-varying LQR on highway-env's kinematic
   bicycle (:func:`bicycle_step`) drives ``T_curve`` from the agent's current state, with every
   control clipped to the vehicle spec, and records the result. -> ``T_final``, which is therefore
   feasible by construction: whatever the input, speeds, steering and accelerations stay in bounds.
   With the stage off, ``T_final`` is ``T_curve`` with kinematics read off by finite differences
   (:func:`derive_kinematics`), unclipped: that is the w/o-PP ablation's point.

Conventions (as :mod:`proto.edit`): world frame, metres, radians from +x counter-clockwise, m/s. A
trajectory of N frames at ``fps``: frame 0 is the current state, frame k is k / fps seconds later.
Controls (``steering``, ``acceleration``) stored at frame k are those applied from frame k to k+1; the
last frame repeats the previous control. Headings are continuous (not wrapped), like highway-env's.

Pure numpy/scipy, no shared state, so it is safe to call from several threads at once (hence
``make_splprep``: the legacy ``splprep`` keeps a module-level work cache).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import make_splprep

from proto.edit import PostprocessStages, Trajectory, VehicleSpec, VehicleState

__all__ = [
    "LQR_MAX_POSITION_ERROR_M",
    "LQR_Q",
    "LQR_R",
    "RETIME_SIGMA_FRAMES",
    "SMOOTHING_TOLERANCE_M",
    "PostprocessResult",
    "bicycle_step",
    "bspline_smooth",
    "derive_kinematics",
    "lqr_track",
    "postprocess",
    "sigmoid_fusion",
    "sigmoid_weights",
    "to_trajectory",
]

SMOOTHING_TOLERANCE_M = 0.5
"""Default B-spline smoothing: the fit may deviate ~this much (rms, per point) from ``T_edit``. It is
about the amplitude of the jitter a VLM's hand-written waypoints carry, and small next to a lane."""

RETIME_SIGMA_FRAMES = 1.5
"""Default width (frames) of the Gaussian that smooths T_B's timing: it removes frame-to-frame
speed jitter (a 2-frame period is filtered out entirely, 4 frames to ~6 %) and keeps deliberate speed
changes (a 6 m/s -> 0 brake at 8 m/s^2 spans 11 frames at 15 fps)."""

_PIN_WEIGHT = 100.0
"""Weight of frame 0 in the spline fit (others 1): keeps the fit's start near the data's, before the
exact shift."""

LQR_Q = np.diag([1.0, 1.0, 2.0, 0.5])
"""State cost on the error in (x [m], y [m], heading [rad], speed [m/s])."""

LQR_R = np.diag([1.0, 0.05])
"""Control cost on the deviation from the reference (steering [rad], acceleration [m/s^2])."""

LQR_Q.flags.writeable = LQR_R.flags.writeable = False  # shared by every call: read-only

LQR_MAX_POSITION_ERROR_M = 2.5
"""The position error fed back is capped at this norm. The linearisation only holds near the
reference; uncapped, a car far off it (a reference behind it, a teleporting edit) is told to turn
harder than any heading error can balance, and it circles instead of driving back. Capped, it heads
for the reference at a bounded angle (the lateral gain is ~0.5 rad/m, so at most ~70 degrees)."""

_MOVING_M = 1e-6
"""A segment shorter than this is a stop: it has no direction of its own."""


# --- stage 1: B-spline smoothing --------------------------------------------------------------------


def _as_path(points: np.ndarray, name: str) -> np.ndarray:
    """``points`` as a float (N, 2) array of finite values, or ``ValueError`` saying what is wrong."""
    try:
        path = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} is not a numeric array: {error}") from error
    if path.ndim != 2 or path.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {path.shape}")
    if len(path) < 2:
        raise ValueError(f"{name} needs at least 2 frames, got {len(path)}")
    if not np.all(np.isfinite(path)):
        raise ValueError(f"{name} has non-finite values (NaN or inf)")
    return path


def _smoothed_timing(u: np.ndarray, sigma_frames: float) -> np.ndarray:
    """``u`` (non-decreasing, 0 .. 1) with its per-frame increments Gaussian-filtered over time.

    Filtering the increments, which are all >= 0, keeps the parameter non-decreasing (the car never
    goes backwards along the path) and keeps stops as near-zero increments; rescaling keeps the end.
    """
    du = np.diff(u)
    radius = max(1, math.ceil(4.0 * sigma_frames))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_frames) ** 2)
    kernel /= kernel.sum()
    padded = np.concatenate((np.full(radius, du[0]), du, np.full(radius, du[-1])))
    smooth = np.convolve(padded, kernel, mode="valid")
    return np.concatenate(([0.0], np.cumsum(smooth))) / smooth.sum()


def bspline_smooth(
    points: np.ndarray, smoothing: float | None = None, retime_sigma: float | None = RETIME_SIGMA_FRAMES
) -> np.ndarray:
    """Cubic smoothing B-spline through ``points`` (N, 2), one output point per frame.

    The spline is parameterised by cumulative chord length (the usual choice for a path: the
    parameter follows the geometry, and a monotone parameter cannot make the path run backwards). It
    is evaluated back at the frames' own parameter values, which keeps the frame count and the
    timing; by default those values are first smoothed over time (``retime_sigma`` frames, see
    :func:`_smoothed_timing`), because the chord lengths carry the waypoints' jitter along the path: a
    VLM's waypoints rounded to 0.1 m at 0.4 m per frame would otherwise leave +-25 % speed noise from
    frame to frame, which the LQR would chase with bang-bang accelerations. ``retime_sigma=None`` (or
    0) evaluates at the raw chord-length parameters. Consecutive duplicate points (a stop) share a
    parameter value: without retiming they map to one output point.

    The ends are clamped (the spline starts and ends at its end control points), and frame 0 is
    returned exactly: it is where the car is now. ``smoothing`` is FITPACK's ``s`` (the bound on the
    sum of squared residuals); by default ``m * SMOOTHING_TOLERANCE_M**2`` for ``m`` distinct
    consecutive points. Degenerate input (fewer than 4 distinct points, zero length) or a failed fit
    returns a copy of the input: there is nothing to smooth, and the later stages cope with anything
    finite. On wild input FITPACK may warn (``RuntimeWarning``) that its search for the smoothing
    factor did not converge; its approximation is used.
    """
    pts = _as_path(points, "points")
    origin = pts[0].copy()
    rel = pts - origin  # fit near the origin: world coordinates can be large
    seg = np.hypot(np.diff(rel[:, 0]), np.diff(rel[:, 1]))
    total = float(seg.sum())
    if len(pts) < 4 or not total > 1e-9 or len(np.unique(pts, axis=0)) < 4:
        return pts.copy()
    u_all = np.concatenate(([0.0], np.cumsum(seg))) / total
    keep = np.concatenate(([True], seg > 1e-9 * max(total, 1.0)))  # strictly increasing parameter
    u_fit, x_fit = u_all[keep], rel[keep]
    weights = np.ones(len(u_fit))
    weights[0] = _PIN_WEIGHT
    s = len(u_fit) * SMOOTHING_TOLERANCE_M**2 if smoothing is None else float(smoothing)
    u_eval = u_all if not retime_sigma or retime_sigma <= 0 else _smoothed_timing(u_all, retime_sigma)
    try:
        spline, _ = make_splprep(x_fit.T, w=weights, u=u_fit, k=3, s=s)
        out = np.asarray(spline(u_eval), dtype=float).T
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        return pts.copy()
    if out.shape != pts.shape or not np.all(np.isfinite(out)):
        return pts.copy()
    out -= out[0]  # pin frame 0 exactly (the residual there is tiny thanks to the weight)
    return out + origin


# --- stage 2: sigmoid fusion ------------------------------------------------------------------------


def sigmoid_weights(n: int, m: float) -> np.ndarray:
    """``w_i = 1 / (1 + exp(m (2i - n) / n))`` for ``i = 0 .. n-1``: ~1 at the start, ~0 at the end."""
    if n < 1:
        raise ValueError(f"n must be positive, got {n}")
    i = np.arange(n, dtype=float)
    return 1.0 / (1.0 + np.exp(m * (2.0 * i - n) / n))


def sigmoid_fusion(t_base: np.ndarray, t_b: np.ndarray, m: float) -> np.ndarray:
    """Per-frame blend ``w T_base + (1 - w) T_B``: T_base near now (continuity), T_B later (the edit)."""
    base = _as_path(t_base, "t_base")
    smooth = _as_path(t_b, "t_b")
    if base.shape != smooth.shape:
        raise ValueError(f"t_base has {len(base)} frames but t_b has {len(smooth)}")
    w = sigmoid_weights(len(base), m)[:, None]
    return w * base + (1.0 - w) * smooth


# --- stage 3: the bicycle and its LQR ---------------------------------------------------------------


def bicycle_step(
    x: float,
    y: float,
    heading: float,
    speed: float,
    steering: float,
    acceleration: float,
    dt: float,
    wheelbase: float = 5.0,
) -> tuple[float, float, float, float]:
    """One step of highway-env's kinematic bicycle (``Vehicle.step``), unclipped.

    ``beta = atan(tan(delta) / 2)`` is the slip angle at the centre of mass; position moves along
    ``heading + beta``; highway-env uses the vehicle length as the wheelbase (5 m).
    """
    beta = math.atan(0.5 * math.tan(steering))
    return (
        x + speed * math.cos(heading + beta) * dt,
        y + speed * math.sin(heading + beta) * dt,
        heading + speed * math.sin(beta) / (wheelbase / 2.0) * dt,
        speed + acceleration * dt,
    )


@dataclass(frozen=True)
class _Geometry:
    """Per-frame kinematics read off a path (length-N arrays), before any clipping to a spec."""

    heading: np.ndarray
    speed: np.ndarray
    beta: np.ndarray
    steering: np.ndarray


def _geometry(
    xy: np.ndarray, fps: float, wheelbase: float, initial_heading: float, max_beta: float
) -> _Geometry:
    """Invert the bicycle along a path by finite differences.

    Segment k (frame k -> k+1) has length ``v_k / fps`` and direction ``heading_k + beta_k``; the turn
    between segments k and k+1 over the length of segment k is the curvature, and
    ``sin(beta) = curvature * wheelbase / 2``. Stops carry the last direction (``initial_heading``
    before any motion). The last frame extrapolates the last segment (speed linearly, turn repeated).
    """
    n = len(xy)
    seg = np.diff(xy, axis=0)
    seglen = np.hypot(seg[:, 0], seg[:, 1])
    moving = seglen > _MOVING_M
    raw = np.arctan2(seg[:, 1], seg[:, 0])
    last = np.maximum.accumulate(np.where(moving, np.arange(n - 1), -1))
    theta = np.where(last >= 0, raw[np.maximum(last, 0)], initial_heading)
    theta = np.unwrap(np.concatenate(([initial_heading], theta)))[1:]
    turn = np.diff(theta)  # n - 2 turns between consecutive segments
    turn = np.concatenate((turn, turn[-1:] if len(turn) else [0.0]))  # the last segment repeats
    curvature = np.divide(turn, seglen, out=np.zeros(n - 1), where=moving)
    curvature = np.concatenate((curvature, curvature[-1:]))
    theta = np.concatenate((theta, theta[-1:] + turn[-1:]))
    speed = seglen * fps
    speed = np.concatenate((speed, [max(2.0 * speed[-1] - speed[-2], 0.0) if n > 2 else speed[-1]]))
    sin_max = math.sin(max_beta)
    beta = np.arcsin(np.clip(curvature * (wheelbase / 2.0), -sin_max, sin_max))
    return _Geometry(heading=theta - beta, speed=speed, beta=beta, steering=np.arctan(2.0 * np.tan(beta)))


def derive_kinematics(
    xy: np.ndarray, fps: float, wheelbase: float = 5.0, initial_heading: float = 0.0
) -> dict[str, np.ndarray]:
    """Heading, speed, acceleration and steering from positions alone (finite differences).

    What a car that passes exactly through ``xy`` at ``fps`` would need, by the bicycle relation
    ``sin(beta) = curvature * wheelbase / 2``; nothing is clipped to a vehicle spec (this is the view of
    a trajectory executed without the LQR, and for analysis), except that a curvature tighter than any
    steering allows saturates at ``|steering| = pi/2``. ``initial_heading`` fills the heading until the
    path first moves.
    """
    path = _as_path(xy, "xy")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive and finite, got {fps}")
    g = _geometry(path, fps, wheelbase, initial_heading, math.pi / 2)
    accel = np.diff(g.speed) * fps
    return {
        "x": path[:, 0].copy(),
        "y": path[:, 1].copy(),
        "heading": g.heading,
        "speed": g.speed,
        "steering": g.steering,
        "acceleration": np.concatenate((accel, accel[-1:])),
    }


def _riccati_gains(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Feedback gains (T, 2, 4) of the finite-horizon LQR ``e' = A_k e + B_k du``, terminal cost Q.

    One backward sweep of the Riccati recursion; the 2x2 inverse is written out (cheaper than a
    LAPACK call on something this small).
    """
    steps = len(a)
    gains = np.empty((steps, 2, 4))
    at = a.transpose(0, 2, 1)
    bt = b.transpose(0, 2, 1)
    p = q
    for k in range(steps - 1, -1, -1):
        btp = bt[k] @ p
        s = r + btp @ b[k]
        g = btp @ a[k]
        (s00, s01), (s10, s11) = s.tolist()
        det = s00 * s11 - s01 * s10
        gain = np.array([[s11, -s01], [-s10, s00]]) @ g / det
        p = q + at[k] @ p @ a[k] - g.T @ gain
        p = 0.5 * (p + p.T)
        gains[k] = gain
    return gains


def lqr_track(
    reference_xy: np.ndarray, start: VehicleState, spec: VehicleSpec, fps: float
) -> dict[str, np.ndarray]:
    """Drive the kinematic bicycle along ``reference_xy`` from ``start`` with a time-varying LQR.

    The reference states (x, y, heading, speed) and controls (steering, acceleration) come from the
    path by finite differences (:func:`_geometry`), clipped to the spec; the bicycle is linearised
    along them (state ``[x, y, psi, v]``, control ``[delta, a]``); one backward Riccati sweep gives
    the gains; then the true nonlinear bicycle is rolled out from ``start`` with
    ``u = u_ref - K (s - s_ref)`` (heading error wrapped to [-pi, pi], position error capped at
    ``LQR_MAX_POSITION_ERROR_M``), every control clipped:
    ``|delta| <= max_steering``, ``-max_dec <= a <= max_acc``, and ``a`` further limited so that the
    next speed stays in ``[0, max_speed]``. The car cannot reverse: a reference that doubles back is
    followed as well as forward driving allows (it turns round, or stops).

    Returns length-N arrays ``x, y, heading, speed, steering, acceleration``; frame 0 is ``start``.
    """
    ref = _as_path(reference_xy, "reference_xy")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive and finite, got {fps}")
    n, dt, half = len(ref), 1.0 / fps, spec.wheelbase / 2.0
    v_max, a_max, d_max, steer_max = (
        spec.max_speed,
        spec.max_acceleration,
        spec.max_deceleration,
        spec.max_steering_rad,
    )
    max_beta = math.atan(0.5 * math.tan(steer_max))
    g = _geometry(ref, fps, spec.wheelbase, start.heading, max_beta)
    psi_r = g.heading  # unwrapped from start.heading, and heading errors are wrapped anyway
    v_r = np.clip(g.speed, 0.0, v_max)
    a_r = np.clip(np.diff(v_r) * fps, -d_max, a_max)
    delta_r, beta_r = g.steering[:-1], g.beta[:-1]

    # Jacobians of the bicycle step at the reference, all N-1 steps at once.
    v, psi = v_r[:-1], psi_r[:-1]
    c, s = np.cos(psi + beta_r) * dt, np.sin(psi + beta_r) * dt
    dbeta = 0.5 / (np.cos(delta_r) ** 2 + 0.25 * np.sin(delta_r) ** 2)  # d beta / d delta
    a = np.broadcast_to(np.eye(4), (n - 1, 4, 4)).copy()
    a[:, 0, 2], a[:, 0, 3] = -v * s, c
    a[:, 1, 2], a[:, 1, 3] = v * c, s
    a[:, 2, 3] = np.sin(beta_r) / half * dt
    b = np.zeros((n - 1, 4, 2))
    b[:, 0, 0], b[:, 1, 0] = -v * s * dbeta, v * c * dbeta
    b[:, 2, 0] = v * np.cos(beta_r) / half * dt * dbeta
    b[:, 3, 1] = dt
    gains = _riccati_gains(a, b, LQR_Q, LQR_R).tolist()

    xr, yr, pr, vr = ref[:, 0].tolist(), ref[:, 1].tolist(), psi_r.tolist(), v_r.tolist()
    dr, ar = delta_r.tolist(), a_r.tolist()
    out = np.empty((6, n))
    x, y, heading, speed = start.x, start.y, start.heading, start.speed
    two_pi, cap = 2.0 * math.pi, LQR_MAX_POSITION_ERROR_M
    for k in range(n - 1):
        ex, ey, ev = x - xr[k], y - yr[k], speed - vr[k]
        distance = math.hypot(ex, ey)
        if distance > cap:
            ex, ey = ex * cap / distance, ey * cap / distance
        epsi = (heading - pr[k] + math.pi) % two_pi - math.pi
        (k0, k1) = gains[k]
        steer = dr[k] - (k0[0] * ex + k0[1] * ey + k0[2] * epsi + k0[3] * ev)
        accel = ar[k] - (k1[0] * ex + k1[1] * ey + k1[2] * epsi + k1[3] * ev)
        steer = min(max(steer, -steer_max), steer_max)
        lo = max(-d_max, -speed * fps)
        hi = max(lo, min(a_max, (v_max - speed) * fps))
        accel = min(max(accel, lo), hi)
        out[:, k] = (x, y, heading, speed, steer, accel)
        x, y, heading, next_speed = bicycle_step(x, y, heading, speed, steer, accel, dt, spec.wheelbase)
        if speed <= v_max:  # only rounding can take it out of range
            next_speed = min(max(next_speed, 0.0), v_max)
        speed = max(next_speed, 0.0)
    out[:, n - 1] = (x, y, heading, speed, out[4, n - 2], out[5, n - 2])
    return dict(zip(("x", "y", "heading", "speed", "steering", "acceleration"), out, strict=True))


# --- the pipeline ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class PostprocessResult:
    """Every intermediate, for the response, the store and the analysis figures."""

    t_b: np.ndarray
    """(N, 2) smoothed ``T_edit`` (``T_edit`` itself with the stage off)."""
    t_curve: np.ndarray
    """(N, 2) fused with ``T_base`` (``T_B`` with the stage off)."""
    t_final: dict[str, np.ndarray]
    """Length-N arrays ``x, y, heading, speed, steering, acceleration``."""


def postprocess(
    t_edit: np.ndarray,
    t_base: np.ndarray,
    start: VehicleState,
    spec: VehicleSpec,
    fps: float,
    stages: PostprocessStages,
) -> PostprocessResult:
    """Run the enabled stages on ``T_edit`` (N, 2), world frame, frame 0 = now.

    Raises ``ValueError`` with a message on malformed input (shape, frame counts, non-finite values,
    fps): the caller answers with a fallback to ``T_base``.
    """
    edit = _as_path(t_edit, "t_edit")
    base = _as_path(t_base, "t_base")
    if len(edit) != len(base):
        raise ValueError(f"t_edit has {len(edit)} frames but t_base has {len(base)}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive and finite, got {fps}")
    t_b = bspline_smooth(edit) if stages.bspline else edit.copy()
    t_curve = sigmoid_fusion(base, t_b, stages.fusion_m) if stages.fusion else t_b.copy()
    if stages.lqr:
        t_final = lqr_track(t_curve, start, spec, fps)
    else:
        t_final = derive_kinematics(t_curve, fps, wheelbase=spec.wheelbase, initial_heading=start.heading)
    return PostprocessResult(t_b=t_b, t_curve=t_curve, t_final=t_final)


def to_trajectory(arrays: dict[str, np.ndarray], fps: float) -> Trajectory:
    """The wire form of a ``t_final``-style dict (``x``, ``y`` required; other fields if present)."""
    fields = ("x", "y", "heading", "speed", "steering", "acceleration")
    return Trajectory(
        fps=fps, **{name: np.asarray(arrays[name], dtype=float).tolist() for name in fields if name in arrays}
    )
