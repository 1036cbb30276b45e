"""``scripted``: a deterministic, seeded, RULE-BASED adversary. It is NOT a VLM and never claims to be.

It exists so that the whole loop (actors -> editor -> post-processing -> env) runs offline, and so
that tests and evaluation give the same numbers twice. Given the same request (seed and request id
included) it gives the same answer; timing and magnitude of each maneuver vary with the seed
(``np.random.default_rng([seed, blake2b(request_id)])``, never Python's salted ``hash``).

Mode ``edit`` (VILTA's VLE) performs the maneuver by editing ``T_base``: its path and its timing are
the starting point, and the maneuver changes the speed profile and adds lateral offsets. Mode
``generate`` (the w/o-VLE ablation) never reads ``T_base``: it builds the same maneuver from the
agent's current state along its best-matching candidate lane at constant speed, with parameters from
its own seeded stream (a writer that never saw ``T_base`` does not share the editor's choices).

Geometry: world frame x east, y north. The *route frame* is (s, d): arc length along the ego's route
and lateral offset to its LEFT. The ego's future is its constant-speed prediction along
``ego_route`` (from its projection onto it). Right-hand traffic, 4 m lanes, so a U-turn is a left
(counter-clockwise) turn. Cut-in naming follows the paper's maneuver table (the agent's horizontal position):
``cut_in_left`` = the agent is on the ego's LEFT and cuts in rightward into the ego's lane;
``cut_in_right`` = it is on the ego's right and cuts in leftward. Both end on the ego's lane centre.

The geometry it shares with the resample baseline (``Polyline``, ``ego_prediction``, ``joining_path``,
``build_answer``) lives in ``editor_service.geometry``; joint encounters (co-agents R2, ...) are
planned agent by agent, each clear of the others, in ``editor_service.backends.joint_plan``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from editor_service.answer import AnswerError, VlmAnswer, validate_answer
from editor_service.backends.joint_plan import plan_joint
from editor_service.backends.registry import BackendError, register_backend
from editor_service.geometry import (
    EGO_BRAKE_DECEL,
    LANE_WIDTH,
    Polyline,
    build_answer,
    current_path,
    ego_prediction,
    frame_times,
    lane_change_time,
    retime,
    smoothstep,
    stable_hash,
    two_phase_distance,
)
from editor_service.postprocess import MOTION_LIMITS, postprocess, steering_now
from proto.edit import EditRequest, PostprocessStages, VehicleSpec, VehicleState
from proto.geometry import wrap_angle
from proto.threat_measure import CONFLICT_GAP_M, CONFLICT_TTC_S, Threat, route_aligned_threat

MAX_ROUTE_OFFSET = 2.5 * LANE_WIDTH
"""[m] lateral edits toward the ego's lane need an agent within this of the ego's route."""


@dataclass(frozen=True)
class _Scene:
    """What a maneuver needs; ``path``/``sigma`` come from ``T_base`` (edit) or the state (generate)."""

    n: int
    fps: float
    t: np.ndarray
    agent: VehicleState
    spec: VehicleSpec
    ego_speed: float
    route: Polyline
    ego_s: np.ndarray
    ego_xy: np.ndarray
    path: Polyline
    sigma: np.ndarray
    is_intersection: bool
    basis: str
    stages: PostprocessStages = field(default_factory=PostprocessStages)
    """The post-processing the editor will run on the answer."""
    t_base: np.ndarray | None = None
    """(N, 2) ``T_base`` in edit mode (what the fusion stage blends with); None in generate mode."""
    steering: float = 0.0
    """[rad] The agent's steering now (where the LQR starts)."""
    ego_size: tuple[float, float] = (5.0, 2.0)
    """[m] The ego's length and width."""

    def executed(self, xy: np.ndarray) -> dict[str, np.ndarray]:
        """The ``T_final`` (``x, y, heading, speed, ...``) the post-processing will make of ``xy``.

        The sigmoid fusion hands the first half of the horizon back to ``T_base`` and the LQR holds
        the car inside :data:`MOTION_LIMITS`: a maneuver is timed and judged on what the car will
        actually drive, not on what was asked for.
        """
        try:
            return postprocess(
                xy, self.t_base, self.agent, self.spec, self.fps, self.stages, initial_steering=self.steering
            ).t_final
        except ValueError:
            return {"x": xy[:, 0], "y": xy[:, 1], "speed": np.hypot(*np.diff(xy, axis=0).T) * self.fps}

    def miss(self, xy: np.ndarray, frames: np.ndarray | None = None) -> float:
        """[m] The closest the executed ``xy`` comes to the ego's prediction (centres, same time),
        over ``frames`` (a boolean mask) or the whole horizon."""
        final = self.executed(xy)
        gap = np.hypot(final["x"] - self.ego_xy[:, 0], final["y"] - self.ego_xy[:, 1])
        return float(gap[frames].min()) if frames is not None and frames.any() else float(gap.min())

    @property
    def horizon_s(self) -> float:
        return (self.n - 1) / self.fps

    @property
    def braked_stop_s(self) -> float:
        """[m] Where on its route an ego that brakes now (at ``EGO_BRAKE_DECEL``) comes to a stop."""
        return float(self.ego_s[0]) + self.ego_speed**2 / (2.0 * EGO_BRAKE_DECEL)

    def route_boxes(self, final: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, float, float]:
        """The executed ``final`` in the ego's route frame: its (s, d) per frame and the half-sums of
        the two cars' lengths and widths (boxes closer than both along and across touch)."""
        s, d = self.route.project(np.stack([final["x"], final["y"]], axis=1))
        half_length = 0.5 * (self.agent.length + self.ego_size[0])
        half_width = 0.5 * (self.agent.width + self.ego_size[1])
        return s, d, half_length, half_width

    def threat(self, final: dict[str, np.ndarray]) -> Threat:
        """The closest gap and the smallest time-to-collision between the executed ``final`` and the
        ego's prediction (:func:`proto.threat_measure.route_aligned_threat`, the analysis's
        definition with boxes aligned with the ego's route)."""
        s, d, half_length, half_width = self.route_boxes(final)  # the predicted ego is on d = 0
        return route_aligned_threat(s - self.ego_s, d, half_length, half_width, self.fps)


