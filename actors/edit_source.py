"""``BusEditSource``: the env's ``EditSource`` in an actor process, each edit a query on the bus.

::

    source = BusEditSource(bus, actor_id, timeout_s=30.0)
    future = source.submit(request)       # EditRequest -> Future[EditResponse], on a worker thread
    response = future.result()            # raises when no editor answered or it refused
    source.close()
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

from proto.bus import Bus
from proto.edit import EditRequest, EditResponse
from proto.keys import edit_key


class BusEditSource:
    """An ``EditSource`` over the bus: each edit is a query on ``vilta/edit/{actor_id}``.

    Zero replies (no editor alive) and error replies raise, which the encounter turns into a
    fallback with the reason; the next encounter asks again, so edits resume by themselves when
    an editor comes back.
    """

    def __init__(self, bus: Bus, actor_id: str, timeout_s: float, workers: int = 8) -> None:
        self.bus, self.key, self.timeout_s = bus, edit_key(actor_id), timeout_s
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="edit")

    def _ask(self, request: EditRequest) -> EditResponse:
        replies = self.bus.query(self.key, request.model_dump_json().encode(), self.timeout_s)
        if not replies:
            raise LookupError("no editor is serving vilta/edit/** (zero replies)")
        reply = replies[0]
        if not reply.ok:
            raise RuntimeError(f"editor refused the request: {reply.payload.decode(errors='replace')}")
        return EditResponse.model_validate_json(reply.payload)

    def submit(self, request: EditRequest) -> Future[EditResponse]:
        return self._pool.submit(self._ask, request)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
