"""``python -m services.up``: run ``docker-compose.yml`` as local processes, no Docker needed.

Why: the compose file is the one description of the topology (docs/architecture.md, "How a run
starts and ends"). Containers run it
with ``docker compose up``; laptops, CI and ``make train`` run the *same file* with this launcher, so the
two cannot drift apart. It implements the part of the compose semantics a process runner can honour:

* variable interpolation (``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``, ``${VAR:?error}``,
  ``${VAR?error}``, ``${VAR:+alt}``, ``${VAR+alt}``, ``$VAR``, ``$$``) from the environment and a
  ``.env`` file (the compose file's directory, or ``--env-file``); the shell environment wins;
* each service's ``command`` (a leading ``python`` becomes this interpreter, so the venv is used) with
  its ``environment`` (list or mapping form) and ``env_file`` over the launcher's environment, in the
  compose file's directory;
* ``deploy.replicas`` (or ``scale``): replica *i* (from 1) gets ``VILTA_REPLICA=i`` and the log prefix
  ``name.i``;
* ``depends_on`` (list or mapping form) with ``service_started``, ``service_healthy`` (the
  ``healthcheck.test`` command is run locally, with its interval / timeout / retries / start_period)
  and ``service_completed_successfully``;
* compose service hostnames in environment values mapped to 127.0.0.1 where they stand as a host
  (``tcp/router:7447``, ``http://editor:8080``, ``router:7447``), since all processes share one host;
* ``restart`` (``no``, ``on-failure[:N]``, ``always``, ``unless-stopped``) with a capped exponential
  backoff and a restart count;
* logs prefixed by process name (coloured on a terminal), SIGINT/SIGTERM forwarded to every child's
  process group (``stop_signal``, then SIGKILL after ``stop_grace_period``; a second Ctrl-C kills at
  once), so no process outlives the launcher;
* ``--exit-code-from X``: when X exits, everything stops and the launcher exits with X's code;
* ``--status-file FILE`` (default ``<log-dir>/status.json`` with ``--log-dir``): a JSON view of the
  launcher and every replica (label, pid, state, restarts, exit code, health), rewritten atomically
  whenever it changes, for tools and tests that need to find a process (``--status-file ''``: none).

Not implemented (no meaning for local processes): images, builds, ports, volumes, networks, profiles,
multiple ``-f`` files. Configuration errors (missing file, unknown dependency, a cycle, a service
without ``command``, a ``${VAR:?}`` without value) are reported before anything starts, with exit 2.
"""

from __future__ import annotations

import argparse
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
from collections import ChainMap
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

CONFIG_ERROR = 2
"""Exit status for a compose file or environment that cannot be run (nothing was started)."""
LOCALHOST = "127.0.0.1"
CONDITIONS = ("service_started", "service_healthy", "service_completed_successfully")
RESTART_POLICIES = ("no", "always", "on-failure", "unless-stopped")
_NAME = re.compile(r"[_a-zA-Z][_a-zA-Z0-9]*")
_BRACED = re.compile(r"(?P<name>[_a-zA-Z][_a-zA-Z0-9]*)(?:(?P<op>:?[-?+])(?P<arg>.*))?\Z", re.S)


class ComposeError(Exception):
    """The compose file, ``.env`` or command line cannot be run as given; the message says why."""


# --------------------------------------------------------------------------------------------------
# Interpolation (compose spec, "Interpolation")


def interpolate(text: str, env: Mapping[str, str], missing: set[str] | None = None) -> str:
    """Expand compose-style variables in ``text`` from ``env``.

    Unset variables without a default become ``""`` and are added to ``missing`` (compose warns about
    them); ``$`` not followed by a name or ``{`` stays as it is; ``$$`` is a literal ``$``.
    """
    out: list[str] = []
    i = 0
    while i < len(text):
        char = text[i]
        if char != "$":
            out.append(char)
            i += 1
            continue
        following = text[i + 1 : i + 2]
        if following == "$":
            out.append("$")
            i += 2
        elif following == "{":
            close = _find_close(text, i + 2)
            out.append(_expand(text[i + 2 : close], env, missing))
            i = close + 1
        elif match := _NAME.match(text, i + 1):
            out.append(_lookup(match.group(), env, missing))
            i = match.end()
        else:
            out.append("$")
            i += 1
    return "".join(out)


