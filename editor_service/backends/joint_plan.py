"""Joint encounters for the offline backends (``scripted``, ``resample``): two or more risky agents
planned together, none in contact with another.

Each agent is planned alone on its own view of the request (:meth:`EditRequest.agent_view`), in the
request's order: R1 exactly as the same request without co-agents gets it, then R2 kept clear of
R1's path and of other traffic (``nearby``, extrapolated as the editor's joint check does it), R3 of
those and R2's, and so on. An agent's path is what the editor will make of its answer: the
post-processing the pipeline runs (:func:`executed`), so the check sees the car the env will drive.
Clear means footprints (:mod:`proto.threat_measure`) at least :data:`JOINT_CLEARANCE_M` apart at
every frame.

The scripted backend draws several candidate plans per co-agent (its maneuver's planner under seeds
derived from the request's) and keeps the clear one that leaves the ego an escape by braking and
threatens it most (:func:`plan_joint`); the resample backend walks its candidates in its own order
and keeps the first clear one (:mod:`.resample`). A scripted co-agent none of whose candidates is
clear yields along its own ``T_base`` path instead (:func:`yielding_plans`: speeding away or holding
back). A co-agent with no clear plan at all gets an entry without waypoints whose ``problem`` says why
(:func:`joint_answer`); the editor falls it back to its ``T_base`` alone with that reason.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from editor_service.answer import AnswerError, CoAgentAnswer, VlmAnswer, validate_answer
from editor_service.backends.registry import BackendError
from editor_service.geometry import EGO_BRAKE_DECEL, Polyline, build_answer, ego_prediction, stable_hash
from editor_service.joint import CONTACT_MARGIN_M, traffic_footprints
from editor_service.pipeline import NO_PLAN, fallback_final
from editor_service.postprocess import postprocess, steering_now
from proto.edit import PRIMARY_AGENT_ID, EditRequest
from proto.threat_measure import (
    CONFLICT_GAP_M,
    CONFLICT_TTC_S,
    Footprints,
    avoidable_by_braking,
    footprint_gap,
    headings_along,
    threat,
)

JOINT_CLEARANCE_M = 0.5
"""[m] The footprint gap a co-agent keeps from every agent planned before it, at every frame: more
than not touching, so that a plan judged clear stays clear once its waypoints are rounded."""

SCRIPTED_CANDIDATES = 8
"""How many candidate plans the scripted backend draws per co-agent."""

YIELD_ACCELERATIONS = (2.5, -1.5, 4.0, -3.0)
"""[m/s^2] The plans a co-agent without a clear plan of its maneuver falls back on, in order: along
its own ``T_base`` path, speeding away (a car ahead clearing the gap another agent cuts into) or
holding back (a car beside or behind letting it in), at a constant acceleration from its speed (to
its :attr:`~proto.edit.VehicleSpec.max_speed`, or down to :data:`YIELD_MIN_SPEED`)."""

YIELD_MIN_SPEED = 1.5
"""[m/s] The slowest a yielding co-agent gets: not a stop, which the fusion stage blends with a
``T_base`` that drives on into a path that backs up (see the scripted ``sudden_brake``)."""

_RISK_ORDER = ("High", "Medium", "Low")


@dataclass(frozen=True)
class AgentPath:
    """An agent's planned path, as the editor will drive it."""

    agent_id: str
    footprints: Footprints


def executed(view: EditRequest, world_xy: np.ndarray) -> Footprints:
    """The footprints of the ``T_final`` the pipeline makes of world waypoints ``world_xy`` (N, 2) for
    the risky car of ``view``: its post-processing stages, ``T_base`` fused in mode ``edit`` only.
    ``ValueError`` where post-processing fails (the pipeline then falls that agent back)."""
    agent, spec = view.risky, view.risky_spec
    base = view.t_base.xy() if view.mode == "edit" else None
    steering = steering_now(view.risky_past, spec.wheelbase)
    final = postprocess(
        world_xy, base, agent, spec, view.fps, view.postprocess, initial_steering=steering
    ).t_final
    xy = np.stack([np.asarray(final["x"], float), np.asarray(final["y"], float)], axis=1)
    heading = final["heading"] if "heading" in final else headings_along(xy, agent.heading, view.fps)
    return Footprints.of(xy, heading, agent.length, agent.width)


