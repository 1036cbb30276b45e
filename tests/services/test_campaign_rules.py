"""The campaign's rules decide as docs/experiments.md writes them: the budget B from the budget
study's checkpoints, and the sequential rule's extra seeds."""

from __future__ import annotations

import pytest

from services.campaign_rules import (
    BUDGET_CEILING,
    Checkpoint,
    campaign_budget,
    difference,
    more_seeds_needed,
    provisional_markdown,
    seeds_wanted,
    sequential_decisions,
    sequential_markdown,
)

SPREAD = {"RC": 0.05, "arrived": 0.1, "AS": 1.0}


def _curve(*values: tuple[float, float, float]) -> list[Checkpoint]:
    return [
        Checkpoint(50_000 * (i + 1), {"RC": rc, "arrived": arr, "AS": speed})
        for i, (rc, arr, speed) in enumerate(values)
    ]


def test_the_budget_is_the_first_flat_checkpoint_from_200k() -> None:
    # still rising to 150k, flat (within the spread) from 200k on
    points = _curve(
        (0.4, 0.2, 6), (0.6, 0.4, 10), (0.8, 0.6, 14), (0.85, 0.7, 15), (0.88, 0.75, 15.5), (0.86, 0.7, 15.8)
    )
    budget, why = campaign_budget(points, SPREAD)
    assert budget == 200_000
    assert "flat from 200,000" in why


def test_flat_before_200k_still_gives_200k() -> None:
    points = _curve(*[(0.9, 0.8, 15)] * 6)
    assert campaign_budget(points, SPREAD)[0] == 200_000


def test_a_later_gain_beyond_the_spread_moves_the_budget_on() -> None:
    # 200k is not flat: speed gains 3 km/h by 300k; 250k is flat against 300k
    points = _curve(
        (0.4, 0.2, 6), (0.6, 0.4, 10), (0.8, 0.6, 12), (0.85, 0.7, 13), (0.86, 0.7, 15.5), (0.87, 0.72, 16)
    )
    assert campaign_budget(points, SPREAD)[0] == 250_000


def test_nothing_flat_by_300k_gives_300k_and_says_so() -> None:
    points = _curve((0.1, 0, 2), (0.2, 0.1, 4), (0.3, 0.2, 6), (0.4, 0.3, 8), (0.5, 0.4, 10), (0.6, 0.5, 12))
    budget, why = campaign_budget(points, SPREAD)
    assert budget == BUDGET_CEILING
    assert "nothing flattened" in why


def test_the_budget_rule_needs_every_measures_spread() -> None:
    with pytest.raises(ValueError, match="arrived"):
        campaign_budget(_curve((0.5, 0.5, 10)), {"RC": 0.1, "AS": 1.0})


def test_close_pairs_get_two_more_seeds_and_clear_ones_do_not() -> None:
    close = more_seeds_needed([1.0, 1.2, 0.9], [1.1, 1.0, 1.3])
    assert close.more_seeds and close.ratio < 2
    clear = more_seeds_needed([0.6, 0.65, 0.7], [1.2, 1.25, 1.3])
    assert not clear.more_seeds and clear.ratio >= 2
    assert clear.delta == pytest.approx(-0.6)


def test_the_sequential_rule_applies_once_and_needs_three_seeds() -> None:
    after = more_seeds_needed([1.0, 1.2, 0.9, 1.1, 1.0], [1.1, 1.0, 1.3, 1.2, 1.0])
    assert not after.more_seeds and "final" in after.reason
    with pytest.raises(ValueError, match="3 seeds"):
        more_seeds_needed([1.0, 1.1], [1.0, 1.2])


