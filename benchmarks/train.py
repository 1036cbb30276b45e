"""End-to-end training throughput against the learner's physical limit and the single-process baseline.

All three figures come from one ``python -m benchmarks --only train`` call, with the same torch
thread settings (``TRAIN_BENCH_TORCH_THREADS``, default: the learner's own default, half the cores):

``learner_limit_updates_per_s.vector``
    The standalone learner (``benchmarks.learner.updates_per_s``: batch 256, MLP [500, 300], no
    transport, nothing else running) with that many torch threads, measured just before and just
    after the stack and averaged (``.before`` / ``.after`` beside it). At UTD 1 one env step costs one
    gradient step, so this is the most env steps/s any topology with this learner can train at.
``train_env_steps_per_s``
    The real stack: ``python -m services.train`` (``services.up`` on ``docker-compose.yml``: router,
    editor, scheduler, learner, 2 actors x 2 envs, ``RATIO=2``) with free ports and ``RUNS_DIR`` in a
    temp dir; the learner gets ``TORCH_THREADS=<threads>`` and each actor one thread. Measured over
    the *learning phase only*, from the learner's ``metrics.jsonl`` (one row a second here):
    ``(env_steps[b] - env_steps[a]) / (time[b] - time[a])`` over the steady part of the learning
    phase: ``b`` the last row before the step budget was reached, ``a`` the first row once 20% of
    the learning phase has passed (so neither start-up, nor the random-action warm-up, nor the
    transient in which the actors fill their ``MAX_POLICY_LAG`` allowance, nor the final drain and
    checkpoint count). At UTD 1 the learner's updates track the env steps within that allowance
    (4 phases x 64 steps), so over the window this is also the stack's training rate;
    ``train_updates_per_s`` (the same window, gradient updates) is reported beside it, and the two
    differ by at most 256 steps over the window. Where the learner measures whether its update
    helper thread pays (``PARALLEL_UPDATE=auto`` on a CPU: ``learner.parallel.HelperProbe``), the
    window starts after its first choice, which full mode's run is long enough to reach (quick
    mode's window holds the probe's own windows); ``train_update_helper`` is the choice (1: the
    helper thread, 0: inline).
``train_vs_learner_limit``
    ``train_env_steps_per_s / learner_limit_updates_per_s.vector`` (target >= 0.85).
``train_env_steps_per_s.unpinned`` / ``train_vs_learner_limit.unpinned`` / ``train_pinned_vs_unpinned``
    ``make train`` pins the learner to ``threads`` cores of its own and every other service to the
    rest (``PIN_CPUS=auto``, ``proto/cpus.py``) where the machine has a core to spare; the figures
    above are that default. Where it pins, the same stack runs again right after with
    ``PIN_CPUS=off`` (the OS places every process), and the ratio of the two rates is what pinning
    is worth on this machine (full mode only; ``train.learner_cpus`` says how many cores it had).
``train_vs_learner_limit.bev`` (and ``learner_limit_updates_per_s.bev``, ``train_*.bev``)
    The same stack with ``OBS=bev`` (the paper's CNN, ~1 update/s on a CPU, so a short run:
    ``BEV_STEPS``), the learner's updates/s from its first training phase to its last (its metrics
    rows come one per phase here: ``training_window``) against the bev learner's standalone limit
    before and after (full mode; ``TRAIN_BENCH_BEV=0`` skips it: see ``BEV_STEPS``).
``learner_limit_updates_per_s.vector.pinned_idle`` / ``.loaded``, ``learner_loaded_vs_idle``,
``train_vs_loaded_limit``
    Where the stack pins (``PIN_CPUS=auto``), the standalone learner once more on the learner's
    cores, first with the other cores idle and then while two processes (the stack's two actors)
    step two towns each, acting with a policy forward, on the workers' cores (:func:`env_load`: the
    actors' work without transport, editor or router). ``learner_loaded_vs_idle`` is what the other
    cores' work costs the learner's core on this machine, which no topology can avoid;
    ``train_vs_loaded_limit`` is the stack's rate against that loaded limit, so what is left of the
    gap is the stack's own (full mode only).
``sac_single_process_env_steps_per_s`` / ``train_vs_single_process``
    One process stepping the same env and training the same networks and loss at UTD 1
    (``benchmarks.learner.sac_single_process``), timed over its training part, with the same torch
    threads; the ratio is the distributed stack's speed-up over it.

Diagnostics (where the time goes): ``train_learner_busy_fraction`` (the learner's time inside
training phases over the window), ``train_actor_paused_fraction`` (the actors' time paused by the
UTD rule, from their last ``vilta/stats/actor/*`` reports, over the learning phase) and ``train_wall_s``.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from multiprocessing.synchronize import Barrier
from pathlib import Path

import gymnasium
import numpy as np
import torch

from benchmarks import PartlyMeasured
from benchmarks.learner import sac_single_process, updates_per_s
from learner.config import LearnerSettings
from proto.bus import ZenohBus
from proto.cpus import parse_cpu_list
from proto.keys import STATS
from proto.policy import PolicyRunner, policy_spec_for
from proto.zenoh_session import open_session
from services.train import pinning_env
from services.up.supervise import pin

ROOT = Path(__file__).resolve().parent.parent

TARGETS = {"train_vs_learner_limit": (">=", 0.85)}
CTRL_C_EXIT = 130
"""``make train``'s exit code after a Ctrl-C (``services.train``): every service stopped cleanly."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_threads() -> int:
    """Torch threads of the learner, the same for the stack and the standalone figures."""
    raw = os.environ.get("TRAIN_BENCH_TORCH_THREADS")
    return int(raw) if raw else LearnerSettings(torch_threads=0).threads()


