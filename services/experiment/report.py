"""The experiment report, ``reports/experiments/<name>.md``, rebuilt from the artefacts present."""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from services.adaptive_plots import adaptive_markdown
from services.campaign_rules import (
    BUDGET_CEILING,
    FLAT_MEASURES,
    SEQUENTIAL_PAIRS,
    Checkpoint,
    budget_markdown,
    provisional_markdown,
    sequential_decisions,
    sequential_markdown,
)
from services.checkpoints import checkpoint_curves, point_figures, read_metrics
from services.evalnoise import noise_markdown, noise_rows
from services.evaluate import read_results, write_results
from services.experiment import goals
from services.experiment.archive import against_archive, commit_lines, steps_range
from services.experiment.artefacts import (
    CHARS_PER_TOKEN,
    GEMINI_IMAGE_TOKENS,
    NO_VLM_BACKENDS,
    RESTART_GAP_S,
    estimated_cost_usd,
    evaluated,
    load_artefacts,
    prices,
    training_wall,
)
from services.experiment.plan import TRAIN_MAP, PlannedRun, collected, trained_steps_of
from services.experiment.stats import (
    ABLATION_REFERENCE,
    differences,
    seed_totals_markdown,
    seed_yardstick,
    totals_by_seed,
)
from services.metrics_table import (
    ABLATION_METRICS,
    TOTAL,
    TableRow,
    ablation_markdown,
    table,
)
from services.threat_summary import threat_markdown

PAPER_STEPS = 1_000_000
"""The paper's budget (its "Hyperparameters" table: total timesteps); a report states its own as a
fraction of it."""


PAPER_CLAIMS = {
    ("vilta-x2", "sac", "CR"): -0.285,
    ("vilta-x2", "cat", "CR"): -0.394,
    ("vilta-x2", "sac", "RC"): 0.133,
    ("vilta-x2", "cat", "RC"): 0.253,
}
"""The paper's comparison table ("Performance comparison with several baselines"), Total
Challenging: VILTA (x2, our ``vilta-x2``) against VLM-RL (our ``sac`` stands there) and CAT. Only
that pair of configurations is compared with them: the paper's table has no x8 row."""


CURVES = (
    ("episode.return", "mean episode return (training)"),
    ("episode.route_completion", "route completion (training)"),
    ("crash_rate.normal", "crash rate, normal-traffic episodes (training)"),
)
"""The learning curves' metrics-row keys and axis labels: return, route completion, crash rate."""


def learning_curves(runs: dict[str, list[Path]], out: Path) -> Path:
    """Each of :data:`CURVES` against env steps: one line per run, a colour per config."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CURVES), figsize=(5.5 * len(CURVES), 4))
    for c, (config, paths) in enumerate(runs.items()):
        for i, path in enumerate(paths):
            metrics = read_metrics(path / "metrics.jsonl")
            for ax, (key, _) in zip(axes, CURVES, strict=True):
                rows = [r for r in metrics if r.get(key) is not None]
                if rows:
                    ax.plot(
                        [r["env_steps"] for r in rows],
                        [r[key] for r in rows],
                        label=config if i == 0 else None,
                        alpha=0.8,
                        color=f"C{c}",
                    )
    for ax, (_, label) in zip(axes, CURVES, strict=True):
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend()
    else:  # runs without metrics rows (a run collected before it logged any): say so, not an empty key
        axes[0].text(0.5, 0.5, "no metrics rows", ha="center", transform=axes[0].transAxes)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


TRAINING_END = 0.1
"""The share of a run's env steps, at its end, over which :func:`training_end` averages its curves."""