def driven(view: EditRequest, answer: VlmAnswer) -> Footprints:
    """The path of an agent's answer as the editor drives it; where that fails, the editor's
    fallback (:func:`~editor_service.pipeline.fallback_final`: ``T_base`` driven by the LQR)."""
    try:
        return executed(view, validate_answer(answer, view))
    except ValueError:
        return driven_fallback(view)


def others_of(request: EditRequest) -> list[AgentPath]:
    """The other traffic a co-agent keeps clear of: ``request.nearby`` as the editor's joint check
    extrapolates it (:func:`editor_service.joint.traffic_footprints`), the risky agents left out."""
    return [AgentPath(name, footprints) for name, footprints in traffic_footprints(request).items()]


def clearance(path: Footprints, planned: Sequence[AgentPath]) -> tuple[float, str | None]:
    """The smallest footprint gap [m] between ``path`` and any of ``planned`` over the horizon, and
    whose it is (inf and None with nothing planned)."""
    gaps = [float(footprint_gap(path, other.footprints).min()) for other in planned]
    if not gaps:
        return math.inf, None
    k = int(np.argmin(gaps))
    return gaps[k], planned[k].agent_id


@dataclass(frozen=True)
class EgoCheck:
    """How a candidate path threatens the ego: against its prediction (the backends' constant-speed
    one, :func:`~editor_service.geometry.ego_prediction`) and against an ego that brakes now."""

    request: EditRequest
    xy: np.ndarray
    heading: np.ndarray
    braking_path: np.ndarray

    @classmethod
    def of(cls, request: EditRequest) -> EgoCheck:
        route, ego_s, ego_xy = ego_prediction(request)
        stop = request.ego.speed**2 / (2.0 * EGO_BRAKE_DECEL)
        ahead = route.at(float(ego_s[0]) + np.arange(0.0, stop + 10.0, 0.5))
        return cls(request, ego_xy, headings_along(ego_xy, request.ego.heading, request.fps), ahead)

    def score(self, path: Footprints) -> tuple[bool, bool, float]:
        """Smaller is better: (no escape by braking, no close call, how far from one). The last is
        ``min(gap / CONFLICT_GAP_M, ttc / CONFLICT_TTC_S)``, rounded to 0.01 so near ties go to the
        earlier candidate."""
        ego = self.request.ego
        measure = threat(
            self.xy, self.heading, path.xy, path.heading, self.request.fps,
            (ego.length, ego.width), (path.length, path.width),
        )  # fmt: skip
        escapes = avoidable_by_braking(
            self.braking_path,
            ego.heading,
            ego.speed,
            EGO_BRAKE_DECEL,
            path.xy,
            path.heading,
            self.request.fps,
        )
        closeness = min(measure.min_gap_m / CONFLICT_GAP_M, measure.min_ttc_s / CONFLICT_TTC_S)
        return not escapes, not measure.conflict, round(closeness, 2)


