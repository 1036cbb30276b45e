"""Trajectory post-processing (paper Sec. "Trajectory Post-processing"): T_edit -> T_B -> T_curve -> T_final.

The VLM's edited trajectory ``T_edit`` is a list of positions with no guarantee of being drivable.
Three stages, each switchable for the ablations (:class:`proto.edit.PostprocessStages`):

1. **B-spline smoothing** (:func:`bspline_smooth`): a cubic smoothing spline through ``T_edit``,
   parameterised by cumulative chord length and evaluated back at the frames' parameter values
   (smoothed over time, so that waypoint jitter along the path does not become speed noise): the
   frame count and the timing are kept. Frame 0 is pinned. -> ``T_B``.
2. **Sigmoid fusion** (:func:`sigmoid_fusion`): ``T_curve[i] = w_i T_base[i] + (1 - w_i) T_B[i]`` with
   ``w_i = 1 / (1 + exp(M (2i - N) / N))``, ``i = 0 .. N-1``: the rule-based ``T_base`` dominates the
   first frames (continuity with what the car is doing now), ``T_B`` the last ones.
3. **LQR tracking** (:func:`lqr_track`): a finite-horizon, time-varying LQR on highway-env's kinematic
   bicycle (:func:`bicycle_step`) with the steering angle as a fifth state and the steering *rate* as
   the input, drives ``T_curve`` from the agent's current state and records the result -> ``T_final``.
   Every step is held inside :class:`MotionLimits` (|steering|, |steering rate|, lateral acceleration
   ``v^2 kappa``) and the vehicle spec (acceleration, deceleration, speed), so ``T_final`` is a car's
   motion whatever the input; below ``MotionLimits.standstill_speed`` the wheels are held (a car
   that barely moves does not swing its wheels to fix a position error).
   With the stage off, ``T_final`` is ``T_curve`` with kinematics read off by finite differences
   (:func:`derive_kinematics`), unclipped: that is the w/o-PP ablation's point.

Mode ``generate`` (the w/o-VLE ablation) has no ``T_base`` to fuse with (the VLM never saw it, and
fusing would hand it back): :func:`postprocess` is called with ``t_base=None`` and runs B-spline + LQR,
``T_curve = T_B``. Continuity with the car's present motion, the fusion's purpose, then comes from the
LQR alone, which starts from the agent's state and is rate-limited.

:func:`motion_limit_report` tells which of those limits any trajectory touches (for analysis).

Conventions (as :mod:`proto.edit`): world frame, metres, radians from +x counter-clockwise, m/s. A
trajectory of N frames at ``fps``: frame 0 is the current state, frame k is k / fps seconds later.
Controls (``steering``, ``acceleration``) stored at frame k are those applied from frame k to k+1; the
last frame repeats the previous control. Headings are continuous (not wrapped), like highway-env's.

Pure numpy/scipy, no shared state, so it is safe to call from several threads at once (hence
``make_splprep``: the legacy ``splprep`` keeps a module-level work cache).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from editor_service.postprocess.bspline import RETIME_SIGMA_FRAMES, SMOOTHING_TOLERANCE_M, bspline_smooth
from editor_service.postprocess.fusion import sigmoid_fusion, sigmoid_weights
from editor_service.postprocess.limits import (
    LIMIT_NAMES,
    MOTION_LIMITS,
    LimitReport,
    MotionLimits,
    as_path,
    bicycle_step,
    derive_kinematics,
    motion_limit_report,
    steering_now,
)
from editor_service.postprocess.lqr import (
    LQR_MAX_ALONG_ERROR_M,
    LQR_MAX_POSITION_ERROR_M,
    LQR_Q,
    LQR_R,
    lqr_track,
)
from proto.edit import PostprocessStages, Trajectory, VehicleSpec, VehicleState

__all__ = [
    "LIMIT_NAMES",
    "LQR_MAX_ALONG_ERROR_M",
    "LQR_MAX_POSITION_ERROR_M",
    "LQR_Q",
    "LQR_R",
    "MOTION_LIMITS",
    "RETIME_SIGMA_FRAMES",
    "SMOOTHING_TOLERANCE_M",
    "LimitReport",
    "MotionLimits",
    "PostprocessResult",
    "bicycle_step",
    "bspline_smooth",
    "derive_kinematics",
    "lqr_track",
    "motion_limit_report",
    "postprocess",
    "sigmoid_fusion",
    "sigmoid_weights",
    "steering_now",
    "to_trajectory",
]


@dataclass(frozen=True)
class PostprocessResult:
    """Every intermediate, for the response, the store and the analysis figures."""

    t_b: np.ndarray
    """(N, 2) smoothed ``T_edit`` (``T_edit`` itself with the stage off)."""
    t_curve: np.ndarray
    """(N, 2) fused with ``T_base`` (``T_B`` with the stage off, or without a ``T_base``)."""
    t_final: dict[str, np.ndarray]
    """Length-N arrays ``x, y, heading, speed, steering, acceleration``."""


def postprocess(
    t_edit: np.ndarray,
    t_base: np.ndarray | None,
    start: VehicleState,
    spec: VehicleSpec,
    fps: float,
    stages: PostprocessStages,
    limits: MotionLimits = MOTION_LIMITS,
    initial_steering: float = 0.0,
) -> PostprocessResult:
    """Run the enabled stages on ``T_edit`` (N, 2), world frame, frame 0 = now.

    ``t_base=None`` (mode ``generate``: there is no ``T_base`` the trajectory may lean on) skips the
    fusion whatever ``stages`` says: ``T_curve = T_B``. ``limits`` and ``initial_steering`` (the
    car's steering now, e.g. :func:`steering_now` of its past) go to :func:`lqr_track`.

    Raises ``ValueError`` with a message on malformed input (shape, frame counts, non-finite values,
    fps): the caller answers with a fallback to ``T_base``.
    """
    edit = as_path(t_edit, "t_edit")
    base = None if t_base is None else as_path(t_base, "t_base")
    if base is not None and len(edit) != len(base):
        raise ValueError(f"t_edit has {len(edit)} frames but t_base has {len(base)}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive and finite, got {fps}")
    t_b = bspline_smooth(edit) if stages.bspline else edit.copy()
    fuse = stages.fusion and base is not None
    t_curve = sigmoid_fusion(base, t_b, stages.fusion_m) if fuse else t_b.copy()
    if stages.lqr:
        t_final = lqr_track(t_curve, start, spec, fps, limits=limits, initial_steering=initial_steering)
    else:
        t_final = derive_kinematics(t_curve, fps, wheelbase=spec.wheelbase, initial_heading=start.heading)
    return PostprocessResult(t_b=t_b, t_curve=t_curve, t_final=t_final)


def to_trajectory(arrays: dict[str, np.ndarray], fps: float) -> Trajectory:
    """The wire form of a ``t_final``-style dict (``x``, ``y`` required; other fields if present)."""
    fields = ("x", "y", "heading", "speed", "steering", "acceleration")
    return Trajectory(
        fps=fps, **{name: np.asarray(arrays[name], dtype=float).tolist() for name in fields if name in arrays}
    )
