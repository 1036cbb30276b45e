"""``python -m services.up``: run ``docker-compose.yml`` as local processes, no Docker needed.

Why: the compose file is the one description of the topology (docs/architecture.md, "How a run
starts and ends"). Containers run it with ``docker compose up``; laptops, CI and ``make train`` run
the *same file* with this launcher, so the two cannot drift apart. It implements the part of the
compose semantics that the project's compose files use and a process runner can honour:

* variable interpolation (``${VAR:-default}`` and the rest of compose's syntax) from the environment
  and a ``.env`` file (the compose file's directory, or ``--env-file``; read with python-dotenv); the
  shell environment wins;
* each service's ``command`` (a leading ``python`` becomes this interpreter, so the venv is used) with
  its ``environment`` over the launcher's environment, in the compose file's directory;
* ``deploy.replicas``: replica *i* (from 1) gets ``VILTA_REPLICA=i`` and the log prefix ``name.i``;
* ``depends_on`` with ``service_started`` and ``service_healthy`` (the ``healthcheck.test`` command
  is run locally, with its interval / timeout / retries / start_period);
* compose service hostnames in environment values mapped to 127.0.0.1 where they stand as a host
  (``tcp/router:7447``, ``http://editor:8080``, ``router:7447``), since all processes share one host;
* ``restart`` (``no``, ``on-failure``, ``unless-stopped``) with a capped exponential backoff;
* logs prefixed by process name (coloured on a terminal) and stored per service with ``--log-dir``;
  SIGINT/SIGTERM forwarded to every child's process group, dependents first and one level at a time
  as compose stops (SIGKILL after ``-t`` seconds a level, default 10; a second Ctrl-C kills at
  once), so no process outlives the launcher;
* ``--exit-code-from X``: when X exits, everything stops and the launcher exits with X's code;
* ``--status-file FILE`` (default ``<log-dir>/status.json`` with ``--log-dir``): a JSON view of the
  launcher and every replica (label, pid, state, restarts, exit code, health), rewritten atomically
  whenever it changes, for tools and tests that need to find a process (``--status-file ''``: none).

Docker-only keys (images, builds, ports, volumes, secrets, logging, ...) are accepted and have no
local meaning; any other compose feature is refused, naming it and what is supported. Configuration
errors (missing file, unknown dependency, a cycle, a service without ``command``, a ``${VAR:?}``
without value, an unsupported feature) are reported before anything starts, with exit 2.

The package: ``compose`` (interpolation, ``.env``, the services and their order), ``supervise``
(processes, health, restarts, logs, stopping), ``cli`` (the command line).
"""

from services.up.cli import CONFIG_ERROR, main
from services.up.compose import (
    ComposeError,
    HealthCheck,
    Project,
    Service,
    interpolate,
    load_project,
    map_hostnames,
    parse_duration,
    parse_env_file,
    select,
)
from services.up.supervise import Supervisor

__all__ = [
    "CONFIG_ERROR",
    "ComposeError",
    "HealthCheck",
    "Project",
    "Service",
    "Supervisor",
    "interpolate",
    "load_project",
    "main",
    "map_hostnames",
    "parse_duration",
    "parse_env_file",
    "select",
]