STEADY_SKIP = 0.2
"""Share of the learning phase dropped at its start: the transient in which the actors, free until
learning starts, fill the ``MAX_POLICY_LAG`` allowance before the UTD rule paces them."""


def learning_window(rows: list[dict], steps: int) -> tuple[dict, dict] | None:
    """The steady part of the learning phase: rows after the first gradient update (or, where the
    learner probes its update helper, after its first choice) and before the step budget, less the
    first ``STEADY_SKIP`` of that time (see the module docstring)."""
    learning = [r for r in rows if r.get("updates", 0) > 0 and r["env_steps"] < steps]
    # A learner that measures whether its update helper pays (PARALLEL_UPDATE=auto on a CPU) trains
    # on its choice once it has made it: the steady part after that, where the run lasts so long.
    decided = [r for r in learning if r.get("update_helper_probes", 0) >= 1]
    if len(decided) >= 3:
        learning = decided
    if len(learning) < 3:
        return None
    t0 = learning[0]["time"] + STEADY_SKIP * (learning[-1]["time"] - learning[0]["time"])
    steady = [r for r in learning if r["time"] >= t0]
    return (steady[0], steady[-1]) if len(steady) >= 2 else (learning[0], learning[-1])


def training_window(rows: list[dict], steps: int) -> tuple[dict, dict] | None:
    """From the row of the first training phase to the row of the last (the phases the learner
    still owes at the step budget included): for a learner whose phases last longer than
    ``LOG_EVERY_S``, whose rows then come one per phase (``bev`` on a CPU)."""
    training = [r for r in rows if r.get("updates", 0) > 0]
    if len(training) < 2 or training[-1]["updates"] == training[0]["updates"]:
        return None
    last = next(r for r in training if r["updates"] == training[-1]["updates"])
    return training[0], last


