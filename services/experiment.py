"""``make experiment CONFIGS=sac,vilta-x2,vilta,cat SEEDS=3 STEPS=<budget>``: train, evaluate, report.

For every named configuration and seed it trains one run (``make train CONFIG=<c> SEED=<s>`` with
``RUN_ID=exp-<name>-<c>-s<s>`` under ``RUNS_DIR``, on the training map ``town-a``), then keeps the
run's small artefacts where they can be committed, evaluates the run from them, and rebuilds the
report after every run::

    reports/experiments/<name>.md                      the report (table, curves, budget, cost, ...)
    reports/experiments/<name>/learning_curves.png
    reports/experiments/<name>/results.{md,csv,json}   every run's episodes, one table
    reports/experiments/<name>/runs/<run>/             one finished run, small enough to commit:
        config.json summary.json metrics.jsonl policy.bin   (never replay buffers or checkpoints)
        usage.json          its edit log digested: edits by status, recorded and estimated VLM tokens
        provenance.json     where and with what it was trained (hardware, torch, commit, backend)
        eval/results.json   its evaluation (also .md, .csv); ``make eval RUN=<this folder>`` redoes it

A run whose artefacts are there is neither trained nor copied again; its evaluation is reused when
it was made with the same settings (maps, episodes, duration, routes, editor backend), else redone
from ``policy.bin``. So a later session, on another machine, carries on where the last one stopped,
and ``REPORT_ONLY=1`` rebuilds the report from what is committed. An interrupted training resumes
from its checkpoint in ``RUNS_DIR``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from proto.logs import setup_logging
from proto.runconfig import available_configs, load_run_config
from proto.source import source_commit
from services.checkpoints import checkpoint_curves, evaluate_checkpoints, read_metrics
from services.evalnoise import noise_markdown, noise_rows
from services.evaluate import eval_settings, evaluate, read_results, write_results
from services.metrics_table import (
    ABLATION_METRICS,
    TOTAL,
    EpisodeResult,
    TableRow,
    ablation_markdown,
    table,
)
from services.threat_summary import analyze_once, threat_markdown

ROOT = Path(__file__).resolve().parent.parent
PAPER_STEPS = 1_000_000
"""The paper's budget (its "Hyperparameters" table: total timesteps); a report states its own as a
fraction of it."""
TRAIN_MAP = "town-a"
"""The paper trains in one town (Town 02) and evaluates in three; ours trains in town-a."""
ABLATION_REFERENCE = "vilta-x2"
"""The paper's ablation table varies one thing at a time from its main VILTA, x2."""
ARTEFACTS = ("config.json", "summary.json", "metrics.jsonl", "policy.bin")
"""The files of a finished run that are kept (and committed); checkpoints and replay never are."""

CHARS_PER_TOKEN = 4.0
"""Text tokens are estimated as characters / 4, Google's rule of thumb for Gemini models
(ai.google.dev/gemini-api/docs/tokens); number-heavy JSON may take more tokens than that."""
GEMINI_IMAGE_TOKENS = 258
"""Gemini 2.x bills an image with both sides <= 384 px as 258 tokens, a larger one as 258 per
768 x 768 tile (ai.google.dev/gemini-api/docs/tokens)."""
EXAMPLE_PRICES = {"input_per_mtok": 0.30, "output_per_mtok": 2.50}
"""[USD per million tokens] used when no ``VILTA_PRICE_*`` is set: gemini-2.5-flash's published
standard paid tier, as the README quotes it (the editor has no built-in price table)."""
NO_VLM_BACKENDS = frozenset({"resample"})
"""Editor backends that never ask a VLM (CAT's resampler): their edits have no VLM cost to estimate.
The offline ``scripted`` backend stands where the paper's VLM answers, so its edits are estimated."""
PAPER_CLAIMS = {
    ("vilta-x2", "sac", "CR"): -0.285,
    ("vilta-x2", "cat", "CR"): -0.394,
    ("vilta-x2", "sac", "RC"): 0.133,
    ("vilta-x2", "cat", "RC"): 0.253,
}
"""The paper's comparison table ("Performance comparison with several baselines"), Total
Challenging: VILTA (x2, our ``vilta-x2``) against VLM-RL (our ``sac`` stands there) and CAT. Only
that pair of configurations is compared with them: the paper's table has no x8 row."""


