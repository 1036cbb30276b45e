"""The paper's evaluation metrics, per episode and aggregated into its tables.

Per episode: RC route completion in [0, 1]; TD distance driven [m]; collided (0/1); CS speed at the
collision [km/h] (0 for clean episodes, as VLM-RL averages it); AS mean speed [km/h]; the encounters
of a challenging episode (edited or fallen back to ``T_base``).

>>> rows = table(results)            # map x traffic x model, then the Total rows (sums of the maps)
>>> print(markdown(rows))            # the comparison table's shape, the definitions under it
>>> print(ablation_markdown(rows, "town-a"))  # the ablation table's shape: training map, RC CR CPM

A cell is (model, training run, map, traffic). Its metrics are computed per run, then mean +- std
over the model's runs (training seeds). How the paper forms each number, checked against its
comparison table ("Performance comparison with several baselines"):

- TD is the *sum* of the distances of the cell's episodes (VLM-RL's "total distance"), not a mean.
- The Total rows sum the maps' cells, every column of them: RC 2.38 = .93 + .77 + .68, CR 1.03 =
  .13 + .50 + .40, and so are TD, CPM, CS and AS: all 36 numbers of the six Total rows (one typo:
  VLM-RL's challenging TD is printed 8305.73, the towns sum to 8315.73). The paper's "-28.5 % crash
  rate against VLM-RL" is 1 - 1.03 / 1.44 of these sums. We sum per run, then take mean +- std over runs.
- The pooled columns (``RC_pooled``, ``CR_pooled``, ``TD_per_episode``, ``CPM_pooled``) are not the
  paper's: means over all of the row's episodes (in a Total row, over every map's episodes), kept
  because a sum over maps of rates is hard to read.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

MIN_KM = 0.01
"""[km] Floor of an episode's distance in the per-episode CPM (10 m)."""

TOTAL = "Total"
PAPER_METRICS = ("RC", "TD", "CR", "CPM", "CS", "AS")
"""The comparison table's columns, in its order, formed as the paper forms them (Total rows: sums
of maps)."""
POOLED_METRICS = ("RC_pooled", "CR_pooled", "TD_per_episode", "CPM_pooled")
"""Extra columns, not the paper's: means over every episode of the row (all maps in a Total row)."""
METRICS = PAPER_METRICS + POOLED_METRICS
ABLATION_METRICS = ("RC", "CR", "CPM")
"""The paper's ablation table's ("Ablation study results") columns; its rows are the training town
alone (its x2 row is the comparison table's VILTA Town 02 row, the training town, to the digit)."""
DEFINITIONS = {
    "RC": "route completion, mean over the cell's episodes, in [0, 1]",
    "TD": "total distance: the sum of the distances driven in the cell's episodes [m] (as VLM-RL)",
    "CR": "crash rate: share of the cell's episodes that ended in a collision",
    "CPM": f"collisions per km, mean over episodes of collisions / max(km, {MIN_KM}) (as VLM-RL); an "
    "episode ends at its first collision, so one that crashes in its first 10 m counts 100 /km and a "
    "few early crashes outweigh the rest of the cell (CPM_pooled is the steadier figure)",
    "CS": "speed at collision [km/h], mean over episodes with 0 for clean ones (as VLM-RL)",
    "AS": "mean speed [km/h], mean over episodes",
    "RC_pooled": "pooled (not the paper's): RC averaged over every episode of the row",
    "CR_pooled": "pooled (not the paper's): share of every episode of the row that crashed",
    "TD_per_episode": "pooled (not the paper's): mean distance per episode [m]",
    "CPM_pooled": "pooled (not the paper's): all collisions of the row / all km it drove",
}
TOTAL_DEFINITION = (
    "**Total** rows: each paper column is the *sum* over the maps of that run's map cells, as in the "
    "paper (RC 2.38 = .93 + .77 + .68; rates and speeds are summed too), then mean ± std over runs; "
    "the pooled columns pool every episode of every map instead."
)
ENCOUNTER_DEFINITION = (
    "**Encounters** (challenging rows, all runs' episodes together): edited / fallback counts the "
    "adversary's encounters by status (fallback = the risky car drove T_base); *engaged* is the "
    "share of episodes with at least one encounter. **⚠ no encounter**: not one episode of the cell "
    "met the adversary, so that Challenging cell measured normal traffic."
)
STD_DEFINITION = "± is the standard deviation over training runs (seeds), population form (ddof 0)."