def test_the_budget_section_waits_for_the_whole_curve_then_names_b() -> None:
    from services.campaign_rules import SAC_100K_SPREAD, budget_markdown

    rising = _curve((0.4, 0.2, 6), (0.6, 0.4, 10), (0.8, 0.6, 14), (0.85, 0.7, 15), (0.86, 0.72, 15.2))
    waiting = budget_markdown(rising)
    assert "**B is not decided yet**: the curve reaches 250,000 of 300,000 env steps" in waiting
    assert "| 200,000 | 0.85 | 0.70 | 15.00 | +0.01 | +0.02 | +0.20 |" in waiting
    assert "| 250,000 | 0.86 | 0.72 | 15.20 | — | — | — |" in waiting
    assert f"RC {SAC_100K_SPREAD['RC']:g}, arrived {SAC_100K_SPREAD['arrived']:g}" in waiting
    whole = budget_markdown([*rising, Checkpoint(300_000, {"RC": 0.87, "arrived": 0.72, "AS": 15.3})])
    assert "**B = 200,000 env steps**: flat from 200,000 env steps" in whole
    still_rising = budget_markdown([*rising, Checkpoint(300_000, {"RC": 0.95, "arrived": 0.72, "AS": 15.3})])
    assert f"**B = {BUDGET_CEILING:,} env steps**: nothing flattened" in still_rising


def test_the_campaign_pairs_send_on_only_the_close_ones_and_read_their_first_three_seeds() -> None:
    """VILTA against CAT close, the adaptive adversary clear of both: seeds 3 and 4 of the close pair
    only; seeds added later do not change the decision, and the section reads them at 5."""
    totals = {"sac": [1.6, 1.5, 1.7], "vilta-x2": [1.0, 1.2, 0.9], "cat-x2": [1.1, 1.0, 1.3]}
    totals["vilta-auto"] = [0.3, 0.35, 0.4]
    decisions = sequential_decisions(totals)
    assert list(decisions) == [("vilta-x2", "cat-x2"), ("vilta-auto", "vilta-x2"), ("vilta-auto", "cat-x2")]
    assert [d.more_seeds for d in decisions.values()] == [True, False, False]
    assert seeds_wanted(decisions) == ["vilta-x2", "cat-x2"]
    assert "| vilta-x2 against cat-x2 | -0.100 |" in sequential_markdown(decisions, totals)
    assert "3 of 5 seeds so far" in sequential_markdown(decisions, totals)
    totals["vilta-x2"] += [0.5, 0.5]  # seeds 3 and 4 added
    totals["cat-x2"] += [1.2, 1.1]
    assert sequential_decisions(totals) == decisions
    final = more_seeds_needed(totals["vilta-x2"], totals["cat-x2"])
    assert f"Δ {final.delta:+.3f}, spread {final.spread:.3f}" in sequential_markdown(decisions, totals)


def test_the_sequential_rule_waits_for_three_seeds_of_both() -> None:
    assert sequential_decisions({"vilta-x2": [1.0, 1.2, 0.9], "cat-x2": [1.1, 1.0]}) == {}
    assert seeds_wanted({}) == []


def test_pairs_short_of_three_seeds_are_shown_provisionally_and_leave_when_read() -> None:
    """Two seeds of both: the difference at those seeds, marked not read; a pair with one seed of a
    side is left out; once both have 3 seeds the pair is the rule's and leaves the provisional table."""
    totals = {"vilta-x2": [1.31, 1.38], "cat-x2": [1.43, 1.37], "vilta-auto": [1.31]}
    section = provisional_markdown(totals)
    delta, spread = difference(totals["vilta-x2"], totals["cat-x2"])
    assert section.startswith("Not read yet, so provisional")
    ratio = abs(delta) / spread
    row = f"| vilta-x2 against cat-x2 | 2, 2 | {delta:+.3f} (-4%) | {spread:.3f} | {ratio:.2f} |"
    assert row in section
    assert "vilta-auto" not in section
    assert sequential_decisions(totals) == {}
    totals = {"vilta-x2": [1.31, 1.38, 1.2], "cat-x2": [1.43, 1.37, 1.5], "vilta-auto": [1.31, 1.19]}
    section = provisional_markdown(totals)
    assert "vilta-x2 against cat-x2" not in section
    assert "| vilta-auto against vilta-x2 | 2, 3 |" in section
    assert provisional_markdown({"vilta-x2": [1.0, 1.1, 1.2], "cat-x2": [1.1, 1.0, 1.3]}) == ""
