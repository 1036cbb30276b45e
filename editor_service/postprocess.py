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
   bicycle (:func:`bicycle_step`) with the steering angle as a fifth state and the steering *rate* as
   the input, drives ``T_curve`` from the agent's current state and records the result -> ``T_final``.
   Every step is held inside :class:`MotionLimits` (|steering|, |steering rate|, lateral acceleration
   ``v^2 kappa``) and the vehicle spec (acceleration, deceleration, speed), so ``T_final`` is a car's
   motion whatever the input; below ``MotionLimits.standstill_speed`` the wheels are held (a car
   that barely moves does not swing its wheels to fix a position error).
   With the stage off, ``T_final`` is ``T_curve`` with kinematics read off by finite differences
   (:func:`derive_kinematics`), unclipped: that is the w/o-PP ablation's point.

Mode ``generate`` (the w/o-VLE ablation) has no ``T_base`` to fuse with (the VLM never saw it, and
fusing would hand it back): :func:`postprocess` is called with ``t_base=None`` and runs B-spline + LQR,
``T_curve = T_B``. Continuity with the car's present motion, the fusion's purpose, then comes from the
LQR alone, which starts from the agent's state and is rate-limited.

:func:`motion_limit_report` tells which of those limits any trajectory touches (for analysis).

Conventions (as :mod:`proto.edit`): world frame, metres, radians from +x counter-clockwise, m/s. A
trajectory of N frames at ``fps``: frame 0 is the current state, frame k is k / fps seconds later.
Controls (``steering``, ``acceleration``) stored at frame k are those applied from frame k to k+1; the
last frame repeats the previous control. Headings are continuous (not wrapped), like highway-env's.

