"""The comparison issue's goals, read off a report's table: a reading, not a pass/fail test.

    lines = goals_markdown(rows, follower_rows(report_dir, settings), train_map="town-a")

The goals (written in the issue before the deciding campaign ran; the numbers are fixed here, not
tuned to any result):

- ``vilta-x2`` against ``sac``: Total challenging CR at least :data:`CR_CUT` lower, at
  :data:`CR_CUT_SPREADS` or more seed spreads;
- every adversarial configuration keeps ``sac``'s normal-traffic Total RC within :data:`RC_KEPT`;
- VILTA against CAT at one ratio (``vilta-x2`` / ``cat-x2``, ``vilta`` / ``cat``): the difference and
  its spread, whatever the outcome;
- a trained policy beats the scripted route follower on the training map (:data:`FOLLOWER_GOALS`);
  the follower's own figures come from its evaluation on the same episodes
  (``make eval RUN=follower``, kept in :data:`FOLLOWER_DIR`).

A spread is the reports' ``sqrt(std_a^2 + std_b^2)`` over seeds (ddof 0); a goal that needs one is
"not read" until both configurations have :data:`MIN_SEEDS` seeds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.evaluate import FOLLOWER_MODEL, read_results
from services.experiment.stats import differences
from services.metrics_table import TOTAL, EpisodeResult, TableRow, table

CR_CUT = 0.30
"""``vilta-x2``'s Total challenging CR at least 30% under ``sac``'s..."""
CR_CUT_SPREADS = 2.0
"""...by at least 2 seed spreads."""
RC_KEPT = 0.03
"""Normal-traffic Total RC within 3% of ``sac``'s."""
FOLLOWER_GOALS: dict[tuple[str, str], tuple[str, float]] = {
    ("normal", "RC"): (">=", 0.95),
    ("normal", "CR"): ("<=", 0.10),
    ("challenging", "CR"): ("<=", 0.25),
}
"""On the training map, (traffic, metric): the bound a trained policy's mean over seeds meets. The
issue set them from the follower's RC / CR on town-a's first 20 routes, 0.90 / 0.20 in normal and
0.59 / 0.50 in challenging traffic; the reports show the follower as measured at their settings."""
MIN_SEEDS = 2
"""Seeds of each configuration before a goal with a spread is read (the campaign reads at 3)."""
FOLLOWER_DIR = "route-follower"
"""``reports/experiments/route-follower/``: the route follower's evaluation, shared by every report
whose evaluation settings it covers."""
SAME_EVAL = ("maps", "duration_s", "eval_seed", "env", "editor_backend")
"""The evaluation settings the follower's must equal; its episodes per cell may be more."""


def applies(configs: list[str], maps: list[str]) -> bool:
    """Whether a report reads the goals: it compares ``vilta-x2`` with ``sac`` over several maps."""
    return {"sac", "vilta-x2"} <= set(configs) and len(maps) > 1


def follower_rows(report_dir: Path, settings: dict[str, Any]) -> tuple[list[TableRow], str]:
    """The route follower's table rows on the report's episodes, and where they come from: its first
    ``settings["episodes"]`` episodes per cell (episode i is the same route and traffic seed at any
    count, and the follower is deterministic); none, with what to run, where it is missing or was
    evaluated otherwise."""
    path = report_dir / FOLLOWER_DIR / "results.json"
    make = (
        f"`make eval RUN=follower MAPS={','.join(settings['maps'])} EPISODES={settings['episodes']} "
        f"OUT=reports/experiments/{FOLLOWER_DIR}`"
    )
    if not path.is_file():
        return [], f"not evaluated yet: {make}"
    episodes, meta = read_results(path)
    theirs = meta.get("eval") or {}
    differ = [k for k in SAME_EVAL if theirs.get(k) != settings.get(k)]
    if differ or int(theirs.get("episodes", 0)) < settings["episodes"]:
        what = ", ".join(differ) or f"{theirs.get('episodes')} episodes per cell"
        return [], f"its evaluation ({path.parent.name}/) differs from this report's in {what}: {make}"
    chosen: list[EpisodeResult] = [e for e in episodes if e.index < settings["episodes"]]
    source = (
        f"`{FOLLOWER_DIR}/results.json` ({len(chosen)} of its {len(episodes)} episodes, "
        f"evaluated at `{meta.get('commit') or 'an unrecorded commit'}`)"
    )
    return table(chosen), source


def _cell(rows: list[TableRow], model: str, map_name: str, traffic: str) -> TableRow | None:
    return next((r for r in rows if (r.model, r.map, r.traffic) == (model, map_name, traffic)), None)