@dataclass(frozen=True)
class PlannedRun:
    config: str
    seed: int
    name: str
    """``exp-<experiment>-<config>-s<seed>``: the training folder's and the artefact folder's name."""


def plan(name: str, configs: list[str], seeds: int) -> list[PlannedRun]:
    """Seed-major: every configuration's seed 0 first, so that a campaign cut short by the end of a
    session has compared all configurations on one seed before it adds seeds."""
    return [PlannedRun(c, s, f"exp-{name}-{c}-s{s}") for s in range(seeds) for c in configs]


def trained_steps_of(art: Path) -> int | None:
    """The ``STEPS`` a collected run was trained with (its learner settings), if recorded."""
    config = json.loads((art / "config.json").read_text())
    steps = (config.get("settings") or {}).get("steps")
    return int(steps) if steps is not None else None


def reusable(report_dir: Path, run: PlannedRun, steps: int | None) -> Path | None:
    """A run of the same configuration, seed and budget collected by another experiment.

    Training is what costs (hours on these 2 cores); ``make experiment CONFIGS=sac,sac-bf16`` after
    the main comparison takes its ``sac`` seeds from there instead of training them again."""
    for art in sorted(report_dir.glob(f"*/runs/exp-*-{run.config}-s{run.seed}")):
        if trained_as(art, run.config, steps):
            return art
    return None


def trained_as(art: Path, config: str, steps: int | None) -> bool:
    """A collected run of ``config`` trained with ``STEPS=steps``."""
    if not collected(art) or steps is None:
        return False
    provenance = (
        json.loads((art / "provenance.json").read_text()) if (art / "provenance.json").is_file() else {}
    )
    return provenance.get("config") == config and trained_steps_of(art) == steps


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


def ended(run: Path) -> bool:
    """A training folder whose learner wrote its end-of-run files (finished or stopped)."""
    return (run / "summary.json").is_file() and (run / "policy.bin").is_file()


def finished(run: Path) -> bool:
    """A training that reached its budget: stopped early (SIGTERM, Ctrl-C), it is resumed instead."""
    if not ended(run):
        return False
    stop_reason = json.loads((run / "summary.json").read_text()).get("stop_reason") or ""
    return stop_reason.startswith("finished")


def collected(art: Path) -> bool:
    """An artefact folder with every file a report and ``make eval`` need."""
    return all((art / f).is_file() for f in ARTEFACTS)


def train_one(work: Path, run: PlannedRun, args: argparse.Namespace) -> int:
    """``make train`` for one (config, seed) on the training map; resumes an interrupted run."""
    env = dict(os.environ) | {
        "CONFIG": run.config,
        "SEED": str(run.seed),
        "RUN_ID": work.name,
        "RUNS_DIR": str(work.parent),
        # make exports its command line: MAPS= of the evaluation must not become the scheduler's.
        "MAPS": args.train_maps,
    }
    env.pop("RESUME", None)
    env.pop("RATIO", None)  # each configuration names its ratio (vilta-x2 must not run at RATIO=8)
    if (work / "checkpoints").is_dir() and any((work / "checkpoints").iterdir()):
        env["RESUME"] = str(work)
    for flag, var in (("steps", "STEPS"), ("learning_starts", "LEARNING_STARTS"), ("actors", "ACTORS")):
        value = getattr(args, flag)
        if value is not None:
            env[var] = str(value)
    return subprocess.call([sys.executable, "-m", "services.train"], env=env, cwd=ROOT)


def hardware() -> str:
    import torch

    gpu = f"CUDA {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "no GPU"
    return (
        f"{os.cpu_count()} cores ({platform.processor() or platform.machine()}), {gpu}, "
        f"torch {torch.__version__}, python {platform.python_version()}, {platform.system()}"
    )