Pure numpy/scipy, no shared state, so it is safe to call from several threads at once (hence
``make_splprep``: the legacy ``splprep`` keeps a module-level work cache).
"""

from __future__ import annotations

import functools
import linecache
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import make_splprep

from proto.edit import PostprocessStages, Trajectory, VehicleSpec, VehicleState

__all__ = [
    "LIMIT_NAMES",
    "LQR_MAX_ALONG_ERROR_M",
    "LQR_MAX_POSITION_ERROR_M",
    "LQR_Q",
    "LQR_R",
    "MOTION_LIMITS",
    "RETIME_SIGMA_FRAMES",
    "SMOOTHING_TOLERANCE_M",
    "LimitReport",
    "MotionLimits",
    "PostprocessResult",
    "bicycle_step",
    "bspline_smooth",
    "derive_kinematics",
    "lqr_track",
    "motion_limit_report",
    "postprocess",
    "sigmoid_fusion",
    "sigmoid_weights",
    "steering_now",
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

LQR_Q = np.diag([1.0, 1.0, 2.0, 0.5, 0.2])
"""State cost on the error in (x [m], y [m], heading [rad], speed [m/s], steering [rad])."""

LQR_R = np.diag([0.3, 0.05])
"""Control cost on the deviation from the reference (steering rate [rad/s], acceleration [m/s^2])."""

LQR_Q.flags.writeable = LQR_R.flags.writeable = False  # shared by every call: read-only

LQR_MAX_POSITION_ERROR_M = 2.5
"""The position error across the reference's heading that is fed back is capped at this. The
linearisation only holds near the reference; uncapped, a car far off it (a reference behind it, a
teleporting edit) is told to turn harder than any heading error can balance, and it circles instead
of driving back. Capped, it heads for the reference at a bounded angle."""

LQR_MAX_ALONG_ERROR_M = 10.0
"""The position error along the reference's heading is capped at this. Larger than the lateral cap:
along the path the error drives the speed, not the steering, and a car left behind (after a U-turn,
or by a reference that jumps ahead) should catch up as fast as its acceleration allows."""

_MOVING_M = 1e-6
"""A segment shorter than this is a stop: it has no direction of its own."""


@dataclass(frozen=True)
class MotionLimits:
    """What makes a trajectory a car's motion: the hard limits :func:`lqr_track` never crosses.

    The one place they are named; pass another instance to :func:`postprocess` (or
    :func:`motion_limit_report`) to change them. Longitudinal limits (acceleration, deceleration,
    top speed) and the wheelbase are the vehicle's own, from :class:`proto.edit.VehicleSpec`; the
    steering limit is the smaller of ``max_steering_rad`` and the spec's.
    """

    max_steering_rad: float = 0.6
    """[rad] |front-wheel angle| (highway-env's bicycle allows pi/3, which no road car uses)."""
    max_steering_rate: float = 1.0
    """[rad/s] |d steering / dt|: a brisk hand at the wheel (lock to lock in ~1.2 s)."""
    max_lateral_acceleration: float = 6.0
    """[m/s^2] ``v^2 kappa`` with the bicycle's curvature ``kappa = 2 sin(beta) / wheelbase``: about
    what a road car's tyres give before they slide."""
    standstill_speed: float = 0.5
    """[m/s] At or below this speed the wheels are held: no steering rate at all."""
    full_steering_speed: float = 2.0
    """[m/s] From this speed up the steering rate is the LQR's; between the two it is scaled down
    linearly (and so is the reference's steering, which a near-stopped path cannot define)."""

    def __post_init__(self) -> None:
        for name in ("max_steering_rad", "max_steering_rate", "max_lateral_acceleration"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"MotionLimits.{name} must be positive and finite, got {value}")
        if not 0.0 <= self.standstill_speed < self.full_steering_speed:
            raise ValueError(
                "MotionLimits needs 0 <= standstill_speed < full_steering_speed, got "
                f"{self.standstill_speed} and {self.full_steering_speed}"
            )

    def steering_limit(self, spec: VehicleSpec) -> float:
        """[rad] The |steering| bound for a vehicle with ``spec``."""
        return min(self.max_steering_rad, spec.max_steering_rad)

    def max_curvature(self, spec: VehicleSpec) -> float:
        """[1/m] The bicycle's curvature at full steering: ``2 sin(beta) / wheelbase`` with
        ``beta = atan(tan(steering_limit) / 2)``."""
        beta = math.atan(0.5 * math.tan(self.steering_limit(spec)))
        return 2.0 * math.sin(beta) / spec.wheelbase

    def min_turn_radius(self, spec: VehicleSpec) -> float:
        """[m] The tightest turn the bicycle makes at full steering, ``1 / max_curvature`` (7.7 m for
        the default car and limits)."""
        return 1.0 / self.max_curvature(spec)

    def max_turn_speed(self, radius: float) -> float:
        """[m/s] The fastest a turn of ``radius`` m is driven inside ``max_lateral_acceleration``."""
        return math.sqrt(self.max_lateral_acceleration * max(radius, 0.0))

    def steering_authority(self, speed: float) -> float:
        """0 at standstill .. 1 at ``full_steering_speed``: the share of the steering rate allowed."""
        span = self.full_steering_speed - self.standstill_speed
        return min(max((speed - self.standstill_speed) / span, 0.0), 1.0)


MOTION_LIMITS = MotionLimits()
"""The default limits (the issue's: 0.6 rad, 1 rad/s, 6 m/s^2)."""

LIMIT_NAMES = ("steer", "steer_rate", "lat_acc", "long_acc")
"""The keys of :attr:`LimitReport.touched` and :attr:`LimitReport.exceeded`."""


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


@functools.lru_cache(maxsize=16)
def _gaussian_kernel(sigma_frames: float) -> np.ndarray:
    """The normalised Gaussian of ``sigma_frames`` on ``-r .. r``, ``r = max(1, ceil(4 sigma))``
    (read-only: cached, as every call uses the same one or two sigmas)."""
    radius = max(1, math.ceil(4.0 * sigma_frames))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_frames) ** 2)
    kernel /= kernel.sum()
    kernel.flags.writeable = False
    return kernel


def _smoothed_timing(u: np.ndarray, sigma_frames: float) -> np.ndarray:
    """``u`` (non-decreasing, 0 .. 1) with its per-frame increments Gaussian-filtered over time.

    Filtering the increments, which are all >= 0, keeps the parameter non-decreasing (the car never
    goes backwards along the path) and keeps stops as near-zero increments; rescaling keeps the end.
    """
    du = np.diff(u)
    kernel = _gaussian_kernel(sigma_frames)
    radius = len(kernel) // 2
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
    # distinct points counted as a set of tuples: the same count as np.unique(axis=0), ~7x cheaper
    if len(pts) < 4 or not total > 1e-9 or len(set(map(tuple, pts.tolist()))) < 4:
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


_UPPER = np.triu_indices(5)
"""Row and column indices of a 5x5 matrix's upper triangle, row by row (00, 01, .. 04, 11, .. 44)."""

Gains = tuple[tuple[float, ...], tuple[float, ...]]
"""One step's feedback gains ``(K_rate, K_accel)``, each over the 5 states."""

_N_ENTRIES = ((0, 2), (0, 3), (0, 4), (1, 2), (1, 3), (1, 4), (2, 3), (2, 4))
"""(row, column) of the entries of ``N_k``, the bicycle's Jacobian less the identity (all others are
0), in the order of the columns of :func:`lqr_track`'s ``jacobian``."""

