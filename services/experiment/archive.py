"""The deciding campaign beside the archive it superseded: which experiments are archived, the
commits their runs trained at, and the two campaigns' settings and Total rows side by side.

    lines = commit_lines(name, done, out)            # "Trained at commit ..." or the archive banner
    lines += against_archive(name, report_dir, planned, done, settings, rows)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from services.experiment.plan import PlannedRun
from services.metrics_table import TOTAL, TableRow

ARCHIVES = {"comparison-210k": ("comparison", "ablations")}
"""The deciding campaign and the 100k experiments it superseded, kept as an archive (why:
docs/experiments.md, "The deciding campaign"). An archive's report says so at the top, with the
commit its runs trained at; the campaign's report sets itself beside the first one."""


def archived_by(name: str) -> str | None:
    """The experiment that superseded ``name``, where ``name`` is an archive."""
    return next((new for new, old in ARCHIVES.items() if name in old), None)


def trained_commits(runs: list[str], out: Path) -> dict[str, int]:
    """The commits the runs (folder names under ``out/runs``) trained at, from their
    ``provenance.json``, with how many runs each."""
    commits: dict[str, int] = {}
    for run in runs:
        path = out / "runs" / run / "provenance.json"
        commit = (json.loads(path.read_text()).get("commit") if path.is_file() else None) or "not recorded"
        commits[commit] = commits.get(commit, 0) + 1
    return commits


def _commits_text(commits: dict[str, int]) -> str:
    return ", ".join(f"`{c}` ({n} run{'s' if n > 1 else ''})" for c, n in commits.items())


def commit_lines(name: str, done: list[PlannedRun], out: Path) -> list[str]:
    """Which commit the runs trained at and, for an archived experiment, what superseded it."""
    commits = trained_commits([r.name for r in done], out)
    if not commits:
        return []
    shown = _commits_text(commits)
    successor = archived_by(name)
    if successor is None:
        return [f"Trained at commit {shown}.", ""]
    return [
        f"> **Archive.** The 100k campaign, kept as it ran: its runs trained at {shown}, an adversary "
        f"the code no longer ships. The comparison that decides is [{successor}]({successor}.md); why "
        'it replaced this one: docs/experiments.md, "The deciding campaign".',
        "",
    ]


def _steps_text(runs: list[str], out: Path) -> str:
    steps = sorted(
        int(json.loads((out / "runs" / r / "summary.json").read_text()).get("env_steps", 0))
        for r in runs
        if (out / "runs" / r / "summary.json").is_file()
    )
    return steps_range(steps) if steps else "—"


def steps_range(steps: list[int]) -> str:
    """``100,115-100,184`` for sorted env-step counts, or the one count where all are equal."""
    return f"{steps[0]:,}" if steps[0] == steps[-1] else f"{steps[0]:,}-{steps[-1]:,}"


def _adversary_text(analyze: Path) -> str:
    path = analyze / "summary.json"
    if not path.is_file():
        return "not measured at its commit"
    edited = json.loads(path.read_text()).get("edited", {})
    conflict, avoidable = edited.get("conflict_rate", 0), edited.get("avoidable_share", 0)
    return f"{conflict:.0%} of edits conflict, {avoidable:.0%} avoidable"


def _total_cell(row: TableRow | None, metric: str) -> str:
    return "—" if row is None else f"{row.mean[metric]:.2f} ± {row.std[metric]:.2f} ({row.runs})"


ARCHIVE_MEASURES = (("challenging", "CR"), ("challenging", "RC"), ("normal", "CR"), ("normal", "RC"))
"""The Total rows set beside the archive's: the decisive two (challenging CR, normal RC) and their
partners."""


def against_archive(
    name: str,
    report_dir: Path,
    planned: list[PlannedRun],
    done: list[PlannedRun],
    settings: dict[str, Any],
    rows: list[TableRow],
) -> list[str]:
    """The campaign beside the archive it superseded: what was set differently, and the Total rows
    of the configurations both have (``rows``: the campaign's table; the archive's from its committed
    ``results.json``)."""
    if name not in ARCHIVES:
        return []
    archive = ARCHIVES[name][0]
    old_out, out = report_dir / archive, report_dir / name
    if not (old_out / "results.json").is_file():
        return []
    data = json.loads((old_out / "results.json").read_text())
    old_runs, old_eval = data["meta"]["runs"], data["meta"]["eval"]
    runs = [r.name for r in done]
    old_configs = list(dict.fromkeys(r["model"] for r in data["table"]))
    configs = list(dict.fromkeys(r.config for r in planned))
    lines = [
        f"## Against the 100k archive ([{archive}]({archive}.md))",
        "",
        f"| | {archive} (the archive) | {name} |",
        "|---|---|---|",
        f"| trained at | {_commits_text(trained_commits(old_runs, old_out))} | "
        f"{_commits_text(trained_commits(runs, out)) or '—'} |",
        f"| env steps per run | {_steps_text(old_runs, old_out)} | {_steps_text(runs, out)} |",
        f"| episodes per map and traffic kind | {old_eval['episodes']} | {settings['episodes']} |",
        f"| configurations | {', '.join(old_configs)} | {', '.join(configs) or '—'} |",
        f"| the adversary (`make analyze`) | {_adversary_text(old_out / 'analyze')} | "
        f"{_adversary_text(out / 'analyze')} |",
        "",
    ]
    both = [c for c in configs if c in old_configs and any(r.config == c for r in done)]
    if not both:
        return lines
    new_rows = {(r.traffic, r.model): r for r in rows if r.map == TOTAL}
    old_rows = {
        (r["traffic"], r["model"]): TableRow(**(r | {"encounters": None}))
        for r in data["table"]
        if r["map"] == TOTAL
    }
    lines += [
        "Total rows of the configurations in both (mean ± std over seeds, runs in brackets):",
        "",
        f"| configuration | Total | {archive} | {name} |",
        "|---|---|---|---|",
    ]
    for config in both:
        for traffic, metric in ARCHIVE_MEASURES:
            cells = [_total_cell(rows.get((traffic, config)), metric) for rows in (old_rows, new_rows)]
            lines.append(f"| {config} | {traffic} {metric} | {cells[0]} | {cells[1]} |")
    return [*lines, ""]
