"""``python -m actors [--id N]``: one actor process (see ``actors.runner``)."""

from __future__ import annotations

import argparse
import os
import signal
import threading

import torch

from actors.runner import ActorSettings, run_actor
from proto.bus import open_bus


def main(argv: list[str] | None = None) -> int:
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
    print(
        f"actor {settings.actor_id}: {settings.envs_per_actor} envs, obs {settings.obs}, "
        f"{settings.torch_threads} torch thread(s)",
        flush=True,
    )
    try:
        counters = run_actor(settings, bus, stop=stop)
    finally:
        bus.close()
    print(
        f"actor {settings.actor_id}: {counters.steps} steps, {counters.episodes} episodes, "
        f"{counters.chunks_sent} chunks sent, {counters.chunks_dropped} dropped, edits {counters.edits}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