_B_STATES = (4, 3)
"""The states the two controls integrate into (times ``dt``): the steering rate into the steering,
the acceleration into the speed."""


def _sweep_source() -> str:
    """The source of ``_riccati_sweep(steps, dt, q, r)``, the scalar sweep of :func:`_riccati_gains`.

    ``steps`` is ``n.tolist()``, ``q`` the upper triangle of ``Q`` (:data:`_UPPER`), ``r`` the entries of
    ``R`` row by row. Every entry of ``P A``, ``G``, ``K`` and the updated ``P`` follows one of a few
    formulas, written once here and spelt out per entry for the sparsity of :data:`_N_ENTRIES` and
    :data:`_B_STATES`, so that the sweep runs as plain float arithmetic on local names (a helper
    called per row of ``P A`` and per row of ``K`` made it a third slower, comprehensions more).
    ``print(_sweep_source())`` shows it.
    """
    states = range(5)
    n_columns = {j for _, j in _N_ENTRIES}

    def p(i: int, j: int) -> str:  # P is symmetric: its upper triangle's entry
        return f"p{min(i, j)}{max(i, j)}"

    def pa(i: int, j: int) -> str:  # (P A)_ij, which is P's own where N has nothing in column j
        return f"a{i}{j}" if j in n_columns else p(i, j)

    upper = [(i, j) for i in states for j in range(i, 5)]
    body = [  # P A = P + P N
        f"a{i}{j} = {' + '.join([p(i, j), *(f'{p(i, m)} * n{m}{j}' for m, c in _N_ENTRIES if c == j)])}"
        for i in states
        for j in sorted(n_columns)
    ]
    # G = B' P A: the rows of P A at the controls' states, times dt; S = R + B' P B
    body += [f"g{row}{j} = dt * {pa(state, j)}" for row, state in enumerate(_B_STATES) for j in states]
    body += [f"s{a}{b} = r{a}{b} + dt2 * {p(_B_STATES[a], _B_STATES[b])}" for a in (0, 1) for b in (0, 1)]
    body.append("det = s00 * s11 - s01 * s10")
    # K = S^-1 G, the 2x2 inverse written out: row a is (s_oo G_a - s_ao G_o) / det, o the other row
    body += [
        f"k{a}{j} = (s{1 - a}{1 - a} * g{a}{j} - s{a}{1 - a} * g{1 - a}{j}) / det"
        for a in (0, 1)
        for j in states
    ]
    rows = ", ".join(f"({', '.join(f'k{a}{j}' for j in states)})" for a in (0, 1))
    body.append(f"gains.append(({rows}))")
    # P <- Q + A' P A - G' K on the upper triangle, with (A' P A)_ij = (P A)_ij + sum_m N_mi (P A)_mj.
    # Each new entry reads only its own old one (N has nothing in columns 0 and 1), so they are
    # assigned one by one.
    for i, j in upper:
        terms = [f"n{m}{i} * {pa(m, j)}" for m, c in _N_ENTRIES if c == i]
        apa = f"({' + '.join([pa(i, j), *terms])})" if terms else pa(i, j)
        body.append(f"{p(i, j)} = q{i}{j} + {apa} - (g0{i} * k0{j} + g1{i} * k1{j})")
    q_names = ", ".join(f"q{i}{j}" for i, j in upper)
    p_names = ", ".join(p(i, j) for i, j in upper)
    n_names = ", ".join(f"n{i}{j}" for i, j in _N_ENTRIES)
    head = [
        "def _riccati_sweep(steps, dt, q, r):",
        "    r00, r01, r10, r11 = r",
        f"    {q_names} = q",
        f"    {p_names} = q",
        "    dt2 = dt * dt",
        "    gains = []",
        f"    for {n_names} in reversed(steps):",
    ]
    tail = ["    gains.reverse()  # swept from the last step back", "    return gains"]
    return "\n".join([*head, *(f"        {line}" for line in body), *tail, ""])


def _compile_sweep() -> Callable[[list[list[float]], float, list[float], list[float]], list[Gains]]:
    """``_riccati_sweep`` from :func:`_sweep_source`, its source kept for tracebacks."""
    source, filename = _sweep_source(), "<postprocess._riccati_sweep>"
    linecache.cache[filename] = (len(source), None, source.splitlines(keepends=True), filename)
    namespace: dict[str, Any] = {}
    exec(compile(source, filename, "exec"), namespace)
    return namespace["_riccati_sweep"]


_RICCATI_SWEEP = _compile_sweep()


