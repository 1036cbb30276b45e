"""Which runs an experiment has, and which of them are trained, stopped, collected or reusable."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


TRAIN_MAP = "town-a"
"""The paper trains in one town (Town 02) and evaluates in three; ours trains in town-a."""


ARTEFACTS = ("config.json", "summary.json", "metrics.jsonl", "policy.bin")
"""The files of a finished run that are kept (and committed); checkpoints and replay never are."""

KEPT_IF_WRITTEN = ("scheduler.json",)
"""Kept too where the run wrote them: the adaptive parts' state at the end (``vilta-auto``'s bandit
and ratio controller, its decisions counted). A run without them is complete all the same."""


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


def has_end_files(run: Path) -> bool:
    """A training folder whose learner wrote its end-of-run files (finished or stopped)."""
    return (run / "summary.json").is_file() and (run / "policy.bin").is_file()


def reached_budget(run: Path) -> bool:
    """A training that reached its budget: stopped early (SIGTERM, Ctrl-C), it is resumed instead."""
    if not has_end_files(run):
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
