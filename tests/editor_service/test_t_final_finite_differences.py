"""T_final read from its positions alone keeps the motion limits: the scripted backend's seven
maneuvers, edited through the whole pipeline, differentiated here by finite differences (speed,
course, curvature, lateral acceleration ``v^2 kappa``, the steering the curvature implies)."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass

import numpy as np
import pytest

from editor_service.pipeline import run_edit
from editor_service.postprocess import MOTION_LIMITS, motion_limit_report
from proto.edit import VehicleSpec
from tests.editor_service.test_backends import MANEUVERS, make_request, scripted

TOLERANCE = 0.01
"""Relative slack on every limit: what the finite differences of a float path add, not more."""

MOVING_M = 1e-3
"""A segment shorter than this (under 1.5 cm/s at 15 fps) has no direction worth reading."""


@dataclass(frozen=True)
class PositionReading:
    """A path's kinematics from its positions only; per segment (N-1) or per pair of segments (N-2)."""

    speed: np.ndarray
    """(N-1,) [m/s] segment length times fps."""
    acceleration: np.ndarray
    """(N-2,) [m/s^2] the speed's change per second."""
    curvature: np.ndarray
    """(N-2,) [1/m] the course's turn between two segments over the first one's length (0 where
    either segment is a stop)."""
    lateral_acceleration: np.ndarray
    """(N-2,) [m/s^2] ``v^2 kappa``."""
    steering: np.ndarray
    """(N-2,) [rad] the bicycle's steering for that curvature: ``atan(2 tan(asin(kappa L / 2)))``
    (``pi/2`` where no steering reaches it)."""


def read_positions(xy: np.ndarray, fps: float, wheelbase: float) -> PositionReading:
    seg = np.diff(xy, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    course = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    moving = (length[:-1] > MOVING_M) & (length[1:] > MOVING_M)
    turn = np.where(moving, np.diff(course), 0.0)
    curvature = np.divide(turn, length[:-1], out=np.zeros_like(turn), where=moving)
    speed = length * fps
    sin_beta = np.clip(curvature * wheelbase / 2.0, -1.0, 1.0)
    return PositionReading(
        speed=speed,
        acceleration=np.diff(speed) * fps,
        curvature=curvature,
        lateral_acceleration=speed[:-1] ** 2 * curvature,
        steering=np.arctan(2.0 * np.tan(np.arcsin(sin_beta))),
    )


def violations(xy: np.ndarray, fps: float, spec: VehicleSpec) -> dict[str, float]:
    """Each limit's worst value over the limit, as a share of it, where that is beyond ``TOLERANCE``."""
    reading = read_positions(xy, fps, spec.wheelbase)
    limits = MOTION_LIMITS
    worst = {
        "lat_acc": np.abs(reading.lateral_acceleration).max() / limits.max_lateral_acceleration,
        "acc": reading.acceleration.max(initial=0.0) / spec.max_acceleration,
        "dec": -reading.acceleration.min(initial=0.0) / spec.max_deceleration,
        "speed": reading.speed.max() / spec.max_speed,
    }
    return {name: round(float(share), 3) for name, share in worst.items() if share > 1.0 + TOLERANCE}


SCENES = [
    (mode, maneuver, seed, speed)
    for mode, maneuver in MANEUVERS
    for seed in range(6)
    for speed in (3.0, 6.0, 10.0, 14.0)
]
"""Every (relative mode, maneuver) of the adversary, six planner seeds, four agent speeds."""


def test_the_finite_difference_reading_measures_a_known_circle():
    """A 10 m circle at 7 m/s: curvature 0.1 /m, 4.9 m/s^2, steering atan(2 tan(asin(0.25))) on 5 m."""
    angle = 0.7 * np.arange(40) / 15.0
    reading = read_positions(np.c_[10.0 * np.sin(angle), 10.0 * (1.0 - np.cos(angle))], 15.0, 5.0)
    assert np.allclose(reading.curvature, 0.1, rtol=1e-3)
    assert np.allclose(reading.lateral_acceleration, 4.9, rtol=1e-3)
    assert np.allclose(reading.steering, math.atan(2.0 * math.tan(math.asin(0.25))), rtol=1e-3)
    assert violations(np.c_[10.0 * np.sin(2 * angle), 10.0 * (1.0 - np.cos(2 * angle))], 15.0, VehicleSpec())


@pytest.mark.parametrize(("mode", "maneuver"), MANEUVERS)
def test_t_final_read_from_its_positions_keeps_every_limit(mode, maneuver):
    """Positions alone: speed, acceleration and lateral acceleration, to :data:`TOLERANCE`.

    The steering and its rate are checked on the steering read back from T_final's heading (the
    report's), not on the steering the positions' curvature implies: that curvature is the course's,
    which also carries the slip angle's rate over the speed (``kappa = 2 sin(beta) / L + beta' / v``),
    so at a crawl it turns tighter than full steering's radius while the wheels stay within it, and its
    steering changes by second differences of the real one. The report's lateral acceleration is the
    positions' own."""
    for _, _, seed, speed in (s for s in SCENES if s[:2] == (mode, maneuver)):
        request = make_request(mode, maneuver, seed=seed, agent_speed=speed)
        response = asyncio.run(run_edit(request, scripted)).response
        assert response.status == "edited", response.reason
        xy, spec = response.t_final.xy(), request.risky_spec
        over = violations(xy, request.fps, spec)
        assert not over, f"seed {seed}, {speed} m/s: {over} of the limits"
        report = motion_limit_report(response.t_final, spec=spec, tolerance=TOLERANCE)
        assert report.peaks["max_abs_steer"] <= MOTION_LIMITS.steering_limit(spec) * (1.0 + TOLERANCE)
        assert report.peaks["max_abs_steer_rate"] <= MOTION_LIMITS.max_steering_rate * (1.0 + TOLERANCE)
        reading = read_positions(xy, request.fps, spec.wheelbase)
        moving = reading.curvature != 0.0
        np.testing.assert_allclose(
            report.lateral_acceleration[:-1][moving], reading.lateral_acceleration[moving], atol=1e-6
        )
