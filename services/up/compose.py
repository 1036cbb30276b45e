"""Reading a compose file as the launcher runs it: interpolation, ``.env``, the services, their order.

Only what the project's compose files use is honoured (``SUPPORTED``), and what only Docker can give
meaning to is accepted and ignored (``DOCKER_ONLY``); anything else is refused with a
:class:`ComposeError` that names it and says what is supported, so a compose file never means one
thing to ``docker compose`` and another to ``services.up``. Every error is raised before anything
starts.

>>> project = load_project(Path("docker-compose.yml"))      # .env beside it; the shell wins
>>> select(project, ["editor"])                              # ['router', 'editor']
"""

from __future__ import annotations

import io
import os
import re
import shlex
import sys
from collections import ChainMap
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from dotenv.parser import parse_stream

from proto.cpus import format_cpu_list, parse_cpu_list, usable_cpus

LOCALHOST = "127.0.0.1"
COMPOSE_FILES = "docker-compose.yml, docker-compose.prod.yml and docker-compose.actors.yml"
"""The compose files whose features the launcher implements (named in its refusals)."""

SUPPORTED = {
    "command": "a list or a string",
    "environment": "a mapping; a key without a value passes the launcher's variable through",
    "deploy": "replicas only",
    "depends_on": "a mapping of service -> {condition: service_started | service_healthy}",
    "healthcheck": "test ([CMD, ...]), interval, timeout, retries, start_period",
    "restart": "no, on-failure, unless-stopped",
    "cpuset": "a CPU list like 0 or 1-3,5 (empty = not pinned), applied with sched_setaffinity",
}
"""Service keys the launcher honours, with the forms it takes."""
DOCKER_ONLY = ("build", "extra_hosts", "image", "init", "logging", "ports", "secrets", "volumes")
"""Service keys with no meaning for local processes: accepted and ignored."""
TOP_LEVEL = ("services", "name", "secrets")
"""Top-level keys (besides ``x-*`` extension fields); ``name`` and ``secrets`` are Docker's alone."""
CONDITIONS = ("service_started", "service_healthy")
RESTART_POLICIES = ("no", "on-failure", "unless-stopped")
HEALTHCHECK_KEYS = ("test", "interval", "timeout", "retries", "start_period")

_NAME = re.compile(r"[_a-zA-Z][_a-zA-Z0-9]*")
_BRACED = re.compile(r"(?P<name>[_a-zA-Z][_a-zA-Z0-9]*)(?:(?P<op>:?[-?+])(?P<arg>.*))?\Z", re.S)


class ComposeError(Exception):
    """The compose file, ``.env`` or command line cannot be run as given; the message says why."""


def _unsupported(where: str, what: str, supported: str) -> ComposeError:
    return ComposeError(
        f"{where}: {what} is not supported by services.up (it runs what {COMPOSE_FILES} use); "
        f"supported: {supported}"
    )


# --------------------------------------------------------------------------------------------------
# Interpolation (compose spec, "Interpolation")


def interpolate(text: str, env: Mapping[str, str], missing: set[str] | None = None) -> str:
    """Expand compose-style variables in ``text`` from ``env``.

    ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``, ``${VAR:?error}``, ``${VAR?error}``,
    ``${VAR:+alt}``, ``${VAR+alt}``, ``$VAR`` and ``$$`` (a literal ``$``), nested defaults included.
    Unset variables without a default become ``""`` and are added to ``missing`` (compose warns about
    them); ``$`` not followed by a name or ``{`` stays as it is.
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
    """Read a dotenv file with python-dotenv's parser: ``KEY=VALUE`` lines, ``#`` comments, ``export``,
    single and double quotes (values may span lines inside quotes).

    As compose does, unquoted and double-quoted values are then interpolated (the compose syntax
    above) from ``environ`` first, then the keys defined above them; single-quoted values are
    literal. A line that is not ``KEY=VALUE`` is an error naming its line.
    """
    environ = {} if environ is None else environ
    values: dict[str, str] = {}
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ComposeError(f"cannot read env file {path}: {error.strerror or error}") from error
    for binding in parse_stream(io.StringIO(text)):
        where = f"{path}:{binding.original.line}"
        if binding.error or (binding.key is not None and binding.value is None):
            raise ComposeError(f"{where}: expected KEY=VALUE, got {binding.original.string.strip()!r}")
        if binding.key is None:  # a comment or a blank line
            continue
        assert binding.value is not None
        raw = binding.original.string.partition("=")[2].lstrip()
        if raw.startswith("'"):
            values[binding.key] = binding.value
        else:
            values[binding.key] = interpolate(binding.value, ChainMap(dict(environ), values))
    return values


# --------------------------------------------------------------------------------------------------
# The project model


@dataclass(frozen=True)
class HealthCheck:
    """``healthcheck``: ``argv`` (the ``CMD`` form) is run directly, with compose's defaults."""

    argv: list[str]
    interval_s: float = 30.0
    timeout_s: float = 30.0
    retries: int = 3
    start_period_s: float = 0.0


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
    cpuset: list[int] | None = None
    """The CPUs its processes may run on (compose's ``cpuset``); ``None``: wherever the OS likes."""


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


def _check_keys(raw: Mapping[str, Any], allowed: tuple[str, ...], where: str, what: str) -> None:
    for key in raw:
        if key not in allowed:
            raise _unsupported(where, f"{what} {key!r}", ", ".join(allowed))


