"""The campaign's decision rules, in code, as docs/experiments.md writes them down before the runs.

>>> campaign_budget(points, SAC_100K_SPREAD)       # the budget B from the budget study's checkpoints
>>> budget_markdown(points)                        # the same, as the budget report's section
>>> more_seeds_needed(vilta_x2_totals, cat_x2_totals)   # the sequential rule after 3 seeds
>>> sequential_decisions(totals)                   # that rule over the campaign's pairs
>>> seeds_wanted(decisions)                        # which configurations get seeds 3 and 4
>>> sequential_markdown(decisions, totals)         # the campaign report's section
>>> provisional_markdown(totals)                   # the pairs not read yet, at the seeds there are

Neither reads a result to pick its own thresholds: the thresholds are constants here, committed
before the runs they decide.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

BUDGET_FLOOR = 200_000
"""The smallest campaign budget [env steps], whatever the curves show."""
BUDGET_CEILING = 300_000
"""The budget study's length: B where nothing has flattened by then."""
FLAT_MEASURES = ("RC", "arrived", "AS")
"""`sac`'s town-a normal-traffic measures that must stop improving: route completion, the share of
routes completed (arrivals), mean speed [km/h]."""
SAC_100K_SPREAD = {"RC": 0.022, "arrived": 0.062, "AS": 0.46}
"""The spread each of :data:`FLAT_MEASURES` must not be exceeded by: the 100k campaign's `sac` seeds
0-2 on town-a in normal traffic, std over seeds (ddof 0), from its 20-episode evaluations; computed
before the budget study's first checkpoint (docs/experiments.md, "The budget B")."""
SEQUENTIAL_SPREADS = 2.0
"""Under this many spreads apart on Total challenging CR after 3 seeds, a pair gets seeds 3 and 4."""
SEQUENTIAL_FIRST_SEEDS = 3
SEQUENTIAL_MORE_SEEDS = 2
SEQUENTIAL_PAIRS = (("vilta-x2", "cat-x2"), ("vilta-auto", "vilta-x2"), ("vilta-auto", "cat-x2"))
"""The pairs the rule reads: VILTA against CAT at one ratio, and the adaptive adversary against
either (docs/experiments.md, "The sequential rule")."""


@dataclass(frozen=True)
class Checkpoint:
    """One evaluated checkpoint of the budget study's `sac` run (town-a, normal traffic)."""

    env_steps: int
    figures: Mapping[str, float]
    """At least :data:`FLAT_MEASURES`."""


def campaign_budget(points: Sequence[Checkpoint], spread: Mapping[str, float]) -> tuple[int, str]:
    """B: the smallest checkpoint budget >= :data:`BUDGET_FLOOR` after which no later checkpoint
    improves any of :data:`FLAT_MEASURES` by more than ``spread`` (the 100k campaign's `sac` seed sd
    of that measure); :data:`BUDGET_CEILING` where none does. Returns B and the reason in words."""
    missing = [m for m in FLAT_MEASURES if m not in spread]
    if missing:
        raise ValueError(f"spread lacks {', '.join(missing)}: it needs one value per {FLAT_MEASURES}")
    ordered = sorted(points, key=lambda p: p.env_steps)
    for i, at in enumerate(ordered):
        if at.env_steps < BUDGET_FLOOR or at.env_steps >= BUDGET_CEILING:
            continue
        later = ordered[i + 1 :]
        if not later:
            break
        gains = {m: max(p.figures[m] for p in later) - at.figures[m] for m in FLAT_MEASURES}
        if all(gains[m] <= spread[m] for m in FLAT_MEASURES):
            gained = ", ".join(f"{m} {g:+.3f} <= {spread[m]:g}" for m, g in gains.items())
            return at.env_steps, (
                f"flat from {at.env_steps:,} env steps: no later checkpoint improved beyond the "
                f"seed spread ({gained})"
            )
    return BUDGET_CEILING, f"nothing flattened before {BUDGET_CEILING:,} env steps: B = {BUDGET_CEILING:,}"


