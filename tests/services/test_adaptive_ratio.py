"""The adaptive ratio's controller on synthetic outcome streams: it rises, holds and falls as its
docstring says, and stays within x1..x16."""

from __future__ import annotations

import itertools

import pytest

from services.adaptive_ratio import RatioController


def feed(controller: RatioController, episodes: int, rc: float, crash: float) -> list[int]:
    """``episodes`` episodes at the controller's current share (1 challenging per R normal), normal
    ones at route completion ``rc`` and challenging ones crashing at rate ``crash`` (every
    round(1 / crash)-th); the ratio after each episode."""
    ratios, challenging = [], 0
    for k in range(episodes):
        if k % (controller.ratio + 1) == controller.ratio:
            challenging += 1
            crashed = crash > 0 and challenging % max(1, round(1 / crash)) == 0
            controller.observe("challenging", 0.3, crashed)
        else:
            controller.observe("normal", rc, False)
        ratios.append(controller.ratio)
    return ratios


def small(ratio: int) -> RatioController:
    return RatioController(ratio, window=10, min_challenging=4, decide_every=5)


def test_it_raises_the_challenging_share_while_normal_driving_holds_and_challenging_still_crashes() -> None:
    controller = small(8)
    ratios = feed(controller, 400, rc=0.9, crash=0.5)
    assert ratios[0] == 8 and ratios[-1] == 1  # x8 -> x4 -> x2 -> x1, never under the bound
    assert all(b <= a for a, b in itertools.pairwise(ratios))
    assert min(ratios) == 1
    assert controller.decisions["raise_share"] >= 3


def test_it_holds_once_the_ego_no_longer_crashes_in_challenging_traffic() -> None:
    controller = small(4)
    ratios = feed(controller, 300, rc=0.9, crash=0.1)  # under the 0.2 target
    assert set(ratios) == {4}
    assert controller.decisions["hold"] > 0 and controller.decisions["raise_share"] == 0


def test_it_lowers_the_share_when_normal_route_completion_falls_and_stops_at_x16() -> None:
    controller = small(2)
    feed(controller, 60, rc=0.9, crash=0.5)  # a running best of 0.9 (and the share up)
    start = controller.ratio
    ratios = feed(controller, 2000, rc=0.6, crash=0.5)  # 0.3 under the best: beyond the margin
    assert ratios[-1] == 16 and max(ratios) == 16 and min(ratios) >= start
    assert controller.decisions["lower_share"] >= 4


def test_within_the_margin_route_completion_counts_as_holding() -> None:
    controller = small(8)
    feed(controller, 60, rc=0.9, crash=0.5)
    before = controller.ratio
    feed(controller, 60, rc=0.85, crash=0.5)  # 0.05 under the best, margin 0.10: still raises
    assert controller.ratio <= before and controller.decisions["lower_share"] == 0


def test_no_decision_before_it_has_read_enough_episodes() -> None:
    controller = small(4)
    assert feed(controller, 9, rc=0.1, crash=1.0) == [4] * 9


def test_bounds_clamp_the_start_and_outside_settings_and_bad_bounds_are_refused() -> None:
    assert RatioController(0).ratio == 1 and RatioController(40).ratio == 16
    controller = RatioController(2)
    controller.set_ratio(100)
    assert controller.ratio == 16
    with pytest.raises(ValueError, match="1 <= min <= max"):
        RatioController(2, ratio_min=4, ratio_max=2)
    with pytest.raises(ValueError, match="must both lie in"):
        RatioController(2, crash_target=1.5)


def test_the_state_round_trips() -> None:
    controller = small(8)
    feed(controller, 97, rc=0.8, crash=0.5)
    copy = small(2)
    copy.load_state_dict(controller.state_dict())
    assert copy.state_dict() == controller.state_dict()
    assert feed(copy, 50, rc=0.8, crash=0.5) == feed(controller, 50, rc=0.8, crash=0.5)