@dataclass(frozen=True)
class EpisodeResult:
    """One evaluated episode."""

    model: str
    seed_run: str
    map: str
    traffic: str
    """``normal`` or ``challenging``."""
    index: int
    route_completion: float
    distance_m: float
    collided: bool
    collision_speed_kmh: float
    avg_speed_kmh: float
    end_reason: str | None = None
    edits_edited: int = 0
    edits_fallback: int = 0


def cell_metrics(episodes: Sequence[EpisodeResult]) -> dict[str, float]:
    """The metrics of one cell (one model, one training run, one map, one traffic kind)."""
    if not episodes:
        raise ValueError("a table cell needs at least one episode")
    km = np.array([e.distance_m / 1000.0 for e in episodes])
    collisions = np.array([float(e.collided) for e in episodes])
    rc = float(np.mean([e.route_completion for e in episodes]))
    return {
        "RC": rc,
        "TD": float(km.sum() * 1000.0),
        "CR": float(collisions.mean()),
        "CPM": float(np.mean(collisions / np.maximum(km, MIN_KM))),
        "CS": float(np.mean([e.collision_speed_kmh if e.collided else 0.0 for e in episodes])),
        "AS": float(np.mean([e.avg_speed_kmh for e in episodes])),
        **pooled_metrics(episodes),
    }


def pooled_metrics(episodes: Sequence[EpisodeResult]) -> dict[str, float]:
    """The pooled columns: every episode given counts once, whatever its map."""
    km = np.array([e.distance_m / 1000.0 for e in episodes])
    collisions = np.array([float(e.collided) for e in episodes])
    return {
        "RC_pooled": float(np.mean([e.route_completion for e in episodes])),
        "CR_pooled": float(collisions.mean()),
        "TD_per_episode": float(km.mean() * 1000.0),
        "CPM_pooled": float(collisions.sum() / km.sum()) if km.sum() > 0 else math.nan,
    }


def total_metrics(per_map: dict[str, Sequence[EpisodeResult]]) -> dict[str, float]:
    """One run's Total: the paper's columns summed over its maps, the pooled ones over all episodes."""
    cells = [cell_metrics(episodes) for episodes in per_map.values()]
    sums = {m: float(sum(c[m] for c in cells)) for m in PAPER_METRICS}
    return sums | pooled_metrics([e for episodes in per_map.values() for e in episodes])


@dataclass(frozen=True)
class Encounters:
    """The adversary's activity in a challenging row, over all of its runs' episodes."""

    edited: int
    fallback: int
    engaged_episodes: int
    episodes: int

    @property
    def total(self) -> int:
        return self.edited + self.fallback

    @classmethod
    def of(cls, episodes: Sequence[EpisodeResult]) -> Encounters:
        return cls(
            edited=sum(e.edits_edited for e in episodes),
            fallback=sum(e.edits_fallback for e in episodes),
            engaged_episodes=sum(1 for e in episodes if e.edits_edited + e.edits_fallback > 0),
            episodes=len(episodes),
        )


@dataclass(frozen=True)
class TableRow:
    map: str
    """A map name, or ``Total`` (the maps summed, as the paper's Total rows)."""
    traffic: str
    model: str
    runs: int
    episodes: int
    mean: dict[str, float]
    std: dict[str, float]
    """Over training runs (seeds); 0 with one run."""
    encounters: Encounters | None = None
    """Challenging rows only."""


def _by_run(cell: Sequence[EpisodeResult]) -> dict[str, list[EpisodeResult]]:
    runs: dict[str, list[EpisodeResult]] = {}
    for r in cell:
        runs.setdefault(r.seed_run, []).append(r)
    return dict(sorted(runs.items()))


def _row(map_name: str, traffic: str, model: str, per_run: list[dict[str, float]], cell) -> TableRow:
    return TableRow(
        map=map_name,
        traffic=traffic,
        model=model,
        runs=len(per_run),
        episodes=len(cell),
        mean={m: float(np.mean([p[m] for p in per_run])) for m in METRICS},
        std={m: float(np.std([p[m] for p in per_run])) for m in METRICS},
        encounters=Encounters.of(cell) if traffic == "challenging" else None,
    )