def run_stack(
    steps: int,
    learning_starts: int,
    threads: int,
    actors: int = 2,
    pin_cpus: str = "auto",
    obs: str = "vector",
    extra_env: dict[str, str] | None = None,
    window: Callable[[list[dict], int], tuple[dict, dict] | None] = learning_window,
    wall_s: float | None = None,
) -> dict[str, float]:
    """One finite ``make train`` through the launcher; the figures over ``window`` of its metrics
    rows (:func:`learning_window` or :func:`training_window`) from its files. ``wall_s``: stop it
    as Ctrl-C does after that long (every service cleanly, the learner's summary written), for a
    run timed by the clock rather than by ``steps``."""
    keep = os.environ.get("TRAIN_BENCH_KEEP")  # a folder to keep the run in (for a closer look)
    with tempfile.TemporaryDirectory(prefix="vilta-bench-train-") as tmp:
        if keep:
            tmp = keep
            Path(tmp).mkdir(parents=True, exist_ok=True)
        env = dict(os.environ) | {
            "RATIO": "2",
            "STEPS": str(steps),
            "ACTORS": str(actors),
            "LEARNING_STARTS": str(learning_starts),
            "RUNS_DIR": tmp,
            "RUN_ID": "bench-train",
            "ZENOH_PORT": str(_free_port()),
            "EDITOR_PORT": str(_free_port()),
            "TORCH_THREADS": str(threads),
            "ACTOR_TORCH_THREADS": "1",
            "LOG_EVERY_S": "1",
            "PROGRESS": "0",
            "PIN_CPUS": pin_cpus,
            "OBS": obs,
            **(extra_env or {}),
        }
        for var in ("RESUME", "CONFIG", "COMPOSE_FILE", "LEARNER_CPUS", "WORKER_CPUS"):
            env.pop(var, None)
        start = time.monotonic()
        log = Path(tmp) / "train.log"
        with log.open("w") as out:
            proc = subprocess.Popen(
                [sys.executable, "-m", "services.train"],
                cwd=ROOT,
                env=env,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own group: a SIGINT there reaches the launcher too
            )
            watcher = StatsWatcher(f"tcp/127.0.0.1:{env['ZENOH_PORT']}")
            try:
                code = proc.wait(timeout=wall_s or 900)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGINT)  # the launcher stops every service cleanly
                code = proc.wait(timeout=120)
            finally:
                watcher.close()
        wall = time.monotonic() - start
        run_dir = Path(tmp) / "bench-train"
        if code != 0 and not (wall_s and code == CTRL_C_EXIT):
            raise RuntimeError(f"make train failed (exit {code}):\n{log.read_text()[-3000:]}")
        rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line]
        summary = json.loads((run_dir / "summary.json").read_text())
        span = window(rows, steps)
        if span is None:
            raise RuntimeError(
                f"too few metrics rows in the learning phase for {window.__name__}: {len(rows)} rows"
            )
        a, b = span
        dt = b["time"] - a["time"]
        figures = {
            "train_env_steps_per_s": (b["env_steps"] - a["env_steps"]) / dt,
            "train_updates_per_s": (b["updates"] - a["updates"]) / dt,
            "train_wall_s": wall,
            "train_lost_chunks": float(summary.get("lost_chunks", -1)),
            "train_policy_lag_mean": float(summary.get("policy_lag_mean", 0.0)),
            "train_update_helper": float(b.get("update_helper", 0)),
        }
        # The learner's time inside training phases (summary's train_seconds) and the actors' time
        # paused by the UTD rule, over the whole learning phase (both happen only inside it).
        phase_s = learning_phase_s(rows)
        figures["train_learner_busy_fraction"] = float(summary.get("train_seconds", 0.0)) / phase_s
        if watcher.actors:
            paused = sum(float(st.get("paused_s", 0.0)) for st in watcher.actors.values())
            figures["train_actor_paused_fraction"] = paused / actors / phase_s
        return figures


BEV_STEPS = (300, 256)
"""The bev stack's learning starts and learning steps (4 training phases of 64): its CNN learner
makes ~1 update/s on a CPU, so the run is short: ~7 minutes on these 2 cores (``TRAIN_BENCH_BEV=0``
skips it)."""


def bev_stack(threads: int) -> dict[str, float]:
    """The same stack and ratio for ``OBS=bev``, against the bev learner's standalone limit (before
    and after). The figure is the learner's updates/s over :func:`training_window` (at UTD 1 the env
    steps follow them within the actors' allowance)."""
    before = updates_per_s("bev", 12)
    starts, learning = BEV_STEPS
    stack = run_stack(starts + learning, starts, threads, obs="bev", window=training_window)
    after = updates_per_s("bev", 12)
    limit = (before + after) / 2
    return {
        "learner_limit_updates_per_s.bev": limit,
        "train_updates_per_s.bev": stack["train_updates_per_s"],
        "train_env_steps_per_s.bev": stack["train_env_steps_per_s"],
        "train_learner_busy_fraction.bev": stack["train_learner_busy_fraction"],
        "train_vs_learner_limit.bev": stack["train_updates_per_s"] / limit,
    }