def budget_markdown(points: Sequence[Checkpoint], spread: Mapping[str, float] = SAC_100K_SPREAD) -> str:
    """The budget study's section: `sac`'s checkpoints (env steps, the three measures, each one's
    best later gain) and B, once the curve reaches :data:`BUDGET_CEILING`; before that, what is left."""
    ordered = sorted(points, key=lambda p: p.env_steps)
    lines = [
        "| env steps | "
        + " | ".join(FLAT_MEASURES)
        + " | "
        + " | ".join(f"later gain {m}" for m in FLAT_MEASURES)
        + " |",
        "|---" * (1 + 2 * len(FLAT_MEASURES)) + "|",
    ]
    for i, at in enumerate(ordered):
        later = ordered[i + 1 :]
        gains = [
            f"{max(p.figures[m] for p in later) - at.figures[m]:+.2f}" if later else "—"
            for m in FLAT_MEASURES
        ]
        lines.append(
            f"| {at.env_steps:,} | "
            + " | ".join(f"{at.figures[m]:.2f}" for m in FLAT_MEASURES)
            + " | "
            + " | ".join(gains)
            + " |"
        )
    allowed = ", ".join(f"{m} {spread[m]:g}" for m in FLAT_MEASURES)
    lines += [
        "",
        f"The spread a later gain must stay within (the 100k campaign's `sac` seed sd): {allowed}.",
        "",
    ]
    reached = ordered[-1].env_steps if ordered else 0
    if reached < BUDGET_CEILING:
        lines.append(
            f"**B is not decided yet**: the curve reaches {reached:,} of {BUDGET_CEILING:,} env steps, and "
            "a later checkpoint could still improve on any earlier one."
        )
    else:
        budget, why = campaign_budget(ordered, spread)
        lines.append(f"**B = {budget:,} env steps**: {why}.")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class SequentialDecision:
    """The sequential rule's answer for one pair of configurations."""

    delta: float
    """Mean Total challenging CR of the first minus the second."""
    spread: float
    """sqrt(std_a^2 + std_b^2) over seeds, ddof 0 (the reports' spread)."""
    more_seeds: bool
    reason: str

    @property
    def ratio(self) -> float:
        return spreads_apart(self.delta, self.spread)


