"""The report's per-seed Totals: each run's sums over the maps, seeds in numeric order."""

from __future__ import annotations

from services.experiment.stats import seed_totals_markdown, totals_by_seed
from tests.services.test_experiment_goals import cells


def test_each_run_gets_its_totals_in_seed_order() -> None:
    # seed 10 before seed 2 in the input: the table orders seeds as numbers, not as text
    results = [
        *cells("sac", "exp-x-sac-s10", {"normal": 1, "challenging": 3}, rc=0.5),
        *cells("sac", "exp-x-sac-s2", {"normal": 0, "challenging": 2}),
        *cells("vilta-x2", "exp-x-vilta-x2-s0", {"normal": 2, "challenging": 1}, rc=0.75),
    ]
    assert totals_by_seed(results, "challenging", "CR") == {"sac": [1.0, 1.5], "vilta-x2": [0.5]}
    rows = seed_totals_markdown(results).splitlines()
    assert rows[0] == "| model | seed | challenging CR | challenging RC | normal CR | normal RC |"
    # 2 maps of 4 episodes: a Total CR is the sum of the maps' crash shares, a Total RC their RCs
    assert rows[2:] == [
        "| sac | 2 | 1.000 | 2.000 | 0.000 | 2.000 |",
        "| sac | 10 | 1.500 | 1.000 | 0.500 | 1.000 |",
        "| vilta-x2 | 0 | 0.500 | 1.500 | 1.000 | 1.500 |",
    ]


def test_a_run_without_challenging_traffic_shows_a_dash() -> None:
    normal_only = [
        e for e in cells("sac", "exp-x-sac-s0", {"normal": 1, "challenging": 0}) if e.traffic == "normal"
    ]
    challenged = cells("cat-x2", "exp-x-cat-x2-s0", {"normal": 0, "challenging": 4})
    rows = seed_totals_markdown(normal_only + challenged).splitlines()
    assert rows[2:] == [
        "| sac | 0 | — | — | 0.500 | 2.000 |",
        "| cat-x2 | 0 | 2.000 | 2.000 | 0.000 | 2.000 |",
    ]
