"""``python -m actors [--id N]``: one actor process (see ``actors.runner``)."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading

import torch

from actors.runner import ActorSettings, run_actor
from proto.bus import open_bus
from proto.logs import setup_logging

log = logging.getLogger("actors")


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
        os.nice(settings.nice)
    bus = open_bus()  # waits for the router; a signal meanwhile ends the process at once
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    log.info(
        "actor %s: %s envs, obs %s, %s torch thread(s)",
        settings.actor_id,
        settings.envs_per_actor,
        settings.obs,
        settings.torch_threads,
    )
    try:
        counters = run_actor(settings, bus, stop=stop)
    finally:
        bus.close()
    log.info(
        "actor %s: %s steps, %s episodes, %s chunks sent, %s dropped, edits %s",
        settings.actor_id,
        counters.steps,
        counters.episodes,
        counters.chunks_sent,
        counters.chunks_dropped,
        counters.edits,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