def joint_answer(
    request: EditRequest,
    primary: VlmAnswer,
    chosen: Sequence[tuple[str, VlmAnswer]],
    notes: Sequence[str],
    left_out: Sequence[tuple[str, str]] = (),
) -> VlmAnswer:
    """R1's answer made the joint one: the co-agents' waypoints (``chosen``: id and that agent's own
    answer), the joint maneuver as the category, the highest of the agents' risk levels, and an
    analysis that names the joint maneuver and says what each agent does (``notes``). A co-agent
    without a plan (``left_out``: id and why) gets an entry without waypoints whose ``problem`` is
    :data:`~editor_service.pipeline.NO_PLAN` and why, which the editor gives as its fallback reason."""
    levels = [primary.risk_level] + [answer.risk_level for _, answer in chosen]
    entries = {agent_id: CoAgentAnswer(agent_id=agent_id, waypoints=a.waypoints) for agent_id, a in chosen}
    entries |= {
        agent_id: CoAgentAnswer(agent_id=agent_id, problem=f"{NO_PLAN}{why}") for agent_id, why in left_out
    }
    order = [co.agent_id for co in request.co_agents]
    return primary.model_copy(
        update={
            "risk_category": request.joint_maneuver,
            "risk_level": min(levels, key=_RISK_ORDER.index),
            "analysis": f"Joint maneuver {request.joint_maneuver}. R1: {primary.analysis} " + " ".join(notes),
            "co_agents": [entries[agent_id] for agent_id in order if agent_id in entries],
        }
    )


class CoAgentPicker(Protocol):
    """How a backend picks one co-agent's plan, clear of what is planned before it."""

    agent_id: str
    maneuver: str
    fallback: Footprints
    """Its path where it gets no plan: ``T_base`` as the editor's fallback drives it."""

    def pick(self, planned: Sequence[AgentPath]) -> tuple[VlmAnswer, Footprints, str] | str:
        """Its answer, driven path and a note on the pick, keeping :data:`JOINT_CLEARANCE_M` from
        ``planned``; or why there is none."""
        ...


@dataclass
class JointPlan:
    """The co-agents' picks given R1's path, and the first co-agent left on a ``T_base`` that touches
    R1's path (the editor's joint check would then fall R1 back too)."""

    chosen: list[tuple[str, VlmAnswer]]
    notes: list[str]
    blocks_r1: str | None
    left_out: list[tuple[str, str]] = field(default_factory=list)
    """The co-agents without a plan, each with why."""


def assign(r1: Footprints, pickers: Sequence[CoAgentPicker], traffic: Sequence[AgentPath]) -> JointPlan:
    """Each co-agent in order picks clear of traffic, R1 and the co-agents before it; one without a
    pick stays on its fallback path, which the co-agents after it keep clear of in turn."""
    planned = [*traffic, AgentPath(PRIMARY_AGENT_ID, r1)]
    plan = JointPlan([], [], None)
    for picker in pickers:
        picked = picker.pick(planned)
        if isinstance(picked, str):
            plan.notes.append(
                f"{picker.agent_id} ({picker.maneuver}): not edited, {picked}; it keeps T_base."
            )
            plan.left_out.append((picker.agent_id, picked))
            touches = float(footprint_gap(picker.fallback, r1).min()) <= CONTACT_MARGIN_M
            if touches and plan.blocks_r1 is None:
                plan.blocks_r1 = picker.agent_id
            planned.append(AgentPath(picker.agent_id, picker.fallback))
            continue
        answer, path, note = picked
        planned.append(AgentPath(picker.agent_id, path))
        plan.chosen.append((picker.agent_id, answer))
        plan.notes.append(f"{picker.agent_id}: {note}: {answer.analysis}")
    return plan


def plan_with_redraws(
    request: EditRequest,
    primary: VlmAnswer,
    redraws: Iterable[tuple[VlmAnswer, str]],
    pickers: Sequence[CoAgentPicker],
) -> VlmAnswer:
    """The joint answer: R1's ``primary`` (its plan as alone) and the co-agents' picks
    (:func:`assign`). Where a co-agent left on its ``T_base`` would touch R1's plan, R1's
    ``redraws`` (its other plans, each with a label, drawn lazily in order) are tried, and the
    first whose joint plan leaves R1 untouched is kept; if none does, R1's plan as alone."""
    first = request.agent_view(PRIMARY_AGENT_ID)
    traffic = others_of(request)
    plan = assign(driven(first, primary), pickers, traffic)
    if plan.blocks_r1 is not None:
        blocker = plan.blocks_r1
        for answer, label in redraws:
            other = assign(driven(first, answer), pickers, traffic)
            if other.blocks_r1 is None:
                why = (
                    f"{label}: its first plan left {blocker} no clear plan and {blocker}'s T_base in its way"
                )
                primary = answer.model_copy(update={"analysis": f"({why}) {answer.analysis}"})
                plan = other
                break
    return joint_answer(request, primary, plan.chosen, plan.notes, plan.left_out)


