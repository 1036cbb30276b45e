"""Stage 3, LQR tracking: ``T_curve`` -> ``T_final``, driven by a time-varying LQR on the bicycle.

The Riccati sweep is plain float arithmetic in :mod:`.riccati_sweep` (generated, committed; its
generator is the test that checks it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from editor_service.postprocess.limits import MOTION_LIMITS, MotionLimits, as_path, path_geometry
from editor_service.postprocess.riccati_sweep import riccati_sweep
from proto.edit import VehicleSpec, VehicleState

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


_COURSE_EDGE_MARGIN = 1e-9
"""[rad] How near the target steering must come to a bound of the course window's edge (``b`` or
``2 b`` for the slip angle ``b``: ``atan(2 tan(b))`` lies between them) before :func:`lqr_track`
computes the edge itself; far above the few ulps of rounding in either."""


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


def _riccati_gains(n: np.ndarray, dt: float, q: np.ndarray, r: np.ndarray) -> list[Gains]:
    """Feedback gains ``(K_rate, K_accel)`` per step of the finite-horizon LQR ``e' = A_k e + B du``.

    ``A_k = I + N_k``, where ``N_k`` (the bicycle's Jacobian less the identity) has its only entries
    at (0, 2), (0, 3), (0, 4), (1, 2), (1, 3), (1, 4), (2, 3), (2, 4) (:data:`_N_ENTRIES`): those are
    ``n[k]`` (T, 8), in that order. ``B`` is the bicycle's: the steering rate integrates into the
    steering (state 4), the acceleration into the speed (state 3), each times ``dt``; so ``B' P B``
    and ``B' P A`` are entries and rows of ``P`` and ``P A``. Terminal cost ``Q`` (symmetric, like
    ``R``). One backward sweep of the Riccati recursion on the 15 entries of the symmetric ``P``,
    written out in scalars (:mod:`.riccati_sweep`): with ``N``'s 8 entries that is ~130
    multiplications a step, which Python does faster than the ~14 numpy calls of 5x5 products would
    (their per-call overhead is most of the cost at this size).
    """
    return riccati_sweep(n.tolist(), dt, q[_UPPER].tolist(), r.ravel().tolist())


@dataclass(frozen=True)
class _SteeringEnvelope:
    """The steering a car may use at a speed, and the speed a steering angle allows (lateral limit)."""

    steer_max: float
    """[rad] the |steering| limit"""
    lateral: float
    """``max_lateral_acceleration * wheelbase / 2``: the bound on ``v^2 sin(beta)``."""
    half_wheelbase: float
    """[m] ``wheelbase / 2``, the bicycle's distance from the centre of mass to either axle."""

    def steering_at(self, speed: float) -> float:
        """[rad] |steering| allowed at ``speed``: ``v^2 * 2 sin(beta) / wheelbase <= a_lat``."""
        v2 = speed * speed
        if v2 <= self.lateral:  # even beta = pi/2 keeps within the lateral limit
            return self.steer_max
        return min(self.steer_max, math.atan(2.0 * math.tan(math.asin(self.lateral / v2))))

    def course_window(self, speed: float, steering: float, dt: float) -> tuple[float, float]:
        """[rad] The next step's steering that keeps the *course* within the lateral limit.

        The bicycle moves along ``heading + beta``, so its path turns by the heading's change plus the
        slip angle's: ``v_k (psi_{k+1} - psi_k + beta_{k+1} - beta_k) / dt`` is the lateral
        acceleration a finite-difference reading of the positions finds. With ``psi_{k+1} - psi_k =
        v_k sin(beta_k) / (L/2) dt`` fixed by this step's steering, that bounds ``beta_{k+1}`` (and so
        the next steering) to a window around ``beta_k``, which holds ``steering`` itself whenever
        ``steering`` keeps within :meth:`steering_at` ``speed``. ``(-steer_max, steer_max)`` at
        standstill.
        """
        if speed <= 0.0:
            return -self.steer_max, self.steer_max
        beta_max = math.atan(0.5 * math.tan(self.steer_max))
        beta = math.atan(0.5 * math.tan(steering))
        turn = speed * math.sin(beta) / self.half_wheelbase  # [rad/s] the heading's rate this step
        slack = self.lateral / self.half_wheelbase / speed  # [rad/s] the course rate allowed, a_lat / v
        lo = min(max(beta + (-slack - turn) * dt, -beta_max), beta_max)
        hi = min(max(beta + (slack - turn) * dt, -beta_max), beta_max)
        return math.atan(2.0 * math.tan(lo)), math.atan(2.0 * math.tan(hi))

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
    xy = as_path(reference_xy, "reference_xy")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive and finite, got {fps}")
    dt, half = 1.0 / fps, spec.wheelbase / 2.0
    envelope = _SteeringEnvelope(limits.steering_limit(spec), limits.max_lateral_acceleration * half, half)
    max_beta = math.atan(0.5 * math.tan(envelope.steer_max))
    g = path_geometry(xy, fps, spec.wheelbase, start.heading, max_beta)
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
    - the course (``heading + beta``, along which the car moves) keeps the lateral limit too,
      ``|v_k (psi_{k+1} - psi_k + beta_{k+1} - beta_k)| / dt <= max_lateral_acceleration``
      (:meth:`_SteeringEnvelope.course_window`): the slip angle's own rate adds to the heading's
      (where the two disagree, the bound above wins);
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
    # course_window and limits.steering_authority are written out in it (same expressions, so the
    # same numbers).
    steer_max, lateral = envelope.steer_max, envelope.lateral
    beta_max, slack_per_speed = math.atan(0.5 * math.tan(steer_max)), lateral / half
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
        turn = speed * sin(beta) / half  # [rad/s] the heading's rate this step
        x, y, heading, next_speed = (
            x + speed * cos(heading + beta) * dt,
            y + speed * sin(heading + beta) * dt,
            heading + turn * dt,
            speed + accel * dt,
        )
        if speed <= v_max:  # only rounding can take it out of range
            next_speed = min(max(next_speed, 0.0), v_max)
        step = rate * dt * min(max((speed - standstill) / span, 0.0), 1.0)  # limits.steering_authority
        step = min(max(step, -rate_step), rate_step)
        target = delta + step
        if speed > 0.0:  # envelope.course_window(speed, delta, dt), with this step's beta and turn
            slack = slack_per_speed / speed
            lo_beta = min(max(beta + (-slack - turn) * dt, -beta_max), beta_max)
            hi_beta = min(max(beta + (slack - turn) * dt, -beta_max), beta_max)
            # atan(2 tan(b)) lies between b and 2 b, so an edge is converted to a steering only where
            # the target may pass it (the margin is far above their rounding): the clip is the same.
            if target <= (lo_beta + lo_beta if lo_beta > 0.0 else lo_beta) + _COURSE_EDGE_MARGIN:
                target = max(target, atan(2.0 * tan(lo_beta)))
            if target >= (hi_beta if hi_beta > 0.0 else hi_beta + hi_beta) - _COURSE_EDGE_MARGIN:
                target = min(target, atan(2.0 * tan(hi_beta)))
        speed = max(next_speed, 0.0)
        v2 = speed * speed  # envelope.steering_at(speed)
        bound = steer_max if v2 <= lateral else min(steer_max, atan(2.0 * tan(math.asin(lateral / v2))))
        delta = min(max(target, -bound), bound)
    rows.append((x, y, heading, speed, delta, rows[-1][5]))
    out = np.array(rows).T
    return dict(zip(("x", "y", "heading", "speed", "steering", "acceleration"), out, strict=True))
