"""Serial (one-process) wiring: an edit source that runs the editor pipeline in this process.

It answers asynchronously, like the Zenoh one will: ``submit`` returns a future at once and the
pipeline runs on an asyncio loop in a background thread.

>>> source = LocalEditSource(make_backend("scripted"))
>>> env.unwrapped.edit_source = source
>>> env.reset(options={"episode": challenging_spec})
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from concurrent.futures import Future

from editor_service.backends import EditorBackend
from editor_service.pipeline import EditOutcome, run_edit
from editor_service.service import check_image, parse_edit_payload
from editor_service.settings import EditorSettings
from proto.bus import Bus, Closeable
from proto.edit import EditRequest, EditResponse
from proto.keys import EDIT_ALL
from proto.logs import setup_logging


class LocalEditSource:
    """An ``EditSource`` backed by the in-process pipeline; ``on_outcome`` sees every edit."""

    def __init__(
        self, backend: EditorBackend, on_outcome: Callable[[EditRequest, EditOutcome], None] | None = None
    ):
        self.backend = backend
        self.on_outcome = on_outcome
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="edit-source", daemon=True)
        self._thread.start()
        # actors sharing one source each close it as they end, from their own threads at once
        self._close_lock = threading.Lock()

    async def _run(self, request: EditRequest) -> EditResponse:
        outcome = await run_edit(request, self.backend)
        if self.on_outcome is not None:
            self.on_outcome(request, outcome)
        return outcome.response

    def submit(self, request: EditRequest) -> Future[EditResponse]:
        return asyncio.run_coroutine_threadsafe(self._run(request), self._loop)

    def close(self) -> None:
        """Stop the loop and close it; idempotent, and safe from several threads at once."""
        with self._close_lock:
            if self._loop.is_closed():
                return
            if self._loop.is_running():
                self._loop.call_soon_threadsafe(self._loop.stop)
                self._thread.join(timeout=5)
            self._loop.close()

    def __enter__(self) -> LocalEditSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve_edits(
    bus: Bus, source: LocalEditSource, timeout_s: float = 60.0, limit: int | None = None
) -> Closeable:
    """Answer ``vilta/edit/**`` queries on ``bus`` with the in-process pipeline (serial mode).

    The same wire contract as the editor service, refusals included: the payload is read by the
    service's own ``parse_edit_payload`` (at most ``limit`` bytes, default ``VILTA_MAX_BODY_BYTES``)
    and the picture checked as the service checks it; a refused request raises ``BadRequest`` (a
    ``ValueError``), which the bus answers with the same error reply as the editor's queryable.
    """
    limit = EditorSettings.load().max_body_bytes if limit is None else limit

    def handle(key: str, payload: bytes) -> bytes:
        request = parse_edit_payload(payload, limit=limit)
        check_image(request)
        return source.submit(request).result(timeout=timeout_s).model_dump_json().encode()

    return bus.serve(EDIT_ALL, handle)


def train_serial(
    *,
    actors: int = 1,
    actor_overrides: dict | None = None,
    learner_overrides: dict | None = None,
    scheduler_overrides: dict | None = None,
    backend: str | None = None,
) -> dict:
    """The whole training topology in one process on a :class:`MemoryBus` (for debugging).

    The same code paths as the distributed run: the scheduler service, the editor pipeline behind
    ``vilta/edit/**``, ``actors.runner.Actor`` on threads and ``learner.process.LearnerProcess`` on
    this thread, all talking through the bus. Settings come from the environment as in every
    process; the overrides win. Returns the learner's summary.
    """
    import json
    from pathlib import Path

    from actors.config import ActorSettings
    from actors.runner import Actor
    from editor_service.backends import make_backend
    from learner.config import load_settings
    from learner.process import LearnerProcess
    from proto.bus import MemoryBus
    from services.scheduler import Schedule, SchedulerService, SchedulerSettings

    bus = MemoryBus()
    settings, run_config = load_settings(**(learner_overrides or {}))
    scheduler = SchedulerService(
        bus, Schedule(SchedulerSettings.load().model_copy(update=scheduler_overrides or {}))
    ).start()
    editor_backend = backend or EditorSettings.load().backend
    with LocalEditSource(make_backend(editor_backend)) as editor:
        serving = serve_edits(bus, editor)
        process = LearnerProcess(settings, run_config, bus)
        stop = threading.Event()
        threads = []
        for i in range(actors):
            actor_settings = ActorSettings(**({"actor_id": f"serial-{i}"} | (actor_overrides or {})))
            actor = Actor(actor_settings, bus, stop=stop)
            thread = threading.Thread(target=actor.run, name=f"actor-{i}", daemon=True)
            threads.append(thread)
        for thread in threads:
            thread.start()
        try:
            process.run()
        finally:
            stop.set()
            for thread in threads:
                thread.join(timeout=60)
            serving.close()
            scheduler.close()
            bus.close()
    return json.loads(Path(process.run_dir, "summary.json").read_text())


def main(argv: list[str] | None = None) -> int:
    """``python -m services.serial [--actors N]``: one-process training (settings from the env)."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m services.serial", description=train_serial.__doc__)
    parser.add_argument("--actors", type=int, default=1)
    args = parser.parse_args(argv)
    setup_logging()  # the actors' and the learner's diagnostics
    summary = train_serial(actors=args.actors)
    print(
        f"serial run: {summary['env_steps']} env steps, {summary['updates']} updates, {summary['run_dir']}/"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