def _riccati_gains(n: np.ndarray, dt: float, q: np.ndarray, r: np.ndarray) -> list[Gains]:
    """Feedback gains ``(K_rate, K_accel)`` per step of the finite-horizon LQR ``e' = A_k e + B du``.

    ``A_k = I + N_k``, where ``N_k`` (the bicycle's Jacobian less the identity) has its only entries
    at (0, 2), (0, 3), (0, 4), (1, 2), (1, 3), (1, 4), (2, 3), (2, 4) (:data:`_N_ENTRIES`): those are
    ``n[k]`` (T, 8), in that order. ``B`` is the bicycle's: the steering rate integrates into the
    steering (state 4), the acceleration into the speed (state 3), each times ``dt``; so ``B' P B``
    and ``B' P A`` are entries and rows of ``P`` and ``P A``. Terminal cost ``Q`` (symmetric, like
    ``R``). One backward sweep of the Riccati recursion on the 15 entries of the symmetric ``P``,
    written out in scalars (:func:`_sweep_source`): with ``N``'s 8 entries that is ~130
    multiplications a step, which Python does faster than the ~14 numpy calls of 5x5 products would
    (their per-call overhead is most of the cost at this size).
    """
    return _RICCATI_SWEEP(n.tolist(), dt, q[_UPPER].tolist(), r.ravel().tolist())


@dataclass(frozen=True)
class _SteeringEnvelope:
    """The steering a car may use at a speed, and the speed a steering angle allows (lateral limit)."""

    steer_max: float
    """[rad] the |steering| limit"""
    lateral: float
    """``max_lateral_acceleration * wheelbase / 2``: the bound on ``v^2 sin(beta)``."""

    def steering_at(self, speed: float) -> float:
        """[rad] |steering| allowed at ``speed``: ``v^2 * 2 sin(beta) / wheelbase <= a_lat``."""
        v2 = speed * speed
        if v2 <= self.lateral:  # even beta = pi/2 keeps within the lateral limit
            return self.steer_max
        return min(self.steer_max, math.atan(2.0 * math.tan(math.asin(self.lateral / v2))))

    def speed_at(self, steering: float) -> float:
        """[m/s] The highest speed at which ``steering`` keeps within the lateral limit."""
        sin_beta = abs(math.sin(math.atan(0.5 * math.tan(steering))))
        return math.inf if sin_beta < 1e-12 else math.sqrt(self.lateral / sin_beta)


@dataclass(frozen=True)
class _ReferenceProfile:
    """The reference :func:`lqr_track` follows, read off a path and limited as the car is.

    Per frame (length N) or per step (N-1, frame k to k+1). The steering is held inside the envelope
    at the reference's speed and faded out where that speed is near standstill (a near-stopped path
    cannot define one); ``beta`` and ``dbeta`` are where the bicycle is linearised.
    """

    xy: np.ndarray
    """(N, 2) the path, validated."""
    dt: float
    """[s] one step, ``1 / fps``."""
    envelope: _SteeringEnvelope
    rate_step: float
    """[rad] the most the steering moves in one step."""
    heading: np.ndarray
    """(N,) [rad] unwrapped from the start's heading (heading errors are wrapped anyway)."""
    speed: np.ndarray
    """(N,) [m/s] within ``[0, max_speed]``."""
    acceleration: np.ndarray
    """(N-1,) [m/s^2] the speed's change, within the spec's acceleration and deceleration."""
    steering: np.ndarray
    """(N,) [rad] within the envelope, times :meth:`MotionLimits.steering_authority`."""
    steering_rate: np.ndarray
    """(N-1,) [rad/s] the steering's change, within ``max_steering_rate``."""
    beta: np.ndarray
    """(N-1,) [rad] the slip angle ``atan(tan(steering) / 2)`` of each step."""
    dbeta: np.ndarray
    """(N-1,) ``d beta / d steering`` of each step."""


