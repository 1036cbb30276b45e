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
from proto.edit import EditRequest, EditResponse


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

    async def _run(self, request: EditRequest) -> EditResponse:
        outcome = await run_edit(request, self.backend)
        if self.on_outcome is not None:
            self.on_outcome(request, outcome)
        return outcome.response

    def submit(self, request: EditRequest) -> Future[EditResponse]:
        return asyncio.run_coroutine_threadsafe(self._run(request), self._loop)

    def close(self) -> None:
        if self._loop.is_running():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5)
        self._loop.close()

    def __enter__(self) -> LocalEditSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