def table(results: Iterable[EpisodeResult]) -> list[TableRow]:
    """Rows map x traffic x model, then the Total rows; each metric mean +- std over the model's runs.

    Every run of a model must cover the same maps (else its Total would sum different things)."""
    results = list(results)
    maps = sorted({r.map for r in results})
    models = list(dict.fromkeys(r.model for r in results))
    rows: list[TableRow] = []
    for map_name in maps:
        for traffic in ("challenging", "normal"):
            for model in models:
                cell = [r for r in results if (r.model, r.traffic, r.map) == (model, traffic, map_name)]
                if cell:
                    per_run = [cell_metrics(eps) for eps in _by_run(cell).values()]
                    rows.append(_row(map_name, traffic, model, per_run, cell))
    for traffic in ("challenging", "normal"):
        for model in models:
            cell = [r for r in results if (r.model, r.traffic) == (model, traffic)]
            if cell:
                per_run = list(run_totals(cell, maps).values())
                rows.append(_row(TOTAL, traffic, model, per_run, cell))
    return rows


def run_totals(cell: Sequence[EpisodeResult], maps: Sequence[str]) -> dict[str, dict[str, float]]:
    """Each training run's Total (``total_metrics``) over one model's episodes of one traffic kind,
    by run name in sorted order; every run must cover ``maps``."""
    totals = {}
    for run, episodes in _by_run(cell).items():
        per_map: dict[str, list[EpisodeResult]] = {}
        for e in episodes:
            per_map.setdefault(e.map, []).append(e)
        if sorted(per_map) != sorted(maps):
            raise ValueError(
                f"run {run} ({episodes[0].model}, {episodes[0].traffic}) was evaluated on "
                f"{sorted(per_map)}, the table has {sorted(maps)}: a Total sums the maps, so every run "
                "needs all of them"
            )
        totals[run] = total_metrics(per_map)
    return totals


DIGITS = {
    "RC": 2,
    "TD": 1,
    "CR": 2,
    "CPM": 2,
    "CS": 2,
    "AS": 2,
    "RC_pooled": 2,
    "CR_pooled": 2,
    "TD_per_episode": 1,
    "CPM_pooled": 2,
}
"""Decimals as in the comparison table (TD one more than its two, our distances are shorter)."""


def _fmt(mean: float, std: float, runs: int, digits: int) -> str:
    if math.isnan(mean):
        return "n/a"
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if runs > 1 else f"{mean:.{digits}f}"


def _encounter_cells(e: Encounters | None) -> list[str]:
    if e is None:
        return ["—", "—"]
    flag = " ⚠ no encounter" if e.total == 0 else ""
    return [f"{e.edited} / {e.fallback}{flag}", f"{e.engaged_episodes}/{e.episodes}"]


def markdown(rows: Sequence[TableRow]) -> str:
    """The table in the paper's shape (its columns, then the pooled and encounter ones), definitions."""
    head = (
        "| Map | Traffic | Model | Runs | Episodes | "
        + " | ".join(METRICS)
        + " | Encounters edited / fallback | Engaged |"
    )
    lines = [head, "|" + "---|" * (7 + len(METRICS))]
    for r in rows:
        cells = [_fmt(r.mean[m], r.std[m], r.runs, DIGITS[m]) for m in METRICS]
        lines.append(
            f"| {r.map} | {r.traffic.capitalize()} | {r.model} | {r.runs} | {r.episodes} | "
            + " | ".join(cells + _encounter_cells(r.encounters))
            + " |"
        )
    return "\n".join(lines) + "\n\n" + definitions_markdown()


def definitions_markdown(metrics: Sequence[str] = METRICS) -> str:
    lines = ["Definitions:", ""]
    lines += [f"- **{m}**: {DEFINITIONS[m]}" for m in metrics]
    lines += [f"- {TOTAL_DEFINITION}", f"- {ENCOUNTER_DEFINITION}", f"- {STD_DEFINITION}"]
    return "\n".join(lines) + "\n"


def ablation_markdown(rows: Sequence[TableRow], map_name: str) -> str:
    """The ablation table's shape: Env (C, N) x model on one map (the paper's is its training town)."""
    lines = ["| Env. | Model | Runs | " + " | ".join(ABLATION_METRICS) + " |"]
    lines.append("|" + "---|" * (3 + len(ABLATION_METRICS)))
    for traffic, short in (("challenging", "C"), ("normal", "N")):
        for r in rows:
            if (r.map, r.traffic) == (map_name, traffic):
                cells = [_fmt(r.mean[m], r.std[m], r.runs, DIGITS[m]) for m in ABLATION_METRICS]
                lines.append(f"| {short} | {r.model} | {r.runs} | " + " | ".join(cells) + " |")
    if len(lines) == 2:
        raise ValueError(f"no row of map {map_name!r} to put in the ablation table")
    return "\n".join(lines) + "\n"
