"""``python -m services.router``: a Zenoh router in a Python process, so no ``zenohd`` is needed.

Every service meets at this router (docs/architecture.md, "The Zenoh keys"). It is our own image's
Python session rather
than the upstream ``zenohd`` container so that ``services.up`` can run the very same command as a local
process, and so that compose and the launcher share one healthcheck (``python -m services.health
zenoh``).

Settings (environment):

``ZENOH_LISTEN``
    Comma-separated endpoints, default ``tcp/0.0.0.0:7447``.
``ZENOH_CONFIG``
    Optional path to a Zenoh JSON5 config (the production profile: ``deploy/zenoh/router.json5`` with
    user/password authentication and access control). It is loaded first; mode, listen endpoints and
    multicast-off are then applied on top, so the endpoints stay in one place (``ZENOH_LISTEN``).

``VILTA_EXIT_ON_STOP``
    ``1`` (the compose files set it): also exit 0 on a ``stop`` on ``vilta/control``, which the learner
    sends when its run has finished, so that a plain ``docker compose up`` ends with the run.

The process prints ``router ready`` (with its id and endpoints) once the session is open, runs until
SIGTERM or SIGINT (or that ``stop``), closes the session and exits 0.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from proto.chunks import ControlMessage
from proto.keys import CONTROL
from proto.logs import setup_logging
from proto.zenoh_session import ZenohSettings, open_session, zenoh_config

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"

log = logging.getLogger("services.router")


def listen_endpoints(environ: dict[str, str] | None = None) -> list[str]:
    """The endpoints to listen on: ``ZENOH_LISTEN`` (comma-separated) or the default port on all hosts."""
    environ = os.environ if environ is None else environ
    raw = environ.get("ZENOH_LISTEN", "") or DEFAULT_LISTEN
    return [part.strip() for part in raw.split(",") if part.strip()]


def config_from_file(path: Path, listen: list[str]) -> zenoh.Config:
    """A router config from a JSON5 file (auth, ACL), with our mode and endpoints applied on top.

    The file's own ``listen`` is overridden on purpose: ports are chosen by ``ZENOH_LISTEN`` (and
    compose interpolation), never by a second copy inside the file.
    """
    if not path.is_file():
        raise FileNotFoundError(f"ZENOH_CONFIG={path} is not a file")
    config = zenoh.Config.from_file(str(path))
    config.insert_json5("mode", json.dumps("router"))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(listen))
    return config


def open_router(listen: list[str], config_path: str | None = None) -> zenoh.Session:
    """Open the router session: from ``ZENOH_CONFIG`` when given, else from the shared proto helper."""
    if config_path:
        return zenoh.open(config_from_file(Path(config_path), listen))
    # connect=[]: a router dials nobody, even when ZENOH_CONNECT is set in its environment for the
    # healthcheck (it would otherwise try to connect to itself).
    return open_session(mode="router", listen=listen, connect=[])


def describe(session: zenoh.Session, listen: list[str]) -> str:
    """One line for the log: who we are and where we listen."""
    return f"router ready zid={session.zid()} listen={','.join(listen)}"


STOP_SETTLE_S = 2.0
"""After a ``stop`` message, how long the router keeps routing: the other services' last messages
(their own exits, the learner's final puts) still pass through it."""


def exit_on_stop(environ: dict[str, str] | None = None) -> bool:
    environ = os.environ if environ is None else environ
    return environ.get("VILTA_EXIT_ON_STOP", "").strip().lower() in ("1", "true", "yes")


def wait_for_stop(stop: threading.Event | None = None) -> int:
    """Block until SIGTERM or SIGINT, or until ``stop`` is set; return the signal number (0 for
    ``stop``), so the caller can log it."""
    stop = stop or threading.Event()
    received: list[int] = []

    def _on_signal(signum: int, _frame: object) -> None:
        received.append(signum)
        stop.set()

    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, _on_signal)
    while not stop.wait(0.5):
        pass
    return received[0] if received else 0


def _on_control(sample: zenoh.Sample, finished: threading.Event) -> None:
    message = ControlMessage.parse(sample.payload.to_bytes())
    if message is not None and message.command == "stop":
        finished.set()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.router", description=__doc__.split("\n")[0])
    parser.add_argument(
        "--print-config",
        action="store_true",
        help="print the effective Zenoh config as JSON and exit (checks ZENOH_CONFIG without listening)",
    )
    args = parser.parse_args(argv)
    setup_logging()
    listen = listen_endpoints()
    config_path = os.environ.get("ZENOH_CONFIG") or None
    if args.print_config:
        config = (
            config_from_file(Path(config_path), listen)
            if config_path
            else zenoh_config(
                ZenohSettings().model_copy(update={"mode": "router", "listen": listen, "connect": []})
            )
        )
        # No "transport" section: it may hold a password (ZENOH_USER/ZENOH_PASSWORD).
        sections = ("mode", "listen", "connect", "scouting", "access_control")
        print(json.dumps({key: json.loads(config.get_json(key)) for key in sections}, indent=2))
        return 0
    session = open_router(listen, config_path)
    try:
        if config_path:
            log.info("config from ZENOH_CONFIG=%s", config_path)
        print(describe(session, listen), flush=True)  # the readiness line
        finished = threading.Event()
        subscriber = (  # kept referenced: a dropped subscriber is undeclared
            session.declare_subscriber(CONTROL, lambda sample: _on_control(sample, finished))
            if exit_on_stop()
            else None
        )
        signum = wait_for_stop(finished)
        if signum:
            log.info("stopping on signal %s", signal.Signals(signum).name)
        else:
            log.info("stopping: the run has finished (stop on %s)", CONTROL)
            time.sleep(STOP_SETTLE_S)
        if subscriber is not None:
            subscriber.undeclare()
    finally:
        session.close()
    log.info("router closed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
