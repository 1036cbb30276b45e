"""Recent edits in memory (for ``GET /edits/{id}``) and the JSONL edit log.

One line of the log per edit, whatever the transport::

    {"time": 1750000000.1, "transport": "zenoh", "request": {...EditRequest...},
     "answer": {...VlmAnswer, or null when the backend gave none...},
     "response": {...EditResponse: status, reason, t_final, timings_ms, usage with cost_usd...}}

The ``replay`` backend reads it back (``editor_service.backends.replay``).
"""

from __future__ import annotations

import json
import pickle
import threading
import time
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass
from pathlib import Path

from editor_service.pipeline import EditOutcome
from proto.edit import EditRequest


@dataclass
class StoredEdit:
    request: EditRequest
    outcome: EditOutcome


@dataclass(frozen=True)
class EditSummary:
    """What a list of edits shows of one (``/ui``), kept beside the pickled edit so that listing
    the recent edits unpickles none of them."""

    request_id: str
    time: float
    """[s] Unix time the edit was stored."""
    transport: str
    status: str
    reason: str | None
    backend: str
    maneuver: str
    """The request's maneuver; a joint encounter's joint maneuver (``sudden_brake+cut_in_left``)."""
    latency_ms: float | None
    """The edit's ``timings_ms["total"]``, when the pipeline timed it."""
    tokens: int | None
    """The VLM's total tokens; ``None`` for a backend that reports no usage (scripted, resample)."""
    cost_usd: float | None

    @classmethod
    def of(cls, request: EditRequest, outcome: EditOutcome, transport: str) -> EditSummary:
        response = outcome.response
        usage = response.usage
        return cls(
            request_id=request.request_id,
            time=time.time(),
            transport=transport,
            status=response.status,
            reason=response.reason,
            backend=response.backend,
            maneuver=request.joint_maneuver,
            latency_ms=response.timings_ms.get("total"),
            tokens=usage.total_tokens if usage is not None else None,
            cost_usd=usage.cost_usd if usage is not None else None,
        )


class EditStore:
    """The last ``keep`` edits by request id, and an append-only JSONL log when a path is given::

        store.add(request, outcome, transport="zenoh")
        store.get(request_id)               # the StoredEdit, or None once it is older than ``keep``
        store.recent(50, status="fallback")  # the newest summaries first
        store.counts()                      # edits by status since the service started
        store.log_to(Path("runs/<id>/edits.jsonl"))  # the held and the following edits go there

    Edits are kept pickled: a thousand live request/response object trees made every full garbage
    collection of the service walk them all (p99 latency 60-90 ms instead of under 20 ms at 100
    edits/s); bytes are not traversed, and ``get`` is rare.
    """

    def __init__(self, keep: int = 1000, log_path: Path | None = None, *, hold: bool = False) -> None:
        """``hold``: with no log yet, keep the last ``keep`` log lines until :meth:`log_to` names one
        (an editor waiting for the learner's run id)."""
        self.keep = keep
        self.log_path = log_path
        self._edits: OrderedDict[str, tuple[EditSummary, bytes]] = OrderedDict()
        self._counts: Counter[str] = Counter()
        # Held (no log yet): the ids of the kept edits the log will get, serialised only then (an
        # edit's JSON line, its BEV image inlined, costs more than its pickle: the hot path makes none).
        self._held: deque[str] | None = deque(maxlen=keep) if hold else None
        self._lock = threading.Lock()
        if log_path is not None:
            log_path.parent.mkdir(parents=True, exist_ok=True)

    def log_to(self, log_path: Path) -> None:
        """Append the following edits to ``log_path`` (its folder is made), the held ones first."""
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with self._lock:
            self.log_path = log_path
            if self._held:
                lines = [
                    self._line(summary, pickle.loads(stored))
                    for summary, stored in (self._edits[i] for i in self._held if i in self._edits)
                ]
                with log_path.open("a", encoding="utf-8") as log:
                    log.writelines(lines)
                self._held.clear()

    def add(self, request: EditRequest, outcome: EditOutcome, *, transport: str = "rest") -> None:
        summary = EditSummary.of(request, outcome, transport)
        with self._lock:
            self._counts[summary.status] += 1
            self._edits[request.request_id] = (
                summary,
                pickle.dumps(StoredEdit(request, outcome), protocol=5),
            )
            self._edits.move_to_end(request.request_id)
            while len(self._edits) > self.keep:
                self._edits.popitem(last=False)
            if self.log_path is None:
                if self._held is not None:
                    self._held.append(request.request_id)
                return
            with self.log_path.open("a", encoding="utf-8") as log:
                log.write(self._line(summary, StoredEdit(request, outcome)))

    @staticmethod
    def _line(summary: EditSummary, edit: StoredEdit) -> str:
        """The edit's line of the log."""
        record = {
            "time": summary.time,
            "transport": summary.transport,
            "request": edit.request.model_dump(mode="json"),
            "answer": edit.outcome.answer.model_dump(mode="json") if edit.outcome.answer else None,
            "response": edit.outcome.response.model_dump(mode="json"),
        }
        return json.dumps(record) + "\n"

    def get(self, request_id: str) -> StoredEdit | None:
        with self._lock:
            stored = self._edits.get(request_id)
        return pickle.loads(stored[1]) if stored is not None else None

    def recent(self, limit: int, status: str | None = None) -> list[EditSummary]:
        """Up to ``limit`` kept edits, the newest first; only those with ``status`` when given."""
        with self._lock:
            summaries = [summary for summary, _ in self._edits.values()]
        picked = [s for s in reversed(summaries) if status is None or s.status == status]
        return picked[:limit]

    def counts(self) -> dict[str, int]:
        """Edits by status since the service started (kept or not)."""
        with self._lock:
            return dict(self._counts)