def _reference_profile(
    reference_xy: np.ndarray, start: VehicleState, spec: VehicleSpec, fps: float, limits: MotionLimits
) -> _ReferenceProfile:
    """The :class:`_ReferenceProfile` of ``reference_xy`` for a car with ``spec`` starting at ``start``,
    or ``ValueError`` on a malformed path or fps."""
    xy = _as_path(reference_xy, "reference_xy")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive and finite, got {fps}")
    dt, half = 1.0 / fps, spec.wheelbase / 2.0
    envelope = _SteeringEnvelope(limits.steering_limit(spec), limits.max_lateral_acceleration * half)
    max_beta = math.atan(0.5 * math.tan(envelope.steer_max))
    g = _geometry(xy, fps, spec.wheelbase, start.heading, max_beta)
    speed = np.clip(g.speed, 0.0, spec.max_speed)
    speeds = speed.tolist()
    bound = np.array([envelope.steering_at(v) for v in speeds])
    authority = np.array([limits.steering_authority(v) for v in speeds])
    steering = np.clip(g.steering, -bound, bound) * authority
    delta = steering[:-1]
    max_rate = limits.max_steering_rate
    return _ReferenceProfile(
        xy=xy,
        dt=dt,
        envelope=envelope,
        rate_step=max_rate * dt,
        heading=g.heading,
        speed=speed,
        acceleration=np.clip(np.diff(speed) * fps, -spec.max_deceleration, spec.max_acceleration),
        steering=steering,
        steering_rate=np.clip(np.diff(steering) * fps, -max_rate, max_rate),
        beta=np.arctan(0.5 * np.tan(delta)),
        dbeta=0.5 / (np.cos(delta) ** 2 + 0.25 * np.sin(delta) ** 2),
    )


def lqr_track(
    reference_xy: np.ndarray,
    start: VehicleState,
    spec: VehicleSpec,
    fps: float,
    limits: MotionLimits = MOTION_LIMITS,
    initial_steering: float = 0.0,
) -> dict[str, np.ndarray]:
    """Drive the kinematic bicycle along ``reference_xy`` from ``start`` with a time-varying LQR.

    State ``[x, y, psi, v, delta]`` (the steering angle is a state), control ``[delta_rate, a]``.
    The reference states and controls come from the path by finite differences
    (:func:`_reference_profile`), its steering limited to the envelope below and faded out where the
    reference is near standstill; the bicycle is linearised along them; one backward Riccati sweep
    gives the gains; then the true nonlinear bicycle is rolled out from ``start`` (steering
    ``initial_steering``) with
    ``u = u_ref - K (s - s_ref)`` (heading error wrapped to [-pi, pi]; position error capped at
    ``LQR_MAX_POSITION_ERROR_M`` across the reference's heading, and along it at
    ``LQR_MAX_ALONG_ERROR_M`` when the car faces the reference's way, else at the lateral cap) and
    every step held inside the limits:

    - ``|delta| <= limits.steering_limit(spec)`` and ``v^2 * 2 sin(beta) / wheelbase <=
      max_lateral_acceleration``, i.e. a steering bound that shrinks with speed;
    - ``|delta_rate| <= max_steering_rate``, scaled by :meth:`MotionLimits.steering_authority` of
      the current speed (0 at standstill: the wheels are held);
    - ``-max_dec <= a <= max_acc``, the next speed in ``[0, max_speed]``, and ``a`` further limited so
      that the next speed still admits a steering one rate step away from the present one (so the
      lateral bound can always be met: the car slows for a bend rather than sliding through it).

    The car cannot reverse: a reference that doubles back is followed as well as forward driving
    allows (it turns round, or stops). Returns length-N arrays ``x, y, heading, speed, steering,
    acceleration``; frame 0 is ``start``, with ``initial_steering`` clipped to what its speed allows.
    """
    ref = _reference_profile(reference_xy, start, spec, fps, limits)
    dt, half, envelope, rate_step = ref.dt, spec.wheelbase / 2.0, ref.envelope, ref.rate_step
    v_max, a_max, d_max = spec.max_speed, spec.max_acceleration, spec.max_deceleration

    # Jacobians of the bicycle step (with steering as a state) at the reference, all N-1 steps at once.
    v, psi, beta_r, dbeta = ref.speed[:-1], ref.heading[:-1], ref.beta, ref.dbeta
    c, s = np.cos(psi + beta_r) * dt, np.sin(psi + beta_r) * dt
    jacobian = np.stack(  # A_k - I at (0, 2..4), (1, 2..4), (2, 3..4): see _riccati_gains
        (
            -v * s,
            c,
            -v * s * dbeta,
            v * c,
            s,
            v * c * dbeta,
            np.sin(beta_r) / half * dt,
            v * np.cos(beta_r) / half * dt * dbeta,
        ),
        axis=1,
    )
    gains = _riccati_gains(jacobian, dt, LQR_Q, LQR_R)

    xr, yr, pr, vr = ref.xy[:, 0].tolist(), ref.xy[:, 1].tolist(), ref.heading.tolist(), ref.speed.tolist()
    dr, wr, ar = ref.steering.tolist(), ref.steering_rate.tolist(), ref.acceleration.tolist()
    cr, sr = np.cos(ref.heading).tolist(), np.sin(ref.heading).tolist()
    # The rollout below is the hot loop: bicycle_step, the envelope's steering_at and speed_at and
    # limits.steering_authority are written out in it (same expressions, so the same numbers).
    steer_max, lateral = envelope.steer_max, envelope.lateral
    standstill = limits.standstill_speed
    span = limits.full_steering_speed - standstill
    rows: list[tuple[float, ...]] = []
    x, y, heading, speed = start.x, start.y, start.heading, start.speed
    bound = envelope.steering_at(speed)
    delta = min(max(float(initial_steering), -bound), bound)
    pi, two_pi, cap, cap_along = math.pi, 2.0 * math.pi, LQR_MAX_POSITION_ERROR_M, LQR_MAX_ALONG_ERROR_M
    sin, cos, tan, atan = math.sin, math.cos, math.tan, math.atan
    for k, ((k0, k1), c_r, s_r) in enumerate(zip(gains, cr, sr, strict=False)):
        ex, ey, ev, ed = x - xr[k], y - yr[k], speed - vr[k], delta - dr[k]
        epsi = (heading - pr[k] + pi) % two_pi - pi
        along, across = ex * c_r + ey * s_r, ey * c_r - ex * s_r
        reach = cap_along if abs(epsi) < 0.5 else cap  # catch up only when facing the right way
        if abs(along) > reach or abs(across) > cap:
            along = min(max(along, -reach), reach)
            across = min(max(across, -cap), cap)
            ex, ey = along * c_r - across * s_r, along * s_r + across * c_r
        rate = wr[k] - (k0[0] * ex + k0[1] * ey + k0[2] * epsi + k0[3] * ev + k0[4] * ed)
        accel = ar[k] - (k1[0] * ex + k1[1] * ey + k1[2] * epsi + k1[3] * ev + k1[4] * ed)
        lo = max(-d_max, -speed * fps)
        # envelope.speed_at(max(|delta| - rate_step, 0)): the speed the next steering must allow
        sin_beta = abs(sin(atan(0.5 * tan(max(abs(delta) - rate_step, 0.0)))))
        turn_speed = math.inf if sin_beta < 1e-12 else math.sqrt(lateral / sin_beta)
        hi = max(lo, min(a_max, (v_max - speed) * fps, (turn_speed - speed) * fps))
        accel = min(max(accel, lo), hi)
        rows.append((x, y, heading, speed, delta, accel))
        beta = atan(0.5 * tan(delta))  # bicycle_step
        x, y, heading, next_speed = (
            x + speed * cos(heading + beta) * dt,
            y + speed * sin(heading + beta) * dt,
            heading + speed * sin(beta) / half * dt,
            speed + accel * dt,
        )
        if speed <= v_max:  # only rounding can take it out of range
            next_speed = min(max(next_speed, 0.0), v_max)
        step = rate * dt * min(max((speed - standstill) / span, 0.0), 1.0)  # limits.steering_authority
        step = min(max(step, -rate_step), rate_step)
        speed = max(next_speed, 0.0)
        v2 = speed * speed  # envelope.steering_at(speed)
        bound = steer_max if v2 <= lateral else min(steer_max, atan(2.0 * tan(math.asin(lateral / v2))))
        delta = min(max(delta + step, -bound), bound)
    rows.append((x, y, heading, speed, delta, rows[-1][5]))
    out = np.array(rows).T
    return dict(zip(("x", "y", "heading", "speed", "steering", "acceleration"), out, strict=True))


