"""``make learning RUN=runs/<id>``: does a trained policy drive? The run's learning check, ready to commit.

It evaluates the run's intermediate policies (``checkpoints/policy-<updates>.bin``, about every
``--every`` updates) and its final one on the fixed evaluation routes of the training town in normal
traffic, and keeps what a reader needs to see when the policy learnt to drive::

    reports/learning/<id>/config.json summary.json metrics.jsonl policy.bin   (the run's small files)
    reports/learning/<id>/provenance.json usage.json                         (as ``make experiment``)
    reports/learning/<id>/eval/results.{md,csv,json}   the final policy, normal and challenging traffic
                                                      (``make eval RUN=reports/learning/<id>`` redoes it)
    reports/learning/<id>/checkpoints.json             RC, CR, AS per evaluated checkpoint
    reports/learning/<id>/learning_curve.png           training curves with the checkpoints' evaluations
    reports/learning/<id>/README.md                    the table, and the first budget that meets the goal

The goal is the learning issue's: route completion >= ``RC_GOAL`` and crash rate <= ``CR_GOAL`` over
20 evaluation episodes of town-a in normal traffic. A checkpoint evaluated before with the same
settings is not evaluated again, so the command can be rerun as a run grows.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from proto.logs import setup_logging
from services.adaptive_plots import adaptive_curves
from services.checkpoints import evaluate_checkpoints, point_figures, read_metrics
from services.evaluate import eval_settings
from services.experiment import (
    PlannedRun,
    collect,
    evaluate_run,
    evaluated,
    hardware,
    has_end_files,
    training_wall,
)
from services.metrics_table import EpisodeResult

RC_GOAL = 0.8
"""Route completion a driving policy reaches (the learning issue's goal)."""
CR_GOAL = 0.2
"""Crash rate a driving policy stays under."""


def drives(point: dict[str, Any]) -> bool:
    return point["RC"] >= RC_GOAL and point["CR"] <= CR_GOAL


def learning_curve(
    metrics: list[dict[str, Any]], points: list[dict[str, Any]], out: Path, title: str
) -> Path:
    """Training return, route completion and crash rate against env steps, with the evaluations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    panels = (
        ("episode.return", None, "episode return"),
        ("episode.route_completion", "RC", "route completion"),
        ("crash_rate.normal", "CR", "crash rate"),
    )
    for ax, (train_key, eval_key, label) in zip(axes, panels, strict=True):
        rows = [r for r in metrics if train_key in r]
        ax.plot(
            [r["env_steps"] for r in rows],
            [r[train_key] for r in rows],
            color="C0",
            alpha=0.7,
            label="training",
        )
        if eval_key:
            ax.plot(
                [p["env_steps"] for p in points],
                [p[eval_key] for p in points],
                "o-",
                color="C3",
                label="evaluation, normal traffic (fixed routes, deterministic)",
            )
            hard = [p for p in points if "challenging" in p]
            if hard:
                ax.plot(
                    [p["env_steps"] for p in hard],
                    [p["challenging"][eval_key] for p in hard],
                    "s--",
                    color="C1",
                    label="evaluation, challenging traffic",
                )
            goal = RC_GOAL if eval_key == "RC" else CR_GOAL
            ax.axhline(goal, color="grey", linestyle="--", linewidth=1, label=f"goal {goal}")
            ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def report(
    art: Path,
    points: list[dict[str, Any]],
    final: dict[str, Any],
    episodes: int,
    wall: tuple[float, int],
    adaptive: bool = False,
) -> str:
    """The run's ``README.md``: its checkpoints' table, the goal, and the adaptive adversary's plot
    (``adaptive.png``: the ratio and the threat weights over training) where the run had one."""
    config = json.loads((art / "config.json").read_text())
    settings = config.get("settings") or {}
    first = next((p for p in points if drives(p)), None)
    resumed = json.loads((art / "summary.json").read_text()).get("resumed")
    why = "stopped and resumed from its checkpoint" if resumed else "paused, the pauses not counted"
    lines = [
        f"# Learning check: {art.name}",
        "",
        f"`make train CONFIG={settings.get('config') or 'default'} STEPS={settings.get('steps')} "
        f"SEED={settings.get('seed')} PRECISION={settings.get('precision')}`, {hardware()}; "
        + (f"trained in {wall[0] / 60:.0f} min" if wall[0] else "wall time unknown")
        + (f" ({wall[1]} segments: {why})." if wall[1] > 1 else "."),
        "",
        f"Goal: RC >= {RC_GOAL} and CR <= {CR_GOAL} over the {episodes} fixed evaluation routes of "
        "town-a in normal traffic, deterministic policy (`services/learning.py`).",
        "",
        "![learning curve](learning_curve.png)",
        "",
        "Normal traffic:",
        "",
        "| policy | env steps | updates | RC | CR | AS [km/h] | meets the goal | episode ends |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for p in [*points, final]:
        lines.append(
            f"| {p.get('label', 'checkpoint')} | {p['env_steps']} | {p['updates']} | {p['RC']:.2f} "
            f"| {p['CR']:.2f} | {p['AS']:.1f} | {'yes' if drives(p) else 'no'} | "
            + ", ".join(f"{k} {v}" for k, v in p["end_reasons"].items())
            + " |"
        )
    hard = [p for p in [*points, final] if "challenging" in p]
    if hard:
        lines += [
            "",
            "Challenging traffic, the same routes:",
            "",
            "| policy | env steps | updates | RC | CR | AS [km/h] | episode ends |",
            "|---|---|---|---|---|---|---|",
        ]
        for p in hard:
            c = p["challenging"]
            lines.append(
                f"| {p.get('label', 'checkpoint')} | {p['env_steps']} | {p['updates']} | {c['RC']:.2f} "
                f"| {c['CR']:.2f} | {c['AS']:.1f} | "
                + ", ".join(f"{k} {v}" for k, v in c["end_reasons"].items())
                + " |"
            )
    lines += [
        "",
        (
            f"The first policy that meets the goal: {first['env_steps']} env steps "
            f"({first['updates']} updates)."
            if first
            else "No evaluated policy meets the goal yet."
        )
        + (
            ""
            if first is None or drives(final)
            else f" The final policy does not (RC {final['RC']:.2f}, CR {final['CR']:.2f}): the policy"
            " does not hold the goal yet, and the run's own `policy.bin` is what `make train` hands over."
        ),
        "",
        "The final policy in both traffic kinds: [eval/results.md](eval/results.md).",
        "",
    ]
    if adaptive:
        schedule = (json.loads((art / "summary.json").read_text()).get("schedule") or {}).get("adaptive")
        lines += [
            "The adaptive adversary over training: the ratio R (normal episodes per challenging one) and "
            "the bandit's probability of each threat:",
            "",
            "![adaptive adversary](adaptive.png)",
            "",
            f"At the end: `{json.dumps(schedule)}`." if schedule else "",
            "",
        ]
    text = "\n".join(lines)
    (art / "README.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    setup_logging()  # diagnostics (env, editor backends) as one-line log records, as the services log
    parser = argparse.ArgumentParser(prog="python -m services.learning", description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, help="a finished training folder, e.g. runs/sac-s0")
    parser.add_argument(
        "--every", type=int, default=20000, help="evaluate a checkpoint about every N updates"
    )
    parser.add_argument("--episodes", type=int, default=20, help="evaluation routes")
    parser.add_argument("--map", default="town-a", help="the evaluation town (the training town)")
    parser.add_argument("--out", default="reports/learning", help="where <run>/ is written")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--traffic",
        default="normal",
        help="checkpoints' traffic kinds: normal, or normal,challenging (the final policy gets both)",
    )
    args = parser.parse_args(argv)
    run = Path(args.run)
    if not has_end_files(run):
        print(
            f"make learning: {run} is not a finished run (it needs summary.json and policy.bin); "
            f"finish it with `make train RESUME={run}`",
            file=sys.stderr,
        )
        return 2
    if args.every < 1 or args.episodes < 1:
        print("make learning: EVERY and EPISODES must be >= 1", file=sys.stderr)
        return 2
    art = Path(args.out) / run.name
    config = json.loads((run / "config.json").read_text())
    settings = config.get("settings") or {}
    collect(
        run,
        art,
        PlannedRun(settings.get("config") or "default", int(settings.get("seed", 0)), run.name),
        args.map,
    )
    traffic = tuple(t for t in args.traffic.split(",") if t)
    try:
        points = evaluate_checkpoints(run, art, args.map, args.episodes, args.every, args.workers, traffic)
    except ValueError as err:
        print(f"make learning: TRAFFIC={args.traffic}: {err}", file=sys.stderr)
        return 2
    eval_config = eval_settings([args.map], args.episodes, None)
    if not evaluated(art, eval_config):
        evaluate_run(art, eval_config, args.workers)
    final_results = json.loads((art / "eval" / "results.json").read_text())["episodes"]
    by_kind = {
        k: point_figures([EpisodeResult(**r) for r in final_results if r["traffic"] == k]) for k in traffic
    }
    summary = json.loads((art / "summary.json").read_text())
    final = {
        "label": "final (policy.bin)",
        "env_steps": summary.get("env_steps", 0),
        "updates": summary.get("updates", 0),
        **by_kind["normal"],
        **({"challenging": by_kind["challenging"]} if "challenging" in by_kind else {}),
    }
    metrics = read_metrics(art / "metrics.jsonl")
    learning_curve(
        metrics, [*points, final], art / "learning_curve.png", f"{run.name}: learning to drive (town-a)"
    )
    adaptive = adaptive_curves(metrics, art / "adaptive.png")
    print(report(art, points, final, args.episodes, training_wall(summary, metrics), adaptive))
    print(
        f"written: {art}/README.md, learning_curve.png, checkpoints.json, eval/"
        + (", adaptive.png" if adaptive else "")
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
