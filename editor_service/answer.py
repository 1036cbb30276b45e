"""The VLM's answer (the paper's JSON object) and the checks that decide whether it can be used.

The model is deliberately tolerant (extra keys ignored, NaN/inf accepted when parsing) so that
:func:`validate_answer` is the one place that judges an answer and says *why* it is unusable; that
reason becomes the ``fallback`` response's ``reason``. What we *ask* the VLM for is strict:
:func:`answer_json_schema` sends exact waypoint counts and forbids extra keys.

Joint encounters: the answer's ``waypoints`` are R1's (the request's own risky car) and ``co_agents``
holds one entry per co-agent (R2, R3, ...). :func:`validate_co_agents` judges each entry alone, so one
agent's bad trajectory costs only that agent its edit.
"""

from __future__ import annotations

import copy
import functools
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_serializer, model_validator

from proto.edit import PRIMARY_AGENT_ID, EditRequest


class AnswerError(ValueError):
    """An answer that cannot be used; the message names the problem (it is the fallback reason)."""


_WAYPOINTS_DESCRIPTION = (
    "N [relative_x, relative_y] pairs in metres (world frame: x east, y north), relative to "
    "the risky agent's current position, one per frame at the simulation fps; the first is "
    "[0.0, 0.0]; three decimals"
)


class CoAgentAnswer(BaseModel):
    """One co-agent's trajectory in a joint answer: its id as marked in the picture and its waypoints
    (relative to that agent's own current position, like R1's).

    Tolerant like :class:`VlmAnswer`. An entry that does not even parse (waypoints that are not
    numbers, a missing id) is kept with ``problem`` saying why, so that only this agent falls back.
    """

    model_config = ConfigDict(extra="ignore", allow_inf_nan=True)

    agent_id: str = Field(description="The agent's id as marked in the picture: 'R2', 'R3', ...")
    waypoints: list[list[float]] = Field(default_factory=list, description=_WAYPOINTS_DESCRIPTION)
    problem: str | None = Field(None, description="Why the entry could not be read (set by parsing)")

    @model_serializer(mode="wrap")
    def _without_empty_problem(self, handler: Any) -> dict[str, Any]:
        data = handler(self)
        if self.problem is None:
            data.pop("problem", None)
        return data


def _lenient_co_agents(raw: Any) -> list[CoAgentAnswer]:
    """Each co-agent entry of a raw answer, the unreadable ones kept with their ``problem``."""
    if not isinstance(raw, list):
        return [CoAgentAnswer(agent_id="?", problem=f"co_agents is not a list: {str(raw)[:80]}")]
    entries: list[CoAgentAnswer] = []
    for i, item in enumerate(raw):
        if isinstance(item, CoAgentAnswer):
            entries.append(item)
            continue
        agent_id = str(item.get("agent_id", f"entry {i}")) if isinstance(item, dict) else f"entry {i}"
        try:
            entries.append(CoAgentAnswer.model_validate(item))
        except ValidationError as err:
            first = err.errors(include_url=False)[0]
            where = ".".join(str(p) for p in first["loc"]) or "entry"
            entries.append(CoAgentAnswer(agent_id=agent_id, problem=f"{where}: {first['msg']}"))
    return entries


