"""The motion limits a car keeps, and the kinematics a path of positions implies.

:class:`MotionLimits` bounds steering, steering rate, lateral and longitudinal acceleration;
:func:`derive_kinematics` reads heading, speed and steering off a path by finite differences;
:func:`motion_limit_report` tells which limits a trajectory touches. Used by every stage and by
analysis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from proto.edit import Trajectory, VehicleSpec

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
    """[m/s^2] ``v^2 kappa`` with ``kappa`` the curvature of the path the car moves along (its course
    ``heading + beta``: the bicycle's ``2 sin(beta) / wheelbase`` plus the slip angle's own turn):
    about what a road car's tyres give before they slide."""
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


def as_path(points: np.ndarray, name: str) -> np.ndarray:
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
class PathGeometry:
    """Per-frame kinematics read off a path (length-N arrays), before any clipping to a spec."""

    heading: np.ndarray
    speed: np.ndarray
    beta: np.ndarray
    steering: np.ndarray


def path_geometry(
    xy: np.ndarray, fps: float, wheelbase: float, initial_heading: float, max_beta: float
) -> PathGeometry:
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
    return PathGeometry(heading=theta - beta, speed=speed, beta=beta, steering=np.arctan(2.0 * np.tan(beta)))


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
    path = as_path(xy, "xy")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive and finite, got {fps}")
    g = path_geometry(path, fps, wheelbase, initial_heading, math.pi / 2)
    accel = np.diff(g.speed) * fps
    return {
        "x": path[:, 0].copy(),
        "y": path[:, 1].copy(),
        "heading": g.heading,
        "speed": g.speed,
        "steering": g.steering,
        "acceleration": np.concatenate((accel, accel[-1:])),
    }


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
    """(N-1,) [m/s^2] ``v_k (chi_{k+1} - chi_k) fps`` with the course ``chi = heading + beta`` (the
    direction the car moves in), signed (left positive): the bicycle's ``v_k^2 * 2 sin(beta_k) /
    wheelbase`` plus ``v_k`` times the slip angle's rate, which is what a finite-difference reading
    of the positions finds (``v^2 kappa``)."""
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
    ``|v^2 kappa|`` of the course (:attr:`LimitReport.lateral_acceleration`) with
    ``max_lateral_acceleration``; ``long_acc`` the speed change per second with
    ``spec.max_acceleration`` and ``-spec.max_deceleration``. ``spec`` defaults to ``VehicleSpec()``.

    >>> report = motion_limit_report(response.t_final, initial_steering=0.0, spec=request.risky_spec)
    >>> report.touches_any, report.touched["lat_acc"], report.peaks["max_abs_steer"]
    """
    spec = spec or VehicleSpec()
    fps = float(trajectory.fps)
    xy = trajectory.xy()
    path = as_path(xy, "trajectory")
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
        heading, speed, steering = derived["heading"], derived["speed"], derived["steering"]
    chain = steering if initial_steering is None else np.concatenate(([float(initial_steering)], steering))
    rate = np.diff(chain) * fps
    v = speed[:-1]
    # The car moves along its course, heading + beta: the slip angle's rate turns it too.
    course = np.unwrap(heading) + np.arctan(0.5 * np.tan(steering))
    lateral = v * np.diff(course) * fps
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
