"""Footprint gap, time-to-collision and avoidability against hand-computed cases."""

import math

import numpy as np
import pytest

from proto.threat_measure import (
    Footprints,
    avoidable_by_braking,
    braking_path,
    footprint_gap,
    headings_along,
    threat,
    time_to_collision,
)


def boxes(xy, heading, length=5.0, width=2.0):
    return Footprints.of(np.atleast_2d(xy), heading, length, width)


def test_gap_of_cars_in_a_row_is_bumper_to_bumper():
    # centres 8 m apart along x, 5 m long: 3 m between the bumpers (not 8 between the centres)
    assert footprint_gap(boxes([0, 0], 0.0), boxes([8, 0], 0.0))[0] == pytest.approx(3.0)


def test_gap_of_cars_side_by_side_is_door_to_door():
    # neighbouring lanes, 4 m apart: 2 m between the bodies
    assert footprint_gap(boxes([0, 0], 0.0), boxes([1.0, 4.0], 0.0))[0] == pytest.approx(2.0)


def test_gap_corner_to_corner():
    # B 7 m right and 4 m up: the nearest corners (2.5, 1) and (4.5, 3) are sqrt(8) apart
    assert footprint_gap(boxes([0, 0], 0.0), boxes([7.0, 4.0], 0.0))[0] == pytest.approx(math.sqrt(8.0))


def test_gap_of_a_rotated_car_uses_its_corner():
    # B turned 90 degrees (2 wide along x, 5 long along y), centred 5 m ahead: its side at x = 4,
    # A's front at x = 2.5: 1.5 m
    assert footprint_gap(boxes([0, 0], 0.0), boxes([5.0, 0.0], math.pi / 2))[0] == pytest.approx(1.5)
    # turned 45 degrees, centred 6 m ahead: its corner (-2.5, +1) in its own frame sits at
    # (6 - 3.5 / sqrt 2, -1.5 / sqrt 2), just right of A's side (y = -1): nearest A's corner (2.5, -1)
    corner = np.array([6.0 - 3.5 / math.sqrt(2), -1.5 / math.sqrt(2)])
    expected = math.hypot(*(corner - [2.5, -1.0]))
    gap = footprint_gap(boxes([0, 0], 0.0), boxes([6.0, 0.0], math.pi / 4))[0]
    assert gap == pytest.approx(expected, abs=1e-9)
    assert gap < 6.0 - 2.5 - 1.0  # closer than its half width would say


def test_overlapping_cars_have_zero_gap():
    assert footprint_gap(boxes([0, 0], 0.0), boxes([4.0, 1.0], 0.3))[0] == 0.0
    assert footprint_gap(boxes([0, 0], 0.0), boxes([0, 0], 1.0))[0] == 0.0  # one on top of the other


def test_ttc_of_a_car_closing_on_a_stopped_one():
    fps = 10.0
    t = np.arange(20) / fps
    # A at 10 m/s towards B standing 25 m ahead: 20 m between bumpers -> 2.0 s at frame 0
    a = Footprints.of(np.stack([10.0 * t, 0 * t], axis=1), 0.0)
    b = Footprints.of(np.tile([25.0, 0.0], (20, 1)), 0.0)
    ttc = time_to_collision(a, b, fps)
    assert ttc[0] == pytest.approx(2.0, abs=0.051)
    assert ttc[10] == pytest.approx(1.0, abs=0.051)  # 1 s later, 10 m gone
    assert threat(a.xy, a.heading, b.xy, b.heading, fps).conflict  # TTC under 1.5 s


def test_ttc_of_parallel_cars_is_infinite_and_no_conflict():
    fps = 10.0
    t = np.arange(20) / fps
    a = np.stack([8.0 * t, 0 * t], axis=1)
    b = np.stack([30.0 - 8.0 * t, 4.0 + 0 * t], axis=1)  # oncoming in the next lane
    measure = threat(a, 0.0, b, math.pi, fps)
    assert math.isinf(measure.min_ttc_s)
    assert measure.min_gap_m == pytest.approx(2.0)
    assert not measure.conflict


def test_ttc_of_a_crossing_car():
    fps = 10.0
    t = np.arange(10) / fps
    # A eastbound at 5 m/s from x = -20; B northbound at 5 m/s from y = -20: both centres at the
    # origin at 4 s; the boxes first touch when |x| = |y| = 3.5 - 2.5 ... solve: A's front-left
    # corner (x + 2.5, 1) meets B's front-left... sampled: first overlap at 3.5 / 5 s before 4 s = 3.3 s
    a = np.stack([-20.0 + 5.0 * t, 0 * t], axis=1)
    b = np.stack([0 * t, -20.0 + 5.0 * t], axis=1)
    ttc = time_to_collision(Footprints.of(a, 0.0), Footprints.of(b, math.pi / 2), fps)
    # overlap starts when A's front (x + 2.5) reaches B's left side (-1) and B's front (y + 2.5)
    # reaches A's right side (-1): both at x = y = -3.5, i.e. 16.5 m / 5 m/s = 3.3 s
    assert ttc[0] == pytest.approx(3.3, abs=0.051)


def test_headings_hold_while_standing():
    xy = np.array([[0, 0], [0, 0], [1, 0], [2, 0], [2, 0], [2, 0]], dtype=float)
    h = headings_along(xy, 1.0, fps=1.0)
    assert h[0] == pytest.approx(1.0)  # not moving yet: the initial heading
    assert h[1] == pytest.approx(0.0)  # moving east
    assert h[-1] == pytest.approx(0.0)  # stopped: held
    assert headings_along(np.zeros((3, 2)), 1.0, 10.0) == pytest.approx([1.0, 1.0, 1.0])


def test_braking_path_stops_where_v2_over_2a_says():
    path = np.stack([np.arange(0, 50.0), np.zeros(50)], axis=1)
    xy = braking_path(path, speed=10.0, deceleration=5.0, n=40, fps=10.0)
    assert xy[-1, 0] == pytest.approx(10.0)  # 10^2 / (2 * 5)
    assert xy[10, 0] == pytest.approx(10.0 * 1.0 - 2.5)


def test_avoidable_by_braking_depends_on_where_the_threat_is():
    fps = 10.0
    t = np.arange(40) / fps
    path = np.stack([8.0 * t, 0 * t], axis=1)
    # a car standing 20 m ahead: an ego at 8 m/s braking at 7 m/s^2 stops in 4.6 m
    standing = np.tile([20.0, 0.0], (40, 1))
    assert avoidable_by_braking(path, 0.0, 8.0, 7.0, standing, 0.0, fps)
    # a car driving at the ego in its lane: braking does not help
    head_on = np.stack([20.0 - 8.0 * t, 0 * t], axis=1)
    assert not avoidable_by_braking(path, 0.0, 8.0, 7.0, head_on, math.pi, fps)