def _lookup(name: str, env: Mapping[str, str], missing: set[str] | None) -> str:
    value = env.get(name)
    if value is None:
        if missing is not None:
            missing.add(name)
        return ""
    return value


def _find_close(text: str, start: int) -> int:
    """Index of the ``}`` closing the ``${`` whose body starts at ``start`` (nested ``${...}`` skipped)."""
    depth, i = 0, start
    while i < len(text):
        if text.startswith("$$", i):
            i += 2
            continue
        if text.startswith("${", i):
            depth += 1
            i += 2
            continue
        if text[i] == "}":
            if depth == 0:
                return i
            depth -= 1
        i += 1
    raise ComposeError(f"invalid interpolation: unterminated '${{' in {text!r}")


def _expand(body: str, env: Mapping[str, str], missing: set[str] | None) -> str:
    """One braced expression ``NAME[op arg]``; the argument is interpolated only when it is used."""
    match = _BRACED.match(body)
    if match is None:
        raise ComposeError(f"invalid interpolation format: '${{{body}}}'")
    name, op, arg = match.group("name"), match.group("op"), match.group("arg")
    value = env.get(name)
    if op is None:
        return _lookup(name, env, missing)
    absent = value is None or (op.startswith(":") and value == "")
    kind = op[-1]
    if kind == "-":
        return interpolate(arg, env, missing) if absent else str(value)
    if kind == "?":
        if absent:
            reason = interpolate(arg, env, missing) or "is required"
            raise ComposeError(f"required variable {name} is missing a value: {reason}")
        return str(value)
    return "" if absent else interpolate(arg, env, missing)  # kind == "+"


def interpolate_tree(value: Any, env: Mapping[str, str], missing: set[str] | None = None) -> Any:
    """Interpolate every string value of a parsed YAML tree (keys stay literal, as in compose)."""
    if isinstance(value, str):
        return interpolate(value, env, missing)
    if isinstance(value, dict):
        return {key: interpolate_tree(item, env, missing) for key, item in value.items()}
    if isinstance(value, list):
        return [interpolate_tree(item, env, missing) for item in value]
    return value


# --------------------------------------------------------------------------------------------------
# .env files


