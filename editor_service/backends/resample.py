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

Joint encounters (co-agents R2, ...): each agent is resampled from its own candidates, its pick kept
clear of the agents picked before it (:meth:`ResampleBackend.resample_joint`).

It picks among futures of the current scene and does not write a trajectory from scratch, so it
cannot serve mode ``generate`` (the w/o-VLE ablation): ``can_generate`` is False and it raises
:class:`BackendError` there.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from editor_service.answer import VlmAnswer
from editor_service.backends.joint_plan import (
    JOINT_CLEARANCE_M,
    AgentPath,
    clearance,
    driven,
    driven_fallback,
    plan_with_redraws,
)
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
from proto.edit import PRIMARY_AGENT_ID, EditRequest
from proto.threat_measure import Footprints

R1_REDRAWS = 8
"""How many further R1 candidates a joint encounter tries where a co-agent's ``T_base`` is in R1's way."""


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
        """The candidate most likely to collide with the ego's prediction, as an answer; with
        co-agents, each agent's (:meth:`resample_joint`)."""
        if request.co_agents:
            return self.resample_joint(request)
        found, closest, distance = self._ranked(request)
        return self._answer(request, found, closest, distance, self._most_likely(closest))

    def _ranked(self, request: EditRequest) -> tuple[_Candidates, np.ndarray, np.ndarray]:
        """The candidates, their closest approach (C,) and centre distance (C, N) to the ego's prediction."""
        found = self.candidates(request)
        _, _, ego_xy = ego_prediction(request)
        gap = found.xy - ego_xy[None]
        distance = np.hypot(gap[..., 0], gap[..., 1])
        return found, distance.min(axis=1), distance

    def _most_likely(self, closest: np.ndarray) -> int:
        """The closest approach's candidate; near ties (``tie_tolerance_m``) to the most plausible."""
        return int(np.flatnonzero(closest <= closest.min() + self.tie_tolerance_m)[0])

    def _answer(
        self, request: EditRequest, found: _Candidates, closest: np.ndarray, distance: np.ndarray, best: int
    ) -> VlmAnswer:
        likelihood = float(np.exp(-(closest[best] ** 2) / (2.0 * self.sigma_m**2)))
        when = int(np.argmin(distance[best])) / request.fps
        analysis = (
            f"CAT-style resample baseline, not a VLM: of {len(found.labels)} kinematic candidate futures "
            f"it picked '{found.labels[best]}', the most likely to collide with the ego's constant-speed "
            f"prediction (likelihood {likelihood:.2f}, closest approach {closest[best]:.1f} m at "
            f"{when:.2f} s)."
        )
        return build_answer(request, found.xy[best], "collision_resample", analysis, float(closest[best]))

    def likelihood_order(self, closest: np.ndarray) -> Iterator[int]:
        """The candidates in the order :meth:`resample` prefers them: the most likely first, near ties
        to the most plausible, then the most likely of the rest, and so on."""
        left = np.ones(len(closest), dtype=bool)
        while left.any():
            best = self._most_likely(np.where(left, closest, np.inf))
            left[best] = False
            yield best

    def resample_joint(self, request: EditRequest) -> VlmAnswer:
        """Each agent resampled on its own view (:meth:`EditRequest.agent_view`), in order: R1 as
        without co-agents, then each co-agent's first candidate in :meth:`likelihood_order` whose driven
        path (:func:`~editor_service.backends.joint_plan.driven`: the request's post-processing,
        fusion included, so a candidate's own positions do not tell) keeps
        :data:`~editor_service.backends.joint_plan.JOINT_CLEARANCE_M` from the agents picked before it
        and from other traffic. Where a co-agent without one would touch R1 on its ``T_base``, R1's
        next :data:`R1_REDRAWS` candidates in its order are tried
        (:func:`~editor_service.backends.joint_plan.plan_with_redraws`)."""
        first = request.agent_view(PRIMARY_AGENT_ID)
        found, closest, distance = self._ranked(first)
        order = self.likelihood_order(closest)
        primary = self._answer(first, found, closest, distance, next(order))

        def redraws() -> Iterator[tuple[VlmAnswer, str]]:
            for k, index in enumerate(itertools.islice(order, R1_REDRAWS)):
                yield (
                    self._answer(first, found, closest, distance, index),
                    f"its pick {k + 2} in likelihood order",
                )

        pickers = [_ResamplePicker(self, request, co.agent_id) for co in request.co_agents]
        return plan_with_redraws(request, primary, redraws(), pickers)


class _ResamplePicker:
    """One co-agent's resampling: its candidates walked in likelihood order, each driven once."""

    def __init__(self, backend: ResampleBackend, request: EditRequest, agent_id: str) -> None:
        view = request.agent_view(agent_id)
        self.backend, self.view, self.agent_id = backend, view, agent_id
        self.maneuver = view.maneuver
        self.fallback = driven_fallback(view)
        self.found, self.closest, self.distance = backend._ranked(view)
        self.order = list(backend.likelihood_order(self.closest))
        self.driven: dict[int, tuple[VlmAnswer, Footprints]] = {}

    def pick(self, planned: Sequence[AgentPath]) -> tuple[VlmAnswer, Footprints, str] | str:
        for rank, index in enumerate(self.order):
            if index not in self.driven:
                answer = self.backend._answer(self.view, self.found, self.closest, self.distance, index)
                self.driven[index] = (answer, driven(self.view, answer))
            answer, path = self.driven[index]
            gap, whose = clearance(path, planned)
            if gap >= JOINT_CLEARANCE_M:
                return (
                    answer,
                    path,
                    f"its pick {rank + 1} in likelihood order, at least {gap:.1f} m from {whose}",
                )
        return (
            f"none of its {len(self.order)} candidates keeps {JOINT_CLEARANCE_M:g} m from the agents picked "
            "before it and other traffic"
        )