def edit_log_digest(log: Path) -> dict[str, Any]:
    """Counts and tokens of a run's edit log (``edits.jsonl``; each line holds the request sent).

    Recorded tokens are what a VLM backend reported (0 for the offline ones). Estimated tokens are
    what the paper's Gemini would have been sent and answered for the same requests: the prompt the
    editor builds for each recorded request (``editor_service.prompt.build_prompt``) at
    ``CHARS_PER_TOKEN``, the BEV image at ``GEMINI_IMAGE_TOKENS`` per 768-px tile, and the recorded
    answer's JSON (the same shape a VLM writes) as the completion. Thinking tokens are none: the
    Gemini backend asks for a thinking budget of 0. Repair prompts after a bad answer are not counted.
    """
    from editor_service.prompt import build_prompt
    from proto.edit import EditRequest

    digest: dict[str, Any] = {
        "edits": 0,
        "by_status": {},
        "by_backend": {},
        "recorded_prompt_tokens": 0,
        "recorded_completion_tokens": 0,
        "recorded_total_tokens": 0,
        "recorded_cost_usd": 0.0,
        "estimated_prompt_tokens": 0,
        "estimated_completion_tokens": 0,
    }
    if not log.is_file():
        return digest
    with log.open() as f:
        for line in f:
            if not line.strip():
                continue
            row = json.loads(line)
            response = row.get("response") or {}
            digest["edits"] += 1
            for key, value in (
                ("by_status", response.get("status")),
                ("by_backend", response.get("backend")),
            ):
                digest[key][str(value)] = digest[key].get(str(value), 0) + 1
            usage = response.get("usage") or {}
            for key in ("prompt_tokens", "completion_tokens", "total_tokens"):
                digest[f"recorded_{key}"] += int(usage.get(key, 0))
            digest["recorded_cost_usd"] += float(usage.get("cost_usd", 0.0))
            request = EditRequest.model_validate(row["request"])
            tiles = math.ceil(request.bev.width_px / 768) * math.ceil(request.bev.height_px / 768)
            image = GEMINI_IMAGE_TOKENS * (
                1 if max(request.bev.width_px, request.bev.height_px) <= 384 else tiles
            )
            digest["estimated_prompt_tokens"] += image + round(len(build_prompt(request)) / CHARS_PER_TOKEN)
            if row.get("answer") is not None:
                digest["estimated_completion_tokens"] += round(
                    len(json.dumps(row["answer"])) / CHARS_PER_TOKEN
                )
    return digest


def prices() -> tuple[dict[str, float], str]:
    """The configured VLM prices, else ``EXAMPLE_PRICES``; and where they came from."""
    from editor_service.settings import EditorSettings

    configured = EditorSettings().prices
    if configured:
        return configured, "VILTA_PRICE_INPUT_PER_MTOK / VILTA_PRICE_OUTPUT_PER_MTOK"
    return dict(EXAMPLE_PRICES), "gemini-2.5-flash standard paid tier (README), no VILTA_PRICE_* set"


def estimated_cost_usd(digest: dict[str, Any], price: dict[str, float]) -> float:
    return (
        digest["estimated_prompt_tokens"] * price["input_per_mtok"]
        + digest["estimated_completion_tokens"] * price["output_per_mtok"]
    ) / 1e6


def collect(work: Path, art: Path, run: PlannedRun, train_maps: str) -> None:
    """Copy a finished training's small files into its artefact folder, with its usage and origin."""
    art.mkdir(parents=True, exist_ok=True)
    for name in ARTEFACTS:
        shutil.copy2(work / name, art / name)
    (art / "usage.json").write_text(json.dumps(edit_log_digest(work / "edits.jsonl"), indent=2) + "\n")
    config = json.loads((work / "config.json").read_text())
    run_config = config.get("run_config") or {}
    from editor_service.settings import EditorSettings

    provenance = {
        "config": run.config,
        "seed": run.seed,
        "hardware": hardware(),
        "device": json.loads((work / "summary.json").read_text()).get("device"),
        "editor_backend": "none (ratio 0)"
        if (json.loads((work / "summary.json").read_text()).get("schedule") or {}).get("ratio") == 0
        else os.environ.get("VILTA_EDITOR_BACKEND")
        or (run_config.get("editor") or {}).get("backend")
        or EditorSettings().backend,
        "train_maps": train_maps,
        # The commit the learner recorded when it started (the one that trained), else today's.
        "commit": config.get("commit") or source_commit(),
        "collected": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    (art / "provenance.json").write_text(json.dumps(provenance, indent=2) + "\n")


def evaluated(art: Path, settings: dict[str, Any]) -> bool:
    results = art / "eval" / "results.json"
    return results.is_file() and read_results(results)[1].get("eval") == settings


def evaluate_run(art: Path, settings: dict[str, Any], workers: int) -> None:
    """``make eval RUN=<art>`` with the experiment's settings, written to ``<art>/eval/``."""
    start = time.monotonic()
    env = {"duration": settings["duration_s"]} if settings["duration_s"] else None
    results = evaluate([str(art)], settings["maps"], settings["episodes"], workers=workers, env=env)
    wall = time.monotonic() - start
    meta = {
        "eval": settings,
        "wall_s": round(wall, 1),
        "hardware": hardware(),
        "summary": f"{len(results)} episodes in {wall:.0f} s, deterministic policy, fixed routes",
    }
    write_results(results, art / "eval", meta)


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
    axes[0].legend()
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
                    "ratio": abs(delta) / spread if spread > 0 else math.inf if delta else 0.0,
                    "runs": runs,
                    # the seeds the spread was measured over (the yardstick's where it stood in
                    # for one-seed rows); under 2 there is no spread
                    "spread_seeds": spread_seeds,
                }
            )
    return out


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
    candidates = [c for c in configs if c not in ("sac", "cat")]
    for baseline in ("sac", "cat"):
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
    lines = [body.strip(), ""]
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


