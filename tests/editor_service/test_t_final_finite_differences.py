"""T_final read from its positions alone keeps the motion limits: the scripted backend's seven
maneuvers on the synthetic road, and the town-a edits of ``make inspect`` seeds 1, 3, 5 and 7, edited
through the whole pipeline, differentiated here by finite differences (speed, course, curvature,
lateral acceleration ``v^2 kappa``, the steering the curvature implies), and its turning radius.

The turning radius is a car's where a car has one: at the rear axle. T_final's positions are the
car's centre, ``L/2`` ahead of the rear axle along the heading; the rear axle rolls along the heading
on a path no tighter than ``L / tan(steering limit)`` (7.3 m for the default car), and the centre
moves along ``heading + beta`` with ``tan(beta) = (L/2)`` times the rear path's curvature. So the
centre's path turns at ``2 sin(beta) / L`` (at most ``1 / MotionLimits.min_turn_radius``, 7.7 m)
plus ``beta' / v``: while the wheel turns at a crawl, the centre's path bends tighter than 7.7 m
(down to 2.6 m over these scenes) though the car itself turns no tighter than it can.

``data/inspect_town_a_requests.json`` holds the requests ``make inspect`` (``services.inspect``, the
scripted backend, 3 challenging episodes a seed) sent for seeds 1, 3, 5 and 7 of town-a. A pytest
run of this file with ``VILTA_REGENERATE_INSPECT=1`` records them again (minutes: it drives the
episodes).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from editor_service.pipeline import run_edit
from editor_service.postprocess import MOTION_LIMITS, bicycle_step, motion_limit_report
from proto.edit import EditRequest, EditResponse, VehicleSpec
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

INSPECT_FIXTURE = Path(__file__).parent / "data" / "inspect_town_a_requests.json"
INSPECT_SEEDS = (1, 3, 5, 7)


def record_inspect_requests() -> list[dict]:
    """The requests ``make inspect`` sends for :data:`INSPECT_SEEDS` of town-a (its defaults otherwise)."""
    from services.inspect import main as inspect

    requests: list[dict] = []
    for seed in INSPECT_SEEDS:
        with tempfile.TemporaryDirectory() as out:
            assert inspect(["--map", "town-a", "--seed", str(seed), "--out", out]) == 0
            for path in sorted(Path(out).glob("*.request.json")):
                requests.append(json.loads(path.read_text()))
    return requests


def inspect_requests() -> list[EditRequest]:
    if os.environ.get("VILTA_REGENERATE_INSPECT"):
        INSPECT_FIXTURE.write_text(json.dumps(record_inspect_requests(), separators=(",", ":")) + "\n")
    return [EditRequest.model_validate(r) for r in json.loads(INSPECT_FIXTURE.read_text())]


def edited(request: EditRequest) -> EditResponse:
    response = asyncio.run(run_edit(request, scripted)).response
    assert response.status == "edited", f"{request.request_id}: {response.reason}"
    return response


@dataclass(frozen=True)
class AxleReading:
    """The rear axle's path, ``L/2`` behind T_final's positions along its heading; per segment (N-1)
    or per pair of segments (N-2), over segments longer than :data:`MOVING_M`."""

    slip: np.ndarray
    """(moving segments,) [rad] the rear axle's direction of travel less its heading (0: it rolls)."""
    curvature: np.ndarray
    """(moving pairs,) [1/m] the rear axle's path's turn between two segments over the first's length."""


