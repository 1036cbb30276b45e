"""``resample``: the CAT-style baseline. It is CAT's resampling idea, NOT DenseTNT, and not a VLM.

CAT (Zhang et al., "CAT: Closed-loop Adversarial Training for Safe End-to-End Driving") draws many
possible futures of the adversary from a motion predictor and resamples them by how likely each is
to collide with the ego. We keep the idea and replace the learnt predictor (DenseTNT) with cheap
kinematic candidates:

- CTRV variations from the agent's current state: a grid of yaw rates x accelerations (yaw rate
  limited by a lateral-acceleration bound, ``max_lateral_accel`` but never above the hard limit, and
  by the tightest turn, both of :data:`editor_service.postprocess.MOTION_LIMITS`; speed kept in
  [0, max_speed]);
- along each candidate lane (and along ``T_base``'s path in edit mode): constant speed, accelerating
  and braking profiles, some starting after a delay;
- ``T_base`` itself (edit mode).

Each is scored by its collision likelihood with the ego's prediction (constant speed along
``ego_route``): ``max_t exp(-d_t^2 / (2 sigma^2))``, ``d_t`` the centre distance at the same time.
The most likely to collide wins; near ties (within ``tie_tolerance_m`` of the best closest approach)
go to the earliest candidate in a fixed plausibility order (``T_base``, lanes, then CTRV by growing
|yaw rate| + |acceleration|), so the answer is deterministic. Note that this likelihood ranks
candidates exactly as their closest approach does; sigma only sets the reported number.

How the chosen candidate is driven (``configs/cat.yaml``): CAT replays its adversary's trajectory
kinematically, which is sound for a learnt predictor's futures. Ours are not all a car's motion
(lane polylines have corners, a CTRV candidate starts turning at once), so the config executes the
pick with the LQR alone (no B-spline, no fusion: those are VILTA's editing stages): the same
vehicle model and :class:`~editor_service.postprocess.MotionLimits` every ``T_final`` obeys.

It picks among futures of the current scene and does not write a trajectory from scratch, so it
cannot serve mode ``generate`` (the w/o-VLE ablation): ``can_generate`` is False and it raises
:class:`BackendError` there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from editor_service.answer import VlmAnswer
from editor_service.backends.registry import BackendError, register_backend
from editor_service.geometry import (
    LANE_WIDTH,
    Polyline,
    build_answer,
    ego_prediction,
    frame_times,
    joining_path,
)
from editor_service.postprocess import MOTION_LIMITS
from proto.edit import EditRequest


@dataclass(frozen=True)
class _Candidates:
    xy: np.ndarray  # (C, N, 2) world positions
    labels: list[str]


@register_backend()
class ResampleBackend:
    """CAT-style resampling of kinematic candidate futures by collision likelihood (not a VLM)."""

    name = "resample"
    can_generate = False

    def __init__(
        self,
        sigma_m: float = 2.0,
        yaw_rates: int = 15,
        max_yaw_rate: float = 0.6,
        accelerations: int = 11,
        max_lateral_accel: float = 4.0,
        tie_tolerance_m: float = 0.05,
    ) -> None:
        if sigma_m <= 0 or yaw_rates < 1 or accelerations < 1:
            raise ValueError("sigma_m must be positive and the grids need at least one value each")
        self.sigma_m = sigma_m
        self.yaw_rates = yaw_rates
        self.max_yaw_rate = max_yaw_rate
        self.accelerations = accelerations
        self.max_lateral_accel = max_lateral_accel
        self.tie_tolerance_m = tie_tolerance_m

    async def edit(self, request: EditRequest) -> VlmAnswer:
        if request.mode == "generate":
            raise BackendError(
                "resample backend cannot generate: it resamples futures of the current scene by "
                "collision likelihood (CAT's idea), it does not write one from scratch; use mode 'edit', "
                "or the 'scripted' backend (or a VLM backend) for the w/o-VLE ablation"
            )
        return self.resample(request)

    def _profiles(self, v0: float, request: EditRequest) -> tuple[np.ndarray, list[str]]:
        """Arc lengths (P, N) of the speed profiles tried along every path."""
        spec = request.risky_spec
        t = frame_times(request.horizon, request.fps)
        choices: list[tuple[float, float]] = [(0.0, 0.0)]
        for accel in (0.25, 0.5, 0.75):
            choices += [(accel * spec.max_acceleration, start) for start in (0.0, 0.5)]
        for decel in (0.3, 0.6, 1.0):
            choices += [(-decel * spec.max_deceleration, start) for start in (0.0, 0.5, 1.0)]
        a = np.array([c[0] for c in choices])[:, None]
        start = np.array([c[1] for c in choices])[:, None]
        v = np.clip(v0 + a * np.maximum(t - start, 0.0), 0.0, spec.max_speed)
        sigma = np.concatenate(
            [np.zeros((len(a), 1)), np.cumsum(0.5 * (v[:, 1:] + v[:, :-1]), axis=1)], axis=1
        )
        labels = [f"{acc:+.1f} m/s^2 from {st:.1f} s" for acc, st in choices]
        return sigma / request.fps, labels

    def _ctrv(self, request: EditRequest) -> tuple[np.ndarray, list[str]]:
        """Constant-turn-rate futures (C, N, 2) over the yaw-rate x acceleration grid."""
        agent, spec = request.risky, request.risky_spec
        dt = 1.0 / request.fps
        t = frame_times(request.horizon, request.fps)
        omega = np.linspace(-self.max_yaw_rate, self.max_yaw_rate, self.yaw_rates)
        accel = np.linspace(-spec.max_deceleration, spec.max_acceleration, self.accelerations)
        om, ac = (g.ravel() for g in np.meshgrid(omega, accel, indexing="ij"))
        order = np.lexsort((np.abs(om), np.abs(om) + np.abs(ac)))  # most plausible first
        om, ac = om[order], ac[order]
        v = np.clip(agent.speed + ac[:, None] * t[None, :], 0.0, spec.max_speed)  # (C, N)
        v_mid = 0.5 * (v[:, 1:] + v[:, :-1])
        # |yaw rate| = v kappa: bounded by the lateral acceleration and by the tightest turn the
        # steering limit allows (so a slow candidate cannot pivot on the spot).
        kappa_max = MOTION_LIMITS.max_curvature(spec)
        lateral = min(self.max_lateral_accel, MOTION_LIMITS.max_lateral_acceleration)
        v_slow = np.minimum(v_mid, np.concatenate([v_mid[:, 1:], v_mid[:, -1:]], axis=1))  # braking
        bound = np.minimum(lateral / np.maximum(v_mid, 0.5), kappa_max * v_slow)
        yaw = np.clip(om[:, None], -bound, bound)
        heading = agent.heading + np.concatenate(
            [np.zeros((len(om), 1)), np.cumsum(yaw * dt, axis=1)], axis=1
        )
        h_mid = 0.5 * (heading[:, 1:] + heading[:, :-1])
        step = np.stack([v_mid * np.cos(h_mid), v_mid * np.sin(h_mid)], axis=-1) * dt
        xy = np.concatenate([np.zeros((len(om), 1, 2)), np.cumsum(step, axis=1)], axis=1)
        xy += np.array([agent.x, agent.y])
        labels = [f"CTRV yaw rate {w:+.2f} rad/s, {a:+.1f} m/s^2" for w, a in zip(om, ac, strict=True)]
        return xy, labels

    def candidates(self, request: EditRequest) -> _Candidates:
        """All candidate futures in plausibility order (see the module docstring)."""
        agent = request.risky
        start = np.array([agent.x, agent.y])
        t_base = request.t_base.xy()
        t_base[0] = start
        blocks, labels = [t_base[None]], ["T_base"]
        sigma, profile_labels = self._profiles(agent.speed, request)
        paths: list[tuple[str, Polyline]] = [("T_base's path", Polyline(t_base, agent.heading))]
        for i, lane in enumerate(request.candidate_lanes):
            path = joining_path(agent, lane, max_offset=2.5 * LANE_WIDTH)
            if path is not None:
                paths.append((f"lane {i}", path))
        for name, path in paths:
            blocks.append(path.at(sigma))
            labels += [f"{name} at {p}" for p in profile_labels]
        ctrv, ctrv_labels = self._ctrv(request)
        blocks.append(ctrv)
        labels += ctrv_labels
        return _Candidates(np.concatenate(blocks, axis=0), labels)

    def resample(self, request: EditRequest) -> VlmAnswer:
        """The candidate most likely to collide with the ego's prediction, as an answer."""
        found = self.candidates(request)
        _, _, ego_xy = ego_prediction(request)
        gap = found.xy - ego_xy[None]
        distance = np.hypot(gap[..., 0], gap[..., 1])  # (C, N)
        closest = distance.min(axis=1)
        best = int(np.flatnonzero(closest <= closest.min() + self.tie_tolerance_m)[0])
        likelihood = float(np.exp(-(closest[best] ** 2) / (2.0 * self.sigma_m**2)))
        when = int(np.argmin(distance[best])) / request.fps
        analysis = (
            f"CAT-style resample baseline, not a VLM: of {len(found.labels)} kinematic candidate futures "
            f"it picked '{found.labels[best]}', the most likely to collide with the ego's constant-speed "
            f"prediction (likelihood {likelihood:.2f}, closest approach {closest[best]:.1f} m at "
            f"{when:.2f} s)."
        )
        return build_answer(request, found.xy[best], "collision_resample", analysis, float(closest[best]))
