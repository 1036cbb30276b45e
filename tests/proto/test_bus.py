"""The Bus over a real Zenoh router and in memory: the same behaviour, reply for reply."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from proto.bus import AsyncQueryable, Bus, MemoryBus, Reply, ZenohBus, open_bus
from proto.zenoh_session import open_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(condition: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


@pytest.fixture
def router_endpoint() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(mode="router", listen=[endpoint], connect=[])
    yield endpoint
    router.close()


def zenoh_pair(endpoint: str) -> tuple[Bus, Bus]:
    return open_bus(connect=[endpoint]), open_bus(connect=[endpoint])


@pytest.fixture(params=["zenoh", "memory"])
def buses(request, router_endpoint: str) -> Iterator[tuple[Bus, Bus]]:
    if request.param == "memory":
        bus = MemoryBus()
        yield bus, bus
        bus.close()
        return
    a, b = zenoh_pair(router_endpoint)
    yield a, b
    a.close()
    b.close()


def test_put_reaches_subscriber_in_order(buses: tuple[Bus, Bus]) -> None:
    a, b = buses
    got: list[tuple[str, bytes]] = []
    done = threading.Event()

    def on_sample(key: str, payload: bytes) -> None:
        got.append((key, payload))
        if len(got) == 100:
            done.set()

    sub = b.subscribe("vilta/transitions/*", on_sample)
    time.sleep(0.3)  # let the subscription propagate through the router
    for i in range(100):
        a.put("vilta/transitions/0", i.to_bytes(4, "little") * 256)
    a.put("vilta/other", b"not for us")
    assert done.wait(10.0)
    assert [int.from_bytes(p[:4], "little") for _, p in got] == list(range(100))
    assert {k for k, _ in got} == {"vilta/transitions/0"}
    sub.close()


def test_query_answers_errors_and_nobody(buses: tuple[Bus, Bus]) -> None:
    a, b = buses
    assert a.query("vilta/schedule", b"{}", timeout_s=10.0) == []  # nobody serves it: no wait

    def handler(key: str, payload: bytes) -> bytes:
        if payload == b"bad":
            raise ValueError("payload must not be 'bad'")
        return key.encode() + b":" + payload

    server = b.serve("vilta/schedule", handler)
    time.sleep(0.3)
    [ok] = a.query("vilta/schedule", b"hello", timeout_s=10.0)
    assert ok.ok and ok.payload == b"vilta/schedule:hello"
    [err] = a.query("vilta/schedule", b"bad", timeout_s=10.0)
    assert not err.ok and b"must not be 'bad'" in err.payload
    server.close()


def test_a_reply_later_than_the_timeout_is_dropped(buses: tuple[Bus, Bus]) -> None:
    """A slow server times out alike on every bus (serial mode must not wait where Zenoh would not)."""
    a, b = buses
    release = threading.Event()

    def slow(key: str, payload: bytes) -> bytes:
        release.wait(10.0)
        return b"late"

    server = b.serve("vilta/schedule", slow)
    time.sleep(0.3)
    started = time.monotonic()
    [late] = a.query("vilta/schedule", b"{}", timeout_s=0.5)
    waited = time.monotonic() - started
    release.set()
    assert not late.ok and late.payload == b"Timeout"  # Zenoh's error reply, on both buses
    assert waited < 5.0  # it gave up at its timeout, not when the handler finished
    server.close()


def test_liveliness_tokens_come_and_go(buses: tuple[Bus, Bus]) -> None:
    a, b = buses
    token = a.declare_alive("learner", "run-1")
    assert wait_for(lambda: b.alive("learner") == {"run-1"})
    assert b.alive("actor") == set()
    token.close()
    assert wait_for(lambda: b.alive("learner") == set())


def test_a_client_reconnects_after_the_router_restarts() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(mode="router", listen=[endpoint], connect=[])
    a, b = zenoh_pair(endpoint)
    got: list[bytes] = []
    b.subscribe("vilta/stats/**", lambda key, payload: got.append(payload))
    time.sleep(0.3)
    a.put("vilta/stats/x/1", b"before")
    assert wait_for(lambda: b"before" in got)
    router.close()
    time.sleep(0.5)
    router = open_session(mode="router", listen=[endpoint], connect=[])

    def delivered() -> bool:
        a.put("vilta/stats/x/1", b"after")
        return b"after" in got

    assert wait_for(delivered, timeout_s=15.0)  # reconnect backoff 200-500 ms: seconds at most
    a.close()
    b.close()
    router.close()


def _bad_request(key: str, payload: bytes) -> bytes:
    raise ValueError(f"payload {payload!r} is not a request")


def _bug(key: str, payload: bytes) -> bytes:
    return {"a": 1}[payload.decode()]  # KeyError: a bug in the handler, not a bad request


def _not_bytes(key: str, payload: bytes) -> bytes:
    return payload.decode()  # type: ignore[return-value]  # str, not bytes


def _echo(key: str, payload: bytes) -> bytes:
    return key.encode() + b":" + payload


HANDLERS = {"bad-request": _bad_request, "bug": _bug, "not-bytes": _not_bytes, "ok": _echo}
EXPECTED = {
    "bad-request": Reply(False, b'{"detail": "payload b\'x\' is not a request"}'),
    "bug": Reply(False, b'{"detail": "internal error: KeyError: \'x\'"}'),
    "not-bytes": Reply(
        False, b'{"detail": "internal error: TypeError: the handler returned str, not bytes"}'
    ),
    "ok": Reply(True, b"vilta/schedule:x"),
}


@pytest.mark.parametrize("case", sorted(HANDLERS))
def test_every_query_path_answers_a_query_alike(router_endpoint: str, case: str) -> None:
    """The same query against ZenohBus.serve, MemoryBus and AsyncQueryable: the very same reply, so
    serial mode answers a bad request (or a broken handler) exactly as a distributed run does."""
    handler = HANDLERS[case]
    memory = MemoryBus()
    memory.serve("vilta/schedule", handler)
    replies = {"memory": memory.query("vilta/schedule", b"x", timeout_s=10.0)}

    server, client = zenoh_pair(router_endpoint)
    try:
        serving = server.serve("vilta/schedule", handler)
        time.sleep(0.3)  # let the queryable propagate through the router
        replies["zenoh"] = client.query("vilta/schedule", b"x", timeout_s=10.0)
        serving.close()

        async def async_handler(key: str, payload: bytes) -> bytes:
            return handler(key, payload)

        loop = asyncio.new_event_loop()
        thread = threading.Thread(target=loop.run_forever, daemon=True)
        thread.start()
        assert isinstance(server, ZenohBus)
        queryable = AsyncQueryable(server.session, "vilta/schedule", async_handler, loop=loop)
        time.sleep(0.3)
        replies["async"] = client.query("vilta/schedule", b"x", timeout_s=10.0)
        queryable.close()
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=5)
        loop.close()
    finally:
        server.close()
        client.close()
    assert replies == {path: [EXPECTED[case]] for path in ("memory", "zenoh", "async")}
    if not EXPECTED[case].ok:
        json.loads(EXPECTED[case].payload)  # error replies are JSON, as REST errors are
