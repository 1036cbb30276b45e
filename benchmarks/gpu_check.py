"""The GPU path in five minutes: ``benchmarks/gpu_check.sh`` (``python -m benchmarks.gpu_check``).

GPU time is rare and short here, so one command measures what the CPU machines cannot and writes
every figure to one JSON file::

    benchmarks/gpu_check.sh                      # DEVICE=cuda: ~1 min of learners, ~3 min of stack
    benchmarks/gpu_check.sh --out gpu.json       # elsewhere than bench/gpu_check.json
    benchmarks/gpu_check.sh --dry-run            # on a CPU in seconds: the same code, tiny counts,
                                                 # the stack planned (its settings checked), not run

1. ``learner_updates_per_s.{vector,bev}.{fp32,bf16}``: the standalone learner
   (``benchmarks.learner.standalone_learner``: the paper's sizes, synthetic data) on the device,
   ``Learner.updates`` timed for ``LEARNER_SECONDS`` each after a warm-up, the device synchronised
   before the clock stops (goal on an H100: bev >= 500).
2. ``stack.*``: ``make train DEVICE=cuda OBS=bev`` (``benchmarks.train.run_stack``: the launcher on
   docker-compose.yml) with ``STACK_ACTORS`` actors for ``STACK_SECONDS``, stopped as Ctrl-C stops
   it; its env steps/s and updates/s over the steady part of the learning phase, the mean policy
   lag and the lost chunks (goal: >= 300 env steps/s, 0 lost).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from benchmarks.learner import standalone_learner
from benchmarks.machine import machine_rows
from benchmarks.train import run_stack
from learner.config import LearnerSettings

LEARNER_SECONDS = 8.0
"""How long each learner figure is timed (after its warm-up); 4 figures."""
STACK_SECONDS = 170.0
"""The stack's wall time, start-up and random warm-up included."""
STACK_ACTORS = 8
"""Actors of the stack (``ENVS_PER_ACTOR`` envs each: 16 towns on a 16-core machine)."""
STACK_ENVS_PER_ACTOR = 2
STACK_LEARNING_STARTS = 3_000
"""Random-action steps before the first update: ~10 s at the goal's rate, so most of the run learns."""
STACK_TORCH_THREADS = 2
"""The CUDA learner's CPU threads (it launches kernels; the cores go to the actors)."""


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def learner_rate(obs: str, precision: str, device: str, seconds: float, warmup: int) -> float:
    """Updates/s of the standalone learner on ``device``: ``warmup`` updates, a short calibration,
    then as many updates as fill ``seconds``."""
    learner = standalone_learner(obs, precision, device)
    learner.updates(warmup)
    _sync(device)
    start = time.perf_counter()
    learner.updates(warmup)
    _sync(device)
    per_update = (time.perf_counter() - start) / max(warmup, 1)
    n = max(1, int(seconds / max(per_update, 1e-6)))
    start = time.perf_counter()
    learner.updates(n)
    _sync(device)
    return n / (time.perf_counter() - start)


def stack_env(device: str) -> dict[str, str]:
    """The stack's settings beyond ``run_stack``'s own (a run of the paper's input on ``device``)."""
    return {"DEVICE": device, "ENVS_PER_ACTOR": str(STACK_ENVS_PER_ACTOR), "MAX_POLICY_LAG": "4"}


def check(device: str, dry_run: bool, save: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    """Every figure of the module docstring; ``save`` gets them after each stage (what a stage
    measured survives the next one failing or the wall-clock limit)."""
    figures: dict[str, Any] = {**machine_rows(), "gpu_check.device": device, "gpu_check.dry_run": dry_run}
    if device.startswith("cuda"):
        figures["machine.gpu"] = torch.cuda.get_device_name(0)
    seconds, warmup = (0.0, 1) if dry_run else (LEARNER_SECONDS, 10)  # dry: 3 updates each
    for obs in ("vector", "bev"):
        for precision in ("fp32", "bf16"):
            key = f"learner_updates_per_s.{obs}.{precision}"
            figures[key] = learner_rate(obs, precision, device, seconds, warmup)
            print(f"{key}: {figures[key]:.1f}", file=sys.stderr, flush=True)
    env = stack_env(device)
    LearnerSettings(**{k.lower(): v for k, v in env.items() if k in ("DEVICE", "MAX_POLICY_LAG")})
    figures["stack.plan"] = (
        f"make train OBS=bev ACTORS={STACK_ACTORS} "
        + " ".join(f"{k}={v}" for k, v in env.items())
        + f" LEARNING_STARTS={STACK_LEARNING_STARTS} for {STACK_SECONDS:.0f} s"
    )
    save(figures)
    if dry_run:
        return figures
    stack = run_stack(
        steps=10_000_000,  # a cap never reached: the clock ends the run
        learning_starts=STACK_LEARNING_STARTS,
        threads=STACK_TORCH_THREADS,
        actors=STACK_ACTORS,
        obs="bev",
        extra_env=env,
        wall_s=STACK_SECONDS,
    )
    figures |= {f"stack.{key}": value for key, value in stack.items()}
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="benchmarks/gpu_check.sh", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench/gpu_check.json", help="where the figures go (JSON)")
    parser.add_argument(
        "--dry-run", action="store_true", help="on a CPU in seconds: tiny counts, the stack planned, not run"
    )
    parser.add_argument("--device", default=os.environ.get("DEVICE") or None, help="default: cuda (cpu dry)")
    args = parser.parse_args(argv)
    device = args.device or ("cpu" if args.dry_run else "cuda")
    if device.startswith("cuda") and not torch.cuda.is_available():
        print("gpu_check: DEVICE=cuda, but torch sees no CUDA device (--dry-run: on a CPU)", file=sys.stderr)
        return 2
    torch.set_num_threads(STACK_TORCH_THREADS if device.startswith("cuda") else torch.get_num_threads())
    started = time.monotonic()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def save(figures: dict[str, Any]) -> None:
        figures["gpu_check.wall_s"] = time.monotonic() - started
        out.write_text(json.dumps(figures, indent=2, sort_keys=True) + "\n")

    figures = check(device, args.dry_run, save)
    save(figures)
    for key in sorted(figures):
        value = figures[key]
        print(f"{key:<44} {value:12.3f}" if isinstance(value, float) else f"{key:<44} {value}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
