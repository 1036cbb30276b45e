"""Running a parsed compose project as local processes: start in dependency order, check health,
restart, prefix and store logs, stop everything (docs/architecture.md, "How a run starts and ends").

>>> supervisor = Supervisor(project, select(project, []), exit_code_from="learner", log_dir=Path("logs"))
>>> supervisor.install_signal_handlers()
>>> code = supervisor.run()          # until stopped, until the learner exits, or until nothing runs

Every process gets its own process group, so a stop reaches its children too and nothing outlives
the launcher. A stop goes as compose's does: SIGTERM to dependents first, one level at a time, SIGKILL
after the grace period; a second Ctrl-C kills at once.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from proto.cpus import format_cpu_list
from proto.files import write_atomic
from services.up.compose import Project, Service, resolve_argv

_COLOURS = ("36", "33", "32", "35", "34", "91", "92", "93", "94", "95", "96")


class Output:
    """Prefixed log lines from many threads, one whole line at a time; colour only on a terminal."""

    def __init__(self, labels: list[str], stream: Any = None, log_dir: Path | None = None) -> None:
        self._stream = stream or sys.stdout
        self._lock = threading.Lock()
        self._log_dir = log_dir
        self._files: dict[str, Any] = {}
        if log_dir is not None:
            log_dir.mkdir(parents=True, exist_ok=True)
        self._width = max([len(label) for label in labels] + [2])
        colour = hasattr(self._stream, "isatty") and self._stream.isatty() and "NO_COLOR" not in os.environ
        self._colour: dict[str, str] = {}
        if colour:
            for i, label in enumerate(labels):
                self._colour[label] = _COLOURS[i % len(_COLOURS)]

    def line(self, label: str, text: str) -> None:
        prefix = f"{label:<{self._width}} | "
        code = self._colour.get(label.split(".")[0]) or self._colour.get(label)
        if code:
            prefix = f"\x1b[{code}m{prefix}\x1b[0m"
        with self._lock:
            self._stream.write(prefix + text + "\n")
            self._stream.flush()
            if self._log_dir is not None:
                name = label.split(".")[0] if label != "up" else "up"
                if name not in self._files:
                    self._files[name] = (self._log_dir / f"{name}.log").open("a", encoding="utf-8")
                log = self._files[name]
                log.write((f"[{label}] " if label != name else "") + text + "\n")
                log.flush()

    def close(self) -> None:
        with self._lock:
            for log in self._files.values():
                log.close()
            self._files.clear()

    def say(self, text: str) -> None:
        self.line("up", text)


def _kill_group(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


def _exited(proc: subprocess.Popen) -> bool:
    """Whether ``proc`` has exited, *without* reaping it: its pid (= group id) stays ours meanwhile."""
    if proc.returncode is not None:
        return True
    try:
        return os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:
        return True


def pin(pid: int, cpus: list[int]) -> None:
    """Restrict ``pid`` to ``cpus``: every thread it has now (just after exec: the main one, as a
    rule), and so every thread and child it starts later, which inherit the set."""
    tasks = Path(f"/proc/{pid}/task")
    tids = [int(tid) for tid in os.listdir(tasks)] if tasks.is_dir() else [pid]
    for tid in tids:
        with contextlib.suppress(ProcessLookupError):  # a thread that has just ended
            os.sched_setaffinity(tid, cpus)


def exit_status(returncode: int) -> int:
    """Exit code as a shell (and docker) reports it: a signal N becomes 128 + N."""
    return 128 - returncode if returncode < 0 else returncode


@dataclass
class Replica:
    """One process of a service, with its restart bookkeeping."""

    service: Service
    index: int
    label: str
    proc: subprocess.Popen | None = None
    reader: threading.Thread | None = None
    restarts: int = 0
    restart_at: float | None = None
    exit_code: int | None = None


class HealthMonitor(threading.Thread):
    """Runs a service's healthcheck until it passes (``healthy``) or fails ``retries`` times in a row."""

    def __init__(self, service: Service, env: dict[str, str], cwd: Path, say: Callable[[str], None]) -> None:
        super().__init__(name=f"health-{service.name}", daemon=True)
        assert service.healthcheck is not None
        self.check = service.healthcheck
        self.service, self.env, self.cwd, self.say = service, env, cwd, say
        self.state = "starting"
        self.stop = threading.Event()

    def run(self) -> None:
        started, failures = time.monotonic(), 0
        while not self.stop.is_set():
            if self.probe():
                self.state = "healthy"
                self.say(f"{self.service.name} is healthy")
                return
            in_start_period = time.monotonic() - started < self.check.start_period_s
            if not in_start_period:
                failures += 1
                if failures >= self.check.retries:
                    self.state = "unhealthy"
                    self.say(f"{self.service.name} is unhealthy after {failures} failed checks")
                    return
            self.stop.wait(self.check.interval_s)

    def probe(self) -> bool:
        """One run of the test command; a timeout counts as a failure and its process group is killed."""
        try:
            proc = subprocess.Popen(
                resolve_argv(self.check.argv),
                cwd=self.cwd,
                env=self.env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
            )
        except OSError:
            return False
        try:
            return proc.wait(timeout=self.check.timeout_s) == 0
        except subprocess.TimeoutExpired:
            _kill_group(proc.pid, signal.SIGKILL)
            proc.wait()
            return False