PlanAgent = Callable[[EditRequest, list[int]], VlmAnswer]
"""A single-agent planner: the answer for a request's risky car from an rng's entropy (raises
:class:`BackendError` where its maneuver does not fit the scene)."""


@dataclass(frozen=True)
class _Draw:
    """One candidate plan of a co-agent: its index, answer, driven path and :meth:`EgoCheck.score`."""

    index: int
    answer: VlmAnswer
    path: Footprints
    score: tuple[bool, bool, float]


@dataclass(frozen=True)
class _ScriptedPicker:
    """A co-agent's scripted candidate plans (those that fit) and why the others did not; it picks
    the clear one with the best :meth:`EgoCheck.score`, ties to the earlier."""

    agent_id: str
    maneuver: str
    fallback: Footprints
    tried: int
    draws: list[_Draw]
    problems: list[str]
    yielding: Callable[[], list[_Draw]]
    """Its :func:`yielding_plans`, drawn where none of ``draws`` is clear."""

    @classmethod
    def draw(
        cls,
        request: EditRequest,
        agent_id: str,
        plan_agent: PlanAgent,
        entropy: list[int],
        count: int,
        ego: EgoCheck,
    ) -> _ScriptedPicker:
        view = request.agent_view(agent_id)
        draws: list[_Draw] = []
        problems: list[str] = []
        for c in range(count):
            try:
                answer = plan_agent(view, [*entropy, stable_hash(agent_id), c])
                path = executed(view, validate_answer(answer, view))
            except (BackendError, AnswerError, ValueError) as err:
                problems.append(str(err))
                continue
            draws.append(_Draw(c, answer, path, ego.score(path)))
        yielding = functools.cache(lambda: yielding_plans(view, ego))
        return cls(agent_id, view.maneuver, driven_fallback(view), count, draws, problems, yielding)

    def pick(self, planned: Sequence[AgentPath]) -> tuple[VlmAnswer, Footprints, str] | str:
        if self.draws:
            fits, gap, whose = _clear_of(self.draws, planned)
            if fits:
                best, gap, whose = min(fits, key=lambda f: (*f[0].score, f[0].index))
                return (
                    best.answer,
                    best.path,
                    f"candidate {best.index + 1} of {self.tried}, at least {gap:.1f} m from {whose}",
                )
            why = (
                f"each of its {len(self.draws)} candidate plans came within {JOINT_CLEARANCE_M:g} m of an "
                f"agent planned before it or of other traffic (closest {gap:.1f} m, to {whose})"
            )
        else:
            why = f"its maneuver does not fit: {self.problems[0]}"
        yielding = self.yielding()
        fits, gap, whose = _clear_of(yielding, planned)
        if not fits:
            return f"{why}, and so did each of its {len(yielding)} plans yielding along its T_base"
        best, gap, whose = min(fits, key=lambda f: (*f[0].score, f[0].index))
        return best.answer, best.path, f"{why}; it yields instead, at least {gap:.1f} m from {whose}"


def _clear_of(
    draws: Sequence[_Draw], planned: Sequence[AgentPath]
) -> tuple[list[tuple[_Draw, float, str | None]], float, str | None]:
    """The draws whose path keeps :data:`JOINT_CLEARANCE_M` from ``planned`` (each with its gap and
    to whom), and the closest any draw comes (inf with no draws) and to whom."""
    clear = [(d, *clearance(d.path, planned)) for d in draws]
    fits = [(d, gap, whose) for d, gap, whose in clear if gap >= JOINT_CLEARANCE_M]
    gap, whose = min(((g, w) for _, g, w in clear), key=lambda pair: pair[0], default=(math.inf, None))
    return fits, gap, whose


