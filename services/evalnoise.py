"""How much of a Total row's spread over seeds is evaluation noise: the sampling of episodes.

A run's cell figure (RC, CR, ...) is a mean over the cell's ``n`` evaluation episodes, so it carries
a sampling variance of (the episodes' variance) / n; for CR that is the binomial p(1 - p) / n. A Total
row sums the maps' cells, so its sampling variance is the sum of theirs. The variance of the Total
over seeds holds both the seeds' own variance and that sampling variance::

    s^2 (over runs, ddof 1)  ~  seed variance  +  mean over runs of sum_maps var_episode / n

>>> rows = noise_rows(results)           # one row per (traffic, model, metric) of the Total rows
>>> print(noise_markdown(rows))          # the sampling share beside the seed share
>>> episodes_for_campaign(rows)          # the episodes per cell the campaign needs (its rule)

The rule (docs/experiments.md, "Episodes per cell"): enough episodes that the evaluation noise of a
Total is under half its seed spread, and at least :data:`MIN_EPISODES`; measured on the decisive
Totals (:data:`DECISIVE`), pooled over the configurations, capped at :data:`MAX_EPISODES`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from services.metrics_table import EpisodeResult

NOISE_METRICS = ("RC", "CR")
"""The Total figures read against their seed spread: route completion and crash rate."""
DECISIVE = (("challenging", "CR"), ("normal", "RC"))
"""The Totals that decide the campaign's comparisons: challenging CR (safety), normal RC (driving)."""
MIN_EPISODES = 50
"""The fewest evaluation episodes per cell the campaign uses, whatever the noise says."""
MAX_EPISODES = 200
"""The most: 200 episodes per cell is 1,200 per run, about as long as a run's training here."""


def episode_value(e: EpisodeResult, metric: str) -> float:
    """An episode's contribution to a cell's ``metric`` (the cell's figure is their mean)."""
    if metric == "RC":
        return float(e.route_completion)
    if metric == "CR":
        return float(e.collided)
    raise ValueError(f"metric {metric!r}: the noise analysis knows {', '.join(NOISE_METRICS)}")


@dataclass(frozen=True)
class NoiseRow:
    """One Total figure of one model: its spread over seeds split into sampling and seeds."""

    traffic: str
    model: str
    metric: str
    runs: int
    episodes_per_cell: int
    """The fewest episodes of any of the model's cells (they are equal in an experiment)."""
    total_sd: float
    """The Total's standard deviation over runs, ddof 1 (nan with one run)."""
    sampling_sd: float
    """The sampling standard deviation of one run's Total at ``episodes_per_cell``."""

    @property
    def sampling_share(self) -> float:
        """The share of the Total's variance over runs that sampling explains (nan with one run)."""
        if self.runs < 2 or math.isnan(self.total_sd):
            return math.nan
        if self.total_sd == 0:
            return 1.0 if self.sampling_sd > 0 else 0.0
        return min(1.0, self.sampling_sd**2 / self.total_sd**2)

    @property
    def seed_sd(self) -> float:
        """The seeds' own standard deviation: what is left after the sampling variance."""
        if math.isnan(self.total_sd):
            return math.nan
        return math.sqrt(max(0.0, self.total_sd**2 - self.sampling_sd**2))

    def episodes_needed(self) -> float:
        """Episodes per cell at which the sampling sd is half the seeds' sd (inf: no seed spread)."""
        if math.isnan(self.seed_sd):
            return math.nan
        if self.seed_sd == 0:
            return math.inf
        return self.episodes_per_cell * (2.0 * self.sampling_sd / self.seed_sd) ** 2


def noise_rows(results: Iterable[EpisodeResult], metrics: Sequence[str] = NOISE_METRICS) -> list[NoiseRow]:
    """The Total rows' (traffic x model x metric) sampling and seed spread, from every episode."""
    by_key: dict[tuple[str, str], dict[str, dict[str, list[EpisodeResult]]]] = {}
    for e in results:
        runs = by_key.setdefault((e.traffic, e.model), {})
        runs.setdefault(e.seed_run, {}).setdefault(e.map, []).append(e)
    rows = []
    for traffic in ("challenging", "normal"):
        for (kind, model), runs in by_key.items():
            if kind != traffic:
                continue
            fewest = min(len(cell) for per_map in runs.values() for cell in per_map.values())
            for metric in metrics:
                totals, sampling = [], []
                for per_map in runs.values():
                    values = [np.array([episode_value(e, metric) for e in c]) for c in per_map.values()]
                    totals.append(sum(float(v.mean()) for v in values))
                    sampling.append(sum(float(v.var()) / len(v) for v in values))
                rows.append(
                    NoiseRow(
                        traffic=traffic,
                        model=model,
                        metric=metric,
                        runs=len(runs),
                        episodes_per_cell=fewest,
                        total_sd=float(np.std(totals, ddof=1)) if len(totals) > 1 else math.nan,
                        sampling_sd=math.sqrt(float(np.mean(sampling))),
                    )
                )
    return rows