def difference(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """The mean of ``a`` minus the mean of ``b``, and their spread: sqrt(std_a^2 + std_b^2) over
    seeds, ddof 0 (the reports' spread)."""
    return float(np.mean(a) - np.mean(b)), math.hypot(float(np.std(a)), float(np.std(b)))


def spreads_apart(delta: float, spread: float) -> float:
    """abs(delta) / spread; infinite for a difference without spread, 0 for none."""
    return abs(delta) / spread if spread > 0 else math.inf if delta else 0.0


def more_seeds_needed(a: Sequence[float], b: Sequence[float]) -> SequentialDecision:
    """After :data:`SEQUENTIAL_FIRST_SEEDS` seeds each (``a``, ``b``: per-seed Total challenging CR),
    whether both configurations get :data:`SEQUENTIAL_MORE_SEEDS` more: where they differ by under
    :data:`SEQUENTIAL_SPREADS` spreads. With more seeds than the first three the rule has been
    applied already and asks for none."""
    if len(a) < SEQUENTIAL_FIRST_SEEDS or len(b) < SEQUENTIAL_FIRST_SEEDS:
        raise ValueError(
            f"the sequential rule reads {SEQUENTIAL_FIRST_SEEDS} seeds of each configuration; "
            f"got {len(a)} and {len(b)}"
        )
    delta, spread = difference(a, b)
    ratio = spreads_apart(delta, spread)
    if len(a) > SEQUENTIAL_FIRST_SEEDS or len(b) > SEQUENTIAL_FIRST_SEEDS:
        return SequentialDecision(delta, spread, False, f"{ratio:.2f} spreads after the added seeds: final")
    if ratio < SEQUENTIAL_SPREADS:
        return SequentialDecision(
            delta, spread, True, f"{ratio:.2f} < {SEQUENTIAL_SPREADS:g} spreads: train seeds 3 and 4 of both"
        )
    return SequentialDecision(delta, spread, False, f"{ratio:.2f} >= {SEQUENTIAL_SPREADS:g} spreads: decided")


def sequential_decisions(
    totals: Mapping[str, Sequence[float]], pairs: Sequence[tuple[str, str]] = SEQUENTIAL_PAIRS
) -> dict[tuple[str, str], SequentialDecision]:
    """The rule for every pair of ``pairs`` whose two configurations both have their first
    :data:`SEQUENTIAL_FIRST_SEEDS` seeds in ``totals`` (configuration -> per-seed Total challenging
    CR, seed 0 first). It reads those first seeds only, so that the runs it adds do not change
    which runs it adds."""
    first = {c: list(v)[:SEQUENTIAL_FIRST_SEEDS] for c, v in totals.items()}
    return {
        (a, b): more_seeds_needed(first[a], first[b])
        for a, b in pairs
        if len(first.get(a, [])) == SEQUENTIAL_FIRST_SEEDS and len(first.get(b, [])) == SEQUENTIAL_FIRST_SEEDS
    }


def seeds_wanted(decisions: Mapping[tuple[str, str], SequentialDecision]) -> list[str]:
    """The configurations that get seeds 3 and 4: both of every pair the rule sends on, each once."""
    return list(dict.fromkeys(c for pair, d in decisions.items() if d.more_seeds for c in pair))


def sequential_markdown(
    decisions: Mapping[tuple[str, str], SequentialDecision], totals: Mapping[str, Sequence[float]]
) -> str:
    """The campaign report's section: each pair after its first seeds, what the rule decided, and,
    where it added seeds, the reading at all of them (read once, final)."""
    lines = [
        f"| pair | Δ Total challenging CR ({SEQUENTIAL_FIRST_SEEDS} seeds) | spread | abs(Δ) / spread "
        f"| rule | at {SEQUENTIAL_FIRST_SEEDS + SEQUENTIAL_MORE_SEEDS} seeds |",
        "|---|---|---|---|---|---|",
    ]
    wanted = SEQUENTIAL_FIRST_SEEDS + SEQUENTIAL_MORE_SEEDS
    for (a, b), d in decisions.items():
        final = "—"
        if d.more_seeds:
            have = min(len(totals[a]), len(totals[b]))
            if have >= wanted:
                at = more_seeds_needed(list(totals[a])[:wanted], list(totals[b])[:wanted])
                final = f"Δ {at.delta:+.3f}, spread {at.spread:.3f}, {at.ratio:.2f} spreads"
            else:
                final = f"{have} of {wanted} seeds so far"
        lines.append(
            f"| {a} against {b} | {d.delta:+.3f} | {d.spread:.3f} | {d.ratio:.2f} | {d.reason} | {final} |"
        )
    lines += [
        "",
        f"The rule, written before the runs: a pair under {SEQUENTIAL_SPREADS:g} spreads apart after "
        f"{SEQUENTIAL_FIRST_SEEDS} seeds (spread = sqrt(std_a² + std_b²) over seeds, ddof 0) gets seeds "
        f"{SEQUENTIAL_FIRST_SEEDS} and {wanted - 1} of both, and is read once more at {wanted} seeds.",
        "",
    ]
    return "\n".join(lines)


def provisional_markdown(
    totals: Mapping[str, Sequence[float]], pairs: Sequence[tuple[str, str]] = SEQUENTIAL_PAIRS
) -> str:
    """The pairs of ``pairs`` the rule has not read yet (fewer than :data:`SEQUENTIAL_FIRST_SEEDS`
    seeds of one side) but that have two or more seeds of both: their difference at the seeds there
    are, for orientation only. It decides nothing; empty where no pair qualifies."""
    rows = []
    for a, b in pairs:
        sa, sb = list(totals.get(a, [])), list(totals.get(b, []))
        if not 2 <= min(len(sa), len(sb)) < SEQUENTIAL_FIRST_SEEDS:
            continue
        delta, spread = difference(sa, sb)
        ratio = spreads_apart(delta, spread)
        relative = f"{delta / float(np.mean(sb)):+.0%}" if np.mean(sb) else "—"
        seeds = f"{len(sa)}, {len(sb)}"
        rows.append(f"| {a} against {b} | {seeds} | {delta:+.3f} ({relative}) | {spread:.3f} | {ratio:.2f} |")
    if not rows:
        return ""
    lines = [
        f"Not read yet, so provisional: these pairs lack {SEQUENTIAL_FIRST_SEEDS} seeds of one side. Their "
        "difference at the seeds there are, which the rule does not use (a spread over two seeds rests "
        "on one difference each):",
        "",
        "| pair | seeds | Δ Total challenging CR | spread | abs(Δ) / spread |",
        "|---|---|---|---|---|",
        *rows,
        "",
    ]
    return "\n".join(lines)