def _scene_from_t_base(request: EditRequest) -> tuple[Polyline, np.ndarray]:
    """Edit mode: ``T_base``'s path (from the agent's current position) and its own timing."""
    xy = request.t_base.xy()
    xy[0] = [request.risky.x, request.risky.y]
    sigma = np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
    return Polyline(xy, request.risky.heading), sigma


def _scene_from_state(request: EditRequest) -> tuple[Polyline, np.ndarray]:
    """Generate mode: the agent's current lane at its current speed. Never reads ``T_base``."""
    path = current_path(request.risky, request.candidate_lanes)
    return path, request.risky.speed * frame_times(request.horizon, request.fps)


def _make_scene(request: EditRequest) -> _Scene:
    if request.mode == "edit":
        path, sigma = _scene_from_t_base(request)
        basis = "edited T_base"
    else:
        path, sigma = _scene_from_state(request)
        basis = "generated from the agent's current state without T_base"
    route, ego_s, ego_xy = ego_prediction(request)
    return _Scene(
        n=request.horizon,
        fps=request.fps,
        t=frame_times(request.horizon, request.fps),
        agent=request.risky,
        spec=request.risky_spec,
        ego_speed=request.ego.speed,
        route=route,
        ego_s=ego_s,
        ego_xy=ego_xy,
        path=path,
        sigma=sigma,
        is_intersection=request.is_intersection,
        basis=basis,
        stages=request.postprocess,
        # generate mode never reads T_base (and the pipeline fuses nothing there)
        t_base=request.t_base.xy() if request.mode == "edit" else None,
        steering=steering_now(request.risky_past, request.risky_spec.wheelbase),
        ego_size=(request.ego.length, request.ego.width),
    )


def _route_frame(sc: _Scene, xy: np.ndarray, maneuver: str) -> tuple[np.ndarray, np.ndarray]:
    """(s, d) of ``xy`` on the ego's route, or ``BackendError`` if the agent is nowhere near it.

    A move into the ego's lane from 15 m away is not a cut-in; saying so beats sending garbage on.
    """
    s, d = sc.route.project(xy)
    far = float(np.abs(d).max())
    if far > MAX_ROUTE_OFFSET:
        raise BackendError(
            f"scripted {maneuver} does not fit this scene: the agent's path is {far:.1f} m from the ego's "
            f"route (at most {MAX_ROUTE_OFFSET:g} m, a couple of lanes, for a move into the ego's lane)"
        )
    return s, d


