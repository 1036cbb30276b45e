"""One edit, start to end: backend -> answer validation -> post-processing -> ``EditResponse``.

Nothing a backend or a model does makes this raise: a backend error, a bad answer or a failed
post-processing is an ordinary outcome, a ``fallback`` response with the reason and ``T_final``
from ``T_base``. Only a request whose own ``T_base`` cannot be executed (schema-valid numbers that
give no finite trajectory, e.g. ``fps = 5e-324``) raises :class:`UnusableRequest`: there is no
fallback to give, and it is the client's to fix.

Post-processing by mode: ``edit`` (VILTA) runs the request's stages, B-spline -> sigmoid fusion with
``T_base`` -> LQR; ``generate`` (w/o VLE) runs B-spline -> LQR: the fusion is skipped, because fusing
with ``T_base`` would hand the ablation the very trajectory it must not see (the LQR, starting from the
car's present state with rate limits, keeps the continuity the fusion is for). A fallback's ``T_final``
is ``T_base`` driven by the LQR (:func:`fallback_final`): the car keeps its rule-based future, in
both modes.

Joint encounters (a request with ``co_agents``): R1, the request's own car, is edited exactly as a
single-agent request is (the answer's ``waypoints``); each co-agent is validated on its own
(:func:`~editor_service.answer.validate_co_agents`) and post-processed on its
:meth:`~proto.edit.EditRequest.agent_view` with the same stages, or falls back alone with its reason,
so one agent's bad trajectory costs only its own edit. When the backend gives no answer at all, every
agent falls back with that reason. Then the joint check (:mod:`editor_service.joint`) falls back
the agents whose ``T_final`` would touch another adversary or other traffic, and says so in
``joint_reason``. A request without co-agents never reaches either: its response is today's.

>>> response = await run_edit(request, backend)
>>> response.status, response.reason
('edited', None)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import ValidationError

from editor_service.answer import AnswerError, VlmAnswer, validate_answer, validate_co_agents
from editor_service.backends import BackendError, EditorBackend
from editor_service.joint import resolve
from editor_service.postprocess import PostprocessResult, postprocess, steering_now, to_trajectory
from proto.edit import (
    PRIMARY_AGENT_ID,
    CoAgentEdit,
    EditRequest,
    EditResponse,
    PostprocessStages,
    TokenUsage,
    Trajectory,
)


@dataclass
class EditOutcome:
    """The response and what produced it (for the edit log and the overlay picture)."""

    response: EditResponse
    answer: VlmAnswer | None
    t_edit: np.ndarray | None
    stages: PostprocessResult | None
    co_agent_stages: dict[str, PostprocessResult] = field(default_factory=dict)
    """A joint encounter's co-agents whose edit was post-processed (kept when the joint check then
    made one fall back): agent id -> its stages, T_edit (``raw``) to T_final."""


class UnusableRequest(ValueError):
    """A valid request whose ``T_base`` gives no finite trajectory (so not even a fallback exists)."""


_NUMERIC_ERRORS = (ValueError, ArithmeticError)
"""What numeric code raises on absurd (but schema-valid) numbers; pydantic's ``ValidationError`` of
a non-finite trajectory and numpy's ``LinAlgError`` are ``ValueError``s."""

NO_PLAN = "the backend has no plan for it: "
"""How a co-agent entry's ``problem`` starts where the backend itself leaves that agent without a plan
(and says why after it): the agent falls back with that as its reason, not as an invalid answer."""


class _NoEdit(AnswerError):
    """A co-agent left without an edit through no fault of the answer's: the backend gave no answer
    at all, or its answer says it has no plan for that agent (:data:`NO_PLAN`). The message is the
    agent's fallback reason as it is, not an "invalid answer"."""


def _why(err: Exception) -> str:
    """One line for a reason: the first field of a validation error, else the first line."""
    if isinstance(err, ValidationError) and err.errors():
        first = err.errors(include_url=False)[0]
        return f"{'.'.join(str(p) for p in first['loc'])}: {first['msg']}"
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


_DRIVE = PostprocessStages(bspline=False, fusion=False, lqr=True)
"""A fallback's post-processing: the LQR alone (``T_base`` is no edit: nothing to smooth or fuse)."""
_REPLAY = PostprocessStages(bspline=False, fusion=False, lqr=False)
"""With the LQR stage off (w/o PP), or when it fails: kinematics read off the positions."""