def parse_env_file(path: Path, environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """Read a dotenv file: ``KEY=VALUE`` lines, ``#`` comments, optional ``export``, quotes.

    Single quotes are literal; double quotes know ``\\n``, ``\\t``, ``\\"`` and ``\\\\``; unquoted values
    end at `` #``. Unquoted and double-quoted values are interpolated from ``environ`` and the keys
    defined above them (as compose does). Values spanning several lines are not supported.
    """
    environ = {} if environ is None else environ
    values: dict[str, str] = {}
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ComposeError(f"cannot read env file {path}: {error.strerror or error}") from error
    for lineno, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if stripped.startswith("export "):
            stripped = stripped[len("export ") :].lstrip()
        key, sep, raw = stripped.partition("=")
        key = key.strip()
        if not sep or not _NAME.fullmatch(key):
            raise ComposeError(f"{path}:{lineno}: expected KEY=VALUE, got {line!r}")
        values[key] = _env_value(raw.strip(), ChainMap(dict(environ), values), f"{path}:{lineno}")
    return values


def _env_value(raw: str, env: Mapping[str, str], where: str) -> str:
    if raw.startswith("'"):
        end = raw.find("'", 1)
        if end < 0:
            raise ComposeError(f"{where}: unterminated single quote")
        return raw[1:end]
    if raw.startswith('"'):
        match = re.match(r'"((?:[^"\\]|\\.)*)"', raw)
        if match is None:
            raise ComposeError(f"{where}: unterminated double quote")
        escapes = {"n": "\n", "t": "\t", '"': '"', "\\": "\\", "$": "$$"}
        body = re.sub(r"\\(.)", lambda m: escapes.get(m.group(1), "\\" + m.group(1)), match.group(1))
        return interpolate(body, env)
    return interpolate(re.split(r"\s+#", raw, maxsplit=1)[0].rstrip(), env)


# --------------------------------------------------------------------------------------------------
# The project model


@dataclass(frozen=True)
class HealthCheck:
    """``healthcheck``: ``argv`` is run directly (CMD) or through ``sh -c`` (CMD-SHELL)."""

    argv: list[str]
    interval_s: float = 30.0
    timeout_s: float = 30.0
    retries: int = 3
    start_period_s: float = 0.0
    start_interval_s: float = 5.0


@dataclass
class Service:
    """One compose service as the launcher runs it."""

    name: str
    command: list[str]
    environment: dict[str, str] = field(default_factory=dict)
    replicas: int = 1
    depends_on: dict[str, str] = field(default_factory=dict)
    healthcheck: HealthCheck | None = None
    restart: str = "no"
    max_restarts: int | None = None
    stop_signal: int = signal.SIGTERM
    stop_grace_s: float = 10.0


@dataclass
class Project:
    """A parsed compose file: services by name, a valid start order, where commands run."""

    path: Path
    directory: Path
    services: dict[str, Service]
    order: list[str]
    environ: dict[str, str]
    unset: set[str] = field(default_factory=set)


def parse_duration(value: Any, what: str) -> float:
    """Compose durations (``1m30s``, ``500ms``, ``2s``, bare numbers as seconds) in seconds."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    text = str(value).strip()
    parts = re.findall(r"(\d+(?:\.\d+)?)(us|ms|s|m|h)", text)
    if not parts or "".join(n + u for n, u in parts) != text.replace(" ", ""):
        raise ComposeError(f"{what}: invalid duration {value!r} (e.g. 2s, 500ms, 1m30s)")
    scale = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "m": 60.0, "h": 3600.0}
    return sum(float(number) * scale[unit] for number, unit in parts)


def map_hostnames(value: str, names: list[str]) -> str:
    """Replace compose service names that stand as a *host* in ``value`` by 127.0.0.1.

    Hosts are recognised after ``scheme://`` (``http://editor:8080``), in Zenoh locators
    (``tcp/router:7447``) and as ``name:port`` at the start or after a comma. A bare word
    (``ZENOH_MODE=router``) or a path segment (``runs/editor/x``) is left alone.
    """
    for name in sorted(names, key=len, reverse=True):
        host = re.escape(name)
        value = re.sub(rf"(://(?:[^@/\s]*@)?){host}(?=[:/?#,]|$)", rf"\g<1>{LOCALHOST}", value)
        value = re.sub(rf"((?:^|,)\s*(?:[a-z][a-z0-9+-]*/)?){host}(?=:\d)", rf"\g<1>{LOCALHOST}", value)
    return value


def _scalar(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _environment(raw: Any, where: str, env: Mapping[str, str]) -> dict[str, str]:
    """``environment`` in list (``KEY=VAL`` / ``KEY``) or mapping form; bare keys come from ``env``."""
    pairs: list[tuple[str, Any]] = []
    if raw is None:
        return {}
    if isinstance(raw, dict):
        pairs = list(raw.items())
    elif isinstance(raw, list):
        for item in raw:
            key, sep, val = str(item).partition("=")
            pairs.append((key, val if sep else None))
    else:
        raise ComposeError(f"{where}: environment must be a list or a mapping")
    result: dict[str, str] = {}
    for key, val in pairs:
        if val is None:
            if str(key) in env:
                result[str(key)] = env[str(key)]
        else:
            result[str(key)] = _scalar(val)
    return result


def _command(raw: Any, where: str) -> list[str]:
    if raw is None:
        raise ComposeError(f"{where}: no 'command' (the launcher runs commands, not images)")
    argv = shlex.split(raw) if isinstance(raw, str) else [_scalar(part) for part in raw]
    if not argv:
        raise ComposeError(f"{where}: 'command' is empty")
    return argv


def _depends_on(raw: Any, where: str) -> dict[str, str]:
    if raw is None:
        return {}
    if isinstance(raw, list):
        return {str(dep): "service_started" for dep in raw}
    if not isinstance(raw, dict):
        raise ComposeError(f"{where}: depends_on must be a list or a mapping")
    result: dict[str, str] = {}
    for dep, spec in raw.items():
        condition = (spec or {}).get("condition", "service_started")
        if condition not in CONDITIONS:
            raise ComposeError(f"{where}: depends_on {dep}: unknown condition {condition!r}")
        result[str(dep)] = condition
    return result


def _healthcheck(raw: Any, where: str) -> HealthCheck | None:
    if not raw or raw.get("disable"):
        return None
    test = raw.get("test")
    if isinstance(test, str):
        argv = ["sh", "-c", test]
    elif isinstance(test, list) and test and test[0] == "CMD":
        argv = [_scalar(part) for part in test[1:]]
    elif isinstance(test, list) and test and test[0] == "CMD-SHELL":
        argv = ["sh", "-c", " ".join(_scalar(part) for part in test[1:])]
    elif isinstance(test, list) and test and test[0] == "NONE":
        return None
    else:
        raise ComposeError(f"{where}: healthcheck.test must be a string or start with CMD / CMD-SHELL")
    if not argv:
        raise ComposeError(f"{where}: healthcheck.test has no command")

    def seconds(key: str, default: float) -> float:
        return parse_duration(raw[key], f"{where}: healthcheck.{key}") if key in raw else default

    return HealthCheck(
        argv=argv,
        interval_s=seconds("interval", 30.0),
        timeout_s=seconds("timeout", 30.0),
        retries=int(raw.get("retries", 3)),
        start_period_s=seconds("start_period", 0.0),
        start_interval_s=seconds("start_interval", 5.0),
    )


def _restart(raw: Any, where: str) -> tuple[str, int | None]:
    if raw is None or raw is False:  # YAML 1.1 reads an unquoted `no` as false
        return "no", None
    policy, _, count = str(raw).partition(":")
    if (
        policy not in RESTART_POLICIES
        or (count and policy != "on-failure")
        or (count and not count.isdigit())
    ):
        raise ComposeError(f"{where}: restart must be one of no, always, on-failure[:N], unless-stopped")
    return policy, int(count) if count else None


def _replicas(raw: dict, where: str) -> int:
    value = (raw.get("deploy") or {}).get("replicas", raw.get("scale", 1))
    try:
        replicas = int(value)
    except (TypeError, ValueError):
        raise ComposeError(f"{where}: deploy.replicas must be an integer, got {value!r}") from None
    if replicas < 0:
        raise ComposeError(f"{where}: deploy.replicas must be >= 0")
    return replicas


def _stop_signal(raw: Any, where: str) -> int:
    name = str(raw or "SIGTERM").upper()
    name = name if name.startswith("SIG") else f"SIG{name}"
    try:
        return int(signal.Signals[name])
    except KeyError:
        raise ComposeError(f"{where}: unknown stop_signal {raw!r}") from None


def parse_service(name: str, raw: Any, env: Mapping[str, str], names: list[str], directory: Path) -> Service:
    """One service from its (already interpolated) mapping."""
    where = f"service {name!r}"
    if not isinstance(raw, dict):
        raise ComposeError(f"{where}: must be a mapping")
    environment: dict[str, str] = {}
    env_files = raw.get("env_file") or []
    for entry in [env_files] if isinstance(env_files, str | dict) else env_files:
        path_text = entry["path"] if isinstance(entry, dict) else entry
        required = entry.get("required", True) if isinstance(entry, dict) else True
        path = directory / str(path_text)
        if path.is_file() or required:
            environment.update(parse_env_file(path, env))
    environment.update(_environment(raw.get("environment"), where, env))
    environment = {key: map_hostnames(val, names) for key, val in environment.items()}
    restart, max_restarts = _restart(raw.get("restart"), where)
    return Service(
        name=name,
        command=_command(raw.get("command"), where),
        environment=environment,
        replicas=_replicas(raw, where),
        depends_on=_depends_on(raw.get("depends_on"), where),
        healthcheck=_healthcheck(raw.get("healthcheck"), where),
        restart=restart,
        max_restarts=max_restarts,
        stop_signal=_stop_signal(raw.get("stop_signal"), where),
        stop_grace_s=parse_duration(raw.get("stop_grace_period", "10s"), f"{where}: stop_grace_period"),
    )


def check_dependencies(services: Mapping[str, Service]) -> None:
    """Every dependency names a service; ``service_healthy`` needs a healthcheck to wait for."""
    for service in services.values():
        for dep, condition in service.depends_on.items():
            if dep not in services:
                known = ", ".join(services)
                raise ComposeError(
                    f"service {service.name!r} depends on unknown service {dep!r} (known: {known})"
                )
            if condition == "service_healthy" and services[dep].healthcheck is None:
                raise ComposeError(
                    f"service {service.name!r} waits for {dep!r} to be healthy, "
                    f"but {dep!r} has no healthcheck"
                )


def start_order(services: Mapping[str, Service]) -> list[str]:
    """Dependencies first, otherwise file order (Kahn's algorithm); a cycle is an error naming it."""
    remaining = {name: set(service.depends_on) for name, service in services.items()}
    order: list[str] = []
    while remaining:
        ready = [name for name, deps in remaining.items() if not deps - set(order)]
        if not ready:
            raise ComposeError(f"dependency cycle: {' -> '.join(_find_cycle(remaining))}")
        for name in ready:
            order.append(name)
            del remaining[name]
    return order


def _find_cycle(graph: Mapping[str, set[str]]) -> list[str]:
    """One cycle in ``graph`` (every node of which has an unmet dependency), as a closed path."""
    path: list[str] = []
    node = next(iter(graph))
    while node not in path:
        path.append(node)
        node = sorted(dep for dep in graph[node] if dep in graph)[0]
    return [*path[path.index(node) :], node]


def load_project(
    path: Path, env_file: Path | None = None, environ: Mapping[str, str] | None = None
) -> Project:
    """Read, interpolate and check a compose file; raises ``ComposeError`` before anything runs."""
    path = Path(path)
    if not path.is_file():
        raise ComposeError(f"compose file not found: {path}")
    base = dict(os.environ if environ is None else environ)
    if env_file is not None and not Path(env_file).is_file():
        raise ComposeError(f"env file not found: {env_file}")
    dotenv = Path(env_file) if env_file is not None else path.parent / ".env"
    file_env = parse_env_file(dotenv, base) if dotenv.is_file() else {}
    env = {**file_env, **base}  # the shell environment wins over .env, as in compose
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as error:
        raise ComposeError(f"{path}: invalid YAML: {error}") from error
    if not isinstance(raw, dict) or not isinstance(raw.get("services"), dict) or not raw["services"]:
        raise ComposeError(f"{path}: no 'services' mapping")
    unset: set[str] = set()
    raw = interpolate_tree(raw, env, unset)
    names = [str(name) for name in raw["services"]]
    directory = path.resolve().parent
    services = {
        str(name): parse_service(str(name), spec, env, names, directory)
        for name, spec in raw["services"].items()
    }
    check_dependencies(services)
    return Project(path, directory, services, start_order(services), base, unset)


def select(project: Project, only: list[str] | None, with_deps: bool = True) -> list[str]:
    """The services to run, in start order: ``only`` and (unless told not to) what they depend on."""
    if not only:
        return list(project.order)
    unknown = [name for name in only if name not in project.services]
    if unknown:
        raise ComposeError(f"unknown service(s): {', '.join(unknown)} (known: {', '.join(project.services)})")
    chosen: set[str] = set()
    stack = list(only)
    while stack:
        name = stack.pop()
        if name not in chosen:
            chosen.add(name)
            if with_deps:
                stack.extend(project.services[name].depends_on)
    return [name for name in project.order if name in chosen]


def resolve_argv(argv: list[str]) -> list[str]:
    """A leading ``python`` / ``python3`` runs this interpreter, so local runs use the venv."""
    if argv and argv[0] in ("python", "python3"):
        return [sys.executable, *argv[1:]]
    return list(argv)


# --------------------------------------------------------------------------------------------------
# Running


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
            wait = self.check.start_interval_s if in_start_period else self.check.interval_s
            self.stop.wait(min(wait, self.check.interval_s))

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
    ) -> None:
        self.project, self.names, self.exit_code_from = project, names, exit_code_from
        self.status_file = status_file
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
        tmp = self.status_file.with_name(f".{self.status_file.name}.tmp")
        try:
            self.status_file.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(status | {"updated": time.time()}, indent=2) + "\n")
            tmp.replace(self.status_file)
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
        if condition == "service_healthy":
            monitor = self.health.get(dep)
            if monitor is None:
                return "wait"
            return {"healthy": "ok", "unhealthy": f"{dep} is unhealthy"}.get(monitor.state, "wait")
        group = self.replicas[dep]
        if dep not in self.started or any(r.proc is not None or r.restart_at is not None for r in group):
            return "wait"
        codes = [r.exit_code for r in group if r.exit_code]
        return "ok" if not codes else f"{dep} exited with code {codes[0]}"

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
        if self.stop_requested.is_set() or not self._should_restart(replica.service, code, replica.restarts):
            return
        replica.restarts += 1
        delay = min(self.BACKOFF_S * 2 ** (replica.restarts - 1), self.BACKOFF_MAX_S)
        replica.restart_at = time.monotonic() + delay
        self.out.say(f"restarting {replica.label} in {delay:.1f}s (restart {replica.restarts})")

    @staticmethod
    def _should_restart(service: Service, code: int, restarts: int) -> bool:
        if service.restart in ("always", "unless-stopped"):
            return True
        if service.restart == "on-failure" and code != 0:
            return service.max_restarts is None or restarts < service.max_restarts
        return False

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
        """Stop signal to every process group (dependents first), SIGKILL after the grace period."""
        for monitor in self.health.values():
            monitor.stop.set()
        for group in self.replicas.values():
            for replica in group:
                replica.restart_at = None
        live = list(self.live())
        if live:
            self.out.say(f"stopping {len(live)} process{'es' * (len(live) != 1)}")
        for replica in live:
            _kill_group(replica.proc.pid, replica.service.stop_signal)  # type: ignore[union-attr]
        deadline = time.monotonic() + max([r.service.stop_grace_s for r in live] + [0.0])
        while (
            any(r.proc is not None for r in live) and time.monotonic() < deadline and not self.force.is_set()
        ):
            self._reap_quietly(live)
            time.sleep(self.POLL_S)
        for replica in live:
            if replica.proc is not None:
                self.out.line(replica.label, "did not stop in time: SIGKILL")
                _kill_group(replica.proc.pid, signal.SIGKILL)
        for replica in live:
            if replica.proc is not None:
                replica.proc.wait()
                replica.proc = None
        self._reap_quietly(live)

    def _reap_quietly(self, live: list[Replica]) -> None:
        for replica in live:
            proc = replica.proc
            if proc is not None and _exited(proc):
                _kill_group(proc.pid, signal.SIGKILL)
                code = exit_status(proc.wait())
                if replica.reader is not None:
                    replica.reader.join(timeout=2.0)
                replica.proc, replica.exit_code = None, code
                self.out.line(replica.label, f"exited with code {code}")


