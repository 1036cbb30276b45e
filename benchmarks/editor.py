"""Editor service figures: the service in its own process (uvicorn), the clients here.

The throughput and latency rows measure the service (FastAPI, queueing, Zenoh, the pipeline's
validation and post-processing), so their backend costs the same every edit: the ``replay`` backend,
answering from a one-edit log recorded here with the scripted backend (a lookup of the nearest
recorded scene, then the normal pipeline). The scripted backend's own cost (it post-processes each
candidate it weighs: tens of ms an edit) would otherwise be what they measure; it has rows of its own.

- ``edit_rest_per_s``: ``replay`` backend, 32 concurrent REST clients (closed loop).
- ``edit_rest_ms.p50`` / ``.p99``: ``replay`` backend, REST latency at an open-loop 100 requests/s,
  1000 requests (10 s: one hiccup of a shared host moves the p99 of 500 samples, its 5th-worst, past
  the target).
- ``edit_zenoh_per_s``: ``replay`` backend, the same edits as queries on ``vilta/edit/...``, 32
  concurrent queriers, through a router session in this process (the service is a Zenoh client of
  it, as in a run).
- ``scripted_edit_ms.p50`` / ``.p99``: the ``scripted`` backend's answer to one request (its planning,
  no pipeline), in this process, by CPU time, over requests with other ids (so other seeded draws).
- ``edit_vlm_overlap``: the ``gemini`` backend against a local fake Gemini that answers after 2 s,
  ``VILTA_VLM_CONCURRENCY=64`` and 96 clients (more than the limit, so that a call waits at the
  service's semaphore, as in a loaded run, and no VLM slot idles while answers are post-processed):
  edits per second. 32/s is the ceiling (64 / 2 s); a service that waited for one VLM call at a time
  would do 0.5/s.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import httpx
import numpy as np
import zenoh

from editor_service.backends import make_backend
from editor_service.pipeline import run_edit
from editor_service.store import EditStore
from proto.edit import EditRequest
from proto.keys import edit_key
from proto.zenoh_session import open_session, query_options
from tests.editor_service.fake_vlm import FakeVlmServer, gemini_ok
from tests.editor_service.test_backends import make_request
from tests.editor_service.test_vlm_backends import answer_dict

TARGETS = {
    "edit_rest_per_s": (">=", 300.0),
    "edit_rest_ms.p99": ("<=", 50.0),
    # Measured here at about the REST figure (the queryable runs the same pipeline on the same loop, and
    # a query costs less than an HTTP request); the floor is the REST target.
    "edit_zenoh_per_s": (">=", 300.0),
    "edit_vlm_overlap": (">=", 25.0),
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _body() -> dict:
    png = base64.b64encode(cv2.imencode(".png", np.full((320, 320, 3), 128, np.uint8))[1].tobytes()).decode()
    data = make_request("same_ahead", "sudden_brake").model_dump(mode="json")
    data["bev"] |= {"png_base64": png, "width_px": 320, "height_px": 320}
    return data


@contextmanager
def _service(env: dict[str, str]) -> Iterator[str]:
    """``uvicorn editor_service.app:app`` in a subprocess with ``env`` added; its URL once it is healthy."""
    port = _free_port()
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "editor_service.app:app",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--log-level",
            "warning",
            "--no-access-log",
        ],
        env=dict(os.environ) | env,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            if server.poll() is not None:
                raise RuntimeError(f"the editor service exited with {server.returncode}")
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        yield url
    finally:
        server.terminate()
        server.wait(timeout=15)


async def _closed_loop(url: str, body: dict, clients: int, total: int) -> float:
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=httpx.Limits(max_connections=clients)) as c:
        counter = iter(range(total))

        async def worker() -> None:
            for k in counter:
                r = await c.post("/edit", json=body | {"request_id": f"b-{k}"})
                r.raise_for_status()
                if r.json()["status"] != "edited":
                    raise RuntimeError(f"edit {k} fell back: {r.json()['reason']}")

        start = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(clients)))
        return total / (time.perf_counter() - start)


async def _open_loop(url: str, body: dict, rate: float, total: int) -> list[float]:
    latencies: list[float] = []
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=httpx.Limits(max_connections=64)) as c:

        async def one(k: int) -> None:
            start = time.perf_counter()
            r = await c.post("/edit", json=body | {"request_id": f"o-{k}"})
            r.raise_for_status()
            latencies.append((time.perf_counter() - start) * 1e3)

        tasks = []
        t0 = time.perf_counter()
        for k in range(total):
            await asyncio.sleep(max(0.0, t0 + k / rate - time.perf_counter()))
            tasks.append(asyncio.create_task(one(k)))
        await asyncio.gather(*tasks)
    return latencies


def _zenoh_closed_loop(session: zenoh.Session, body: dict, clients: int, total: int) -> float:
    """``clients`` threads, each querying as an actor does (one best-matching editor) until ``total``."""
    counter = iter(range(total))
    lock = threading.Lock()
    failures: list[str] = []

    def worker() -> None:
        while True:
            with lock:
                k = next(counter, None)
            if k is None or failures:
                return
            payload = json.dumps(body | {"request_id": f"z-{k}"}).encode()
            replies = list(session.get(edit_key("bench"), payload=payload, **query_options(30.0)))
            if len(replies) != 1 or replies[0].ok is None:
                failures.append(f"query {k}: {len(replies)} replies, first {replies[:1]}")

    threads = [threading.Thread(target=worker) for _ in range(clients)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if failures:
        raise RuntimeError(f"{len(failures)} Zenoh queries failed, e.g. {failures[0]}")
    return total / (time.perf_counter() - start)


def _wait_for_queryable(session: zenoh.Session, body: dict, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    payload = json.dumps(body | {"request_id": "warm"}).encode()
    while time.monotonic() < deadline:
        replies = list(session.get(edit_key("bench"), payload=payload, **query_options(5.0)))
        if replies and replies[0].ok is not None:
            return
        time.sleep(0.1)
    raise RuntimeError("the editor's queryable did not answer within 30 s")


def _record_log(body: dict, path: Path) -> None:
    """A one-edit log at ``path``: the scripted backend's edit of ``body`` (what ``replay`` answers from)."""
    request = EditRequest.model_validate(body)
    outcome = asyncio.run(run_edit(request, make_backend("scripted")))
    if outcome.response.status != "edited":
        raise RuntimeError(f"the recorded edit fell back: {outcome.response.reason}")
    EditStore(log_path=path).add(request, outcome)