def training_end(runs: dict[str, list[Path]]) -> list[str]:
    """Where each config's training curves ended: per run, the mean of :data:`CURVES` (and the
    learner's updates/s) over the metrics rows of the last :data:`TRAINING_END` of its env steps;
    per config, their mean ± std over runs (ddof 0, as the results table)."""
    keys = [key for key, _ in CURVES] + ["updates_per_s"]
    lines = [
        f"Training at its end (per run, the mean of its metrics rows over the last {TRAINING_END:.0%} "
        "of its env steps; mean ± std over runs; the rows are the learner's windows over recent "
        "training episodes, not an evaluation):",
        "",
        "| config | runs | " + " | ".join(keys) + " |",
        "|---|---|" + "---|" * len(keys),
    ]
    for config, paths in runs.items():
        per_run: dict[str, list[float]] = {k: [] for k in keys}
        for path in paths:
            metrics = read_metrics(path / "metrics.jsonl")
            if not metrics:
                continue
            start = (1.0 - TRAINING_END) * max(r["env_steps"] for r in metrics)
            tail = [r for r in metrics if r["env_steps"] >= start]
            for k in keys:
                values = [r[k] for r in tail if r.get(k) is not None]
                if values:
                    per_run[k].append(float(np.mean(values)))
        cells = [
            f"{np.mean(v):.3f} ± {np.std(v):.3f}" if len(v) > 1 else f"{v[0]:.3f}" if v else "—"
            for v in per_run.values()
        ]
        lines.append(f"| {config} | {len(paths)} | " + " | ".join(cells) + " |")
    return [*lines, ""]


HIGHER_IS_BETTER = {"RC": True, "TD": True, "CR": False, "CPM": False, "CS": False, "AS": True}
"""The arrows of the "Performance comparison with several baselines" table."""


def _direction(d: dict[str, Any]) -> str:
    if abs(d["delta"]) < 5e-4:  # what the tables print as +0.000
        return "equal"
    return "better" if (d["delta"] > 0) == HIGHER_IS_BETTER[d["metric"]] else "worse"


def _verdict(d: dict[str, Any]) -> str:
    if d["spread_seeds"] < 2:
        return "one seed: no spread to compare with"
    if d["ratio"] < 1:
        return "within the seeds' spread"
    if d["ratio"] < 2:
        return "1-2x the spread"
    return "more than 2x the spread"