# --------------------------------------------------------------------------------------------------
# Command line


def describe(project: Project, names: list[str]) -> str:
    """What would run, for ``--dry-run``: order, replicas, command, dependency conditions, env keys."""
    lines = []
    for position, name in enumerate(names, 1):
        service = project.services[name]
        deps = ", ".join(
            f"{dep} ({cond.removeprefix('service_')})" for dep, cond in service.depends_on.items()
        )
        lines.append(f"{position}. {name} x{service.replicas}: {shlex.join(resolve_argv(service.command))}")
        if deps:
            lines.append(f"   after: {deps}")
        if service.environment:
            lines.append(f"   env: {', '.join(sorted(service.environment))}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m services.up", description=__doc__.split("\n")[0])
    parser.add_argument("-f", "--file", type=Path, default=Path("docker-compose.yml"), help="compose file")
    parser.add_argument("--env-file", type=Path, default=None, help="default: .env beside the compose file")
    parser.add_argument("--only", default="", help="comma-separated services (their dependencies come too)")
    parser.add_argument("--no-deps", action="store_true", help="with --only: do not start dependencies")
    parser.add_argument("--exit-code-from", default=None, metavar="SERVICE", help="stop all when it exits")
    parser.add_argument("--dry-run", action="store_true", help="print the start order and exit")
    parser.add_argument(
        "--log-dir", type=Path, default=None, help="also write each service's log to DIR/<name>.log"
    )
    parser.add_argument(
        "--status-file",
        default=None,
        metavar="FILE",
        help="keep a JSON view of every process (label, pid, state, restarts) in FILE; "
        "default DIR/status.json with --log-dir, '' for none",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        project = load_project(args.file, args.env_file)
        only = [name.strip() for name in args.only.split(",") if name.strip()]
        names = select(project, only, with_deps=not args.no_deps)
        if args.exit_code_from and args.exit_code_from not in names:
            raise ComposeError(f"--exit-code-from {args.exit_code_from}: not among the services to run")
    except ComposeError as error:
        print(f"services.up: error: {error}", file=sys.stderr)
        return CONFIG_ERROR
    for name in sorted(project.unset):
        print(
            f"services.up: warning: the {name!r} variable is not set, defaulting to a blank string",
            file=sys.stderr,
        )
    if args.dry_run:
        print(describe(project, names))
        return 0
    if args.status_file is None:
        status_file = args.log_dir / "status.json" if args.log_dir is not None else None
    else:
        status_file = Path(args.status_file) if args.status_file else None
    supervisor = Supervisor(
        project, names, args.exit_code_from, log_dir=args.log_dir, status_file=status_file
    )
    supervisor.install_signal_handlers()
    try:
        return supervisor.run()
    finally:
        supervisor.out.close()


if __name__ == "__main__":
    sys.exit(main())
