"""``python -m learner``: the learner process on a Bus (Zenoh, or ``MemoryBus`` in serial mode).

Components (Sample Factory style)::

    Bus thread   vilta/transitions/*  --> inbox (raw bytes only: the callback must stay quick)
    Bus thread   vilta/control        --> control inbox (stop; the learner puts drain and received)
    Bus thread   vilta/drained/*      --> control inbox (each actor's end-of-run report)
    main loop    decode + ingest  ->  train phases (UTD held)  ->  put vilta/policy (version += 1)
                 re-broadcast every BROADCAST_EVERY_S, metrics rows, checkpoints, progress bar
    finite run   env steps >= STEPS: put ControlMessage(drain); wait for every alive actor's
                 `drained` (each answered `received`) and every chunk it announced (DRAIN_GRACE_S
                 at most); final checkpoint;
                 runs/<id>/summary.json; exit 0.  SIGTERM / SIGINT / `stop`: checkpoint, exit 0
                 (on a signal, a phase in progress ends within two updates: Learner.updates).

Decoding happens in the main loop, between training phases, never on the transport thread; while a
phase runs, chunks simply queue (actors pace themselves by the policy lag).

A run lives in ``runs/<id>/``: ``config.json`` (settings, env config, policy spec: enough to rebuild
env and networks), ``metrics.jsonl``, ``tb/`` (TensorBoard), ``checkpoints/latest.pt`` (everything,
written atomically) with ``checkpoints/policy-<updates>.bin`` (the broadcast weights at that point),
and ``summary.json`` at the end.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from learner.config import LearnerSettings, policy_spec
from learner.core import Learner
from proto.bus import Bus
from proto.chunks import ControlMessage, TransitionChunk
from proto.files import write_atomic
from proto.keys import CONTROL, DRAINED_ALL, POLICY, TRANSITIONS_ALL, stats_key
from proto.runconfig import RunConfig
from proto.source import source_commit
from proto.threats import adaptive_metrics

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoints/latest.pt"
POLICY_FILE = "policy.bin"
"""The latest policy weights (``proto.policy`` codec), rewritten at every checkpoint."""


def resolve_run(settings: LearnerSettings) -> tuple[LearnerSettings, Path, bool]:
    """``(settings, run_dir, resuming)``. With ``RESUME``, the saved settings are the base and the
    variables set explicitly now win (say, a larger ``STEPS`` to go on training)."""
    if settings.resume:
        run_dir = Path(settings.resume)
        saved = run_dir / "config.json"
        if not saved.is_file():
            raise ValueError(f"RESUME={settings.resume}: no config.json there")
        base = json.loads(saved.read_text())["settings"]
        explicit = {k: getattr(settings, k) for k in settings.model_fields_set}
        merged = LearnerSettings(**(base | explicit | {"resume": settings.resume, "run_id": run_dir.name}))
        return merged, run_dir, (run_dir / CHECKPOINT).is_file()
    run_id = settings.run_id or time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + f"-{settings.obs}"
    settings = settings.model_copy(update={"run_id": run_id})
    return settings, Path(settings.runs_dir) / run_id, False


class LearnerProcess:
    """One learner on one bus; :meth:`run` returns the exit code."""

    def __init__(self, settings: LearnerSettings, run_config: RunConfig, bus: Bus) -> None:
        self.settings, self.run_dir, self.resuming = resolve_run(settings)
        self.run_config, self.bus = run_config, bus
        self.inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self.control: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self.stop = threading.Event()
        self.stop_reason = ""
        self.bad_chunks = 0
        self.schedule_stats: dict[str, Any] = {}
        """The scheduler's latest report (realised challenging share), for the summary."""
        self.resumed_from: dict[str, int] | None = None
        """With RESUME: the checkpoint's counters and what the previous learner ingested after it."""

    # -- setup ------------------------------------------------------------------------------------
    def _setup(self) -> None:
        s = self.settings
        torch.set_num_threads(s.threads())
        spec = policy_spec(s, self.run_config.env)
        self.learner = Learner(s, spec)
        if self.resuming:
            self.learner.restore(self.run_dir / CHECKPOINT)
            self.resumed_from = self._resume_report()
            r = self.resumed_from
            log.warning(
                "learner: resumed %s from its checkpoint at %s env steps, %s updates; %s transitions "
                "(%s chunks) the previous learner ingested after it are lost",
                s.run_id,
                r["env_steps"],
                r["updates"],
                r["lost_transitions"],
                r["lost_chunks"],
            )
        (self.run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
        if not (self.run_dir / "config.json").is_file():
            config = {
                "run_id": s.run_id,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "obs": s.obs,
                "env": {**self.run_config.env, "obs": s.obs},
                "run_config": self.run_config.model_dump(mode="json"),
                "policy_spec": spec.model_dump(mode="json"),
                "layout_hash": spec.layout_hash,
                "settings": s.model_dump(mode="json"),
                "torch_threads": torch.get_num_threads(),
                "device": str(self.learner.device),
                "commit": source_commit(),
            }
            _write_json(self.run_dir / "config.json", config)
        from torch.utils.tensorboard import SummaryWriter  # heavy import: only in the process

        self.tb = SummaryWriter(str(self.run_dir / "tb"))
        self.metrics_file = (self.run_dir / "metrics.jsonl").open("a")
        # What exists now (torch, torchrl, the networks: ~350k objects) lives for the whole run: out
        # of the collector's full passes, each of which took ~200 ms of CPU here.
        gc.freeze()

    def _resume_report(self) -> dict[str, int]:
        """The restored counters, and the transitions lost with the previous learner: what it had
        ingested after its last checkpoint, as far as its last ``metrics.jsonl`` row shows (a lower
        bound when it died between rows; 0 after a clean stop, whose last row is the checkpoint's)."""
        counters = self.learner.counters
        last: dict[str, Any] = {}
        metrics = self.run_dir / "metrics.jsonl"
        if metrics.is_file():
            for line in metrics.read_text().splitlines():
                with contextlib.suppress(ValueError):
                    row = json.loads(line)
                    if isinstance(row, dict) and "env_steps" in row:
                        last = row
        return {
            "env_steps": counters.env_steps,
            "updates": counters.updates,
            "chunks": counters.chunks,
            "logged_env_steps": int(last.get("env_steps", counters.env_steps)),
            "lost_transitions": max(0, int(last.get("env_steps", 0)) - counters.env_steps),
            "lost_chunks": max(0, int(last.get("chunks", 0)) - counters.chunks),
        }

    def _on_schedule_stats(self, _key: str, payload: bytes) -> None:
        with contextlib.suppress(ValueError):
            self.schedule_stats = json.loads(payload)

    def _install_signals(self) -> None:
        self._previous_handlers: dict[int, Any] = {}
        if threading.current_thread() is not threading.main_thread():
            return  # a process run in a thread (tests, serial mode): signals belong to the main one

        def on_signal(signum: int, _frame: object) -> None:
            self.stop_reason = signal.Signals(signum).name
            self.stop.set()

        for signum in (signal.SIGTERM, signal.SIGINT):
            self._previous_handlers[signum] = signal.signal(signum, on_signal)

    # -- the loop ---------------------------------------------------------------------------------
    def run(self) -> int:
        self._setup()
        s, learner = self.settings, self.learner
        started = time.monotonic()
        closers = [
            # The token's id is the run id: the run's announcement, which the editor's log follows
            # (proto/runs.py).
            self.bus.declare_alive("learner", s.run_id),
            self.bus.subscribe(TRANSITIONS_ALL, lambda _key, payload: self.inbox.put(payload)),
            self.bus.subscribe(CONTROL, lambda _key, payload: self.control.put(payload)),
            self.bus.subscribe(DRAINED_ALL, lambda _key, payload: self.control.put(payload)),
            self.bus.subscribe(stats_key("scheduler", "0"), self._on_schedule_stats),
        ]
        self._install_signals()
        self.bar = tqdm(
            total=s.steps or None,
            initial=learner.counters.env_steps,
            unit="step",
            desc=f"learner {s.run_id}",
            disable=not s.progress,
            dynamic_ncols=True,
            file=sys.stderr,
            # Under the launcher (a pipe, not a terminal) every redraw becomes a log line: fewer.
            mininterval=0.1 if sys.stderr.isatty() else 5.0,
        )
        try:
            self._broadcast()
            last_log = time.monotonic()
            next_checkpoint = (learner.counters.updates // s.checkpoint_every + 1) * s.checkpoint_every
            while not self.stop.is_set():
                self._ingest_pending(block_s=0.0 if learner.ready_to_train() else 0.05)
                self._handle_control()
                if learner.ready_to_train():
                    if not self._broadcast_learning:
                        # Learning starts: say so before the first phase, so that the actors pace
                        # themselves by this header (they run free while it says `learning` false).
                        self._broadcast()
                    learner.train_phase(self.stop)
                    self._broadcast()
                    if learner.counters.updates >= next_checkpoint:
                        self._checkpoint()
                        next_checkpoint += s.checkpoint_every
                elif time.monotonic() - self._last_broadcast >= s.broadcast_every_s:
                    self._broadcast()  # late joiners get weights
                if time.monotonic() - last_log >= s.log_every_s:
                    self._log()
                    last_log = time.monotonic()
                if s.steps and learner.counters.env_steps >= s.steps:
                    drained = self._drain()
                    self.stop_reason = "finished" if drained else "finished (drain incomplete)"
                    # The updates the last data still owes (at most ~MAX_POLICY_LAG phases).
                    while learner.ready_to_train() and not self.stop.is_set():
                        learner.train_phase(self.stop)
                    break
            self._log()
            self._checkpoint()
            summary = self._summary(time.monotonic() - started)
            _write_json(self.run_dir / "summary.json", summary)
            if self.stop_reason.startswith("finished"):
                # The run is over for everyone: the scheduler, the editor and the router exit 0 on
                # it (the actors have drained), so a plain `docker compose up` ends as make train does.
                stop = ControlMessage(command="stop", reason=f"run {s.run_id} finished")
                self.bus.put(CONTROL, stop.model_dump_json().encode())
            self.bar.close()  # the summary goes on a line of its own
            self._print_summary(summary)
            return 0
        finally:
            for signum, handler in self._previous_handlers.items():
                signal.signal(signum, handler)
            self.bar.close()
            for closer in reversed(closers):
                closer.close()
            self.tb.close()
            self.metrics_file.close()

    def _ingest_pending(self, block_s: float, limit: int = 256) -> int:
        """Decode and ingest what the inbox holds (waiting up to ``block_s`` for the first)."""
        n = 0
        while n < limit:
            try:
                payload = (
                    self.inbox.get(timeout=block_s) if n == 0 and block_s > 0 else self.inbox.get_nowait()
                )
            except queue.Empty:
                break
            n += 1
            try:
                chunk = TransitionChunk.decode(payload)
                before = self.learner.counters.env_steps
                self.learner.ingest(chunk)
            except ValueError as err:
                self.bad_chunks += 1  # a malformed chunk is reported, never fatal
                log.warning("learner: dropped a bad chunk: %s", err)
                continue
            self.bar.update(self.learner.counters.env_steps - before)
        return n

    def _handle_control(self) -> list[ControlMessage]:
        messages = []
        while True:
            try:
                payload = self.control.get_nowait()
            except queue.Empty:
                return messages
            message = ControlMessage.parse(payload)
            if message is None:
                continue
            if message.command == "drained" and message.actor_id is not None:
                self.learner.accounting.announce(message.actor_id, message.sent, message.dropped)
                # The receipt ends the actor's repeats: it may exit now, not at DRAINED_REPEAT_S.
                receipt = ControlMessage(command="received", actor_id=message.actor_id, sent=message.sent)
                self.bus.put(CONTROL, receipt.model_dump_json().encode())
            elif message.command == "stop":
                self.stop_reason = f"stop message {message.reason}".strip()
                self.stop.set()
            messages.append(message)

    def _broadcast(self) -> None:
        self.bus.put(POLICY, self.learner.weights())
        self._last_broadcast = time.monotonic()
        self._broadcast_learning = self.learner.learning

    DRAIN_SETTLE_S = 2.0
    """Once every alive actor has reported, how long chunks it announced may still be on their way.
    An actor reports after its last put, so what is missing then was lost (a put into a router that
    just died, say): it is counted, not waited for until the grace period ends."""

    def _drain(self) -> bool:
        """Ask actors to drain; wait for each alive actor's `drained` and all chunks announced.

        True when every alive actor reported (chunks still missing after ``DRAIN_SETTLE_S`` are lost
        and counted); False when the grace period ended first."""
        s, learner = self.settings, self.learner
        deadline = time.monotonic() + s.drain_grace_s
        drained_from: set[str] = set()
        next_ask = 0.0
        all_reported_at: float | None = None
        while time.monotonic() < deadline and not self.stop.is_set():
            if time.monotonic() >= next_ask:  # repeated: an actor that just joined hears it too
                self.bus.put(
                    CONTROL, ControlMessage(command="drain", reason="step budget").model_dump_json().encode()
                )
                next_ask = time.monotonic() + 1.0
            self._ingest_pending(block_s=0.05)
            for message in self._handle_control():
                if message.command == "drained" and message.actor_id is not None:
                    drained_from.add(message.actor_id)
            waiting = self.bus.alive("actor") - drained_from
            if waiting:
                all_reported_at = None
                continue
            all_reported_at = all_reported_at or time.monotonic()
            if learner.accounting.missing() == 0 or time.monotonic() - all_reported_at >= self.DRAIN_SETTLE_S:
                self._ingest_pending(block_s=0.0)
                return True
        return False

    # -- outputs ----------------------------------------------------------------------------------
    def _log(self) -> None:
        row = self.learner.metrics() | {"time": time.time(), "bad_chunks": self.bad_chunks}
        row |= adaptive_metrics(self.schedule_stats)  # the adaptive ratio and threat weights, where on
        self.metrics_file.write(json.dumps(row) + "\n")
        self.metrics_file.flush()
        for key, value in row.items():
            if key != "time":
                self.tb.add_scalar(key.replace(".", "/"), value, self.learner.counters.env_steps)
        self.bar.set_postfix(
            upd=self.learner.counters.updates,
            v=self.learner.counters.version,
            sps=f"{row['sps']:.0f}",
            lost=row["lost_chunks"],
        )
        # Best effort: a small JSON for the launcher / scheduler views; stats never stop training.
        with contextlib.suppress(Exception):
            self.bus.put(
                stats_key("learner", self.settings.run_id), json.dumps(row).encode(), best_effort=True
            )

    def _checkpoint(self) -> None:
        self.learner.checkpoint(self.run_dir / CHECKPOINT)
        weights = self.learner.weights()
        (self.run_dir / "checkpoints" / f"policy-{self.learner.counters.updates}.bin").write_bytes(weights)
        write_atomic(self.run_dir / POLICY_FILE, weights)  # the latest policy: what `make eval` reads

    def _summary(self, wall_s: float) -> dict[str, Any]:
        streams = [
            {
                "actor_id": actor_id,
                "incarnation": incarnation,
                "received": stream.received,
                "announced": stream.announced,  # None: the incarnation never said (killed, or no drain)
                "lost": stream.lost,
                "duplicates": stream.duplicates,
            }
            for (actor_id, incarnation), stream in sorted(self.learner.accounting.streams.items())
        ]
        return self.learner.accounting.summary() | {
            "per_stream": streams,
            "announced_chunks": sum(s["announced"] or 0 for s in streams),
            "resumed_from": self.resumed_from,
            "lost_transitions_on_resume": (self.resumed_from or {}).get("lost_transitions", 0),
            "run_id": self.settings.run_id,
            "run_dir": str(self.run_dir),
            "stop_reason": self.stop_reason or "stopped",
            "wall_s": wall_s,
            "schedule": self.schedule_stats,
            "bad_chunks": self.bad_chunks,
            "resumed": self.resuming,
            "torch_threads": torch.get_num_threads(),
            "device": str(self.learner.device),
        }

    @staticmethod
    def _print_summary(summary: dict[str, Any]) -> None:
        kinds = ", ".join(
            f"{k}: {v['episodes']} episodes, crash rate {v['crash_rate']:.2f}, RC {v['route_completion']:.2f}"
            for k, v in summary["episodes"].items()
        )
        s = summary
        print(
            f"learner {s['run_id']}: {s['stop_reason']} after {s['wall_s']:.0f} s; "
            f"{s['env_steps']} env steps, {s['updates']} updates, {s['versions']} versions, "
            f"{s['lost_chunks']} chunks lost; {kinds or 'no episodes'}; edits {s['edits'] or {}}; "
            f"files in {s['run_dir']}/",
            flush=True,
        )


def _write_json(path: Path, data: dict[str, Any]) -> None:
    write_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")