STOP_GRACE_S = 10.0
"""How long a process may take to exit after SIGTERM before SIGKILL (compose's default; ``-t``)."""


class Supervisor:
    """Starts services in dependency order, restarts crashed ones, stops everything on request."""

    POLL_S = 0.05
    BACKOFF_S = 0.5
    BACKOFF_MAX_S = 10.0

    def __init__(
        self,
        project: Project,
        names: list[str],
        exit_code_from: str | None = None,
        log_dir: Path | None = None,
        status_file: Path | None = None,
        stop_grace_s: float = STOP_GRACE_S,
    ) -> None:
        self.project, self.names, self.exit_code_from = project, names, exit_code_from
        self.status_file, self.stop_grace_s = status_file, stop_grace_s
        self._status_written: dict | None = None
        self.replicas: dict[str, list[Replica]] = {}
        for name in names:
            service = project.services[name]
            count = service.replicas
            labels = [name] if count == 1 else [f"{name}.{i}" for i in range(1, count + 1)]
            self.replicas[name] = [Replica(service, i, label) for i, label in enumerate(labels, 1)]
        self.out = Output(
            [r.label for group in self.replicas.values() for r in group] + ["up"], log_dir=log_dir
        )
        self.pending = list(names)
        self.started: set[str] = set()
        self.health: dict[str, HealthMonitor] = {}
        self.result: int | None = None
        self.stop_requested = threading.Event()
        self.force = threading.Event()
        self.signum = 0

    # -- signals

    def _on_signal(self, signum: int, _frame: object) -> None:
        if self.stop_requested.is_set():
            self.force.set()  # a second Ctrl-C: no more grace
        self.signum = self.signum or signum
        self.stop_requested.set()

    def install_signal_handlers(self) -> None:
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._on_signal)

    # -- main loop

    def run(self) -> int:
        """Run until stopped, until ``--exit-code-from`` exits, or until nothing is left to run."""
        try:
            while not self.stop_requested.is_set():
                self._start_ready()
                self._reap()
                self._restart_due()
                self.write_status("running")
                if self.result is not None or self._all_done():
                    break
                time.sleep(self.POLL_S)
            if self.stop_requested.is_set() and self.result is None:
                self.out.say(f"stopping on {signal.Signals(self.signum).name if self.signum else 'request'}")
                self.result = 128 + self.signum if self.signum else 0
        finally:
            self.write_status("stopping")
            self.shutdown()
            self.write_status("stopped")
        return self.result if self.result is not None else 0

    # -- the status file

    def status(self, state: str) -> dict[str, Any]:
        """The launcher and every replica now (what ``--status-file`` holds, less its timestamp)."""
        replicas = {}
        for name, group in self.replicas.items():
            monitor = self.health.get(name)
            for r in group:
                if r.proc is not None:
                    where = "running"
                elif r.restart_at is not None:
                    where = "restarting"
                else:
                    where = "exited" if r.exit_code is not None else "pending"
                replicas[r.label] = {
                    "service": name,
                    "replica": r.index,
                    "pid": r.proc.pid if r.proc is not None else None,
                    "state": where,
                    "restarts": r.restarts,
                    "exit_code": r.exit_code,
                    "health": monitor.state if monitor is not None else None,
                }
        return {"launcher_pid": os.getpid(), "state": state, "result": self.result, "replicas": replicas}

    def write_status(self, state: str) -> None:
        """Rewrite the status file (atomically) when something in it changed; never fatal."""
        if self.status_file is None:
            return
        status = self.status(state)
        if status == self._status_written:
            return
        try:
            write_atomic(self.status_file, json.dumps(status | {"updated": time.time()}, indent=2) + "\n")
        except OSError as error:
            self.out.say(f"cannot write the status file {self.status_file}: {error}")
            self.status_file = None
            return
        self._status_written = status

    def _all_done(self) -> bool:
        running = any(
            r.proc is not None or r.restart_at is not None for g in self.replicas.values() for r in g
        )
        return not running and not self.pending

    def _condition(self, dep: str, condition: str) -> str:
        """``ok``, ``wait`` or a reason why the dependency failed."""
        if condition == "service_started":
            return "ok" if dep in self.started else "wait"
        monitor = self.health.get(dep)  # service_healthy
        if monitor is None:
            return "wait"
        return {"healthy": "ok", "unhealthy": f"{dep} is unhealthy"}.get(monitor.state, "wait")

    def _start_ready(self) -> None:
        for name in list(self.pending):
            service = self.project.services[name]
            states = [
                self._condition(dep, cond) for dep, cond in service.depends_on.items() if dep in self.replicas
            ]
            failed = [state for state in states if state not in ("ok", "wait")]
            if failed:
                self.out.say(f"cannot start {name}: dependency failed: {failed[0]}")
                self.result = 1
                return
            if all(state == "ok" for state in states):
                self.pending.remove(name)
                self._start_service(service)

    def _start_service(self, service: Service) -> None:
        self.out.say(f"starting {service.name} ({service.replicas} replica{'s' * (service.replicas != 1)})")
        for replica in self.replicas[service.name]:
            self._spawn(replica)
        self.started.add(service.name)
        if service.healthcheck is not None:
            monitor = HealthMonitor(service, self.env_for(service, 1), self.project.directory, self.out.say)
            self.health[service.name] = monitor
            monitor.start()

    def env_for(self, service: Service, index: int) -> dict[str, str]:
        env = {**self.project.environ, **service.environment}
        env["VILTA_REPLICA"] = str(index)
        env.setdefault("PYTHONUNBUFFERED", "1")  # logs line by line, as in the image
        return env

    def _spawn(self, replica: Replica) -> None:
        argv = resolve_argv(replica.service.command)
        try:
            proc = subprocess.Popen(
                argv,
                cwd=self.project.directory,
                env=self.env_for(replica.service, replica.index),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own process group: signals reach its children too
            )
        except OSError as error:
            self.out.line(replica.label, f"cannot start {shlex.join(argv)}: {error}")
            replica.exit_code = 127
            self._after_exit(replica, 127)
            return
        if replica.service.cpuset is not None:
            try:
                pin(proc.pid, replica.service.cpuset)
            except OSError as error:  # e.g. a CPU taken offline since the file was read
                cpus = format_cpu_list(replica.service.cpuset)
                self.out.line(replica.label, f"cannot pin to CPUs {cpus}: {error}; it runs unpinned")
        replica.proc, replica.restart_at, replica.exit_code = proc, None, None
        replica.reader = threading.Thread(target=self._pump, args=(replica.label, proc), daemon=True)
        replica.reader.start()

    def _pump(self, label: str, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        pending = b""
        # A progress bar redraws with \r and no \n: each redraw becomes a line of its own, so the
        # bar shows as it moves (the learner redraws every few seconds when not on a terminal).
        while chunk := proc.stdout.read1(65536):
            pending += chunk
            *complete, pending = re.split(rb"[\r\n]", pending)
            for raw in complete:
                text = raw.decode("utf-8", errors="replace")
                if text.strip():
                    self.out.line(label, text)
        if pending.strip():
            self.out.line(label, pending.decode("utf-8", errors="replace"))
        proc.stdout.close()

    def _reap(self) -> None:
        for group in self.replicas.values():
            for replica in group:
                proc = replica.proc
                if proc is None or not _exited(proc):
                    continue
                _kill_group(proc.pid, signal.SIGKILL)  # whatever it left behind in its group
                code = exit_status(proc.wait())
                if replica.reader is not None:
                    replica.reader.join(timeout=2.0)
                replica.proc, replica.exit_code = None, code
                self.out.line(replica.label, f"exited with code {code}")
                self._after_exit(replica, code)

    def _after_exit(self, replica: Replica, code: int) -> None:
        name = replica.service.name
        if name == self.exit_code_from:
            if not any(r.proc is not None for r in self.replicas[name]):
                codes = [r.exit_code for r in self.replicas[name] if r.exit_code]
                self.result = codes[0] if codes else 0
                self.out.say(f"{name} exited with code {self.result}: stopping everything")
            return
        if self.stop_requested.is_set() or not self._should_restart(replica.service, code):
            return
        replica.restarts += 1
        delay = min(self.BACKOFF_S * 2 ** (replica.restarts - 1), self.BACKOFF_MAX_S)
        replica.restart_at = time.monotonic() + delay
        self.out.say(f"restarting {replica.label} in {delay:.1f}s (restart {replica.restarts})")

    @staticmethod
    def _should_restart(service: Service, code: int) -> bool:
        if service.restart == "unless-stopped":
            return True
        return service.restart == "on-failure" and code != 0

    def _restart_due(self) -> None:
        now = time.monotonic()
        for group in self.replicas.values():
            for replica in group:
                if replica.restart_at is not None and now >= replica.restart_at:
                    replica.restart_at = None
                    self._spawn(replica)

    # -- stopping

    def live(self) -> Iterator[Replica]:
        for name in reversed(self.names):
            for replica in self.replicas[name]:
                if replica.proc is not None:
                    yield replica

    def shutdown(self) -> None:
        """Stop every process group as compose does: dependents first, one level at a time (SIGTERM,
        SIGKILL after the grace period), so a service still reaches what it depends on while it
        stops (the learner its router, for its last checkpoint's broadcast and its summary)."""
        for monitor in self.health.values():
            monitor.stop.set()
        for group in self.replicas.values():
            for replica in group:
                replica.restart_at = None
        live = list(self.live())
        if live:
            self.out.say(f"stopping {len(live)} process{'es' * (len(live) != 1)}")
        remaining = {replica.service.name for replica in live}
        while remaining:
            # A service waits for everything that depends on it, through services not running too.
            level = {name for name in remaining if not remaining & self._dependents(name)}
            level = level or remaining  # cycles are refused at parse time: this only bounds the loop
            self._stop([replica for replica in live if replica.service.name in level], live)
            remaining -= level
            self.write_status("stopping")

    def _dependents(self, name: str) -> set[str]:
        """Every service that depends on ``name``, directly or through others."""
        found: set[str] = set()
        frontier = {name}
        while frontier:
            frontier = {
                other
                for other, service in self.project.services.items()
                if frontier & set(service.depends_on) and other not in found
            }
            found |= frontier
        return found

    def _stop(self, replicas: list[Replica], live: list[Replica]) -> None:
        """SIGTERM to ``replicas``, wait up to the grace period (reaping any of ``live`` that exits
        meanwhile), then SIGKILL what still runs; after a second Ctrl-C, SIGKILL at once."""
        forced = self.force.is_set()
        for replica in replicas:
            if replica.proc is not None and not forced:
                _kill_group(replica.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + self.stop_grace_s
        while (
            any(r.proc is not None for r in replicas)
            and time.monotonic() < deadline
            and not self.force.is_set()
        ):
            self._reap_quietly(live)
            time.sleep(self.POLL_S)
        for replica in replicas:
            if replica.proc is not None:
                why = "killed (a second Ctrl-C)" if self.force.is_set() else "did not stop in time"
                self.out.line(replica.label, f"{why}: SIGKILL")
                _kill_group(replica.proc.pid, signal.SIGKILL)
        for replica in replicas:
            if replica.proc is not None:
                replica.exit_code = exit_status(replica.proc.wait())
                replica.proc = None
        self._reap_quietly(live)

    def _reap_quietly(self, replicas: list[Replica]) -> None:
        for replica in replicas:
            proc = replica.proc
            if proc is not None and _exited(proc):
                _kill_group(proc.pid, signal.SIGKILL)
                code = exit_status(proc.wait())
                if replica.reader is not None:
                    replica.reader.join(timeout=2.0)
                replica.proc, replica.exit_code = None, code
                self.out.line(replica.label, f"exited with code {code}")
