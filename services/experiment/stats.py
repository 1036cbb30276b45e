"""The statistics a report states: differences against the seeds' spread, one-seed yardsticks."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from services.campaign_rules import (
    SEQUENTIAL_FIRST_SEEDS,
    SEQUENTIAL_MORE_SEEDS,
    seeds_wanted,
    sequential_decisions,
    spreads_apart,
)
from services.experiment.artefacts import evaluated, load_artefacts
from services.experiment.plan import PlannedRun, collected, trained_as
from services.metrics_table import (
    EpisodeResult,
    TableRow,
    run_totals,
    table,
)

ABLATION_REFERENCE = "vilta-x2"
"""The paper's ablation table varies one thing at a time from its main VILTA, x2."""


def seed_yardstick(
    report_dir: Path, config: str, steps: int | None, settings: dict[str, Any]
) -> list[TableRow]:
    """``config``'s table rows over every seed that an experiment under ``report_dir`` trained at
    ``steps`` and evaluated with ``settings``, one run per seed (a reused copy counts once); none
    where fewer than 2 seeds are there.

    The ablations train one seed per configuration; the comparison holds three of ``vilta-x2``,
    whose spread between seeds is what the ablations' one-seed differences are read against."""
    by_seed: dict[int, Path] = {}
    for art in sorted(report_dir.glob(f"*/runs/exp-*-{config}-s*")):
        seed = art.name.rpartition("-s")[2]
        fresh = seed.isdigit() and int(seed) not in by_seed
        if fresh and trained_as(art, config, steps) and evaluated(art, settings):
            by_seed[int(seed)] = art
    if len(by_seed) < 2:
        return []
    runs = [(PlannedRun(config, seed, f"{config}-s{seed}"), art) for seed, art in sorted(by_seed.items())]
    return table([e for run, art in runs for e in load_artefacts(art, run)])


def differences(
    rows: list[TableRow],
    candidate: str,
    baseline: str,
    map_name: str,
    metrics: tuple[str, ...],
    yardstick: list[TableRow] | None = None,
) -> list[dict[str, Any]]:
    """Per traffic kind and metric: the two means, their difference, and the seeds' spread.

    The spread is sqrt(std_a^2 + std_b^2) of the two rows' stds over seeds (the std of the
    difference of two independent means of one seed each); ``ratio`` = |difference| / spread.
    Where either row has one seed, the spread comes from ``yardstick`` if it is given: the
    baseline's rows over its seeds in other experiments (``seed_yardstick``), sqrt(2) x its std,
    the spread of a difference of two one-seed runs that vary between seeds as the baseline does."""
    out = []
    for traffic in ("challenging", "normal"):
        pair = {r.model: r for r in rows if (r.map, r.traffic) == (map_name, traffic)}
        if candidate not in pair or baseline not in pair:
            continue
        a, b = pair[candidate], pair[baseline]
        runs = min(a.runs, b.runs)
        yard = next(
            (
                r
                for r in yardstick or []
                if (r.map, r.traffic, r.model) == (map_name, traffic, baseline) and r.runs >= 2
            ),
            None,
        )
        for m in metrics:
            delta = a.mean[m] - b.mean[m]
            spread_seeds = runs
            spread = math.hypot(a.std[m], b.std[m])
            if runs < 2 and yard is not None:
                spread_seeds, spread = yard.runs, math.sqrt(2.0) * yard.std[m]
            out.append(
                {
                    "traffic": traffic,
                    "metric": m,
                    "candidate": a.mean[m],
                    "baseline": b.mean[m],
                    "delta": delta,
                    "relative": delta / b.mean[m] if b.mean[m] else math.nan,
                    "spread": spread,
                    "ratio": spreads_apart(delta, spread),
                    "runs": runs,
                    "seeds": (a.runs, b.runs),
                    # the seeds the spread was measured over (the yardstick's where it stood in
                    # for one-seed rows); under 2 there is no spread
                    "spread_seeds": spread_seeds,
                }
            )
    return out


def _seed(run: str) -> int:
    return int(run.rpartition("-s")[2])  # run names end in -s<seed>


def totals_by_run(results: list[EpisodeResult], traffic: str) -> dict[str, dict[str, dict[str, float]]]:
    """Per configuration, each run's Total metrics in ``traffic`` by run name, seed 0 first."""
    maps = sorted({e.map for e in results})
    out: dict[str, dict[str, dict[str, float]]] = {}
    for model in dict.fromkeys(e.model for e in results):
        cell = [e for e in results if (e.model, e.traffic) == (model, traffic)]
        if cell:
            totals = run_totals(cell, maps)
            out[model] = {run: totals[run] for run in sorted(totals, key=_seed)}
    return out


def totals_by_seed(results: list[EpisodeResult], traffic: str, metric: str) -> dict[str, list[float]]:
    """Per configuration, each run's Total ``metric`` in ``traffic``, seed 0 first: what the
    sequential rule reads."""
    return {
        model: [t[metric] for t in runs.values()] for model, runs in totals_by_run(results, traffic).items()
    }


SEED_TOTALS = (("challenging", "CR"), ("challenging", "RC"), ("normal", "CR"), ("normal", "RC"))
"""The Totals a statement reads seed by seed: the sequential rule's and the goals'."""


def seed_totals_markdown(results: list[EpisodeResult]) -> str:
    """One row per run: its Total challenging and normal CR and RC (the sums over the maps), so that
    a statement's per-seed figures can be read off the report itself."""
    by_kind = {
        traffic: totals_by_run(results, traffic) for traffic in dict.fromkeys(t for t, _ in SEED_TOTALS)
    }
    columns = [(t, m) for t, m in SEED_TOTALS if by_kind[t]]
    lines = [
        "| model | seed | " + " | ".join(f"{t} {m}" for t, m in columns) + " |",
        "|---|---|" + "---|" * len(columns),
    ]
    for model in dict.fromkeys(e.model for e in results):
        runs = dict.fromkeys(run for t, _ in columns for run in by_kind[t].get(model, {}))
        for run in sorted(runs, key=_seed):
            cells = [by_kind[t].get(model, {}).get(run, {}).get(m) for t, m in columns]
            shown = " | ".join("—" if v is None else f"{v:.3f}" for v in cells)
            lines.append(f"| {model} | {_seed(run)} | {shown} |")
    return "\n".join(lines) + "\n"


def sequential_runs(
    name: str, planned: list[PlannedRun], report_dir: Path, settings: dict[str, Any]
) -> list[PlannedRun]:
    """The runs the sequential rule adds to ``planned``: seeds 3 and 4 (seed-major) of both
    configurations of every pair it sends on, once their first 3 seeds are trained and evaluated
    with ``settings``; none before that, or where no pair needs them."""
    out = report_dir / name / "runs"
    first = [r for r in planned if r.seed < SEQUENTIAL_FIRST_SEEDS]
    done = [r for r in first if collected(out / r.name) and evaluated(out / r.name, settings)]
    results = [e for r in done for e in load_artefacts(out / r.name, r)]
    if not results:
        return []
    wanted = seeds_wanted(sequential_decisions(totals_by_seed(results, "challenging", "CR")))
    have = {(r.config, r.seed) for r in planned}
    more = range(SEQUENTIAL_FIRST_SEEDS, SEQUENTIAL_FIRST_SEEDS + SEQUENTIAL_MORE_SEEDS)
    return [PlannedRun(c, s, f"exp-{name}-{c}-s{s}") for s in more for c in wanted if (c, s) not in have]
