"""The VLM's answer (the paper's JSON object) and the checks that decide whether it can be used.

The model is deliberately tolerant (extra keys ignored, NaN/inf accepted when parsing) so that
:func:`validate_answer` is the one place that judges an answer and says *why* it is unusable; that
reason becomes the ``fallback`` response's ``reason``. What we *ask* the VLM for is strict:
:func:`answer_json_schema` sends exact waypoint counts and forbids extra keys.
"""

from __future__ import annotations

import copy
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from proto.edit import EditRequest


class AnswerError(ValueError):
    """An answer that cannot be used; the message names the problem (it is the fallback reason)."""


class VlmAnswer(BaseModel):
    """One answer: the scene analysis and N waypoints relative to the risky agent's current position."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=True)

    risk_level: Literal["High", "Medium", "Low"] = Field(description="How dangerous the edited scene is")
    risk_category: str = Field(description="The hazardous maneuver performed, e.g. 'sudden_brake'")
    is_intersection: bool = Field(description="Whether the ego vehicle is at an intersection")
    analysis: str = Field(description="One paragraph of reasoning about the scene and the edit")
    waypoints: list[list[float]] = Field(
        description=(
            "N [relative_x, relative_y] pairs in metres (world frame: x east, y north), relative to "
            "the risky agent's current position, one per frame at the simulation fps; the first is "
            "[0.0, 0.0]; three decimals"
        )
    )


def answer_json_schema(n: int) -> dict[str, Any]:
    """The JSON schema a backend sends as the response schema: exactly ``n`` waypoint pairs, no extras.

    Self-contained (no ``$ref``), every field required, properties in the paper's order (analysis
    before waypoints, so that a model reasons before it writes numbers).
    """
    if n < 1:
        raise ValueError(f"the waypoint count must be positive, got {n}")
    schema = copy.deepcopy(VlmAnswer.model_json_schema())
    waypoints = schema["properties"]["waypoints"]
    waypoints["items"] = {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
    waypoints["minItems"] = n
    waypoints["maxItems"] = n
    schema["required"] = list(VlmAnswer.model_fields)
    schema["additionalProperties"] = False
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
