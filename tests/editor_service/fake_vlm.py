"""A real local HTTP server that speaks the Gemini ``generateContent`` and OpenAI ``chat/completions``
wire formats, replaying a scripted list of replies (the last one repeats) and recording every call.

>>> with FakeVlmServer([gemini_error(429, retry_delay="1s"), gemini_ok(text)]) as server:
...     backend = GeminiBackend(client, base_url=server.url, api_key="k")
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any


@dataclass
class Reply:
    status: int = 200
    body: Any = None
    """A dict/list (sent as JSON) or raw ``bytes``/``str``."""
    headers: dict[str, str] = field(default_factory=dict)
    delay_s: float = 0.0
    """Sleep this long before answering (a server that never answers: a long delay)."""


@dataclass
class Call:
    path: str
    headers: dict[str, str]
    body: Any
    time: float


def gemini_usage(usage: tuple[int, int], thoughts: int = 0) -> dict[str, int]:
    """``usageMetadata``: prompt and candidate tokens, thinking tokens apart (as the API counts them)."""
    meta = {
        "promptTokenCount": usage[0],
        "candidatesTokenCount": usage[1],
        "totalTokenCount": usage[0] + usage[1] + thoughts,
    }
    if thoughts:
        meta["thoughtsTokenCount"] = thoughts
    return meta


def gemini_ok(
    text: str, finish: str = "STOP", usage: tuple[int, int] = (1000, 200), thoughts: int = 0
) -> Reply:
    """A candidate with ``text`` that stopped with ``finish`` (``MAX_TOKENS``: a cut-off answer)."""
    return Reply(
        body={
            "candidates": [
                {"content": {"role": "model", "parts": [{"text": text}]}, "finishReason": finish, "index": 0}
            ],
            "usageMetadata": gemini_usage(usage, thoughts),
            "modelVersion": "gemini-2.5-flash",
        }
    )


def gemini_no_answer(
    finish: str, usage: tuple[int, int] = (1000, 0), thoughts: int = 0, message: str | None = None
) -> Reply:
    """A candidate without content, stopped by ``finish`` (``SAFETY``, ``RECITATION``, or ``MAX_TOKENS``
    when thinking used up the output limit), with its billed usage and optional ``finishMessage``."""
    candidate: dict[str, Any] = {"finishReason": finish, "index": 0}
    if message is not None:
        candidate["finishMessage"] = message
    return Reply(body={"candidates": [candidate], "usageMetadata": gemini_usage(usage, thoughts)})


def gemini_blocked(reason: str = "SAFETY", prompt_tokens: int = 1000) -> Reply:
    """A prompt blocked before generation: no candidates, ``promptFeedback.blockReason``."""
    return Reply(
        body={
            "promptFeedback": {"blockReason": reason},
            "usageMetadata": {"promptTokenCount": prompt_tokens, "totalTokenCount": prompt_tokens},
        }
    )


def gemini_error(
    code: int, status: str = "", message: str = "error", retry_delay: str | None = None
) -> Reply:
    status = status or {
        400: "INVALID_ARGUMENT",
        403: "PERMISSION_DENIED",
        404: "NOT_FOUND",
        429: "RESOURCE_EXHAUSTED",
        500: "INTERNAL",
        503: "UNAVAILABLE",
        504: "DEADLINE_EXCEEDED",
    }.get(code, "UNKNOWN")
    error: dict[str, Any] = {"code": code, "message": message, "status": status}
    if retry_delay is not None:
        error["details"] = [{"@type": "type.googleapis.com/google.rpc.RetryInfo", "retryDelay": retry_delay}]
    return Reply(status=code, body={"error": error})


def openai_ok(
    text: str | None,
    usage: tuple[int, int] = (1000, 200),
    finish: str = "stop",
    refusal: str | None = None,
    reasoning_tokens: int | None = None,
) -> Reply:
    """A choice with ``text`` that stopped with ``finish`` (``length``: cut off; ``content_filter``),
    or a ``refusal``; ``reasoning_tokens`` are part of ``completion_tokens``, as the API counts them."""
    counts: dict[str, Any] = {
        "prompt_tokens": usage[0],
        "completion_tokens": usage[1],
        "total_tokens": sum(usage),
    }
    if reasoning_tokens is not None:
        counts["completion_tokens_details"] = {"reasoning_tokens": reasoning_tokens}
    message = {"role": "assistant", "content": text, "refusal": refusal}
    return Reply(
        body={
            "id": "chatcmpl-1",
            "object": "chat.completion",
            "created": 0,
            "model": "fake",
            "choices": [{"index": 0, "message": message, "finish_reason": finish}],
            "usage": counts,
        }
    )


def openai_error(
    code: int, message: str = "error", kind: str = "", headers: dict[str, str] | None = None
) -> Reply:
    kind = kind or {429: "rate_limit_exceeded", 400: "invalid_request_error"}.get(code, "server_error")
    return Reply(
        status=code, body={"error": {"message": message, "type": kind, "code": code}}, headers=headers or {}
    )


class _Server(ThreadingHTTPServer):
    request_queue_size = 256
    """Many clients connect at once in the overlap benchmark; the default backlog (5) drops SYNs."""


class FakeVlmServer:
    """Serves ``replies`` in order on 127.0.0.1 (random port); ``calls`` records what arrived.

    ``replies`` may instead be a function of the call, for a stand-in that answers what it is asked
    (``tests.editor_service.vlm_dialects``)."""

    def __init__(self, replies: list[Reply] | Callable[[Call], Reply]) -> None:
        if not replies:
            raise ValueError("give at least one reply")
        self.respond = replies if callable(replies) else None
        self.replies = [] if callable(replies) else list(replies)
        self.calls: list[Call] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, format: str, *args: Any) -> None:
                pass

            def do_POST(self) -> None:
                length = int(self.headers.get("content-length", 0))
                raw = self.rfile.read(length)
                try:
                    body = json.loads(raw)
                except ValueError:
                    body = raw
                headers = {k.lower(): v for k, v in self.headers.items()}
                call = Call(self.path, headers, body, time.monotonic())
                with outer._lock:
                    index = len(outer.calls)
                    outer.calls.append(call)
                    if outer.respond is None:
                        reply = outer.replies[min(index, len(outer.replies) - 1)]
                if outer.respond is not None:
                    reply = outer.respond(call)
                if reply.delay_s and outer._stop.wait(reply.delay_s):
                    return
                payload = reply.body
                if isinstance(payload, bytes):
                    data = payload
                elif isinstance(payload, str):
                    data = payload.encode()
                else:
                    data = json.dumps(payload).encode()
                try:
                    self.send_response(reply.status)
                    self.send_header("content-type", "application/json; charset=UTF-8")
                    self.send_header("content-length", str(len(data)))
                    for key, value in reply.headers.items():
                        self.send_header(key, value)
                    self.end_headers()
                    self.wfile.write(data)
                except OSError:
                    pass

        self._server = _Server(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self._server.block_on_close = False
        self._thread = threading.Thread(
            target=self._server.serve_forever, kwargs={"poll_interval": 0.01}, daemon=True
        )

    @property
    def url(self) -> str:
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}"

    def __enter__(self) -> FakeVlmServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)