def yielding_plans(view: EditRequest, ego: EgoCheck) -> list[_Draw]:
    """The co-agent's plans along its own ``T_base`` path at each of :data:`YIELD_ACCELERATIONS`
    (those the editor accepts), driven as the editor drives them, scored against the ego."""
    agent, spec = view.risky, view.risky_spec
    path = Polyline(view.t_base.xy(), agent.heading)
    t = np.arange(len(view.t_base.x)) / view.fps
    plans: list[_Draw] = []
    for index, accel in enumerate(YIELD_ACCELERATIONS):
        speed = np.clip(
            agent.speed + accel * t, min(YIELD_MIN_SPEED, agent.speed), max(spec.max_speed, agent.speed)
        )
        s = np.r_[0.0, np.cumsum(0.5 * (speed[1:] + speed[:-1]) / view.fps)]
        xy = path.at(s)
        what = "sped away" if accel > 0 else "held back"
        analysis = f"it {what} along its T_base at {accel:+.1f} m/s^2 to keep clear of the other agents"
        answer = build_answer(view, xy, view.maneuver, analysis, float(np.hypot(*(xy - ego.xy).T).min()))
        try:
            driven_path = executed(view, validate_answer(answer, view))
        except (AnswerError, ValueError):
            continue
        plans.append(_Draw(index, answer, driven_path, ego.score(driven_path)))
    return plans


def driven_fallback(view: EditRequest) -> Footprints:
    """The path of the agent of ``view`` as the editor's fallback drives it
    (:func:`~editor_service.pipeline.fallback_final`: ``T_base`` through the LQR)."""
    t = fallback_final(view)
    xy = t.xy()
    heading = t.heading if t.heading is not None else headings_along(xy, view.risky.heading, view.fps)
    return Footprints.of(xy, heading, view.risky.length, view.risky.width)


def plan_joint(
    request: EditRequest, plan_agent: PlanAgent, candidates: int = SCRIPTED_CANDIDATES
) -> VlmAnswer:
    """The scripted joint answer of a request with co-agents, each agent planned by ``plan_agent``
    on its view.

    R1: ``plan_agent(agent_view('R1'), [seed, stable_hash(request_id)])``, the entropy the same
    request without co-agents is planned with. Each co-agent: ``candidates`` plans, candidate ``c``
    from ``[seed, stable_hash(request_id), stable_hash(agent_id), c]``; of those whose driven path
    keeps :data:`JOINT_CLEARANCE_M` from the agents planned before it and from traffic, the best by
    :meth:`EgoCheck.score` (ties to the earlier candidate); without one, the best clear one of its
    :func:`yielding_plans`. Where a co-agent without any would
    touch R1 on its ``T_base``, R1's redraws are candidate ``c`` from ``[seed,
    stable_hash(request_id), stable_hash('R1'), c]`` (:func:`plan_with_redraws`). R1's failure to
    fit raises :class:`BackendError` (the encounter falls back).
    """
    entropy = [request.seed, stable_hash(request.request_id)]
    first = request.agent_view(PRIMARY_AGENT_ID)
    primary = plan_agent(first, entropy)
    ego = EgoCheck.of(request)
    pickers = [
        _ScriptedPicker.draw(request, co.agent_id, plan_agent, entropy, candidates, ego)
        for co in request.co_agents
    ]

    def redraws() -> Iterator[tuple[VlmAnswer, str]]:
        for c in range(candidates):
            try:
                yield (
                    plan_agent(first, [*entropy, stable_hash(PRIMARY_AGENT_ID), c]),
                    f"candidate {c + 1} of {candidates}",
                )
            except BackendError:
                continue

    return plan_with_redraws(request, primary, redraws(), pickers)