LIMIT_UPDATES = 400
"""Updates timed for each standalone limit of the full suite (before, after, pinned idle, loaded)."""


def loaded_limit(learner_cpus: str, worker_cpus: str, processes: int) -> dict[str, float]:
    """The standalone learner on ``learner_cpus`` with the ``worker_cpus`` idle, then while
    ``processes`` :func:`env_load` processes act and step there: what the actors' work alone costs
    the learner's core (shared caches, memory bandwidth, a host's sibling threads)."""
    own = sorted(os.sched_getaffinity(0))
    pin(os.getpid(), parse_cpu_list(learner_cpus))  # every thread: torch's pool too, where threads > 1
    try:
        idle = updates_per_s("vector", LIMIT_UPDATES)
        with env_loads(worker_cpus, processes):
            loaded = updates_per_s("vector", LIMIT_UPDATES)
    finally:
        pin(os.getpid(), own)
    return {
        "learner_limit_updates_per_s.vector.pinned_idle": idle,
        "learner_limit_updates_per_s.vector.loaded": loaded,
        "learner_loaded_vs_idle": loaded / idle,
    }


@contextlib.contextmanager
def env_loads(cpus: str, processes: int) -> Iterator[None]:
    """``processes`` :func:`env_load` processes on ``cpus``, every one stepping when the block
    starts, terminated when it ends."""
    spawn = multiprocessing.get_context("spawn")
    ready = spawn.Barrier(processes + 1)
    loads = [spawn.Process(target=env_load, args=(cpus, ready), daemon=True) for _ in range(processes)]
    for load in loads:
        load.start()
    try:
        try:
            ready.wait(timeout=300)  # every env made and stepping
        except threading.BrokenBarrierError:
            codes = [load.exitcode for load in loads]
            raise RuntimeError(f"the env load did not start stepping the town (exit codes {codes})") from None
        yield
    finally:
        for load in loads:
            load.terminate()
            load.join(timeout=30)


def env_load(cpus: str, ready: Barrier, envs: int = 2) -> None:
    """An actor's work without its transport, on ``cpus`` until terminated: ``envs`` towns (vector
    obs) stepped with actions from one batched forward of an untrained policy (``PolicyRunner``,
    1 torch thread), as ``actors.runner`` acts. Passes ``ready`` once the envs step."""
    pin(os.getpid(), parse_cpu_list(cpus))
    torch.set_num_threads(1)
    import actors  # noqa: F401 - registers vilta/Town-v0 (in this spawned process)

    config = {"map": "town-a", "obs": "vector"}
    town = [gymnasium.make("vilta/Town-v0", config=config) for _ in range(envs)]
    policy = PolicyRunner(policy_spec_for(config["obs"], config), seed=os.getpid())
    rng = np.random.default_rng(os.getpid())
    obs = [env.reset(seed=int(rng.integers(1 << 16)))[0] for env in town]

    def step() -> None:
        actions = policy.act({"vector": np.stack(obs)}, deterministic=False)
        for i, (env, action) in enumerate(zip(town, actions, strict=True)):
            o, _, terminated, truncated, _ = env.step(action)
            obs[i] = env.reset(seed=int(rng.integers(1 << 16)))[0] if terminated or truncated else o

    step()
    ready.wait(timeout=300)
    while True:
        step()


def learning_phase_s(rows: list[dict]) -> float:
    """From the last row before the first update to the last row (the end of the run)."""
    first = next((i for i, r in enumerate(rows) if r.get("updates", 0) > 0), len(rows) - 1)
    return max(rows[-1]["time"] - rows[max(first - 1, 0)]["time"], 1e-9)


