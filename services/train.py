"""``make train RATIO=8``: one finite training run of the whole topology, as local processes
(``make up`` is the same launcher with ``STEPS=0``: a standing stack, until Ctrl-C).

It names the run (``RUN_ID``, or the one ``RESUME=runs/<id>`` continues), launches
``docker-compose.yml`` with ``services.up`` until the learner exits (``--exit-code-from learner``,
as ``docker compose up`` would), then prints the run's summary and where its files are::

    runs/<id>/config.json       everything needed to rebuild the env and the networks
    runs/<id>/checkpoints/      modules, optimizers, replay, counters, RNG (atomic writes)
    runs/<id>/policy.bin        the final policy weights (what ``make eval`` reads)
    runs/<id>/metrics.jsonl     one row per training phase; runs/<id>/tb/ the same for TensorBoard
    runs/<id>/summary.json      the end-of-run report
    runs/<id>/logs/             every service's output

The Make variables (RATIO, STEPS, ACTORS, OBS, BACKEND, SEED, DEVICE, LEARNING_STARTS, CONFIG,
RESUME) reach the services through the compose file's ``${VAR:-default}`` interpolation, and so does
the CPU split it adds (``PIN_CPUS``, :func:`pinning_env`).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from proto.cpus import cpu_split, learner_threads, usable_cpus
from services.up.compose import ComposeError, parse_env_file

ROOT = Path(__file__).resolve().parent.parent


def run_id_from_env(environ: dict[str, str]) -> str:
    """``RESUME=runs/<id>`` continues ``<id>``; else ``RUN_ID``; else ``<config>-<time>``."""
    resume = environ.get("RESUME", "").strip()
    if resume:
        path = Path(resume)
        if not (path / "checkpoints").is_dir():
            raise ValueError(f"RESUME={resume}: no checkpoints/ in that run folder; nothing to resume")
        return path.name
    if environ.get("RUN_ID"):
        return environ["RUN_ID"]
    config = Path(environ.get("CONFIG") or "vilta").stem
    return f"{config}-{time.strftime('%Y%m%d-%H%M%S')}"


PIN_CPUS_VALUES = ("auto", "off")


def pinning_env(environ: dict[str, str]) -> dict[str, str]:
    """``LEARNER_CPUS`` / ``WORKER_CPUS`` for the compose file's ``cpuset`` (``proto/cpus.py``).

    ``PIN_CPUS=auto`` (the default): a learner on the CPU gets its ``TORCH_THREADS`` cores to itself
    and every other service shares the rest, where the machine has a core to spare for them; this is
    what keeps the learner's gradient steps, the pace of a UTD-1 run, at its standalone speed on few
    cores (docs/learning.md, "Where the cores go"). ``off``, a CUDA learner or given CPU lists: as
    given (empty = the OS places every process)."""
    mode = environ.get("PIN_CPUS", "").strip().lower() or "auto"
    if mode not in PIN_CPUS_VALUES:
        raise ValueError(f"PIN_CPUS={environ['PIN_CPUS']!r}: allowed values are {', '.join(PIN_CPUS_VALUES)}")
    if mode == "off" or environ.get("LEARNER_CPUS") or environ.get("WORKER_CPUS") or cuda_learner(environ):
        return {}
    raw = environ.get("TORCH_THREADS", "").strip() or "0"
    try:
        threads = learner_threads(int(raw))
    except ValueError:
        raise ValueError(f"TORCH_THREADS={raw!r}: a whole number of threads (0 = half the cores)") from None
    split = cpu_split(threads, usable_cpus())
    if split is None:
        return {}
    return {"LEARNER_CPUS": split[0], "WORKER_CPUS": split[1]}


def cuda_learner(environ: dict[str, str]) -> bool:
    """Whether the learner will run on a GPU (``DEVICE=cuda``, or ``auto`` with an NVIDIA GPU in
    sight), where it needs few CPU cycles and pinning would only take cores from the actors."""
    device = environ.get("DEVICE", "").strip() or "auto"
    if device == "auto":
        gpus = Path("/proc/driver/nvidia/gpus")
        return gpus.is_dir() and any(gpus.iterdir())
    return device.startswith("cuda")


PORTS = {"ZENOH_PORT": 7447, "EDITOR_PORT": 8080}
"""The ports the run's router and editor listen on (the compose file's defaults)."""


def with_dotenv(environ: dict[str, str], compose: Path) -> dict[str, str]:
    """``environ`` over the ``.env`` beside ``compose``: what the launcher will see, so that this
    front's own choices (the run's name, the CPU split, the ports, ``RUNS_DIR``) read the file too."""
    dotenv = compose.parent / ".env"
    return {**(parse_env_file(dotenv, environ) if dotenv.is_file() else {}), **environ}


def busy_ports(environ: dict[str, str]) -> list[str]:
    """``VAR=port`` for each of :data:`PORTS` that something on this machine already listens on;
    ``environ`` is what the launcher will see (:func:`with_dotenv`).

    A second run on the same ports does not fail: its router and editor cannot bind, and its
    learner, scheduler and actors join the *first* run's router and train into it. So a busy port
    stops the launch instead."""
    busy = []
    for var, default in PORTS.items():
        raw = environ.get(var) or str(default)
        try:
            port = int(raw)
        except ValueError:
            raise ValueError(f"{var}={raw!r}: a port number") from None
        with socket.socket() as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is not busy
            try:
                probe.bind(("0.0.0.0", port))
            except OSError:
                busy.append(f"{var}={port}")
    return busy


def summary_lines(summary: dict) -> list[str]:
    """The few numbers a person wants at the end of a run (from the learner's summary.json)."""
    lines = [
        f"env steps {summary.get('env_steps', '?')}, gradient updates {summary.get('updates', '?')}, "
        f"policy versions {summary.get('versions', '?')}, wall {float(summary.get('wall_s', 0)):.0f} s",
        f"chunks {summary.get('chunks', '?')} received, {summary.get('lost_chunks', '?')} lost, "
        f"{summary.get('dropped_by_actors', 0)} dropped by actors",
    ]
    for kind, row in sorted((summary.get("episodes") or {}).items()):
        lines.append(
            f"{kind}: {row['episodes']} episodes, return {row['mean_return']:.1f}, "
            f"route completion {row['route_completion']:.2f}, crash rate {row['crash_rate']:.2f}"
        )
    edits = summary.get("edits") or {}
    if edits:
        lines.append("edits: " + ", ".join(f"{k} {v}" for k, v in sorted(edits.items())))
    schedule = summary.get("schedule") or {}
    if schedule:
        lines.append(
            f"challenging share {schedule.get('challenging_share', 0):.1%} of "
            f"{schedule.get('issued', 0)} scheduled episodes (target {schedule.get('target_share', 0):.1%})"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    environ = dict(os.environ)
    compose = environ.get("COMPOSE_FILE", str(ROOT / "docker-compose.yml"))
    try:
        seen = with_dotenv(environ, Path(compose))
    except ComposeError as err:
        print(f"make train: {err}", file=sys.stderr)
        return 2
    name = "make up" if seen.get("STEPS", "").strip() == "0" else "make train"
    try:
        run_id = run_id_from_env(seen)
        pinning = pinning_env(seen)
        busy = busy_ports(seen)
    except ValueError as err:
        print(f"{name}: {err}", file=sys.stderr)
        return 2
    environ.update(pinning)
    if busy:
        print(
            f"{name}: {', '.join(busy)} already in use on this machine (another run's router or editor?): "
            "its services would join that run. Stop it, or give this run free ports, e.g. "
            "ZENOH_PORT=27447 EDITOR_PORT=28080",
            file=sys.stderr,
        )
        return 2
    runs_dir = Path(seen.get("RUNS_DIR") or "runs")
    run_dir = runs_dir / run_id
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    environ.update({"RUN_ID": run_id, "RUNS_DIR": str(runs_dir)})
    command = [
        sys.executable,
        "-m",
        "services.up",
        "-f",
        compose,
        "--exit-code-from",
        "learner",
        "--log-dir",
        str(run_dir / "logs"),
    ]
    print(f"{name}: run {run_id} -> {run_dir}/", flush=True)
    if pinning:
        print(
            f"{name}: the learner runs on CPU {pinning['LEARNER_CPUS']}, the other services on CPU "
            f"{pinning['WORKER_CPUS']} (PIN_CPUS=off: the OS places them)",
            flush=True,
        )
    # Ctrl-C reaches the launcher too (same process group); it stops everything, we wait for it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    code = subprocess.call(command, env=environ, cwd=ROOT)
    summary_path = run_dir / "summary.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        print(f"\nrun {run_id}:")
        for line in summary_lines(summary):
            print(f"  {line}")
    print(f"\nfiles: {run_dir}/ (config.json, checkpoints/, policy.bin, metrics.jsonl, tb/, logs/)")
    if code == 0:
        print(f"next: make eval RUN={run_dir}   |   tensorboard --logdir {run_dir}/tb")
    elif code == 130:  # Ctrl-C: every service stopped cleanly and the learner wrote its checkpoint
        print(
            f"stopped by Ctrl-C; evaluate: make eval RUN={run_dir}   |   resume: make train RESUME={run_dir}"
        )
    else:
        print(
            f"the run stopped with exit code {code}; see {run_dir}/logs/; resume: make train RESUME={run_dir}"
        )
    return code


if __name__ == "__main__":
    raise SystemExit(main())