def _rest_and_zenoh(body: dict, quick: bool) -> dict[str, float]:
    zport = _free_port()
    router = open_session(mode="router", listen=[f"tcp/127.0.0.1:{zport}"], connect=[])
    scratch = tempfile.TemporaryDirectory(prefix="vilta-bench-")
    try:
        log_path = Path(scratch.name) / "edits.jsonl"
        _record_log(body, log_path)
        env = {
            "VILTA_EDITOR_BACKEND": "replay",
            "VILTA_REPLAY_LOG": str(log_path),
            "VILTA_ZENOH": "1",
            "ZENOH_MODE": "client",
            "ZENOH_CONNECT": f"tcp/127.0.0.1:{zport}",
            "VILTA_EDITOR_ID": "bench",
        }
        with _service(env) as url:
            asyncio.run(_closed_loop(url, body, 8, 50))  # warm-up
            per_s = asyncio.run(_closed_loop(url, body, 32, 200 if quick else 1000))
            latencies = asyncio.run(_open_loop(url, body, 100.0, 100 if quick else 1000))
            client = open_session(mode="client", connect=[f"tcp/127.0.0.1:{zport}"], listen=[])
            try:
                _wait_for_queryable(client, body)
                _zenoh_closed_loop(client, body, 8, 50)  # warm-up
                zenoh_per_s = _zenoh_closed_loop(client, body, 32, 200 if quick else 1000)
            finally:
                client.close()
    finally:
        router.close()
        scratch.cleanup()
    return {
        "edit_rest_per_s": per_s,
        "edit_rest_ms.p50": float(np.percentile(latencies, 50)),
        "edit_rest_ms.p99": float(np.percentile(latencies, 99)),
        "edit_zenoh_per_s": zenoh_per_s,
    }


def _vlm_overlap(
    body: dict, quick: bool, *, delay_s: float = 2.0, concurrency: int = 64, clients: int = 96
) -> float:
    """Edits per second when every VLM call takes ``delay_s``, the service may hold ``concurrency``
    calls at once and ``clients`` (more than that) ask: the service must overlap the waits."""
    answer = json.dumps(answer_dict(body["horizon"]))
    with FakeVlmServer([gemini_ok(answer)]) as fake:
        fake.replies[0].delay_s = delay_s
        env = {
            "VILTA_EDITOR_BACKEND": "gemini",
            "GEMINI_API_KEY": "bench-key",
            "VILTA_GEMINI_URL": fake.url,
            "VILTA_VLM_CONCURRENCY": str(concurrency),
            "VILTA_VLM_RETRIES": "0",
            "VILTA_ZENOH": "0",
        }
        with _service(env) as url:
            asyncio.run(_closed_loop(url, body, concurrency, concurrency))  # warm-up: connections
            return asyncio.run(_closed_loop(url, body, clients, 192 if quick else 384))


def _scripted_rows(body: dict, quick: bool) -> dict[str, float]:
    """The scripted backend's own cost per edit [ms of CPU time], each request with its own id."""
    backend = make_backend("scripted")
    count = 20 if quick else 100
    requests = [EditRequest.model_validate(body | {"request_id": f"s-{k}"}) for k in range(count)]
    backend.plan(requests[0])  # warm-up
    times = []
    for request in requests:
        begin = time.process_time()
        backend.plan(request)
        times.append((time.process_time() - begin) * 1e3)
    return {
        "scripted_edit_ms.p50": float(np.percentile(times, 50)),
        "scripted_edit_ms.p99": float(np.percentile(times, 99)),
    }


def run(quick: bool = False) -> dict[str, float]:
    body = _body()
    results = _rest_and_zenoh(body, quick) | _scripted_rows(body, quick)
    results["edit_vlm_overlap"] = _vlm_overlap(body, quick)
    return results
