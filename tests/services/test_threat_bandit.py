"""Learned threat selection's bandit, without a bus: it concentrates on what the ego fails at and
keeps every threat at its floor."""

from __future__ import annotations

import numpy as np
import pytest

from services.threat_bandit import MIN_FLOOR, THREAT_KEYS, ThreatBandit

CONCENTRATES_WITHIN = 50
"""Encounters after which the bandit puts at least :data:`CONCENTRATED` on the one failing threat."""
CONCENTRATED = 0.6
"""The most it can put on one threat is 1 - 6 x 0.05 = 0.70."""


def test_the_seven_threats_of_the_table_start_uniform() -> None:
    bandit = ThreatBandit()
    assert len(THREAT_KEYS) == 7 and len({k.split(".")[1] for k in THREAT_KEYS}) == 7
    assert list(bandit.probabilities().values()) == pytest.approx([1 / 7] * 7)


@pytest.mark.parametrize("seed", range(5))
def test_a_synthetic_ego_that_fails_at_one_threat_draws_it_and_no_other_falls_below_the_floor(
    seed: int,
) -> None:
    rng = np.random.default_rng(seed)
    target = THREAT_KEYS[seed % len(THREAT_KEYS)]
    bandit = ThreatBandit()
    lowest = 1.0
    for _ in range(CONCENTRATES_WITHIN):
        threat, _ = bandit.draw(rng)[0]
        bandit.update(threat, failure=threat == target)  # the ego fails there and only there
        p = bandit.probabilities()
        lowest = min(lowest, *(v for k, v in p.items() if k != target))
        assert sum(p.values()) == pytest.approx(1.0)
    p = bandit.probabilities()
    assert p[target] >= CONCENTRATED, p
    assert lowest >= MIN_FLOOR - 1e-12
    # and it is that threat the draws now go to
    firsts = [bandit.draw(rng)[0][0] for _ in range(400)]
    assert firsts.count(target) / len(firsts) >= CONCENTRATED - 0.08


def test_a_draw_orders_every_threat_once_by_the_probabilities() -> None:
    bandit = ThreatBandit()
    for _ in range(20):
        bandit.update(THREAT_KEYS[0], failure=True)
    order = bandit.draw(np.random.default_rng(0))
    assert sorted(k for k, _ in order) == sorted(THREAT_KEYS)
    assert dict(order) == pytest.approx(bandit.probabilities())


def test_a_draw_as_the_episode_spec_carries_it() -> None:
    bandit = ThreatBandit()
    pairs, threats = bandit.draw(np.random.default_rng(3)), bandit.draw_threats(np.random.default_rng(3))
    assert [(t.key, t.probability) for t in threats] == pairs


def test_old_encounters_count_less_so_a_threat_the_ego_has_learnt_loses_its_weight() -> None:
    bandit = ThreatBandit()
    target = THREAT_KEYS[2]
    for _ in range(60):
        bandit.update(target, failure=True)
    high = bandit.probabilities()[target]
    for _ in range(60):
        bandit.update(target, failure=False)  # the ego now comes through it
    assert bandit.probabilities()[target] < high
    assert bandit.probabilities()[target] < 1 / 7 + 0.05


def test_the_state_round_trips_and_a_mismatched_state_is_refused() -> None:
    bandit = ThreatBandit()
    for k, threat in enumerate(THREAT_KEYS * 3):
        bandit.update(threat, failure=k % 3 == 0)
    copy = ThreatBandit()
    copy.load_state_dict(bandit.state_dict())
    assert copy.probabilities() == bandit.probabilities() and copy.updates == bandit.updates
    with pytest.raises(ValueError, match="this bandit has"):
        ThreatBandit(THREAT_KEYS[:3], floor=0.1).load_state_dict(bandit.state_dict())


def test_bad_settings_and_unknown_threats_are_refused_naming_what_is_allowed() -> None:
    with pytest.raises(ValueError, match=r"0\.05 <= floor"):
        ThreatBandit(floor=0.01)
    with pytest.raises(ValueError, match=r"0\.05 <= floor"):
        ThreatBandit(floor=0.2)  # 7 x 0.2 > 1
    with pytest.raises(ValueError, match="temperature"):
        ThreatBandit(temperature=0.0)
    with pytest.raises(ValueError, match="allowed: \\["):
        ThreatBandit().update("same_ahead.u_turn", failure=True)