def load_artefacts(art: Path, run: PlannedRun) -> list[EpisodeResult]:
    """A run's evaluated episodes, labelled by its run name (not the path it was evaluated under)."""
    episodes, _ = read_results(art / "eval" / "results.json")
    return [replace(e, seed_run=run.name) for e in episodes]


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
    budget = (
        f"{steps[0]:,}" if len(steps) == 1 else f"{steps[0]:,}-{steps[-1]:,}" if steps else "no"
    ) + " env steps per run"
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
    if steps and steps[-1] < PAPER_STEPS // 10:
        lines += [
            f"> **A small budget**: {steps[-1]:,} env steps is {steps[-1] / PAPER_STEPS:.2%} of the paper's "
            f"{PAPER_STEPS:,}. Read the numbers as this budget's, not as the method's.",
            "",
        ]
    if results:
        rows = table(results)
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
            "## Evaluation noise against the seeds' spread (Total rows)",
            "",
            noise_markdown(noise_rows(results)),
        ]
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
        lines += training_end({c: p for c, p in by_config.items() if p})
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
        facts = statement_skeleton(rows, configs, train_map, yardstick)
        lines += facts[:2] + written_statement(out, done) + facts[2:]
    lines += runs_section(done, out)
    report = report_dir / f"{name}.md"
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text("\n".join(lines).rstrip() + "\n")
    return report


RESTART_GAP_S = 300.0
"""A pause between two metrics rows longer than this is a stop and a resume, not training (rows come
every few seconds)."""


def training_wall(summary: dict[str, Any], metrics: list[dict[str, Any]]) -> tuple[float, int]:
    """The wall time a run trained for, and in how many segments. A run resumed from its checkpoint
    (``summary["resumed"]``) reports only its last segment's ``wall_s``; its whole time is the sum of
    the spans between consecutive metrics rows within each segment. A segment ends where the env
    steps go back (the resume restarts from the checkpoint) or where the rows pause for more than
    :data:`RESTART_GAP_S`. What a segment spent before its first row (start-up) is not counted."""
    if not summary.get("resumed") or len(metrics) < 2:
        return float(summary.get("wall_s", summary.get("wall_time_s", 0.0))), 1  # the older summaries' key
    total, segments = 0.0, 1
    for before, after in itertools.pairwise(metrics):
        span = after["time"] - before["time"]
        if after["env_steps"] < before["env_steps"] or span > RESTART_GAP_S:
            segments += 1
        else:
            total += span
    return total, segments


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
        f"({total_train / 3600:.1f} h). A run stopped and resumed from its checkpoint trained in segments: "
        "its wall is the sum of the spans between its metrics rows within each segment (start-ups not "
        "counted), and the env steps after its last checkpoint were trained again.",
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


