"""The edit pipeline turns every failure into a fallback with a reason, never an exception."""

import asyncio
import math

import numpy as np
import pytest

from editor_service.answer import VlmAnswer
from editor_service.backends import BackendError
from editor_service.pipeline import run_edit
from editor_service.postprocess import motion_limit_report
from proto.edit import EditRequest


def _request(**changes) -> EditRequest:
    data = EditRequest.model_json_schema()["examples"][0]
    n = 12
    xs = [30.0 + 0.4 * k for k in range(n)]
    data = data | {
        "horizon": n,
        "t_base": {"fps": 15.0, "x": xs, "y": [-2.0] * n},
    }
    return EditRequest.model_validate(data | changes)


class Canned:
    """A backend that answers what it is told to (or raises it)."""

    name = "canned"

    def __init__(self, answer, can_generate: bool = True) -> None:
        self.answer = answer
        self.can_generate = can_generate

    async def edit(self, request: EditRequest) -> VlmAnswer:
        if isinstance(self.answer, BaseException):
            raise self.answer
        return self.answer


def _answer(waypoints) -> VlmAnswer:
    return VlmAnswer(
        risk_level="High",
        risk_category="sudden_brake",
        is_intersection=False,
        analysis="test",
        waypoints=waypoints,
    )


def _run(backend, request=None):
    return asyncio.run(run_edit(request or _request(), backend)).response


def test_a_good_answer_is_edited_and_post_processed():
    waypoints = [[0.3 * k, 0.0] for k in range(12)]  # braking: shorter steps than T_base's 0.4 m
    response = _run(Canned(_answer(waypoints)))
    assert response.status == "edited" and response.reason is None
    assert len(response.t_final) == 12 and response.t_final.speed is not None
    assert response.t_edit.x[0] == pytest.approx(30.0)  # relative waypoints -> world frame
    assert response.t_final.x[0] == pytest.approx(30.0)
    assert {"backend", "postprocess", "total"} <= set(response.timings_ms)


@pytest.mark.parametrize(
    ("backend", "reason"),
    [
        (Canned(_answer([[0.0, 0.0]] * 5)), "invalid answer"),
        (Canned(_answer([[0.0, 0.0]] * 11 + [[5000.0, 0.0]])), "invalid answer"),
        (Canned(BackendError("quota exhausted")), "backend: quota exhausted"),
        (Canned(ZeroDivisionError("boom")), "ZeroDivisionError"),
    ],
)
def test_failures_fall_back_to_t_base_with_a_reason(backend, reason):
    request = _request()
    response = _run(backend, request)
    assert response.status == "fallback" and reason in response.reason
    assert np.allclose(response.t_final.x, request.t_base.x)
    assert response.backend == "canned"


def test_generate_on_a_backend_that_cannot_is_a_fallback_naming_the_mode():
    response = _run(Canned(_answer([[0, 0]] * 12), can_generate=False), _request(mode="generate"))
    assert response.status == "fallback" and "cannot generate" in response.reason


def test_the_lqr_starts_from_the_steering_the_past_shows():
    """The risky car is turning now (its past's heading grows at 6 m/s): T_final starts with that
    steering, not with the wheels snapped straight (which would be an impossible steering rate)."""
    fps, speed, steering = 15.0, 6.0, 0.2
    yaw_rate = speed * math.sin(math.atan(0.5 * math.tan(steering))) / 2.5  # highway-env's bicycle, 5 m
    past = {
        "fps": fps,
        "x": [29.2, 29.6, 30.0],
        "y": [-2.0, -2.0, -2.0],
        "heading": [-2 * yaw_rate / fps, -yaw_rate / fps, 0.0],
        "speed": [speed] * 3,
    }
    waypoints = [[0.4 * k, 0.0] for k in range(12)]
    response = _run(Canned(_answer(waypoints)), _request(risky_past=past))
    assert response.t_final.steering[0] == pytest.approx(steering, abs=1e-6)


def test_generate_mode_is_b_spline_and_lqr_without_fusion():
    waypoints = [[0.4 * k, 0.05 * k * k] for k in range(12)]  # away from T_base's straight line
    outcome = asyncio.run(run_edit(_request(mode="generate"), Canned(_answer(waypoints))))
    assert outcome.response.status == "edited"
    assert np.array_equal(outcome.stages.t_curve, outcome.stages.t_b)
    edit = asyncio.run(run_edit(_request(), Canned(_answer(waypoints))))
    assert not np.allclose(edit.stages.t_curve, edit.stages.t_b)  # edit mode fuses with T_base


def test_a_fallback_drives_t_base_within_the_motion_limits():
    """A kinked T_base (it zig-zags 1 m from frame to frame) is driven by the LQR on a fallback; with
    the LQR off (w/o PP) it is replayed as it is."""
    n = 12
    kinked = {"fps": 15.0, "x": [30.0 + 0.4 * k for k in range(n)], "y": [-2.0 + (k % 2) for k in range(n)]}
    backend = Canned(BackendError("down"))
    response = _run(backend, _request(t_base=kinked))
    assert response.status == "fallback"
    report = motion_limit_report(response.t_final, initial_steering=0.0)
    assert not report.exceeds_any, report.peaks
    replayed = _run(backend, _request(t_base=kinked, postprocess={"lqr": False}))
    assert replayed.t_final.y == pytest.approx(kinked["y"])
    assert motion_limit_report(replayed.t_final, initial_steering=0.0).exceeds_any