def _execute(
    request: EditRequest, t_edit: np.ndarray, stages: PostprocessStages, *, fuse_with_t_base: bool
) -> tuple[PostprocessResult, Trajectory]:
    """``t_edit`` post-processed for this request's risky car (from its state and its steering now,
    in the vehicle's spec and :data:`~editor_service.postprocess.MOTION_LIMITS`, the same for an edit
    and for a fallback): every stage's result and ``T_final`` in wire form. ``fuse_with_t_base``: the
    fusion may lean on the request's ``T_base``. Raises one of :data:`_NUMERIC_ERRORS` when the
    numbers give no finite trajectory."""
    result = postprocess(
        t_edit,
        request.t_base.xy() if fuse_with_t_base else None,
        request.risky,
        request.risky_spec,
        request.fps,
        stages,
        initial_steering=steering_now(request.risky_past, request.risky_spec.wheelbase),
    )
    return result, to_trajectory(result.t_final, request.fps)


def fallback_final(request: EditRequest) -> Trajectory:
    """``T_final`` when there is no usable edit: the car drives ``T_base``.

    With the LQR stage on, ``T_base`` is driven by it like any edit (a rule-based future has kinks
    too, and a ``T_final`` must be a car's motion whatever happened); should that fail, and with the
    stage off (w/o PP), ``T_base`` is replayed with kinematics read off its positions.
    """
    base = request.t_base.xy()
    if request.postprocess.lqr:
        try:
            return _execute(request, base, _DRIVE, fuse_with_t_base=False)[1]
        except _NUMERIC_ERRORS:
            pass  # replay it as it is, below
    try:
        return _execute(request, base, _REPLAY, fuse_with_t_base=False)[1]
    except _NUMERIC_ERRORS as err:
        raise UnusableRequest(
            f"t_base cannot be executed at fps {request.fps:g} (no finite kinematics): {_why(err)}"
        ) from None


async def run_edit(request: EditRequest, backend: EditorBackend) -> EditOutcome:
    """The edit of ``request`` by ``backend`` (every agent's, for a joint encounter)."""
    outcome = await _edit_primary(request, backend)
    if not request.co_agents:
        return outcome
    return _edit_co_agents(request, outcome)


async def _edit_primary(request: EditRequest, backend: EditorBackend) -> EditOutcome:
    """R1's edit: the whole edit of a single-agent request."""
    timings: dict[str, float] = {}
    start = time.perf_counter()
    usage_for = getattr(backend, "usage_for", None)  # VLM backends count tokens per request

    def usage() -> TokenUsage | None:
        """The tokens (and cost) of this request's upstream calls, also when they gave no usable edit."""
        return usage_for(request.request_id) if usage_for else None

    def fallback(reason: str, answer: VlmAnswer | None = None) -> EditOutcome:
        timings["total"] = (time.perf_counter() - start) * 1e3
        response = EditResponse(
            request_id=request.request_id,
            status="fallback",
            reason=reason,
            risk_level=answer.risk_level if answer else None,
            risk_category=answer.risk_category if answer else None,
            is_intersection=answer.is_intersection if answer else None,
            analysis=answer.analysis if answer else None,
            t_final=fallback_final(request),
            backend=backend.name,
            timings_ms=timings,
            usage=usage(),
        )
        return EditOutcome(response, answer, None, None)

    if request.mode == "generate" and not backend.can_generate:
        return fallback(f"backend {backend.name!r} cannot generate (mode 'generate'); use mode 'edit'")
    try:
        answer = await backend.edit(request)
    except BackendError as err:
        timings["backend"] = (time.perf_counter() - start) * 1e3
        return fallback(f"backend: {err}")
    except Exception as err:  # a backend bug must not take the service down
        timings["backend"] = (time.perf_counter() - start) * 1e3
        return fallback(f"backend error: {type(err).__name__}: {err}")
    timings["backend"] = (time.perf_counter() - start) * 1e3
    try:
        t_edit = validate_answer(answer, request)
    except AnswerError as err:
        return fallback(f"invalid answer: {err}", answer)
    post_start = time.perf_counter()
    try:
        # generate: never fused with T_base
        stages, t_final = _execute(
            request, t_edit, request.postprocess, fuse_with_t_base=request.mode == "edit"
        )
        t_edit_out = Trajectory(fps=request.fps, x=t_edit[:, 0].tolist(), y=t_edit[:, 1].tolist())
    except _NUMERIC_ERRORS as err:
        return fallback(f"post-processing failed: {_why(err)}", answer)
    timings["postprocess"] = (time.perf_counter() - post_start) * 1e3
    timings["total"] = (time.perf_counter() - start) * 1e3
    response = EditResponse(
        request_id=request.request_id,
        status="edited",
        risk_level=answer.risk_level,
        risk_category=answer.risk_category,
        is_intersection=answer.is_intersection,
        analysis=answer.analysis,
        t_edit=t_edit_out,
        t_final=t_final,
        backend=backend.name,
        timings_ms=timings,
        usage=usage(),
    )
    return EditOutcome(response, answer, t_edit, stages)