# --- limits of a trajectory, for analysis ----------------------------------------------------------


def _steering_from_heading(
    heading: np.ndarray, speed: np.ndarray, fps: float, wheelbase: float, first: float
) -> np.ndarray:
    """Invert the bicycle's heading update: ``sin(beta_k) = (psi_{k+1} - psi_k) fps (L/2) / v_k``.

    Exact for a trajectory the bicycle produced. Where the car does not move the steering cannot be
    read: it holds the last value (``first`` before any motion). The last frame repeats.
    """
    rate = np.diff(np.unwrap(heading)) * fps
    v = speed[:-1]
    moving = v > 1e-6
    sin_beta = np.divide(rate * (wheelbase / 2.0), v, out=np.zeros(len(v)), where=moving)
    steer = np.arctan(2.0 * np.tan(np.arcsin(np.clip(sin_beta, -1.0, 1.0))))
    last = np.maximum.accumulate(np.where(moving, np.arange(len(v)), -1))
    steer = np.where(last >= 0, steer[np.maximum(last, 0)], first)
    return np.concatenate((steer, steer[-1:]))


def steering_now(past: Trajectory, wheelbase: float) -> float:
    """[rad] The steering a past trajectory (last frame = now) ends with, from its heading and speed.

    0 when the past has no heading and speed, or fewer than 2 frames.
    """
    if past.heading is None or past.speed is None or len(past) < 2:
        return 0.0
    heading = np.asarray(past.heading[-2:], dtype=float)
    speed = np.asarray(past.speed[-2:], dtype=float)
    if not (np.all(np.isfinite(heading)) and np.all(np.isfinite(speed))):
        return 0.0
    return float(_steering_from_heading(heading, speed, past.fps, wheelbase, 0.0)[0])