def episodes_for_campaign(rows: Sequence[NoiseRow]) -> tuple[int, str]:
    """The rule's episodes per cell, and why.

    Per decisive Total (:data:`DECISIVE`), the seeds' variance and the sampling variance are pooled
    over the configurations (their means: three seeds give one configuration's seed sd to within a
    factor of about 2, so no single row sets the rule), and the episodes per cell are those at which
    the pooled sampling sd is half the pooled seeds' sd. The campaign takes the larger of the two
    Totals' figures, within [:data:`MIN_EPISODES`, :data:`MAX_EPISODES`]."""
    needs: list[tuple[float, str]] = []
    for traffic, metric in DECISIVE:
        group = [r for r in rows if (r.traffic, r.metric) == (traffic, metric) and r.runs >= 2]
        if not group:
            continue
        seed_var = float(np.mean([r.seed_sd**2 for r in group]))
        sampling_var = float(np.mean([r.sampling_sd**2 * r.episodes_per_cell for r in group]))
        need = 4.0 * sampling_var / seed_var if seed_var > 0 else math.inf
        n = len(group)
        needs.append((need, f"{traffic} Total {metric} over {n} configuration{'s' * (n != 1)}"))
    if not needs:
        return MIN_EPISODES, f"no decisive Total with 2+ runs: the floor, {MIN_EPISODES}"
    need, label = max(needs)
    if math.isinf(need) or need > MAX_EPISODES:
        return MAX_EPISODES, f"{label} would need {need:.0f}: capped at {MAX_EPISODES}"
    if need <= MIN_EPISODES:
        return MIN_EPISODES, f"{label} needs the most, {need:.0f}: the floor, {MIN_EPISODES}"
    return math.ceil(need), f"{label} needs the most: {math.ceil(need)}"


def _f(x: float, digits: int = 2) -> str:
    return "—" if math.isnan(x) else "inf" if math.isinf(x) else f"{x:.{digits}f}"


def noise_markdown(rows: Sequence[NoiseRow]) -> str:
    """The table: each Total's sd over seeds beside its sampling sd, their shares, the episodes needed."""
    lines = [
        "| Traffic | Model | Total | Runs | Episodes / cell | sd over runs | sampling sd | sampling share "
        "| seed share | seeds' sd | episodes / cell for sampling sd = seeds' sd / 2 |",
        "|" + "---|" * 11,
    ]
    for r in rows:
        seed_share = 1.0 - r.sampling_share if not math.isnan(r.sampling_share) else math.nan
        lines.append(
            f"| {r.traffic.capitalize()} | {r.model} | {r.metric} | {r.runs} | {r.episodes_per_cell} "
            f"| {_f(r.total_sd)} | {_f(r.sampling_sd)} | {_f(r.sampling_share * 100, 0)}% "
            f"| {_f(seed_share * 100, 0)}% | {_f(r.seed_sd)} | {_f(r.episodes_needed(), 0)} |"
        )
    n, why = episodes_for_campaign(rows)
    lines += [
        "",
        "sd over runs: the Total's standard deviation over training seeds (ddof 1, so its square "
        "estimates seed variance plus sampling variance). Sampling sd: one run's Total's standard "
        "deviation from its episodes alone (per map, the episodes' variance / n, summed over the maps; "
        "for CR the binomial p(1-p)/n), averaged over runs. Sampling share: its variance over the "
        "variance over runs (at most 100%). Seeds' sd: sqrt(sd over runs² - sampling sd²). With 3 "
        "runs an sd is itself uncertain by a factor of about 2.",
        "",
        f"**Episodes per cell by the campaign's rule** (sampling sd under half the seeds' sd on the "
        f"decisive Totals, challenging CR and normal RC, each pooled over the configurations; at "
        f"least {MIN_EPISODES}, at most {MAX_EPISODES}): **{n}** ({why}).",
    ]
    return "\n".join(lines) + "\n"