def _edit_co_agents(request: EditRequest, primary: EditOutcome) -> EditOutcome:
    """``primary`` (R1's outcome) with every co-agent's edit or fallback and the joint check."""
    start = time.perf_counter()
    answer = primary.answer
    views = {co.agent_id: request.agent_view(co.agent_id) for co in request.co_agents}
    if answer is None:  # no answer at all (the backend failed): nobody has an edit
        results: dict[str, np.ndarray | AnswerError] = {
            agent_id: _NoEdit(primary.response.reason or "no answer") for agent_id in views
        }
    else:
        results = validate_co_agents(answer, request)
        for entry in answer.co_agents:
            if entry.problem is not None and entry.problem.startswith(NO_PLAN) and entry.agent_id in views:
                results[entry.agent_id] = _NoEdit(f"{entry.agent_id}: {entry.problem}")
    edits: dict[str, CoAgentEdit] = {}
    co_stages: dict[str, PostprocessResult] = {}
    for co in request.co_agents:
        view = views[co.agent_id]
        result = results[co.agent_id]
        reason: str | None = None
        if isinstance(result, AnswerError):
            reason = str(result) if isinstance(result, _NoEdit) else f"invalid answer: {result}"
        else:
            try:
                stages, t_final = _execute(
                    view, result, request.postprocess, fuse_with_t_base=request.mode == "edit"
                )
            except _NUMERIC_ERRORS as err:
                reason = f"{co.agent_id}: post-processing failed: {_why(err)}"
            else:
                co_stages[co.agent_id] = stages
                edits[co.agent_id] = CoAgentEdit(
                    agent_id=co.agent_id,
                    status="edited",
                    maneuver=co.maneuver,
                    t_edit=Trajectory(fps=request.fps, x=result[:, 0].tolist(), y=result[:, 1].tolist()),
                    t_final=t_final,
                )
        if reason is not None:
            edits[co.agent_id] = _co_fallback(co.agent_id, co.maneuver, reason, fallback_final(view))

    finals = {PRIMARY_AGENT_ID: primary.response.t_final} | {a: e.t_final for a, e in edits.items()}
    edited = {a for a, e in edits.items() if e.status == "edited"}
    if primary.response.status == "edited":
        edited.add(PRIMARY_AGENT_ID)
    joint = resolve(
        request,
        finals,
        edited,
        lambda agent_id: fallback_final(request if agent_id == PRIMARY_AGENT_ID else views[agent_id]),
    )
    for agent_id, reason in joint.fallen_back.items():
        if agent_id in edits:
            co = edits[agent_id]
            edits[agent_id] = _co_fallback(agent_id, co.maneuver, reason, joint.finals[agent_id])

    response = primary.response
    timings = dict(response.timings_ms)
    timings["co_agents"] = (time.perf_counter() - start) * 1e3
    timings["total"] = timings.get("total", 0.0) + timings["co_agents"]
    update: dict = {
        "co_agents": list(edits.values()),
        "joint_reason": joint.joint_reason,
        "timings_ms": timings,
    }
    t_edit, stages = primary.t_edit, primary.stages
    if PRIMARY_AGENT_ID in joint.fallen_back:
        update |= {
            "status": "fallback",
            "reason": joint.fallen_back[PRIMARY_AGENT_ID],
            "t_edit": None,
            "t_final": joint.finals[PRIMARY_AGENT_ID],
        }
        t_edit, stages = None, None
    return EditOutcome(response.model_copy(update=update), answer, t_edit, stages, co_stages)


def _co_fallback(agent_id: str, maneuver: str | None, reason: str, t_final: Trajectory) -> CoAgentEdit:
    return CoAgentEdit(
        agent_id=agent_id, status="fallback", reason=reason, maneuver=maneuver, t_final=t_final
    )
