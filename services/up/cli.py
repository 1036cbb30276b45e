"""The launcher's command line: ``python -m services.up [-f FILE] [--only ...] [--exit-code-from X]``."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from services.up.compose import ComposeError, Project, load_project, resolve_argv, select
from services.up.supervise import STOP_GRACE_S, Supervisor

DESCRIPTION = "Run a compose file (docker-compose.yml) as local processes, no Docker needed."
CONFIG_ERROR = 2
"""Exit status for a compose file or environment that cannot be run (nothing was started)."""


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
    parser = argparse.ArgumentParser(prog="python -m services.up", description=DESCRIPTION)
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
    parser.add_argument(
        "-t",
        "--timeout",
        type=float,
        default=STOP_GRACE_S,
        metavar="SECONDS",
        help=f"at a stop, seconds a process may take after SIGTERM before SIGKILL (default {STOP_GRACE_S:g})",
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
        project,
        names,
        args.exit_code_from,
        log_dir=args.log_dir,
        status_file=status_file,
        stop_grace_s=args.timeout,
    )
    supervisor.install_signal_handlers()
    try:
        return supervisor.run()
    finally:
        supervisor.out.close()