def main(argv: list[str] | None = None) -> int:
    setup_logging()  # diagnostics (env, editor backends) as one-line log records, as the services log
    parser = argparse.ArgumentParser(prog="python -m services.experiment", description=__doc__.split("\n")[0])
    parser.add_argument("--configs", default="sac,vilta")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--steps", type=int, default=None, help="env steps per run (default: make train's)")
    parser.add_argument("--learning-starts", type=int, default=None)
    parser.add_argument("--actors", type=int, default=None)
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per map and traffic")
    parser.add_argument("--maps", default="town-a,town-b,town-c", help="evaluation maps")
    parser.add_argument("--train-maps", default=TRAIN_MAP, help="training maps (the scheduler's MAPS)")
    parser.add_argument("--name", default=None, help="default: the configs joined by '-'")
    parser.add_argument("--report-only", action="store_true", help="train and evaluate nothing")
    parser.add_argument(
        "--eval-duration",
        type=float,
        default=float(os.environ["EVAL_DURATION"]) if os.environ.get("EVAL_DURATION") else None,
        help="evaluation episode time limit [s] (default: the env's, 120; env EVAL_DURATION)",
    )
    parser.add_argument("--eval-workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=0,
        help="after training, evaluate the run's checkpoints about every N updates (0: none)",
    )
    parser.add_argument(
        "--analyze",
        type=int,
        default=0,
        help="first, `make analyze N=<this>` at this commit into <name>/analyze/ (0: none)",
    )
    parser.add_argument(
        "--checkpoint-episodes", type=int, default=20, help="checkpoint evaluation routes (training map)"
    )
    # Environment defaults, so that `make experiment` (which passes neither flag) can be pointed
    # elsewhere too: RUNS_DIR as for `make train`, REPORTS_DIR for the report.
    parser.add_argument("--runs-dir", default=os.environ.get("RUNS_DIR") or "runs")
    parser.add_argument("--reports-dir", default=os.environ.get("REPORTS_DIR") or "reports/experiments")
    args = parser.parse_args(argv)
    configs = [c for c in args.configs.split(",") if c]
    args.maps_list = [m for m in args.maps.split(",") if m]
    try:
        for config in configs:
            load_run_config(config)
    except ValueError as err:
        print(f"make experiment: {err}", file=sys.stderr)
        return 2
    if args.seeds < 1:
        print(f"make experiment: SEEDS must be >= 1 (known configs: {', '.join(available_configs())})")
        return 2
    name = args.name or "-".join(configs)
    runs_dir, report_dir = Path(args.runs_dir), Path(args.reports_dir)
    planned = plan(name, configs, args.seeds)
    settings = eval_settings(args.maps_list, args.episodes, args.eval_duration)
    failed = 0
    train_map = args.train_maps.split(",")[0]
    if args.analyze and not args.report_only:
        analyze_once(report_dir / name / "analyze", args.analyze)
    for run in planned:
        work, art = runs_dir / run.name, report_dir / name / "runs" / run.name
        changed = False
        donor = None if collected(art) or args.report_only else reusable(report_dir, run, args.steps)
        if collected(art):
            print(f"experiment {name}: {run.name} finished before, not retrained", flush=True)
        elif args.report_only:
            continue
        elif donor is not None:
            print(f"experiment {name}: {run.name} reuses {donor} (same config, seed and STEPS)", flush=True)
            shutil.copytree(donor, art, dirs_exist_ok=True)  # its evaluation too, if the settings match
            provenance = json.loads((art / "provenance.json").read_text())
            (art / "provenance.json").write_text(
                json.dumps(provenance | {"reused_from": str(donor)}, indent=2) + "\n"
            )
            changed = True
        else:
            if not finished(work):
                print(f"experiment {name}: training {run.name}", flush=True)
                code = train_one(work, run, args)
                if code != 0 or not finished(work):
                    print(
                        f"experiment {name}: {run.name} failed (exit {code}); rerun to resume",
                        file=sys.stderr,
                    )
                    failed = code or 1
                    break
            collect(work, art, run, args.train_maps)
            changed = True
        if args.checkpoint_every and not args.report_only and (work / "checkpoints").is_dir():
            # while the training folder (not committed) is here: its checkpoints' curve, both kinds
            evaluate_checkpoints(
                work,
                art,
                train_map,
                args.checkpoint_episodes,
                args.checkpoint_every,
                args.eval_workers,
                ("normal", "challenging"),
            )
        if not evaluated(art, settings):
            if args.report_only:
                print(f"experiment {name}: {run.name} has no evaluation with these settings", flush=True)
                continue
            print(f"experiment {name}: evaluating {run.name}", flush=True)
            try:
                evaluate_run(art, settings, args.eval_workers)
            except ValueError as err:
                print(f"make experiment: {err}", file=sys.stderr)
                return 2
            changed = True
        if changed:  # a report after every new run: an interrupted session still leaves one
            build_report(name, planned, report_dir, settings, train_map)
    report = build_report(name, planned, report_dir, settings, train_map)
    print(f"experiment {name}: report {report}")
    return failed


if __name__ == "__main__":
    raise SystemExit(main())
