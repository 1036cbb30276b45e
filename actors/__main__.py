"""``python -m actors [--id N]``: one actor process (see ``actors.runner``)."""

from __future__ import annotations

import argparse
import contextlib
import gc
import logging
import os
import signal
import threading
from collections.abc import Callable
from pathlib import Path

import torch

from actors.config import ActorSettings
from actors.runner import run_actor
from proto.bus import open_bus
from proto.logs import setup_logging

log = logging.getLogger("actors")
AUTOGROUP = Path("/proc/self/autogroup")


def drain_then_stop(draining: threading.Event, stop: threading.Event) -> Callable[..., None]:
    """The signal handler: the first signal drains (the steps in flight finish, the chunks go out and
    are announced, so a replica that ``docker service scale`` removes loses nothing); a second one
    stops at once."""

    def on_signal(*_: object) -> None:
        if draining.is_set():
            stop.set()
        draining.set()

    return on_signal


def yield_cpu(nice: int) -> None:
    """Lower this process's priority by ``nice``, against other sessions too.

    Linux's autogroup scheduling (on by default) shares the CPU between *sessions* first and applies
    a process's nice only inside its own; the launcher starts each service in a session of its own,
    so ``os.nice`` alone left the actors an equal share with the learner. The autogroup's nice
    (``/proc/self/autogroup``; raising it needs no privilege) makes the yield real.
    """
    os.nice(nice)
    with contextlib.suppress(OSError):  # not Linux, or no autogroups: os.nice is all there is
        AUTOGROUP.write_text(str(nice))


def main(argv: list[str] | None = None) -> int:
    setup_logging()
    parser = argparse.ArgumentParser(prog="python -m actors", description=__doc__)
    parser.add_argument("--id", help="actor id (default: VILTA_ACTOR_ID, else <host>-<replica>)")
    args = parser.parse_args(argv)
    if args.id is not None:
        os.environ["VILTA_ACTOR_ID"] = str(args.id)
    settings = ActorSettings()
    torch.set_num_threads(settings.torch_threads)
    if settings.nice:
        yield_cpu(settings.nice)
    bus = open_bus()  # waits for the router; a signal meanwhile ends the process at once
    stop, draining = threading.Event(), threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, drain_then_stop(draining, stop))
    log.info(
        "actor %s: %s envs, obs %s, %s torch thread(s)",
        settings.actor_id,
        settings.envs_per_actor,
        settings.obs,
        settings.torch_threads,
    )
    try:
        counters = run_actor(settings, bus, stop=stop, draining=draining)
    finally:
        bus.close()
    log.info(
        "actor %s: %s steps, %s episodes, %s chunks sent, %s dropped, edits %s",
        settings.actor_id,
        counters.steps,
        counters.episodes,
        counters.chunks_sent,
        counters.chunks_dropped,
        dict(counters.edits),
    )
    # Out of the collector's passes at exit: the interpreter's last full collection over what the
    # envs left took over 4 s (bev, a loaded 2-core CPU), past the 10 s a stopping service gets.
    gc.freeze()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