def _mapping(raw: Any, where: str, key: str) -> dict:
    """The value of a service key that must be a mapping (``{}`` when absent); other forms are refused."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        form = "a list" if isinstance(raw, list) else f"a {type(raw).__name__}"
        raise _unsupported(where, f"{key} as {form}", SUPPORTED[key])
    return raw


def _environment(raw: Any, where: str, env: Mapping[str, str]) -> dict[str, str]:
    """``environment``; a key without a value comes from ``env`` (or stays unset)."""
    result: dict[str, str] = {}
    for key, val in _mapping(raw, where, "environment").items():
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
    result: dict[str, str] = {}
    for dep, spec in _mapping(raw, where, "depends_on").items():
        spec = spec or {}
        _check_keys(spec, ("condition",), where, f"depends_on {dep}:")
        condition = spec.get("condition", "service_started")
        if condition not in CONDITIONS:
            raise _unsupported(where, f"depends_on {dep}: condition {condition!r}", ", ".join(CONDITIONS))
        result[str(dep)] = condition
    return result


def _healthcheck(raw: Any, where: str) -> HealthCheck | None:
    if raw is None:
        return None
    raw = _mapping(raw, where, "healthcheck")
    _check_keys(raw, HEALTHCHECK_KEYS, where, "healthcheck key")
    test = raw.get("test")
    if not (isinstance(test, list) and len(test) > 1 and test[0] == "CMD"):
        raise _unsupported(where, f"healthcheck.test {test!r}", "a list [CMD, program, args...]")

    def seconds(key: str, default: float) -> float:
        return parse_duration(raw[key], f"{where}: healthcheck.{key}") if key in raw else default

    return HealthCheck(
        argv=[_scalar(part) for part in test[1:]],
        interval_s=seconds("interval", 30.0),
        timeout_s=seconds("timeout", 30.0),
        retries=int(raw.get("retries", 3)),
        start_period_s=seconds("start_period", 0.0),
    )


def _restart(raw: Any, where: str) -> str:
    if raw is None or raw is False:  # YAML 1.1 reads an unquoted `no` as false
        return "no"
    if raw not in RESTART_POLICIES:
        raise _unsupported(where, f"restart {raw!r}", ", ".join(RESTART_POLICIES))
    return str(raw)


def _cpuset(raw: Any, where: str) -> list[int] | None:
    """Compose's ``cpuset`` as CPU ids this machine offers; empty or absent = not pinned."""
    text = _scalar(raw).strip() if raw is not None else ""
    if not text:
        return None
    try:
        cpus = parse_cpu_list(text)
    except ValueError as error:
        raise ComposeError(f"{where}: cpuset: {error}") from None
    usable = usable_cpus()
    foreign = [cpu for cpu in cpus if cpu not in usable]
    if foreign:
        raise ComposeError(
            f"{where}: cpuset {text!r} names CPU {format_cpu_list(foreign)}, which this machine does not "
            f"offer the launcher (usable: {format_cpu_list(usable)}); leave it empty to run unpinned"
        )
    return cpus


def _replicas(raw: Any, where: str) -> int:
    raw = _mapping(raw, where, "deploy")
    _check_keys(raw, ("replicas",), where, "deploy key")
    value = raw.get("replicas", 1)
    try:
        replicas = int(value)
    except (TypeError, ValueError):
        raise ComposeError(f"{where}: deploy.replicas must be an integer, got {value!r}") from None
    if replicas < 0:
        raise ComposeError(f"{where}: deploy.replicas must be >= 0")
    return replicas


def parse_service(name: str, raw: Any, env: Mapping[str, str], names: list[str]) -> Service:
    """One service from its (already interpolated) mapping; an unsupported key is refused."""
    where = f"service {name!r}"
    if not isinstance(raw, dict):
        raise ComposeError(f"{where}: must be a mapping")
    for key in raw:
        if key not in SUPPORTED and key not in DOCKER_ONLY:
            supported = ", ".join(SUPPORTED)
            raise _unsupported(
                where, f"key {key!r}", f"{supported} (and, with no local meaning, {', '.join(DOCKER_ONLY)})"
            )
    environment = _environment(raw.get("environment"), where, env)
    return Service(
        name=name,
        command=_command(raw.get("command"), where),
        environment={key: map_hostnames(val, names) for key, val in environment.items()},
        replicas=_replicas(raw.get("deploy"), where),
        depends_on=_depends_on(raw.get("depends_on"), where),
        healthcheck=_healthcheck(raw.get("healthcheck"), where),
        restart=_restart(raw.get("restart"), where),
        cpuset=_cpuset(raw.get("cpuset"), where),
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
    for key in raw:
        if key not in TOP_LEVEL and not str(key).startswith("x-"):
            raise _unsupported(str(path), f"top-level key {key!r}", f"{', '.join(TOP_LEVEL)} and x-* fields")
    unset: set[str] = set()
    raw = interpolate_tree(raw, env, unset)
    names = [str(name) for name in raw["services"]]
    services = {
        str(name): parse_service(str(name), spec, env, names) for name, spec in raw["services"].items()
    }
    check_dependencies(services)
    return Project(path, path.resolve().parent, services, start_order(services), base, unset)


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