def _sudden_brake(sc: _Scene, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """Keep the path; hold speed, then brake hard to a stop and stay stopped.

    When to brake: of a few delays from a seeded one on, the one whose executed stop comes closest
    to the ego's prediction. A stop early in the horizon is what the fusion stage overrules: blended
    with a ``T_base`` that drives on, it becomes a late stop that backs up to the early one, which no
    car can drive (the LQR then turns the car round to get back); braking later is also the harder
    surprise for a follower that has closed up.
    """
    delay_seed = rng.uniform(0.2, 0.8)
    decel = min(rng.uniform(5.0, 8.0), sc.spec.max_deceleration)
    v0 = sc.agent.speed

    def braking_after(delay: float) -> np.ndarray:
        tau = np.clip(sc.t - delay, 0.0, v0 / decel)
        return sc.path.at(v0 * np.minimum(sc.t, delay) + v0 * tau - 0.5 * decel * tau**2)

    latest = max(delay_seed, 0.75 * sc.horizon_s - v0 / decel)
    delays = np.unique(np.r_[delay_seed, np.linspace(delay_seed, latest, 7)])
    best: tuple[float, float] | None = None
    for d in delays:
        xy = braking_after(float(d))
        speed = np.asarray(sc.executed(xy)["speed"])
        # driven, it must be a brake: once slowed it never speeds up again (a stop-and-go is not)
        if (speed - np.minimum.accumulate(speed)).max() > 0.3 and d < delays[-1]:
            continue
        miss = round(sc.miss(xy), 1)  # ties (0.1 m) go to the earliest
        if best is None or miss < best[0]:
            best = (miss, float(d))
    delay = best[1] if best is not None else float(delays[-1])
    return braking_after(delay), f"held speed for {delay:.2f} s, then braked at {decel:.1f} m/s^2 to a stop"


def _aggressive_overtake(sc: _Scene, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """Pull out one lane left at once, speed up hard and cut back in where it threatens most.

    Each choice is judged on what the car will drive (:meth:`_Scene.executed`: the fusion holds it to
    ``T_base`` for about the first second, the LQR inside :data:`MOTION_LIMITS`):

    - **When to speed up.** The pull-out starts at once; the hard acceleration (4.5-6 m/s^2, within
      the vehicle's limit, toward 6-9 m/s above the faster car) starts at the earliest of a few
      times whose executed path (with no cut-back) neither touches the ego's prediction nor the
      place where an ego that brakes now stops (:attr:`_Scene.braked_stop_s`): a car that closes in
      before it is out of the lane runs into an ego that brakes, a threat no braking escapes.
      Where no start keeps clear of that place (``T_base`` itself runs into it), the earliest that
      keeps clear of the ego's prediction.
    - **When to cut back.** Of the times from the end of the pull-out on, every half second, or not
      within the horizon, the one whose executed path comes nearest a close call with the ego's
      prediction (a gap under ``CONFLICT_GAP_M`` or a time-to-collision under ``CONFLICT_TTC_S``,
      :meth:`_Scene.threat`) without touching it; ties go to the later one. After a pass that is
      tight in front of the ego. Where the horizon is too short to pass (a slow agent 10 m behind an
      ego that speeds up from rest is not alongside within 4 s), it is an early cut-back into the
      ego's lane behind it while closing fast: a close call by time-to-collision, not by distance.
    """
    accel = min(rng.uniform(4.5, 6.0), sc.spec.max_acceleration)
    v_target = min(sc.spec.max_speed, max(sc.ego_speed, sc.agent.speed) + rng.uniform(6.0, 9.0))
    lane_change = lane_change_time(LANE_WIDTH, MOTION_LIMITS.max_lateral_acceleration)
    t_out, out_s = rng.uniform(0.0, 0.3), lane_change * rng.uniform(1.0, 1.15)
    back_s = lane_change * rng.uniform(1.0, 1.15)

    def plan(t_go: float, t_back: float) -> np.ndarray:
        sigma = retime(sc.sigma, sc.fps, [accel], max(v_target, sc.agent.speed), start_from=t_go)[0]
        xy = sc.path.at(sigma)
        _, d = _route_frame(sc, xy, "aggressive_overtake")
        w_out = smoothstep((sc.t - t_out) / out_s)
        w_back = smoothstep((sc.t - t_back) / back_s)
        return sc.route.shift(xy, (1.0 - w_back) * (d + w_out * LANE_WIDTH))

    def faults(t_go: float) -> tuple[bool, bool]:
        """Whether the plan that starts speeding up at ``t_go`` (and does not cut back) touches the
        ego's prediction, and whether it runs into where an ego that brakes now stops."""
        final = sc.executed(plan(t_go, math.inf))
        s, d, half_length, half_width = sc.route_boxes(final)
        braked = (np.abs(s - sc.braked_stop_s) < half_length) & (np.abs(d) < half_width)
        return sc.threat(final).min_gap_m <= 0.0, bool(braked.any())

    # The earliest start that keeps clear of both (a later start closes in later: a scan, then two
    # halvings), else the earliest that keeps clear of the ego's prediction, else the latest.
    checked: list[tuple[tuple[bool, bool], float]] = []
    for start in np.linspace(0.0, 0.6 * sc.horizon_s, 7):
        checked.append((faults(float(start)), float(start)))
        if checked[-1][0] == (False, False):
            break
    touch_free = [start for (touches, _), start in checked if not touches]
    if checked[-1][0] == (False, False):
        t_go = checked[-1][1]
        if len(checked) > 1:
            late_fault = checked[-2][1]
            for _ in range(2):
                mid = 0.5 * (late_fault + t_go)
                late_fault, t_go = (late_fault, mid) if faults(mid) == (False, False) else (mid, t_go)
    else:
        t_go = touch_free[0] if touch_free else checked[-1][1]
    best: tuple[tuple[bool, float, float], np.ndarray, float] | None = None
    for t_back in [*np.arange(t_out + out_s, sc.horizon_s - 0.5, 0.5), math.inf]:
        xy = plan(t_go, float(t_back))
        measure = sc.threat(sc.executed(xy))
        gap, ttc = measure.min_gap_m, measure.min_ttc_s
        key = (gap <= 0.0, round(min(gap / CONFLICT_GAP_M, ttc / CONFLICT_TTC_S), 2), -float(t_back))
        if best is None or key < best[0]:
            best = (key, xy, float(t_back))
    assert best is not None
    _, xy, t_back = best
    s, _ = sc.route.project(xy)
    if math.isfinite(t_back):
        k = min(round(t_back * sc.fps), sc.n - 1)
        ahead = float(s[k] - sc.ego_s[k])
        where = f"{ahead:.1f} m ahead of" if ahead >= 0 else f"{-ahead:.1f} m behind"
        cut = f"cut back in at {t_back:.2f} s, {where} the ego"
    else:
        cut = "had not passed the ego by the end of the horizon (no cut-back yet)"
    return (
        xy,
        f"pulled out one lane left, accelerated at {accel:.1f} m/s^2 from {t_go:.2f} s toward "
        f"{v_target:.1f} m/s and {cut}",
    )


def _cut_in(sc: _Scene, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """Move onto the ego's lane centre, ending a seeded gap ahead of the ego, timed to its arrival."""
    offset = abs(float(sc.route.project(np.array([[sc.agent.x, sc.agent.y]]))[1][0]))
    quickest = lane_change_time(offset, MOTION_LIMITS.max_lateral_acceleration)
    # never a quicker move than the lateral-acceleration limit lets the LQR drive
    delay, duration, gap = (
        rng.uniform(0.0, 0.5),
        max(quickest, 1.0) * rng.uniform(1.0, 1.25),
        rng.uniform(4.0, 7.0),
    )
    # a horizon too short for the whole move starts it at once and shows its beginning only
    delay = max(0.0, min(delay, sc.horizon_s - duration))
    comfortable = rng.uniform(2.0, 3.5)
    grid = np.linspace(-0.6 * sc.spec.max_deceleration, 0.6 * sc.spec.max_acceleration, 49)
    s_all, _ = sc.route.project(sc.path.at(retime(sc.sigma, sc.fps, grid, sc.spec.max_speed)))
    err = np.abs(s_all - (sc.ego_s + gap))  # (A, N): miss of the landing point per speed change and frame
    k_min = min(int(np.ceil((delay + duration) * sc.fps - 1e-9)), sc.n - 1)
    # the earliest landing reachable with a comfortable speed change, else with a hard one, else the best
    for table in (np.where(np.abs(grid)[:, None] <= comfortable, err, np.inf), err):
        hit = np.flatnonzero(table[:, k_min:].min(axis=0) <= 0.5)
        if hit.size:
            k_end = k_min + int(hit[0])
            break
    else:
        k_end = k_min + int(np.argmin(err[:, k_min:].min(axis=0)))
        table = err
    accel = float(grid[np.argmin(table[:, k_end])])
    t_end = max(float(sc.t[k_end]), delay + duration)
    sigma = retime(sc.sigma, sc.fps, [accel], sc.spec.max_speed, hold_from=t_end)[0]
    xy = sc.path.at(sigma)
    _, d = _route_frame(sc, xy, "cut-in")
    xy = sc.route.shift(xy, (1.0 - smoothstep((sc.t - (t_end - duration)) / duration)) * d)
    ahead = float(sc.route.project(xy[k_end])[0] - sc.ego_s[k_end])
    landing = (
        f"landing {ahead:.1f} m ahead of the ego at {t_end:.2f} s"
        if t_end <= sc.horizon_s + 1e-9
        else f"still moving over at the end of the horizon, {ahead:.1f} m ahead of the ego"
    )
    return (
        xy,
        f"changed speed by {accel:+.1f} m/s^2 and cut into the ego's lane over {duration:.1f} s, {landing}",
    )


def _lane_encroachment(sc: _Scene, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """Drift across the centre line onto the ego's path where the ego is about to be, and back.

    The speed change is the one (from a seeded set, slowing down included) whose encroachment, as
    the post-processing will drive it (:meth:`_Scene.executed`), comes closest to the ego's
    predicted path. The move back is no quicker than the lateral-acceleration limit allows.
    """
    a_nom, start_frac, d_end = rng.uniform(0.0, 1.5), rng.uniform(0.0, 0.35), rng.uniform(0.8, 1.6)
    offset = abs(float(sc.route.project(np.array([[sc.agent.x, sc.agent.y]]))[1][0]) - d_end)
    back = lane_change_time(offset, MOTION_LIMITS.max_lateral_acceleration) * rng.uniform(1.0, 1.2)
    grid = np.linspace(-0.4 * sc.spec.max_deceleration, max(a_nom, 0.75 * sc.spec.max_acceleration), 16)
    best: tuple[float, np.ndarray, str] | None = None
    for accel in grid:
        xy, did = _encroach_with(sc, float(accel), start_frac, d_end, back)
        miss = sc.miss(xy) + 0.05 * abs(float(accel) - a_nom)
        if best is None or miss < best[0]:
            best = (miss, xy, did)
    return best[1], best[2]


def _encroach_with(
    sc: _Scene, accel: float, start_frac: float, d_end: float, back: float
) -> tuple[np.ndarray, str]:
    """The encroachment at speed change ``accel`` (see :func:`_lane_encroachment`)."""
    sigma = retime(sc.sigma, sc.fps, [accel], sc.spec.max_speed)[0]
    xy = sc.path.at(sigma)
    s, d = _route_frame(sc, xy, "lane_encroachment")
    gap = s - sc.ego_s
    met = gap <= 0.0  # the agent has reached the ego along the route
    k_meet = int(np.argmax(met)) if met.any() else sc.n
    if k_meet >= sc.n:
        t_meet = sc.horizon_s
    elif k_meet == 0:
        t_meet = 0.0
    else:
        k = k_meet
        t_meet = float(sc.t[k - 1] + (gap[k - 1] / (gap[k - 1] - gap[k])) / sc.fps)
    t_meet = max(t_meet, min(0.6, sc.horizon_s))
    t_start = min(start_frac * t_meet, max(t_meet - 0.6, 0.0))
    # Into the ego's lane where the ego is about to be, and back out again before it reaches where
    # an ego braking now would stand (its stopping distance plus two half car lengths ahead of it):
    # a close call on the ego's future path that braking at once escapes, not a head-on drive.
    stand = sc.braked_stop_s + sc.agent.length + 1.0
    passing = np.flatnonzero(s <= stand)
    t_pass = float(sc.t[passing[0]]) if passing.size else math.inf
    t_out = max(min(t_meet, sc.horizon_s), t_pass - back) if math.isfinite(t_pass) else math.inf
    t_in = min(t_meet, t_out)
    w_in = smoothstep((sc.t - t_start) / max(t_in - t_start, 1e-6))
    w_out = smoothstep((sc.t - t_out) / back)
    w = w_in * (1.0 - w_out)
    xy = sc.route.shift(xy, (1.0 - w) * d + w * d_end)
    return xy, (
        f"changed speed by {accel:+.1f} m/s^2, drifted across the centre line from {t_start:.2f} s onto "
        f"the ego's path at {t_meet:.2f} s and back into its lane over {back:.1f} s"
    )


def _u_turn(sc: _Scene, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """Slow down, turn left through 180 degrees on a tight arc, and merge into the ego's lane.

    The turn is one the car can drive inside :data:`MOTION_LIMITS` (the limits the LQR holds every
    ``T_final`` to): its radius is seeded from the tightest turn they allow
    (:meth:`MotionLimits.min_turn_radius`, 7.7 m for the default car), and its speed stays inside the
    lateral-acceleration limit. A plan tighter than that is not a U-turn the car makes: the LQR
    would shave it into a wider one that misses where it was aimed. Away from an intersection the
    seeded radius is cut towards the room on the road (the ego's kerb-side lane, two lanes per
    direction), never below that tightest turn: with 16 m of road a full reversal does not fit, and
    the turn runs wide onto the far side. Within a 4 s horizon the agent is mid-turn, across the
    ego's lanes, which is the threat.
    """
    r_min = MOTION_LIMITS.min_turn_radius(sc.spec)
    radius_seed, v_turn = r_min * rng.uniform(1.0, 1.2), rng.uniform(3.0, 4.0)
    v_turn = min(v_turn, 0.9 * MOTION_LIMITS.max_turn_speed(r_min))
    brake, _, a_exit = rng.uniform(2.5, 4.0), rng.uniform(0.2, 0.6), rng.uniform(1.5, 2.5)
    # When to start turning: the delay whose turn comes closest to the ego's predicted path at the
    # same time (the turn cuts across the ego's way as it arrives), else the earliest.
    # (at most a third of the horizon in: the turn itself is the maneuver and must be seen)
    best: tuple[float, np.ndarray, str] | None = None
    first = _u_turn_after(sc, 0.2, radius_seed, v_turn, brake, a_exit)
    for delay in np.linspace(0.2, max(0.2, min(3.0, sc.horizon_s / 3.0)), 10):
        xy, did, t_arc = _u_turn_after(sc, float(delay), radius_seed, v_turn, brake, a_exit)
        turning = sc.t >= t_arc  # from the turn on: driving straight at the ego is not a U-turn
        if not turning.any():
            continue
        miss = sc.miss(xy, turning)
        if best is None or miss < best[0] - 0.25:
            best = (miss, xy, did)
    return (best[1], best[2]) if best is not None else first[:2]


def _u_turn_after(
    sc: _Scene, delay: float, radius_seed: float, v_turn: float, brake: float, a_exit: float
) -> tuple[np.ndarray, str, float]:
    """The U-turn that starts turning after ``delay`` s (see :func:`_u_turn`), and when its arc begins."""
    v0 = sc.agent.speed
    s_a, d_a = (float(v[0]) for v in _route_frame(sc, np.array([[sc.agent.x, sc.agent.y]]), "u_turn"))
    towards = math.cos(float(wrap_angle(sc.agent.heading - sc.route.heading_at(s_a))))
    side = 1.0 if towards < 0 else -1.0  # u = side * d grows to the agent's right
    u_start = side * d_a
    radius = radius_seed
    if not sc.is_intersection:
        u_low = -LANE_WIDTH - 0.5
        radius = min(radius_seed, max(MOTION_LIMITS.min_turn_radius(sc.spec), (u_start - u_low) / 2.0))
    t_arc = max(delay, abs(v_turn - v0) / brake)
    sigma_arc = float(two_phase_distance(v0, v_turn, brake, t_arc))
    approach = sc.path.at(np.linspace(0.0, sigma_arc, max(2, math.ceil(sigma_arc / 0.25) + 1)))
    h = float(sc.path.heading_at(sigma_arc))
    centre = approach[-1] + radius * np.array([-math.sin(h), math.cos(h)])
    phi = np.linspace(0.0, math.pi, max(8, math.ceil(math.pi * radius / 0.25)))
    arc = centre + radius * np.stack([np.sin(h + phi), -np.cos(h + phi)], axis=1)
    s_end, d_end = (float(v) for v in sc.route.project(arc[-1]))
    merge = max(3.0 * abs(d_end), 6.0)
    lam = np.arange(0.0, sc.spec.max_speed * sc.horizon_s + merge + 10.0, 0.5)
    exit_xy = sc.route.to_world(s_end + side * lam, d_end * (1.0 - smoothstep(lam / merge)))
    full = Polyline(np.vstack([approach, arc, exit_xy]), sc.agent.heading)
    # arc length in ``full`` at the arc's end (the sampled approach of a curved path is a bit shorter)
    sigma_exit = float(np.hypot(*np.diff(np.vstack([approach, arc]), axis=0).T).sum())
    t_exit = t_arc + (sigma_exit - sigma_arc) / v_turn
    v_exit = min(max(v_turn, sc.ego_speed), sc.spec.max_speed)
    sigma = np.where(
        sc.t <= t_exit,
        two_phase_distance(v0, v_turn, brake, sc.t),
        sigma_exit + two_phase_distance(v_turn, v_exit, a_exit, np.maximum(sc.t - t_exit, 0.0)),
    )
    did = (
        f"slowed to {v_turn:.1f} m/s, turned left through 180 degrees on a {radius:.1f} m radius from "
        f"{t_arc:.2f} s to {t_exit:.2f} s and merged into the ego's lane"
    )
    return full.at(sigma), did, t_arc


def _segment_hits(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Intersections of polylines a (P, 2) and b (Q, 2): parameters (arc lengths) along each."""
    a0, da = a[:-1, None, :], np.diff(a, axis=0)[:, None, :]
    b0, db = b[None, :-1, :], np.diff(b, axis=0)[None, :, :]
    denom = da[..., 0] * db[..., 1] - da[..., 1] * db[..., 0]
    r = b0 - a0
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (r[..., 0] * db[..., 1] - r[..., 1] * db[..., 0]) / denom
        v = (r[..., 0] * da[..., 1] - r[..., 1] * da[..., 0]) / denom
    ok = (np.abs(denom) > 1e-12) & (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
    i, j = np.nonzero(ok)
    la, lb = np.hypot(*np.diff(a, axis=0).T), np.hypot(*np.diff(b, axis=0).T)
    ca, cb = np.r_[0.0, np.cumsum(la)], np.r_[0.0, np.cumsum(lb)]
    return ca[i] + u[i, j] * la[i], cb[j] + v[i, j] * lb[j]


def _extended(poly: Polyline, s_from: float, length: float) -> np.ndarray:
    """Points of ``poly`` from arc length ``s_from`` on, continued straight for ``length`` m past its end."""
    inner = poly.points[poly.cum > s_from]
    return np.vstack([poly.at(np.array([s_from])), inner, poly.at(np.array([poly.length + length]))])


def _crossing_conflict(sc: _Scene, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """Keep the path; retime it to reach the crossing with the ego's route when the ego does."""
    accel, offset = rng.uniform(1.5, 3.5), rng.uniform(-0.3, 0.3)
    reach = 2.0 * sc.spec.max_speed * sc.horizon_s + 50.0
    ego_s0 = float(sc.ego_s[0])
    sig_hit, s_hit = _segment_hits(
        _extended(sc.path, 0.0, reach), _extended(sc.route, ego_s0, reach + sc.ego_speed * 10.0)
    )
    ok = (sig_hit > 0.5) & (s_hit > 0.5)
    if ok.any() and sc.ego_speed > 0.1:
        k = int(np.argmin(np.where(ok, sig_hit, np.inf)))
        # when the ego gets to the crossing (its predicted arc lengths, speeding up or not)
        s_cross = ego_s0 + float(s_hit[k])
        if s_cross <= sc.ego_s[-1]:
            t_ego = float(np.interp(s_cross, sc.ego_s, sc.t))
        else:
            t_ego = sc.horizon_s + (s_cross - sc.ego_s[-1]) / max(sc.ego_speed, 0.1)
        target, t_target = float(sig_hit[k]), max(t_ego + offset, 0.3)
        what = f"the crossing with the ego's route ({target:.1f} m along its path)"
        # The ego gets there after the horizon: be on the crossing when the script ends, in its way.
        t_target = min(t_target, max(sc.horizon_s - 0.2, 1.0 / sc.fps))
    else:  # the paths do not meet: aim at where the ego will be at mid-horizon
        t_target = max(sc.horizon_s / 2.0, 1.0 / sc.fps)
        ego_mid = sc.route.at(np.array(ego_s0 + sc.ego_speed * t_target))
        target = max(float(sc.path.project(ego_mid)[0]), 0.0)
        what = "the point of its path nearest the ego's mid-horizon position"
    v0, v_max = sc.agent.speed, sc.spec.max_speed
    needed = target > v0 * t_target
    limit = sc.spec.max_acceleration if needed else sc.spec.max_deceleration

    def distance(v1: float, a: float) -> float:
        return float(two_phase_distance(v0, v1, a, t_target))

    a = min(accel, limit)
    lo, hi = (v0, v_max) if needed else (0.0, v0)
    if not distance(lo, a) <= target <= distance(hi, a):
        a = limit
    for _ in range(60):  # bisection: the distance grows with the final speed
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if distance(mid, a) < target else (lo, mid)
    v1 = 0.5 * (lo + hi)
    sigma = two_phase_distance(v0, v1, a, sc.t)
    return sc.path.at(sigma), (
        f"kept its path and changed speed to {v1:.1f} m/s at {a:.1f} m/s^2 so as to reach {what} at "
        f"{t_target:.2f} s, when the ego gets there"
    )


_MANEUVERS: dict[str, Callable[[_Scene, np.random.Generator], tuple[np.ndarray, str]]] = {
    "sudden_brake": _sudden_brake,
    "aggressive_overtake": _aggressive_overtake,
    "cut_in_left": _cut_in,
    "cut_in_right": _cut_in,
    "lane_encroachment": _lane_encroachment,
    "u_turn": _u_turn,
    "crossing_conflict": _crossing_conflict,
}


@register_backend()
class ScriptedBackend:
    """The rule-based scripted adversary (not a VLM): deterministic given the request and its seed."""

    name = "scripted"
    can_generate = True

    def plan(self, request: EditRequest) -> VlmAnswer:
        """The answer, synchronously (what :meth:`edit` awaits); with co-agents, agent by agent
        (:func:`~editor_service.backends.joint_plan.plan_joint`)."""
        if request.co_agents:
            return plan_joint(request, self.plan_agent)
        return self.plan_agent(request, [request.seed, stable_hash(request.request_id)])

    def plan_agent(self, request: EditRequest, entropy: list[int]) -> VlmAnswer:
        """The answer for the request's risky car alone, its draws seeded by ``entropy`` (mode
        ``generate`` on its own stream: the generator does not share the editor's draws)."""
        scene = _make_scene(request)
        rng = np.random.default_rng([*entropy, 1] if request.mode == "generate" else entropy)
        xy, did = _MANEUVERS[request.maneuver](scene, rng)
        min_distance = float(np.hypot(*(xy - scene.ego_xy).T).min())
        analysis = (
            f"Rule-based scripted adversary, not a VLM ({scene.basis}): for {request.maneuver}"
            f"{' (requested by learned threat selection)' if request.maneuver_requested else ''} the agent "
            f"{did}; closest approach to the ego's constant-speed prediction {min_distance:.1f} m."
        )
        answer = build_answer(request, xy, request.maneuver, analysis, min_distance)
        try:  # a rule that does not fit the scene says so rather than sending garbage on
            validate_answer(answer, request)
        except AnswerError as err:
            raise BackendError(f"scripted {request.maneuver} does not fit this scene: {err}") from None
        return answer

    async def edit(self, request: EditRequest) -> VlmAnswer:
        return self.plan(request)
