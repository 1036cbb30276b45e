"""The real stack as subprocesses: ``make train`` (services.train -> services.up -> every service).

A :class:`Stack` is one ``make train`` with free ports, its run in ``tmp_path`` and its output in a
file; it finds the processes through the launcher's status file (``runs/<id>/logs/status.json``),
reads the run's files, and waits for conditions (every wait bounded, nothing timed). :meth:`close`
stops whatever it started, also after a failure: SIGTERM to the launcher (which stops every service's
process group), then SIGKILL to the ``make`` group and to every service group that is still there.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]

TRAIN_VARS = (
    *("RATIO", "STEPS", "ACTORS", "ENVS_PER_ACTOR", "OBS", "BACKEND", "SEED", "DEVICE"),
    *("LEARNING_STARTS", "CONFIG", "RESUME", "RUN_ID", "PIN_CPUS", "LEARNER_CPUS", "WORKER_CPUS"),
)
"""The Makefile's run knobs: never inherited from the test's environment, only set by the test."""
SCRUB = (*TRAIN_VARS, "MAKEFLAGS", "MAKELEVEL", "MFLAGS", "RUNS_DIR", "COMPOSE_FILE", "ZENOH_CONNECT")

WAIT_S = 120.0
"""Default bound of one wait: generous, since a loaded 2-core machine may be slow (never asserted)."""

FAULT_CONFIG = {
    "description": "e2e fault tests: short episodes and frequent encounters, so edits happen often",
    "env": {
        "duration": 30.0,
        "encounter_cooldown_s": 1.0,
        "max_encounters": 30,
        "hazard_radius_m": 40.0,
    },
}


def free_port() -> int:
    """A TCP port nobody listens on now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def alive(pid: int | None) -> bool:
    """Whether ``pid`` is a live process (a zombie counts as gone)."""
    if not pid:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def write_fault_config(directory: Path) -> Path:
    """``FAULT_CONFIG`` as a run configuration file (``CONFIG=<path>``)."""
    import yaml

    path = directory / "e2e-faults.yaml"
    path.write_text(yaml.safe_dump(FAULT_CONFIG, sort_keys=False))
    return path