def differences_markdown(diffs: list[dict[str, Any]], candidate: str, baseline: str) -> list[str]:
    lines = [f"**{candidate} against {baseline}**:", ""]
    if any(d["runs"] < 2 <= d["spread_seeds"] for d in diffs):
        seeds = max(d["spread_seeds"] for d in diffs)
        lines += [
            f"One seed of each: the spread is {baseline}'s own between its {seeds} seeds at this "
            "budget (other experiments' runs, `seed_yardstick`), x sqrt(2), what a difference of two "
            f"one-seed runs spreads by if {candidate} varies between seeds as {baseline} does.",
            "",
        ]
    lines += [
        f"| traffic | metric | {candidate} | {baseline} | Δ | Δ relative | seed spread | abs(Δ) / spread "
        f"| {candidate} is |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for d in diffs:
        claim = (candidate, baseline, d["metric"])
        paper = PAPER_CLAIMS.get(claim) if d["traffic"] == "challenging" else None
        note = f"{_direction(d)}, {_verdict(d)}" + (
            f"; paper (x2 vs {baseline}): {paper:+.1%}" if paper is not None else ""
        )
        relative = "n/a" if math.isnan(d["relative"]) else f"{d['relative']:+.1%}"  # a zero baseline
        spread, ratio = (f"{d['spread']:.3f}", f"{d['ratio']:.2f}") if d["spread_seeds"] >= 2 else ("—", "—")
        lines.append(
            f"| {d['traffic']} | {d['metric']} | {d['candidate']:.3f} | {d['baseline']:.3f} | "
            f"{d['delta']:+.3f} | {relative} | {spread} | {ratio} | {note} |"
        )
    beyond = [d for d in diffs if d["spread_seeds"] >= 2 and d["ratio"] >= 1]
    worse = [f"{d['traffic']} {d['metric']}" for d in diffs if _direction(d) == "worse"]
    beyond_named = ", ".join(f"{d['traffic']} {d['metric']} ({_direction(d)})" for d in beyond)
    lines += [
        "",
        f"{len(beyond)} of {len(diffs)} differences are at least the seeds' spread"
        f"{': ' + beyond_named if beyond else ''}. In the direction alone, whatever the spread, "
        f"{candidate} is worse than {baseline} in: {', '.join(worse) or 'none'}.",
        "",
    ]
    return lines


def statement_skeleton(
    rows: list[TableRow], configs: list[str], train_map: str, yardstick: list[TableRow] | None = None
) -> list[str]:
    """Facts the plain statement rests on, computed: differences against the seeds' spread (for
    the ablations' one-seed rows, ``yardstick``'s: the reference's rows over its seeds elsewhere)."""
    lines = [
        "## What the numbers show",
        "",
        "_The plain statement is written from the results; below are the facts it rests on, computed "
        "from the table (Total rows: sums over the maps, as the paper's)._",
        "",
    ]
    unengaged = [
        f"{r.model} on {r.map}"
        for r in rows
        if r.encounters is not None and r.encounters.total == 0 and r.map != TOTAL
    ]
    engaged = [r.encounters for r in rows if r.encounters is not None and r.map != TOTAL]
    if engaged:
        share = sum(e.engaged_episodes for e in engaged) / max(1, sum(e.episodes for e in engaged))
        lines += [f"- Challenging episodes that met the adversary: {share:.0%}.", ""]
    if unengaged:
        lines += [f"- ⚠ Challenging cells without any encounter: {', '.join(unengaged)}.", ""]
    # Each trained variant against the baselines: the VILTA configurations, and the precision
    # check's `sac-bf16` against `sac`.
    # Against `sac`: every trained variant but the x8 CAT (as the 100k comparison read it); against
    # a CAT (x8 `cat`, x2 `cat-x2`): the VILTA configurations.
    vilta = [c for c in configs if c.startswith("vilta")]
    rivals = {"sac": [c for c in configs if c not in ("sac", "cat")], "cat": vilta, "cat-x2": vilta}
    for baseline, candidates in rivals.items():
        if baseline not in configs:
            continue
        for candidate in candidates:
            diffs = differences(rows, candidate, baseline, TOTAL, ("RC", "CR", "CPM", "CS"))
            if diffs:
                lines += differences_markdown(diffs, candidate, baseline)
    reference = ABLATION_REFERENCE
    if reference in configs:
        for other in configs:
            if other != reference and other.startswith("vilta"):
                diffs = differences(rows, other, reference, train_map, ABLATION_METRICS, yardstick)
                if diffs:
                    lines += [f"Ablation on {train_map} (the shape of the paper's ablation table):", ""]
                    lines += differences_markdown(diffs, other, reference)
    return lines


STATEMENT = "statement.md"
"""The plain statement, written by hand from the results into ``<report_dir>/<name>/statement.md``;
its first line names the runs it was written for: ``<!-- runs: exp-a-sac-s0, exp-a-vilta-s0 -->``."""


_RELATIVE_LINK = re.compile(r"\]\((?![a-z][a-z0-9+.-]*:|#|/)([^)\s#]+)")


def _links_from(text: str, out: Path) -> str:
    """``text``'s relative links, written from ``out`` (the statement's folder), rewritten for the
    report one folder up, so a link works in both files."""
    return _RELATIVE_LINK.sub(lambda m: "](" + os.path.relpath(out / m.group(1), out.parent), text)


def written_statement(out: Path, done: list[PlannedRun]) -> list[str]:
    """The hand-written statement, if there is one, flagged when runs were added after it was written
    (the report is rebuilt after every run; the statement is not, and must not pass for current)."""
    path = out / STATEMENT
    if not path.is_file():
        return []
    text = path.read_text().strip()
    first, _, body = text.partition("\n")
    written_for: set[str] = set()
    if first.startswith("<!--") and "runs:" in first:
        names = first.split("runs:", 1)[1].removesuffix("-->")
        written_for = {n.strip() for n in names.split(",") if n.strip()}
    else:
        body = text
    now = {r.name for r in done}
    lines = [_links_from(body.strip(), out), ""]
    if written_for != now:
        added = sorted(now - written_for)
        gone = sorted(written_for - now)
        lines = [
            f"> ⚠ This statement was written for {len(written_for)} run(s) "
            f"({', '.join(sorted(written_for)) or 'none named'}); "
            + (f"added since: {', '.join(added)}" if added else "")
            + ("; " if added and gone else "")
            + (f"no longer in the table: {', '.join(gone)}" if gone else "")
            + ". Read it against the table until it is rewritten.",
            "",
            *lines,
        ]
    return lines


def build_report(
    name: str,
    planned: list[PlannedRun],
    report_dir: Path,
    settings: dict[str, Any],
    train_map: str = TRAIN_MAP,
) -> Path:
    """``<report_dir>/<name>.md`` from the artefacts present (any number of the planned runs)."""
    out = report_dir / name
    done = [
        r for r in planned if collected(out / "runs" / r.name) and evaluated(out / "runs" / r.name, settings)
    ]
    configs = list(dict.fromkeys(r.config for r in planned))
    seeds = max(r.seed for r in planned) + 1
    results = [e for r in done for e in load_artefacts(out / "runs" / r.name, r)]
    summaries = {r.name: json.loads((out / "runs" / r.name / "summary.json").read_text()) for r in done}
    steps = sorted({int(s.get("env_steps", 0)) for s in summaries.values()})
    lines = [
        f"# Experiment `{name}`",
        "",
        f"**Runs done: {len(done)} of {len(planned)} planned** ({len(configs)} configurations x {seeds} "
        f"seed(s): {', '.join(configs)}).",
    ]
    missing = [r.name for r in planned if r not in done]
    if missing:
        lines += [
            "",
            f"Not done yet: {', '.join(missing)}. `make experiment` with the same arguments carries on.",
        ]
    budget = (steps_range(steps) if steps else "no") + " env steps per run"
    fraction = f" = {steps[-1] / PAPER_STEPS:.1%} of the paper's {PAPER_STEPS:,}" if steps else ""
    lines += [
        "",
        f"Budget: {budget}{fraction}. Trained on {train_map}; evaluated on {', '.join(settings['maps'])}, "
        f"{settings['episodes']} episode(s) per map and traffic kind per run"
        + (f", {settings['duration_s']:g} s episodes" if settings["duration_s"] else ", 120 s episodes")
        + f", fixed routes (EVAL_SEED {settings['eval_seed']}), deterministic policy, challenging traffic "
        f"by the `{settings['editor_backend']}` editor backend.",
        "",
    ]
    lines += commit_lines(name, done, out)
    if steps and steps[-1] < PAPER_STEPS // 10:
        lines += [
            f"> **A small budget**: {steps[-1]:,} env steps is {steps[-1] / PAPER_STEPS:.2%} of the paper's "
            f"{PAPER_STEPS:,}. Read the numbers as this budget's, not as the method's.",
            "",
        ]
    rows: list[TableRow] = table(results) if results else []
    if results:
        meta = {"experiment": name, "eval": settings, "runs": [r.name for r in done]}
        meta["summary"] = f"{len(done)} runs, {len(results)} evaluation episodes"
        table_md = write_results(results, out, meta)
        by_config = {c: [out / "runs" / r.name for r in done if r.config == c] for c in configs}
        curves = learning_curves({c: p for c, p in by_config.items() if p}, out / "learning_curves.png")
        lines += [
            "## Results (the shape of the paper's 'Performance comparison with several baselines' table)",
            "",
            table_md,
            f"## Ablation shape: {train_map} (the training map)",
            "",
        ]
        try:
            lines += [ablation_markdown(rows, train_map)]
        except ValueError as err:
            lines += [f"({err})", ""]
        lines += [
            "## Total rows by seed",
            "",
            "Each run's Totals (the sums over the maps, as the Total rows above; 3 decimals, since a "
            "statement reads the seeds one by one):",
            "",
            seed_totals_markdown(results),
            "## Evaluation noise against the seeds' spread (Total rows)",
            "",
            noise_markdown(noise_rows(results)),
        ]
        if any(a in configs and b in configs for a, b in SEQUENTIAL_PAIRS):
            totals = totals_by_seed(results, "challenging", "CR")
            decisions = sequential_decisions(totals)
            lines += ["## The sequential rule (Total challenging CR)", ""]
            if decisions:
                lines += [sequential_markdown(decisions, totals)]
            provisional = provisional_markdown(totals)
            if provisional or not decisions:
                lines += [provisional or "Not read yet: it reads each pair after 3 seeds of both.\n"]
        if (out / "analyze").is_dir():
            lines += ["## The adversary it trained against", "", threat_markdown(out / "analyze")]
        lines += ["## Learning curves", "", f"![learning curves]({name}/{curves.name})", ""]
        points = {
            c: [json.loads((p / "checkpoints.json").read_text())["points"] for p in paths]
            for c, paths in by_config.items()
            if paths and all((p / "checkpoints.json").is_file() for p in paths)
        }
        if points:
            ckpt = checkpoint_curves(points, out / "checkpoint_curves.png")
            lines += [
                f"Evaluation of the runs' checkpoints on {train_map}'s fixed routes, both kinds of "
                "traffic (mean over seeds at each checkpoint; `checkpoints.json` of each run):",
                "",
                f"![checkpoint curves]({name}/{ckpt.name})",
                "",
            ]
            # The budget study's section: one `sac` run trained to the rule's ceiling (a campaign's
            # `sac` at B has no curve past B to read the rule from).
            sac_runs = by_config.get("sac", [])
            to_ceiling = len(sac_runs) == 1 and (trained_steps_of(sac_runs[0]) or 0) >= BUDGET_CEILING
            if to_ceiling and "sac" in points:
                lines += [
                    "## The budget B (the rule on `sac`'s checkpoints, town-a, normal traffic)",
                    "",
                    budget_markdown(budget_points(by_config["sac"][0])),
                ]
        lines += training_end({c: p for c, p in by_config.items() if p})
        lines += adaptive_markdown(
            {r.name: read_metrics(out / "runs" / r.name / "metrics.jsonl") for r in done},
            summaries,
            out,
            name,
        )
        reference_runs = [r for r in done if r.config == ABLATION_REFERENCE]
        yardstick = (
            seed_yardstick(
                report_dir,
                ABLATION_REFERENCE,
                trained_steps_of(out / "runs" / reference_runs[0].name),
                settings,
            )
            if len(reference_runs) == 1
            else []
        )
        if goals.applies(configs, settings["maps"]):
            follower = goals.follower_rows(report_dir, settings)
            lines += goals.goals_markdown(rows, follower, configs, train_map)
        facts = statement_skeleton(rows, configs, train_map, yardstick)
        lines += facts[:2] + written_statement(out, done) + facts[2:]
    elif (out / "analyze").is_dir():  # made before the first run trains: the adversary is known first
        lines += ["## The adversary it trains against", "", threat_markdown(out / "analyze")]
    lines += against_archive(name, report_dir, planned, done, settings, rows)
    lines += runs_section(done, out)
    report = report_dir / f"{name}.md"
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text("\n".join(lines).rstrip() + "\n")
    return report


def budget_points(art: Path) -> list[Checkpoint]:
    """A run's evaluated checkpoints in normal traffic and, where it was evaluated on the same routes
    with as many episodes, its final policy at the run's last env step: the budget rule's curve."""
    data = json.loads((art / "checkpoints.json").read_text())
    points = [Checkpoint(p["env_steps"], {m: p[m] for m in FLAT_MEASURES}) for p in data["points"]]
    results, summary = art / "eval" / "results.json", art / "summary.json"
    if not (results.is_file() and summary.is_file() and data.get("eval")):
        return points
    episodes, meta = read_results(results)
    same = {k: data["eval"].get(k) for k in ("duration_s", "eval_seed", "env", "editor_backend")}
    final = [r for r in episodes if r.map == data["eval"]["maps"][0] and r.traffic == "normal"]
    steps = int(json.loads(summary.read_text()).get("env_steps", 0))
    if (
        {k: meta.get("eval", {}).get(k) for k in same} == same
        and len(final) == data["eval"]["episodes"]
        and steps > max((p.env_steps for p in points), default=0)
    ):
        figures = point_figures(final)
        points.append(Checkpoint(steps, {m: figures[m] for m in FLAT_MEASURES}))
    return points


def runs_section(done: list[PlannedRun], out: Path) -> list[str]:
    price, price_source = prices()
    lines = [
        "## Runs, hardware and cost",
        "",
        "| run | env steps | train wall [s] | eval wall [s] | device | editor backend "
        "| edits (edited / fallback) | VLM tokens recorded | cost recorded [USD] "
        "| est. Gemini tokens in / out | est. cost [USD] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    hardware_seen: dict[str, list[str]] = {}
    total_train = total_est = 0.0
    total_edits = 0
    vlm_configs: dict[str, list[tuple[float, int, int]]] = {}  # config: (est. USD, edits, env steps)
    for r in done:
        art = out / "runs" / r.name
        summary = json.loads((art / "summary.json").read_text())
        provenance = (
            json.loads((art / "provenance.json").read_text()) if (art / "provenance.json").is_file() else {}
        )
        usage = json.loads((art / "usage.json").read_text()) if (art / "usage.json").is_file() else None
        _, eval_meta = read_results(art / "eval" / "results.json")
        hardware_seen.setdefault(provenance.get("hardware", "not recorded"), []).append(r.name)
        wall, segments = training_wall(summary, read_metrics(art / "metrics.jsonl"))
        total_train += wall
        shown_wall = f"{wall:.0f}" + (f" ({segments} segments)" if segments > 1 else "")
        if usage is None:
            edits = tokens = cost = est_tokens = est_cost = "not recorded"
        else:
            status = usage["by_status"]
            edits = f"{status.get('edited', 0)} / {status.get('fallback', 0)}"
            tokens, cost = str(usage["recorded_total_tokens"]), f"{usage['recorded_cost_usd']:.4f}"
            backends = set(usage.get("by_backend") or {})
            if backends and backends <= NO_VLM_BACKENDS:
                est_tokens = est_cost = f"— (no VLM: {', '.join(sorted(backends))})"
            else:
                est = estimated_cost_usd(usage, price)
                total_est += est
                total_edits += usage["edits"]
                if usage["edits"]:
                    vlm_configs.setdefault(r.config, []).append(
                        (est, usage["edits"], int(summary.get("env_steps", 0)))
                    )
                est_tokens = (
                    f"{usage['estimated_prompt_tokens']:,} / {usage['estimated_completion_tokens']:,}"
                )
                est_cost = f"{est:.4f}"
        lines.append(
            f"| {r.name} | {summary.get('env_steps', '?')} | {shown_wall} | {eval_meta.get('wall_s', '?')} | "
            f"{summary.get('device', '?')} | {provenance.get('editor_backend', '?')} | {edits} | {tokens} | "
            f"{cost} | {est_tokens} | {est_cost} |"
        )
    lines += [
        "",
        f"Training wall time, summed over the {len(done)} runs: {total_train:.0f} s "
        f"({total_train / 3600:.1f} h). A run stopped and resumed from its checkpoint trained in segments "
        f"(a pause of its metrics rows over {RESTART_GAP_S / 60:.0f} min, such as a stopped process tree, "
        "also starts one): its wall is the sum of the spans between its metrics rows within each segment "
        "(start-ups and pauses not counted), and the env steps after its last checkpoint were trained again.",
        "",
        "Hardware (recorded when each run's artefacts were collected):",
        "",
    ]
    lines += [f"- {hw}: {len(names)} run(s)" for hw, names in hardware_seen.items()]
    per_edit = total_est / total_edits if total_edits else 0.0
    at_paper = [
        f"`{config}` about {sum(e for e, _, _ in runs) / sum(n for _, _, n in runs) * PAPER_STEPS:.2f} USD "
        f"({sum(k for _, k, _ in runs) / len(runs):.0f} edits per run of ~{runs[0][2]:,} steps)"
        for config, runs in vlm_configs.items()
        if sum(n for _, _, n in runs)
    ]
    lines += [
        "",
        f"**Estimated VLM cost** (the recorded tokens are 0 where no VLM key was used): what the paper's "
        f"Gemini would have cost for the same {total_edits} edit requests, {total_est:.4f} USD over these "
        f"runs, {per_edit:.5f} USD per edit (CAT's resampled futures never go to a VLM and are left out). "
        f"A run of the paper's {PAPER_STEPS:,} steps, at each configuration's edits per env step here: "
        f"{'; '.join(at_paper) or 'no configuration made VLM edits'}. How: prompt tokens are the prompt "
        f"the editor builds for each recorded request (`build_prompt`) at {CHARS_PER_TOKEN:g} characters "
        f"per token, plus {GEMINI_IMAGE_TOKENS} per BEV image (<= 384 px a side); completion tokens are "
        f"the recorded answer's JSON at the same rate, no thinking tokens (the editor's default model, "
        f"gemini-2.5-flash, runs with thinking off: budget 0); "
        f"repair prompts are not counted. Prices: {price['input_per_mtok']:g} / "
        f"{price['output_per_mtok']:g} USD per million input / output tokens ({price_source}).",
    ]
    return lines
