"""``python -m services.up.swarm``: the compose topology as a Swarm stack file, for ``docker stack deploy``.

``docker stack deploy`` reads the Compose *v3* schema, which refuses what ``docker compose`` and the
local launcher take from the Compose Specification: the top-level ``name``, ``cpuset``, long-form
``depends_on`` with conditions, ``build`` (ignored), ``restart`` (a ``deploy.restart_policy`` there).
So one compose file stays the one description of the topology, and this renders it for Swarm::

    python -m services.up.swarm -f docker-compose.yml -f docker-compose.swarm.yml > stack.yml
    docker stack deploy -c stack.yml vilta                    # make swarm-up does both
    docker service scale vilta_actor=8                        # while the run trains

What it does, in order: reads the files (a later file's mappings merged into the earlier ones',
lists replaced, as compose merges overlays), interpolates ``${VAR:-default}`` from the environment and
``.env`` (:mod:`services.up.compose`, the launcher's own rules), then per service drops the keys Swarm
refuses (:data:`DROPPED`), turns ``restart`` into ``deploy.restart_policy``, resolves environment keys
given without a value from this environment (a key that is unset there is left out, as compose
does), makes relative bind mounts absolute (Swarm runs them on whichever node a task lands on) and
types ``deploy.replicas`` and long-syntax ports as numbers. Dependencies are not Swarm's: every
service waits for the router by itself (Zenoh clients retry, actors hold their chunks until a
learner lives) and ``restart_policy`` restarts one that gave up.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from services.up.compose import ComposeError, interpolate_tree, parse_env_file

STACK_VERSION = "3.8"
"""The Compose file format ``docker stack deploy`` of Engine 20.10 reads (3.8 has ``init`` and
``healthcheck.start_period``)."""
DROPPED = ("build", "cpuset", "depends_on", "restart")
"""Service keys Swarm refuses or has no use for (``restart`` becomes ``deploy.restart_policy``)."""
RESTART_CONDITIONS = {"no": "none", "on-failure": "on-failure", "unless-stopped": "any", "always": "any"}
"""compose ``restart`` -> Swarm ``deploy.restart_policy.condition``."""


def merge(base: Any, overlay: Any) -> Any:
    """``overlay`` over ``base``: mappings merged key by key, anything else replaced."""
    if isinstance(base, dict) and isinstance(overlay, dict):
        merged = dict(base)
        for key, value in overlay.items():
            merged[key] = merge(base[key], value) if key in base else value
        return merged
    return overlay


def read_files(paths: Sequence[Path], environ: Mapping[str, str]) -> tuple[dict[str, Any], dict[str, str]]:
    """The merged, interpolated tree of ``paths`` and the environment it was interpolated from."""
    if not paths:
        raise ComposeError("no compose file given (-f docker-compose.yml)")
    first = Path(paths[0])
    dotenv = first.parent / ".env"
    env = {**(parse_env_file(dotenv, environ) if dotenv.is_file() else {}), **environ}
    tree: dict[str, Any] = {}
    for path in paths:
        path = Path(path)
        if not path.is_file():
            raise ComposeError(f"compose file not found: {path}")
        try:
            raw = yaml.safe_load(path.read_text(encoding="utf-8"))
        except yaml.YAMLError as error:
            raise ComposeError(f"{path}: invalid YAML: {error}") from error
        if not isinstance(raw, dict):
            raise ComposeError(f"{path}: a compose file is a mapping with 'services'")
        tree = merge(tree, raw)
    if not isinstance(tree.get("services"), dict) or not tree["services"]:
        raise ComposeError(f"{', '.join(map(str, paths))}: no 'services' mapping")
    return interpolate_tree(tree, env), env


def _environment(raw: Any, env: Mapping[str, str], where: str) -> dict[str, str]:
    if raw is None:
        return {}
    if isinstance(raw, list):  # KEY=VALUE or bare KEY entries
        raw = dict(item.split("=", 1) if "=" in item else (item, None) for item in map(str, raw))
    if not isinstance(raw, dict):
        raise ComposeError(f"{where}: environment must be a mapping or a list")
    out = {}
    for key, value in raw.items():
        if value is None:
            if key in env:
                out[str(key)] = env[key]
        else:
            out[str(key)] = str(value)
    return out


def _volumes(raw: Any, base_dir: Path) -> list[Any]:
    out = []
    for volume in raw or []:
        if isinstance(volume, str) and volume.startswith((".", "~")):
            source, _, rest = volume.partition(":")
            volume = f"{(base_dir / Path(source).expanduser()).resolve()}:{rest}"
        out.append(volume)
    return out


def _port(port: Any, where: str) -> Any:
    """A long-syntax port with its numbers typed (interpolation leaves them strings)."""
    if not isinstance(port, dict):
        return port
    typed = dict(port)
    for key in ("target", "published"):
        if key in typed:
            try:
                typed[key] = int(typed[key])
            except (TypeError, ValueError):
                raise ComposeError(f"{where}: ports {key} {typed[key]!r} is not a port number") from None
    return typed


def stack_service(name: str, raw: dict[str, Any], env: Mapping[str, str], base_dir: Path) -> dict[str, Any]:
    """One service as Swarm takes it."""
    where = f"service {name!r}"
    service = {k: v for k, v in raw.items() if k not in DROPPED}
    if "environment" in raw:
        service["environment"] = _environment(raw["environment"], env, where)
    if "volumes" in raw:
        service["volumes"] = _volumes(raw["volumes"], base_dir)
    if "ports" in raw:
        service["ports"] = [_port(port, where) for port in raw["ports"] or []]
    deploy = dict(raw.get("deploy") or {})
    if "replicas" in deploy:
        try:
            deploy["replicas"] = int(deploy["replicas"])
        except (TypeError, ValueError):
            raise ComposeError(
                f"{where}: deploy.replicas {deploy['replicas']!r} is not a whole number"
            ) from None
    restart = str(raw.get("restart", "no"))
    if restart not in RESTART_CONDITIONS:
        raise ComposeError(f"{where}: restart {restart!r}; allowed: {', '.join(RESTART_CONDITIONS)}")
    deploy.setdefault("restart_policy", {}).setdefault("condition", RESTART_CONDITIONS[restart])
    service["deploy"] = deploy
    return service


def render(paths: Sequence[Path], environ: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The stack file's tree for ``paths`` (the first file's folder is the project's)."""
    tree, env = read_files(paths, dict(os.environ if environ is None else environ))
    base_dir = Path(paths[0]).resolve().parent
    services = {
        str(name): stack_service(str(name), dict(spec or {}), env, base_dir)
        for name, spec in tree["services"].items()
    }
    stack: dict[str, Any] = {"version": STACK_VERSION, "services": services}
    for key in ("networks", "volumes", "secrets", "configs"):
        if key in tree:
            stack[key] = tree[key]
    return stack


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.up.swarm", description=__doc__.splitlines()[0])
    parser.add_argument(
        "-f", "--file", action="append", type=Path, help="compose file (repeatable, in order)"
    )
    parser.add_argument("-o", "--output", type=Path, default=None, help="write here (default: stdout)")
    args = parser.parse_args(argv)
    try:
        stack = render(args.file or [Path("docker-compose.yml"), Path("docker-compose.swarm.yml")])
    except ComposeError as error:
        print(f"swarm: {error}", file=sys.stderr)
        return 2
    text = yaml.safe_dump(stack, sort_keys=False, default_flow_style=False)
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