@dataclass(frozen=True)
class LimitReport:
    """Which motion limits a trajectory touches, and what it does (see :func:`motion_limit_report`)."""

    steering: np.ndarray
    """(N,) [rad] the steering, derived from the trajectory's own heading and speed."""
    steering_rate: np.ndarray
    """(N-1,) [rad/s], or (N,) with ``initial_steering`` given (its first entry: the step into frame 0)."""
    lateral_acceleration: np.ndarray
    """(N-1,) [m/s^2] ``v_k^2 * 2 sin(beta_k) / wheelbase``, signed (left positive)."""
    longitudinal_acceleration: np.ndarray
    """(N-1,) [m/s^2] ``(v_{k+1} - v_k) fps``."""
    peaks: dict[str, float]
    """``max_abs_steer``, ``max_abs_steer_rate``, ``max_abs_lat_acc``, ``max_acc``, ``max_dec`` (>= 0)."""
    touched: dict[str, bool]
    """Per name in :data:`LIMIT_NAMES`: reaches the limit, within ``tolerance`` of it or beyond."""
    exceeded: dict[str, bool]
    """Per name in :data:`LIMIT_NAMES`: goes beyond the limit (by more than rounding)."""

    @property
    def touches_any(self) -> bool:
        return any(self.touched.values())

    @property
    def exceeds_any(self) -> bool:
        return any(self.exceeded.values())


def motion_limit_report(
    trajectory: Trajectory,
    *,
    initial_heading: float | None = None,
    initial_steering: float | None = None,
    spec: VehicleSpec | None = None,
    limits: MotionLimits = MOTION_LIMITS,
    tolerance: float = 0.01,
) -> LimitReport:
    """Which of the motion limits (:data:`LIMIT_NAMES`) ``trajectory`` touches, and its peaks.

    With ``heading`` and ``speed`` in the trajectory (every ``T_final`` has them), the steering is
    read off the trajectory's own heading and speed by inverting the bicycle's heading update
    (exact for a ``T_final`` of :func:`lqr_track`); a given ``steering`` field is not trusted, only
    its first value seeds frames before the car first moves. With positions only (``T_base``,
    ``T_edit``), heading, speed and steering come from :func:`derive_kinematics` with
    ``initial_heading``, which is then required (the heading before the path first moves: without
    it the first bend would be measured from +x).

    A limit is *touched* when a value comes within ``tolerance`` (relative) of it, *exceeded* when it
    goes beyond by more than 1e-6 (relative). ``steer`` compares ``|steering|`` with
    ``limits.steering_limit(spec)``; ``steer_rate`` ``|d steering / dt|`` (including the step from
    ``initial_steering`` into frame 0, when given) with ``max_steering_rate``; ``lat_acc``
    ``|v^2 kappa|`` with ``max_lateral_acceleration``; ``long_acc`` the speed change per second with
    ``spec.max_acceleration`` and ``-spec.max_deceleration``. ``spec`` defaults to ``VehicleSpec()``.

    >>> report = motion_limit_report(response.t_final, initial_steering=0.0, spec=request.risky_spec)
    >>> report.touches_any, report.touched["lat_acc"], report.peaks["max_abs_steer"]
    """
    spec = spec or VehicleSpec()
    fps = float(trajectory.fps)
    xy = np.stack([np.asarray(trajectory.x, float), np.asarray(trajectory.y, float)], axis=1)
    path = _as_path(xy, "trajectory")
    if trajectory.heading is not None and trajectory.speed is not None:
        heading = np.asarray(trajectory.heading, float)
        speed = np.asarray(trajectory.speed, float)
        if initial_steering is not None:
            first = float(initial_steering)
        elif trajectory.steering is not None:
            first = float(trajectory.steering[0])
        else:
            first = 0.0
        steering = _steering_from_heading(heading, speed, fps, spec.wheelbase, first)
    else:
        if initial_heading is None:
            raise ValueError(
                "trajectory has no heading and speed: pass initial_heading (the heading at frame 0), "
                "from which they are derived"
            )
        derived = derive_kinematics(path, fps, wheelbase=spec.wheelbase, initial_heading=initial_heading)
        speed, steering = derived["speed"], derived["steering"]
    chain = steering if initial_steering is None else np.concatenate(([float(initial_steering)], steering))
    rate = np.diff(chain) * fps
    v = speed[:-1]
    lateral = v * v * 2.0 * np.sin(np.arctan(0.5 * np.tan(steering[:-1]))) / spec.wheelbase
    longitudinal = np.diff(speed) * fps

    def peak(values: np.ndarray) -> float:
        return float(np.max(np.abs(values))) if len(values) else 0.0

    peaks = {
        "max_abs_steer": peak(steering),
        "max_abs_steer_rate": peak(rate),
        "max_abs_lat_acc": peak(lateral),
        "max_acc": float(max(longitudinal.max(initial=0.0), 0.0)),
        "max_dec": float(max(-longitudinal.min(initial=0.0), 0.0)),
    }
    pairs = {
        "steer": [(peaks["max_abs_steer"], limits.steering_limit(spec))],
        "steer_rate": [(peaks["max_abs_steer_rate"], limits.max_steering_rate)],
        "lat_acc": [(peaks["max_abs_lat_acc"], limits.max_lateral_acceleration)],
        "long_acc": [(peaks["max_acc"], spec.max_acceleration), (peaks["max_dec"], spec.max_deceleration)],
    }
    touched = {name: any(p >= lim * (1.0 - tolerance) for p, lim in pairs[name]) for name in LIMIT_NAMES}
    exceeded = {name: any(p > lim * (1.0 + 1e-6) for p, lim in pairs[name]) for name in LIMIT_NAMES}
    return LimitReport(
        steering=steering,
        steering_rate=rate,
        lateral_acceleration=lateral,
        longitudinal_acceleration=longitudinal,
        peaks=peaks,
        touched=touched,
        exceeded=exceeded,
    )


