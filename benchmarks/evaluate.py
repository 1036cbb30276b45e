"""Evaluation throughput: ``eval_episodes_per_min`` of ``services.evaluate.evaluate()`` on these cores.

A run folder is made in a temp dir the way ``make eval`` finds one (``policy.bin`` with a freshly
initialised vector policy for the town's observation, and ``config.json`` naming the ``vilta``
config), and evaluated exactly as ``make eval`` does it: the fixed routes of ``town-a``, the
deterministic policy, both traffic kinds (challenging episodes ask the scripted editor in-process),
full-length episodes (the env's own 120 s time limit: the untrained policy barely moves, so every
episode runs to it, the longest an episode can be and so a conservative rate), and a
``ProcessPoolExecutor`` with ``EVAL_BENCH_WORKERS`` workers (default 2, one per core here).
Episodes per minute = episodes / wall time of the whole ``evaluate()`` call, pool start-up included.
Full: 4 routes x 2 traffic kinds = 8 episodes; quick: 2 x 2.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import torch

from proto.policy import PolicyNet, WeightsHeader, encode_weights, policy_spec_for
from services.evaluate import evaluate

TARGETS: dict[str, tuple[str, float]] = {}


def make_run(path: Path) -> Path:
    """A run folder with an untrained vector policy (like tests/services/test_evaluate.make_run)."""
    path.mkdir(parents=True, exist_ok=True)
    spec = policy_spec_for("vector")
    torch.manual_seed(0)
    header = WeightsHeader(version=1, learning=True, layout_hash=spec.layout_hash, spec=spec)
    (path / "policy.bin").write_bytes(encode_weights(PolicyNet(spec), header))
    (path / "config.json").write_text(json.dumps({"obs": "vector", "config": "vilta", "env": {}}))
    return path


def run(quick: bool = False) -> dict[str, float]:
    workers = int(os.environ.get("EVAL_BENCH_WORKERS", 2))
    routes = 2 if quick else 4
    with tempfile.TemporaryDirectory(prefix="vilta-bench-eval-") as tmp:
        run_dir = make_run(Path(tmp) / "bench-eval")
        start = time.perf_counter()
        results = evaluate([str(run_dir)], ["town-a"], routes, workers=workers, progress=False)
        wall = time.perf_counter() - start
    return {
        "eval_episodes_per_min": len(results) * 60.0 / wall,
        "eval_episodes": float(len(results)),
        "eval_workers": float(workers),
        "eval_wall_s": wall,
        "eval_mean_episode_distance_m": sum(r.distance_m for r in results) / len(results),
    }