def read_rear_axle(xy: np.ndarray, heading: np.ndarray, wheelbase: float) -> AxleReading:
    rear = xy - 0.5 * wheelbase * np.c_[np.cos(heading), np.sin(heading)]
    seg = np.diff(rear, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    direction = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    slip = (direction - heading[:-1] + math.pi) % (2.0 * math.pi) - math.pi
    moving = (length[:-1] > MOVING_M) & (length[1:] > MOVING_M)
    return AxleReading(
        slip=slip[length > MOVING_M], curvature=np.diff(direction)[moving] / length[:-1][moving]
    )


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


def test_the_rear_axle_reading_measures_a_known_circle():
    """The bicycle (:func:`bicycle_step`, as the LQR rolls it out) at 0.3 rad and 7 m/s: its rear axle
    rolls along the heading on a circle of ``L / tan(0.3)``; read with the course for a heading, it slides."""
    states = [(0.0, 0.0, 0.0, 7.0)]
    for _ in range(40):
        states.append(bicycle_step(*states[-1], 0.3, 0.0, 1.0 / 15.0, 5.0))
    x, y, heading, _ = np.array(states).T
    reading = read_rear_axle(np.c_[x, y], heading, 5.0)
    assert np.abs(reading.slip).max() < 1e-4
    assert np.allclose(reading.curvature, math.tan(0.3) / 5.0, rtol=5e-3)  # chords of 0.47 m
    course = heading + math.atan(0.5 * math.tan(0.3))
    assert np.abs(read_rear_axle(np.c_[x, y], course, 5.0).slip).min() > 0.1


def test_the_inspect_scenes_are_edited_through_every_maneuver_they_met():
    """The fixture holds what ``make inspect`` met on those seeds: edits of several maneuvers."""
    requests = inspect_requests()
    assert len(requests) >= 8
    assert len({r.maneuver for r in requests}) >= 4
    assert {r.request_id.split("/")[0] for r in requests}  # recorded from the actors' encounters


def assert_a_cars_motion(request: EditRequest, response: EditResponse) -> None:
    """T_final keeps every limit read off its positions, and its rear axle rolls along its heading
    on a path no tighter than the car's steering allows (to :data:`TOLERANCE`)."""
    final, spec = response.t_final, request.risky_spec
    xy, heading = final.xy(), np.asarray(final.heading, dtype=float)
    over = violations(xy, request.fps, spec)
    assert not over, f"{request.request_id} ({request.maneuver}): {over} of the limits"
    axle = read_rear_axle(xy, heading, spec.wheelbase)
    assert np.abs(axle.slip).max(initial=0.0) < 1e-3, f"{request.request_id}: the rear axle slides"
    rear_radius = spec.wheelbase / math.tan(MOTION_LIMITS.steering_limit(spec))  # 7.3 m
    assert np.abs(axle.curvature).max(initial=0.0) <= (1.0 + TOLERANCE) / rear_radius, (
        f"{request.request_id} ({request.maneuver}): the rear axle turns at "
        f"{1.0 / np.abs(axle.curvature).max():.2f} m, under {rear_radius:.2f} m"
    )
    # The centre turns tighter than the car's minimum radius only by the slip angle's rate: where
    # the steering holds, its path is the bicycle's 2 sin(beta) / L, within 1 / min_turn_radius.
    reading = read_positions(xy, request.fps, spec.wheelbase)
    steering = motion_limit_report(final, spec=spec, tolerance=TOLERANCE).steering
    beta_rate = np.abs(np.diff(np.arctan(0.5 * np.tan(steering))))[:-1] * request.fps
    kappa_max = MOTION_LIMITS.max_curvature(spec)
    with np.errstate(divide="ignore", invalid="ignore"):
        held = (reading.curvature != 0.0) & (beta_rate / reading.speed[:-1] <= 0.01 * kappa_max)
    assert np.abs(reading.curvature[held]).max(initial=0.0) <= (1.0 + TOLERANCE) * kappa_max


@pytest.mark.parametrize(("mode", "maneuver"), MANEUVERS)
def test_t_final_on_the_synthetic_road_is_a_cars_motion(mode, maneuver):
    for _, _, seed, speed in (s for s in SCENES if s[:2] == (mode, maneuver)):
        request = make_request(mode, maneuver, seed=seed, agent_speed=speed)
        assert_a_cars_motion(request, edited(request))


def test_t_final_of_the_inspect_scenes_is_a_cars_motion():
    for request in inspect_requests():
        assert_a_cars_motion(request, edited(request))


def test_the_rear_axle_check_catches_a_path_smoothed_after_the_lqr():
    """T_final's positions smoothed after the LQR (its heading kept) no longer roll: the check fails."""
    request = make_request("adjacent_left", "cut_in_left", seed=0, agent_speed=6.0)
    response = edited(request)
    final = response.t_final
    xy = final.xy()
    kernel = np.ones(9) / 9.0
    smoothed = xy.copy()
    for axis in range(2):
        smoothed[4:-4, axis] = np.convolve(xy[:, axis], kernel, mode="valid")
    shifted = final.model_copy(update={"x": smoothed[:, 0].tolist(), "y": smoothed[:, 1].tolist()})
    with pytest.raises(AssertionError):
        assert_a_cars_motion(request, response.model_copy(update={"t_final": shifted}))