# --- the pipeline ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class PostprocessResult:
    """Every intermediate, for the response, the store and the analysis figures."""

    t_b: np.ndarray
    """(N, 2) smoothed ``T_edit`` (``T_edit`` itself with the stage off)."""
    t_curve: np.ndarray
    """(N, 2) fused with ``T_base`` (``T_B`` with the stage off, or without a ``T_base``)."""
    t_final: dict[str, np.ndarray]
    """Length-N arrays ``x, y, heading, speed, steering, acceleration``."""


def postprocess(
    t_edit: np.ndarray,
    t_base: np.ndarray | None,
    start: VehicleState,
    spec: VehicleSpec,
    fps: float,
    stages: PostprocessStages,
    limits: MotionLimits = MOTION_LIMITS,
    initial_steering: float = 0.0,
) -> PostprocessResult:
    """Run the enabled stages on ``T_edit`` (N, 2), world frame, frame 0 = now.

    ``t_base=None`` (mode ``generate``: there is no ``T_base`` the trajectory may lean on) skips the
    fusion whatever ``stages`` says: ``T_curve = T_B``. ``limits`` and ``initial_steering`` (the
    car's steering now, e.g. :func:`steering_now` of its past) go to :func:`lqr_track`.

    Raises ``ValueError`` with a message on malformed input (shape, frame counts, non-finite values,
    fps): the caller answers with a fallback to ``T_base``.
    """
    edit = _as_path(t_edit, "t_edit")
    base = None if t_base is None else _as_path(t_base, "t_base")
    if base is not None and len(edit) != len(base):
        raise ValueError(f"t_edit has {len(edit)} frames but t_base has {len(base)}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive and finite, got {fps}")
    t_b = bspline_smooth(edit) if stages.bspline else edit.copy()
    fuse = stages.fusion and base is not None
    t_curve = sigmoid_fusion(base, t_b, stages.fusion_m) if fuse else t_b.copy()
    if stages.lqr:
        t_final = lqr_track(t_curve, start, spec, fps, limits=limits, initial_steering=initial_steering)
    else:
        t_final = derive_kinematics(t_curve, fps, wheelbase=spec.wheelbase, initial_heading=start.heading)
    return PostprocessResult(t_b=t_b, t_curve=t_curve, t_final=t_final)


def to_trajectory(arrays: dict[str, np.ndarray], fps: float) -> Trajectory:
    """The wire form of a ``t_final``-style dict (``x``, ``y`` required; other fields if present)."""
    fields = ("x", "y", "heading", "speed", "steering", "acceleration")
    return Trajectory(
        fps=fps, **{name: np.asarray(arrays[name], dtype=float).tolist() for name in fields if name in arrays}
    )