class StatsWatcher:
    """Listens to the actors' stats (``vilta/stats/actor/*``) on the run's router, in a thread."""

    def __init__(self, endpoint: str) -> None:
        self.actors: dict[str, dict] = {}
        self._bus = None
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._open, args=(endpoint,), daemon=True)
        self._thread.start()

    def _open(self, endpoint: str) -> None:
        try:
            bus = ZenohBus(open_session(wait_s=120, mode="client", connect=[endpoint]))  # router start-up
        except Exception:  # diagnostics only: the benchmark goes on without them
            return
        if self._closed.is_set():
            bus.close()
            return
        self._bus = bus
        self._sub = bus.subscribe(f"{STATS}/actor/*", self._on_stats)

    def _on_stats(self, _key: str, payload: bytes) -> None:
        with contextlib.suppress(ValueError):
            stats = json.loads(payload)
            self.actors[f"{stats['actor_id']}/{stats['incarnation']}"] = stats

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=10)
        if self._bus is not None:
            self._sub.close()
            self._bus.close()


def run(quick: bool = False) -> dict[str, float]:
    threads = bench_threads()
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        figures: dict[str, float] = {"train.torch_threads": float(threads)}
        # The limit is measured just before and just after the stack and averaged: on a shared
        # machine one short measurement drifts by +-10%, more than the effect we look for.
        before = updates_per_s("vector", 60 if quick else LIMIT_UPDATES)
        # Full mode runs long enough for the learner's helper probe (about 3,600 updates) to choose.
        steps, starts = (2_000, 500) if quick else (8_000, 1_000)
        figures.update(run_stack(steps, starts, threads))
        # make train's default pins the learner to cores of its own where it can (PIN_CPUS=auto);
        # the same run unpinned, right after, shows what that is worth here (full mode only).
        pinned = pinning_env(
            {k: v for k, v in os.environ.items() if k not in ("LEARNER_CPUS", "WORKER_CPUS")}
            | {"TORCH_THREADS": str(threads), "PIN_CPUS": "auto"}
        )
        if pinned and not quick:
            figures["train.learner_cpus"] = float(len(parse_cpu_list(pinned["LEARNER_CPUS"])))
            figures.update(loaded_limit(pinned["LEARNER_CPUS"], pinned["WORKER_CPUS"], processes=2))
            figures["train_vs_loaded_limit"] = (
                figures["train_env_steps_per_s"] / figures["learner_limit_updates_per_s.vector.loaded"]
            )
            unpinned = run_stack(steps, starts, threads, pin_cpus="off")
            figures["train_env_steps_per_s.unpinned"] = unpinned["train_env_steps_per_s"]
            figures["train_learner_busy_fraction.unpinned"] = unpinned["train_learner_busy_fraction"]
            figures["train_pinned_vs_unpinned"] = (
                figures["train_env_steps_per_s"] / unpinned["train_env_steps_per_s"]
            )
        after = updates_per_s("vector", 60 if quick else LIMIT_UPDATES)
        limit = (before + after) / 2
        figures["learner_limit_updates_per_s.vector"] = limit
        figures["learner_limit_updates_per_s.vector.before"] = before
        figures["learner_limit_updates_per_s.vector.after"] = after
        figures["train_vs_learner_limit"] = figures["train_env_steps_per_s"] / limit
        if "train_env_steps_per_s.unpinned" in figures:
            figures["train_vs_learner_limit.unpinned"] = figures["train_env_steps_per_s.unpinned"] / limit
        single = sac_single_process(
            "vector", steps=800 if quick else 2_000, learning_starts=300 if quick else 500
        )
        figures["train.sac_single_process_env_steps_per_s"] = single
        figures["train_vs_single_process"] = figures["train_env_steps_per_s"] / single
        if not quick and os.environ.get("TRAIN_BENCH_BEV", "1") != "0":
            try:
                figures.update(bev_stack(threads))
            except Exception as error:
                raise PartlyMeasured(f"the bev stack: {error}", figures) from error
        return figures
    finally:
        torch.set_num_threads(previous)