def _mean_sd(row: TableRow | None, metric: str) -> str:
    if row is None:
        return "—"
    return f"{row.mean[metric]:.2f}" + (f" ± {row.std[metric]:.2f}" if row.runs > 1 else "")


def _pair(rows: list[TableRow], a: str, b: str, traffic: str, metric: str) -> dict[str, Any] | None:
    return next((d for d in differences(rows, a, b, TOTAL, (metric,)) if d["traffic"] == traffic), None)


def _reading(d: dict[str, Any]) -> str:
    spread = f"{d['ratio']:.1f} spreads" if d["runs"] >= MIN_SEEDS and d["spread"] > 0 else "no spread yet"
    ours, theirs = d["seeds"]
    plural = "s" if ours > 1 else ""
    seeds = f"{ours} and {theirs} seeds" if ours != theirs else f"{ours} seed{plural} of each"
    return f"{d['candidate']:.2f} against {d['baseline']:.2f}: {d['relative']:+.0%}, {spread} ({seeds})"


def goals_markdown(
    rows: list[TableRow], follower: tuple[list[TableRow], str], configs: list[str], train_map: str
) -> list[str]:
    """The goals section: each goal, what the table measures for it, and whether it is met."""
    lines = [
        "## The goals (the comparison issue's, a reading of the table above)",
        "",
        "| goal | measured | met |",
        "|---|---|---|",
    ]
    cut = _pair(rows, "vilta-x2", "sac", "challenging", "CR")
    if cut is not None:
        read = cut["runs"] >= MIN_SEEDS
        met = cut["relative"] <= -CR_CUT and cut["ratio"] >= CR_CUT_SPREADS
        lines.append(
            f"| `vilta-x2` against `sac`: Total challenging CR at least {CR_CUT:.0%} lower, at "
            f"{CR_CUT_SPREADS:g}+ spreads | {_reading(cut)} | "
            f"{('yes' if met else 'no') if read else 'not read'} |"
        )
    for config in [c for c in configs if c != "sac"]:
        kept = _pair(rows, config, "sac", "normal", "RC")
        if kept is not None:
            met = kept["relative"] >= -RC_KEPT
            lines.append(
                f"| `{config}` keeps `sac`'s normal-traffic Total RC, within {RC_KEPT:.0%} | "
                f"{_reading(kept)} | {'yes' if met else 'no'} |"
            )
    for vilta, cat in (("vilta-x2", "cat-x2"), ("vilta", "cat")):
        for metric in ("CR", "RC"):
            d = _pair(rows, vilta, cat, "challenging", metric)
            if d is not None:
                lines.append(
                    f"| VILTA against CAT at one ratio: `{vilta}` against `{cat}`, Total challenging "
                    f"{metric} (whatever the outcome) | {_reading(d)} | — |"
                )
    if len(lines) == 4:  # no pair of the goals has runs of both sides yet
        lines[2:] = ["None read yet: each goal compares two configurations, and needs runs of both."]
    follower_table, source = follower
    bounds = "; ".join(f"{t} {m} {op} {v:.2f}" for (t, m), (op, v) in FOLLOWER_GOALS.items())
    lines += [
        "",
        f"**Against the scripted route follower on {train_map}** (goal: {bounds}; each "
        f"configuration's mean over seeds). The follower: {source}.",
        "",
        "| model | runs | normal RC | normal CR | challenging RC | challenging CR | meets every bound |",
        "|---|---|---|---|---|---|---|",
    ]
    models = [*configs, FOLLOWER_MODEL] if follower_table else configs
    for model in models:
        cells = {
            t: _cell(follower_table if model == FOLLOWER_MODEL else rows, model, train_map, t)
            for t in ("normal", "challenging")
        }
        if cells["normal"] is None and cells["challenging"] is None:
            continue
        met = all(
            cells[t] is not None and (cells[t].mean[m] >= v if op == ">=" else cells[t].mean[m] <= v)  # type: ignore[union-attr]
            for (t, m), (op, v) in FOLLOWER_GOALS.items()
        )
        runs = max(c.runs for c in cells.values() if c is not None)
        lines.append(
            f"| {model} | {runs} | {_mean_sd(cells['normal'], 'RC')} | {_mean_sd(cells['normal'], 'CR')} | "
            f"{_mean_sd(cells['challenging'], 'RC')} | {_mean_sd(cells['challenging'], 'CR')} | "
            f"{'yes' if met else 'no'} |"
        )
    return [*lines, ""]