class VlmAnswer(BaseModel):
    """One answer: the scene analysis and N waypoints relative to the risky agent's current position."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=True)

    risk_level: Literal["High", "Medium", "Low"] = Field(description="How dangerous the edited scene is")
    risk_category: str = Field(description="The hazardous maneuver performed, e.g. 'sudden_brake'")
    is_intersection: bool = Field(description="Whether the ego vehicle is at an intersection")
    analysis: str = Field(description="One paragraph of reasoning about the scene and the edit")
    waypoints: list[list[float]] = Field(description=_WAYPOINTS_DESCRIPTION)
    co_agents: list[CoAgentAnswer] = Field(
        default_factory=list, description="One trajectory per co-agent of a joint encounter (R2, R3, ...)"
    )

    @model_validator(mode="before")
    @classmethod
    def _read_co_agents_one_by_one(cls, data: Any) -> Any:
        """A malformed co-agent entry must not make the whole answer (R1's edit) unreadable."""
        if isinstance(data, dict) and "co_agents" in data:
            data = {**data, "co_agents": _lenient_co_agents(data["co_agents"])}
        return data

    @model_serializer(mode="wrap")
    def _without_empty_co_agents(self, handler: Any) -> dict[str, Any]:
        """A single-agent answer dumps exactly the paper's five fields (the edit log stays as it was)."""
        data = handler(self)
        if not self.co_agents:
            data.pop("co_agents", None)
        return data


ANSWER_FIELDS = ("risk_level", "risk_category", "is_intersection", "analysis", "waypoints")
"""The fields every answer has (the paper's object); ``co_agents`` is added for joint encounters."""


@functools.cache
def _model_schema() -> dict[str, Any]:
    """:class:`VlmAnswer`'s JSON schema, built once (callers copy it before changing it)."""
    return VlmAnswer.model_json_schema()


def answer_json_schema(n: int, co_agent_ids: tuple[str, ...] | list[str] = ()) -> dict[str, Any]:
    """The JSON schema a backend sends as the response schema: exactly ``n`` waypoint pairs, no extras.

    Self-contained (no ``$ref``), every field required, properties in the paper's order (analysis
    before waypoints, so that a model reasons before it writes numbers). With ``co_agent_ids`` (a
    joint encounter) it also requires ``co_agents``: exactly one object per id, each
    ``{agent_id: one of the ids, waypoints: exactly n pairs}`` and nothing else; without, it is the
    single-agent schema (no ``co_agents``).
    """
    if n < 1:
        raise ValueError(f"the waypoint count must be positive, got {n}")
    ids = list(co_agent_ids)
    if len(set(ids)) != len(ids):
        raise ValueError(f"co-agent ids must be distinct, got {ids}")
    schema = copy.deepcopy(_model_schema())
    schema.pop("$defs", None)
    co_agents = schema["properties"].pop("co_agents")
    waypoints = schema["properties"]["waypoints"]
    waypoints["items"] = {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
    waypoints["minItems"] = n
    waypoints["maxItems"] = n
    schema["required"] = list(ANSWER_FIELDS)
    schema["additionalProperties"] = False
    if ids:
        entry_waypoints = copy.deepcopy(waypoints)
        entry_waypoints["description"] = entry_waypoints["description"].replace(
            "the risky agent's", "this agent's"
        )
        entry_waypoints.pop("title", None)
        schema["properties"]["co_agents"] = {
            "description": co_agents["description"],
            "type": "array",
            "minItems": len(ids),
            "maxItems": len(ids),
            "items": {
                "type": "object",
                "properties": {
                    "agent_id": {
                        "description": "The agent's id as marked in the picture",
                        "type": "string",
                        "enum": ids,
                    },
                    "waypoints": entry_waypoints,
                },
                "required": ["agent_id", "waypoints"],
                "additionalProperties": False,
            },
        }
        schema["required"].append("co_agents")
    return schema


def validate_answer(answer: VlmAnswer, request: EditRequest) -> np.ndarray:
    """The answer's waypoints as an (N, 2) array in WORLD coordinates, or :class:`AnswerError`.

    Rejects a wrong waypoint count, a waypoint that is not a pair, non-finite numbers, and absurd
    geometry: a waypoint farther from the agent than it could drive at ``max_speed`` over the horizon
    plus 30 m, or one frame-to-frame step longer than ``3 * max_speed / fps + 2`` m. The limits are
    loose on purpose: post-processing makes a plausible answer feasible; these only catch garbage.
    """
    n = request.horizon
    waypoints = answer.waypoints
    if len(waypoints) != n:
        raise AnswerError(f"expected {n} waypoints (the horizon), got {len(waypoints)}")
    for i, pair in enumerate(waypoints):
        if len(pair) != 2:
            raise AnswerError(
                f"waypoint {i} has {len(pair)} values {pair}, expected a pair of 2 numbers "
                "[relative_x, relative_y]"
            )
    rel = np.asarray(waypoints, dtype=float)
    finite = np.isfinite(rel).all(axis=1)
    if not finite.all():
        i = int(np.argmin(finite))
        raise AnswerError(f"waypoint {i} is non-finite: {waypoints[i]}")
    spec = request.risky_spec
    fps = request.fps
    reach = spec.max_speed * (n - 1) / fps + 30.0
    distance = np.hypot(rel[:, 0], rel[:, 1])
    far = int(np.argmax(distance))
    if distance[far] > reach:
        raise AnswerError(
            f"waypoint {far} is {distance[far]:.1f} m from the agent, too far: more than {reach:.1f} m "
            f"(max_speed {spec.max_speed:g} m/s over {n - 1} frames at {fps:g} fps, + 30 m)"
        )
    if n > 1:
        steps = np.hypot(*np.diff(rel, axis=0).T)
        longest = int(np.argmax(steps))
        max_step = 3.0 * spec.max_speed / fps + 2.0
        if steps[longest] > max_step:
            raise AnswerError(
                f"step from waypoint {longest} to {longest + 1} is {steps[longest]:.1f} m, longer than "
                f"{max_step:.1f} m (3 x max_speed {spec.max_speed:g} m/s / {fps:g} fps + 2 m)"
            )
    return rel + np.array([request.risky.x, request.risky.y])


def validate_co_agents(answer: VlmAnswer, request: EditRequest) -> dict[str, np.ndarray | AnswerError]:
    """Per co-agent id of ``request`` (in its order): that agent's waypoints as an (N, 2) array in
    WORLD coordinates, or the :class:`AnswerError` that makes it fall back alone.

    An agent fails when the answer has no entry for it, more than one, an entry that could not be
    read, or waypoints that :func:`validate_answer` rejects on the agent's own view
    (:meth:`~proto.edit.EditRequest.agent_view`: its position, spec and the horizon). Entries for ids
    the request does not have are named in the reason of the agents left without one.
    """
    known = [co.agent_id for co in request.co_agents]
    by_id: dict[str, list[CoAgentAnswer]] = {}
    for entry in answer.co_agents:
        by_id.setdefault(entry.agent_id, []).append(entry)
    strangers = [agent_id for agent_id in by_id if agent_id not in known]
    results: dict[str, np.ndarray | AnswerError] = {}
    for agent_id in known:
        entries = by_id.get(agent_id, [])
        if not entries:
            got = f"; it has entries for {strangers}" if strangers else ""
            results[agent_id] = AnswerError(
                f"{agent_id}: the answer has no co_agents entry with agent_id {agent_id!r}{got} "
                f"(expected one per co-agent: {known})"
            )
        elif len(entries) > 1:
            results[agent_id] = AnswerError(
                f"{agent_id}: the answer has {len(entries)} co_agents entries for it, expected one"
            )
        elif entries[0].problem is not None:
            results[agent_id] = AnswerError(f"{agent_id}: its entry is malformed: {entries[0].problem}")
        else:
            view = request.agent_view(agent_id)
            as_answer = answer.model_copy(update={"waypoints": entries[0].waypoints, "co_agents": []})
            try:
                results[agent_id] = validate_answer(as_answer, view)
            except AnswerError as err:
                results[agent_id] = AnswerError(f"{agent_id}: {err}")
    return results


def answer_problems(answer: VlmAnswer, request: EditRequest) -> dict[str, str]:
    """Per agent id (``R1`` first) whose trajectory in ``answer`` is unusable, why; empty: all usable."""
    problems: dict[str, str] = {}
    try:
        validate_answer(answer, request)
    except AnswerError as err:
        problems[PRIMARY_AGENT_ID] = f"{PRIMARY_AGENT_ID}: {err}" if request.co_agents else str(err)
    for agent_id, result in validate_co_agents(answer, request).items():
        if isinstance(result, AnswerError):
            problems[agent_id] = str(result)
    return problems


def merge_answers(
    first: VlmAnswer | None, second: VlmAnswer | None, request: EditRequest
) -> VlmAnswer | None:
    """One answer from an answer and its repair: each agent's trajectory from ``second`` where it is
    usable there, else from ``first`` where it is usable there, else ``second``'s (or ``first``'s)
    unusable one, so that the pipeline falls that agent back with its reason. The analysis and risk
    fields are the latest answer's. ``None`` when no agent has a usable trajectory in either."""
    answers = [a for a in (second, first) if a is not None]
    if not answers:
        return None
    judged = [(a, answer_problems(a, request)) for a in answers]
    base = answers[0]
    if not judged[0][1]:
        return base

    def usable(agent_id: str) -> VlmAnswer | None:
        return next((a for a, problems in judged if agent_id not in problems), None)

    if all(usable(agent_id) is None for agent_id in request.agent_ids):
        return None
    waypoints = (usable(PRIMARY_AGENT_ID) or base).waypoints
    entries: list[CoAgentAnswer] = []
    for agent_id in request.agent_ids[1:]:
        source = usable(agent_id) or base
        entries += [e for e in source.co_agents if e.agent_id == agent_id][:1]
    return base.model_copy(update={"waypoints": waypoints, "co_agents": entries})
