"""The evaluation-noise analysis splits a Total's spread over seeds into sampling and seeds, and sets
the campaign's episodes per cell by its rule."""

from __future__ import annotations

import math

import numpy as np

from services.evalnoise import MAX_EPISODES, MIN_EPISODES, episodes_for_campaign, noise_markdown, noise_rows
from services.metrics_table import EpisodeResult


def _episodes(model: str, crash_p: dict[str, float], n: int, seeds: int, rng) -> list[EpisodeResult]:
    out = []
    for s in range(seeds):
        for map_name, p in crash_p.items():
            for i in range(n):
                crashed = bool(rng.random() < p)
                out.append(
                    EpisodeResult(
                        model, f"{model}-s{s}", map_name, "challenging", i, 0.5, 100.0, crashed, 0, 10
                    )
                )
    return out


def test_identical_seeds_leave_only_sampling_noise() -> None:
    # every seed the same policy: the spread over seeds is sampling alone
    rng = np.random.default_rng(0)
    results = _episodes("m", {"a": 0.4, "b": 0.3, "c": 0.5}, 100, 12, rng)
    (row,) = [r for r in noise_rows(results) if r.metric == "CR"]
    expected = math.sqrt(sum(p * (1 - p) / 100 for p in (0.4, 0.3, 0.5)))
    assert abs(row.sampling_sd - expected) < 0.01
    assert row.sampling_share > 0.5  # sampling explains (nearly) all of it
    assert row.runs == 12 and row.episodes_per_cell == 100


def test_seeds_that_differ_show_a_seed_share() -> None:
    rng = np.random.default_rng(1)
    results = []
    for s, p in enumerate((0.1, 0.5, 0.9)):
        results += [
            EpisodeResult("m", f"m-s{s}", "a", "challenging", i, 0.5, 100.0, bool(rng.random() < p), 0, 10)
            for i in range(200)
        ]
    (row,) = [r for r in noise_rows(results) if r.metric == "CR"]
    assert row.sampling_share < 0.1
    assert row.seed_sd > 0.3
    assert row.episodes_needed() < MIN_EPISODES


def test_the_campaign_rule_floors_and_caps_the_episodes() -> None:
    rng = np.random.default_rng(2)
    differ = []
    for s, p in enumerate((0.1, 0.5, 0.9)):
        differ += [
            EpisodeResult("m", f"m-s{s}", "a", "challenging", i, 0.5, 100.0, bool(rng.random() < p), 0, 10)
            for i in range(200)
        ]
    assert episodes_for_campaign(noise_rows(differ))[0] == MIN_EPISODES
    same = _episodes("m", {"a": 0.4}, 20, 3, np.random.default_rng(3))
    n, why = episodes_for_campaign(noise_rows(same))
    assert MIN_EPISODES <= n <= MAX_EPISODES
    assert "challenging Total CR" in why
    assert "Episodes per cell by the campaign's rule" in noise_markdown(noise_rows(same))
