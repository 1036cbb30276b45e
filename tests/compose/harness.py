"""Driving real ``docker compose`` projects from the compose checks (``make compose-test``).

A :class:`Project` is one compose project (its name, files and environment); the checks build the
image once, bring projects up, watch their containers and always tear them down::

    project = Project("vilta-ct-123", [COMPOSE], env)
    with project.running():                 # up -d ... down (also on failure), no containers left
        project.wait_healthy(["router", "editor"])
        ...
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker-compose.yml"
PROD = REPO / "docker-compose.prod.yml"
ACTORS = REPO / "docker-compose.actors.yml"
STEPS = int(os.environ.get("COMPOSE_TEST_STEPS", "2000"))
"""Env steps of each check's run: small (the machine is shared), and enough that the run still trains
when the killed editor is started again and while the swarm check scales the actors."""
T = TypeVar("T")


class CheckFailed(Exception):
    """A compose check saw something other than what it expects; the message says what."""


def say(text: str) -> None:
    print(f"[compose-test {time.strftime('%H:%M:%S')}] {text}", flush=True)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def docker_answers() -> bool:
    """Whether a Docker engine answers (``docker info``), and Compose v2 is there."""
    try:
        info = subprocess.run(["docker", "info"], capture_output=True, timeout=20)
        compose = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return info.returncode == 0 and compose.returncode == 0


def wait_for(what: str, probe: Callable[[], T | None], timeout_s: float, every_s: float = 1.0) -> T:
    """Poll ``probe`` until it returns something other than None/False; CheckFailed after the timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = probe()
        if value is not None and value is not False:
            return value
        if time.monotonic() > deadline:
            raise CheckFailed(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(every_s)


def check_owned(paths: list[Path]) -> None:
    """Each path exists on the host and belongs to the caller (no chown by hand)."""
    for path in paths:
        if not path.exists():
            raise CheckFailed(f"{path} is not on the host")
        if path.stat().st_uid != os.getuid():
            raise CheckFailed(f"{path} belongs to uid {path.stat().st_uid}, not the caller's {os.getuid()}")


def build_env(environ: dict[str, str] | None = None) -> dict[str, str]:
    """The environment for compose: the caller's, with UID/GID exported (bash keeps them unexported)."""
    env = dict(os.environ if environ is None else environ)
    env.setdefault("UID", str(os.getuid()))
    env.setdefault("GID", str(os.getgid()))
    return env


def build_image(env: dict[str, str]) -> float:
    """``docker compose build`` (the router's build: the one image); returns the wall seconds."""
    started = time.monotonic()
    result = subprocess.run(["docker", "compose", "-f", str(COMPOSE), "build"], cwd=REPO, env=env)
    if result.returncode != 0:
        raise CheckFailed(f"docker compose build failed (exit {result.returncode})")
    return time.monotonic() - started


@dataclass
class Project:
    """One compose project, by name, files and environment."""

    name: str
    files: Sequence[Path]
    env: dict[str, str]

    def compose(
        self, *args: str, check: bool = True, capture: bool = True, timeout_s: float = 600
    ) -> subprocess.CompletedProcess[str]:
        argv = ["docker", "compose", "-p", self.name]
        for path in self.files:
            argv += ["-f", str(path)]
        result = subprocess.run(
            [*argv, *args], cwd=REPO, env=self.env, capture_output=capture, text=True, timeout=timeout_s
        )
        if check and result.returncode != 0:
            raise CheckFailed(f"docker compose {' '.join(args)} (exit {result.returncode}): {result.stderr}")
        return result

    def containers(self) -> list[dict[str, Any]]:
        """Every container of the project, running or not (``docker compose ps -a``)."""
        out = self.compose("ps", "-a", "--format", "json").stdout.strip()
        if not out:
            return []
        if out.startswith("["):  # older Compose v2 prints one JSON array
            return list(json.loads(out))
        return [json.loads(line) for line in out.splitlines() if line.strip()]

    def service(self, name: str) -> list[dict[str, Any]]:
        return [c for c in self.containers() if c.get("Service") == name]

    def wait_healthy(self, services: Sequence[str], timeout_s: float = 600) -> float:
        """Wait until every container of ``services`` reports ``healthy``; returns the seconds taken."""
        started = time.monotonic()
        for name in services:

            def healthy(name: str = name) -> bool:
                found = self.service(name)
                states = [(c.get("State"), c.get("Health")) for c in found]
                if any(state in ("exited", "dead") for state, _ in states):
                    raise CheckFailed(f"{self.name}: {name} exited before turning healthy: {states}")
                return bool(found) and all(health == "healthy" for _, health in states)

            wait_for(f"{self.name}: {name} healthy", healthy, timeout_s)
        return time.monotonic() - started

    def exit_code(self, service: str) -> int | None:
        """The exit code of the service's (single) container once it has exited, else None."""
        found = self.service(service)
        if found and found[0].get("State") == "exited":
            return int(found[0].get("ExitCode", -1))
        return None

    def down(self) -> None:
        """``docker compose down``: containers and networks go; then check that none is left."""
        self.compose("down", "--remove-orphans", "--timeout", "20", check=False)
        label = f"label=com.docker.compose.project={self.name}"
        for kind, argv in (("container", ["ps", "-aq"]), ("network", ["network", "ls", "-q"])):
            left = subprocess.run(
                ["docker", *argv, "--filter", label], capture_output=True, text=True
            ).stdout.split()
            if left:
                raise CheckFailed(f"{self.name}: docker compose down left {len(left)} {kind}(s): {left}")
        say(f"{self.name}: docker compose down left no containers and no networks")

    @contextlib.contextmanager
    def running(self, *up_args: str) -> Iterator[Project]:
        """``up -d`` for the block; on the way out (failure too) print the logs of a failure, then down."""
        self.compose("up", "-d", "--no-build", *up_args)
        failed = True
        try:
            yield self
            failed = False
        finally:
            if failed:
                tail = self.compose("logs", "--no-color", "--tail", "60", check=False).stdout
                print(tail, file=sys.stderr)
            self.down()