class Stack:
    """One ``make train`` run (see the module docstring)::

    stack = Stack(tmp_path, "run", RATIO=2, STEPS=1500).start()
    stack.wait_for(lambda: stack.summary(), "the summary")
    code = stack.wait_exit()
    stack.close()
    """

    def __init__(
        self, runs_dir: Path, run_id: str, *, env: dict[str, str] | None = None, **make_vars: object
    ) -> None:
        self.runs_dir, self.run_id = runs_dir, run_id
        self.run_dir = runs_dir / run_id
        self.zenoh_port, self.editor_port = free_port(), free_port()
        while self.editor_port == self.zenoh_port:
            self.editor_port = free_port()
        self.make_vars = {"RUN_ID": run_id, **{k: str(v) for k, v in make_vars.items()}}
        base = {k: v for k, v in os.environ.items() if k not in SCRUB}
        self.env = base | {
            "ZENOH_PORT": str(self.zenoh_port),
            "EDITOR_PORT": str(self.editor_port),
            "RUNS_DIR": str(runs_dir),
            "NO_COLOR": "1",
            "LOG_EVERY_S": "1",  # metrics rows every second: the tests watch training through them
            **(env or {}),
        }
        self.output = runs_dir / f"{run_id}.make-{len(list(runs_dir.glob(f'{run_id}.make-*')))}.out"
        self.proc: subprocess.Popen | None = None
        self.seen_pids: dict[str, set[int]] = {}
        """Every pid the status file ever showed, by label (what close() may have to kill)."""

    # -- running --------------------------------------------------------------------------------
    def start(self) -> Stack:
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        argv = ["make", "--no-print-directory", "train", *(f"{k}={v}" for k, v in self.make_vars.items())]
        with self.output.open("wb") as out:
            self.proc = subprocess.Popen(
                argv,
                cwd=REPO,
                env=self.env,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # make, services.train and services.up: one group of ours
            )
        return self

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def wait_exit(self, limit_s: float = 240.0) -> int:
        """The exit code of ``make train`` (bounded wait)."""
        assert self.proc is not None
        try:
            return self.proc.wait(timeout=limit_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"make train did not finish within {limit_s} s\n{self.tail()}") from None

    def wait_for(self, predicate: Callable[[], Any], what: str, limit_s: float = WAIT_S) -> Any:
        """Poll ``predicate`` until it returns something truthy; fail (with the logs) at the bound or
        when the run ends first."""
        deadline = time.monotonic() + limit_s
        while True:
            self.status()  # keeps seen_pids current
            value = predicate()
            if value:
                return value
            if not self.running:
                value = predicate()
                if value:
                    return value
                raise AssertionError(f"the run ended while waiting for {what}\n{self.tail()}")
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {limit_s} s waiting for {what}\n{self.tail()}")
            time.sleep(0.25)

    # -- what the run shows -----------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """The launcher's status file ({} before it exists)."""
        path = self.run_dir / "logs" / "status.json"
        try:
            status = json.loads(path.read_text())
        except (OSError, ValueError):
            return {}
        for label, replica in status.get("replicas", {}).items():
            if replica.get("pid"):
                self.seen_pids.setdefault(label, set()).add(int(replica["pid"]))
        if status.get("launcher_pid"):
            self.seen_pids.setdefault("up", set()).add(int(status["launcher_pid"]))
        return status

    def replica(self, label: str) -> dict[str, Any]:
        return self.status().get("replicas", {}).get(label, {})

    def running_pid(self, label: str) -> int | None:
        """The pid of ``label`` when the launcher shows it running and the process is alive."""
        replica = self.replica(label)
        pid = replica.get("pid")
        return pid if replica.get("state") == "running" and alive(pid) else None

    def kill(self, label: str) -> int:
        """SIGKILL the running process of ``label`` (only it, not its group); returns its pid."""
        pid = self.wait_for(lambda: self.running_pid(label), f"{label} to be running")
        os.kill(pid, signal.SIGKILL)
        return pid

    def metrics(self) -> list[dict[str, Any]]:
        return read_jsonl(self.run_dir / "metrics.jsonl")

    def summary(self) -> dict[str, Any]:
        path = self.run_dir / "summary.json"
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return {}

    def log(self, name: str) -> str:
        path = self.run_dir / "logs" / f"{name}.log"
        return path.read_text(errors="replace") if path.is_file() else ""

    def tail(self, lines: int = 60) -> str:
        parts = []
        for path in [self.output, *sorted((self.run_dir / "logs").glob("*.log"))]:
            if path.is_file():
                text = path.read_text(errors="replace").splitlines()[-lines:]
                parts.append(f"--- {path.name} (last {len(text)} lines)\n" + "\n".join(text))
        return "\n".join(parts)

    # -- stopping -------------------------------------------------------------------------------
    def interrupt(self) -> None:
        """Ctrl-C for the launcher: it stops every service (the learner checkpoints on the way)."""
        pid = self.status().get("launcher_pid")
        if pid and alive(pid):
            os.kill(pid, signal.SIGINT)

    def close(self, grace_s: float = 45.0) -> None:
        """Stop everything this stack started; SIGKILL what does not stop within ``grace_s``."""
        if self.proc is None:
            return
        self.status()
        if self.proc.poll() is None:
            self.interrupt()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=grace_s)
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        for pids in self.seen_pids.values():
            for pid in pids:
                if alive(pid) and self._ours(pid):
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(pid, signal.SIGKILL)  # each service is its own process group
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.kill(pid, signal.SIGKILL)

    def _ours(self, pid: int) -> bool:
        """Whether ``pid`` runs with this stack's port (a recycled pid is somebody else's)."""
        try:
            environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            return False
        return f"ZENOH_PORT={self.zenoh_port}".encode() in environ

    def leftovers(self) -> list[int]:
        """Processes of this stack still alive (should be none after the run or close())."""
        return sorted(
            pid for pids in self.seen_pids.values() for pid in pids if alive(pid) and self._ours(pid)
        )


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The complete JSON lines of ``path`` (a line being written is skipped)."""
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text(errors="replace").splitlines():
        with contextlib.suppress(ValueError):
            row = json.loads(line)
            if isinstance(row, dict):
                rows.append(row)
    return rows
