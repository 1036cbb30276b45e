"""The ``cat`` baseline: CAT's resampling pick, executed by the LQR alone (configs/cat.yaml).

Replayed as they are, the picks are not all a car's motion (a CTRV candidate turns from frame 0, a
lane polyline has corners); through the LQR they keep every motion limit and stay close to the pick.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from editor_service.backends.resample import ResampleBackend
from editor_service.pipeline import run_edit
from editor_service.postprocess import motion_limit_report
from proto.edit import PostprocessStages
from proto.runconfig import load_run_config
from tests.editor_service.test_backends import MANEUVERS, make_request


def cat_stages() -> PostprocessStages:
    env = load_run_config("cat").env
    return PostprocessStages(
        bspline=env["postprocess_bspline"], fusion=env["postprocess_fusion"], lqr=env["postprocess_lqr"]
    )


def test_the_cat_config_runs_the_resample_backend_with_the_lqr_only():
    config = load_run_config("cat")
    assert config.editor["backend"] == "resample"
    assert cat_stages() == PostprocessStages(bspline=False, fusion=False, lqr=True)


def test_cat_x2_is_cat_at_vilta_x2s_ratio_and_nothing_else_differs():
    cat, cat_x2, vilta_x2 = (load_run_config(n) for n in ("cat", "cat-x2", "vilta-x2"))
    assert cat_x2.scheduler["ratio"] == vilta_x2.scheduler["ratio"] == 2
    assert cat.scheduler["ratio"] == 8
    assert (cat_x2.env, cat_x2.editor, cat_x2.learner) == (cat.env, cat.editor, cat.learner)
    assert {k: v for k, v in cat_x2.scheduler.items() if k != "ratio"} == {
        k: v for k, v in cat.scheduler.items() if k != "ratio"
    }


@pytest.mark.parametrize(("relative_mode", "maneuver"), MANEUVERS)
@pytest.mark.parametrize("speed", [2.0, 6.0, 12.0])
def test_the_pick_is_driven_within_the_limits_and_close_to_itself(relative_mode, maneuver, speed):
    request = make_request(relative_mode, maneuver, agent_speed=speed)
    request = request.model_copy(update={"postprocess": cat_stages()})
    outcome = asyncio.run(run_edit(request, ResampleBackend()))
    assert outcome.response.status == "edited", outcome.response.reason
    pick = outcome.t_edit
    assert np.array_equal(outcome.stages.t_curve, pick)  # neither smoothed nor fused
    final = outcome.response.t_final
    report = motion_limit_report(final, spec=request.risky_spec, initial_steering=0.0)
    assert not report.exceeds_any, report.peaks
    deviation = np.hypot(np.asarray(final.x) - pick[:, 0], np.asarray(final.y) - pick[:, 1])
    assert deviation.max() < 1.5, deviation.max()


@pytest.mark.parametrize("speed", [1.0, 3.0, 6.0])
def test_ctrv_candidates_turn_no_tighter_than_the_steering_limit(speed):
    """A slow car cannot pivot: its CTRV candidates' curvature stays within the 0.6 rad steering's."""
    request = make_request("same_ahead", agent_speed=speed)
    found = ResampleBackend().candidates(request)
    ctrv = np.array([label.startswith("CTRV") for label in found.labels])
    xy = found.xy[ctrv]
    seg = np.diff(xy, axis=1)
    length = np.hypot(seg[..., 0], seg[..., 1])
    turn = np.abs(np.diff(np.unwrap(np.arctan2(seg[..., 1], seg[..., 0]), axis=1), axis=1))
    moving = (length[:, 1:] > 0.05) & (length[:, :-1] > 0.05)  # finite differences of a crawl are noise
    curvature = np.where(moving, turn / np.maximum(length[:, 1:], 1e-9), 0.0)
    kappa_max = 2.0 * np.sin(np.arctan(0.5 * np.tan(0.6))) / request.risky_spec.wheelbase
    assert curvature.max() <= kappa_max * 1.1
