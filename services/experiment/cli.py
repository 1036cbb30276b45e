"""``python -m services.experiment``: train, evaluate and report every planned run, skipping what is done."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from proto.logs import setup_logging
from proto.runconfig import available_configs, load_run_config
from services.checkpoints import evaluate_checkpoints
from services.evaluate import eval_settings
from services.experiment.artefacts import collect, evaluate_run, evaluated
from services.experiment.plan import (
    TRAIN_MAP,
    PlannedRun,
    collected,
    plan,
    reached_budget,
    reusable,
    train_one,
)
from services.experiment.report import build_report
from services.experiment.stats import sequential_runs
from services.threat_summary import analyze_once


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
        "--analyze-k",
        type=int,
        default=1,
        help="that analysis's risky cars per encounter (`make analyze K=`)",
    )
    parser.add_argument(
        "--checkpoint-episodes", type=int, default=20, help="checkpoint evaluation routes (training map)"
    )
    parser.add_argument(
        "--sequential",
        action="store_true",
        help="after the planned seeds, the campaign's sequential rule: seeds 3 and 4 of both configurations "
        "of every pair it sends on (services.campaign_rules)",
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
    report_dir = Path(args.reports_dir)
    planned = plan(name, configs, args.seeds)
    settings = eval_settings(args.maps_list, args.episodes, args.eval_duration)
    train_map = args.train_maps.split(",")[0]
    if args.analyze and not args.report_only:
        analyze_once(report_dir / name / "analyze", args.analyze, k=args.analyze_k)
    failed = carry_out(planned, planned, name, args, settings)
    if args.sequential and not failed:
        # the rule reads the first 3 seeds' results, so it adds the same runs on every rerun
        added = sequential_runs(name, planned, report_dir, settings)
        if added:
            print(
                f"experiment {name}: the sequential rule adds {', '.join(r.name for r in added)}", flush=True
            )
            planned = planned + added
            failed = carry_out(added, planned, name, args, settings)
    report = build_report(name, planned, report_dir, settings, train_map)
    print(f"experiment {name}: report {report}")
    return failed


def carry_out(
    runs: list[PlannedRun], planned: list[PlannedRun], name: str, args: argparse.Namespace, settings: dict
) -> int:
    """Train (or reuse), collect, checkpoint-evaluate and evaluate each of ``runs`` that is not done,
    rebuilding the report over ``planned`` after each; the exit code of the first run that fails
    to train (and nothing after it), else 0."""
    runs_dir, report_dir = Path(args.runs_dir), Path(args.reports_dir)
    train_map = args.train_maps.split(",")[0]
    failed = 0
    for run in runs:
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
            if not reached_budget(work):
                print(f"experiment {name}: training {run.name}", flush=True)
                code = train_one(work, run, args)
                if code != 0 or not reached_budget(work):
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
    return failed


if __name__ == "__main__":
    raise SystemExit(main())
