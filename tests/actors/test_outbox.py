"""``ChunkOutbox``: chunks held while no learner is alive, the oldest dropped beyond capacity, the
rest sent in order once a learner is there."""

from __future__ import annotations

from actors.runner import ChunkOutbox
from proto.bus import MemoryBus
from proto.keys import transitions_key


def test_held_without_a_learner_then_sent_in_order_and_the_oldest_dropped() -> None:
    bus = MemoryBus()
    key = transitions_key("a0")
    received: list[bytes] = []
    bus.subscribe(key, lambda _key, payload: received.append(payload))
    outbox = ChunkOutbox(bus, key, capacity=3)
    dropped = [outbox.add(bytes([i])) for i in range(5)]
    assert dropped == [0, 0, 0, 1, 1] and len(outbox) == 3
    assert outbox.send() == 0 and received == []  # no learner alive: held
    token = bus.declare_alive("learner", "l0")
    assert outbox.send() == 3 and len(outbox) == 0
    assert received == [bytes([2]), bytes([3]), bytes([4])]
    token.close()


def test_flush_stops_when_the_learner_is_gone() -> None:
    bus = MemoryBus()
    outbox = ChunkOutbox(bus, transitions_key("a0"), capacity=10)
    outbox.add(b"x")
    assert outbox.flush(timeout_s=5.0) == 0 and len(outbox) == 1  # returns at once: no learner
    with_learner = bus.declare_alive("learner", "l0")
    assert outbox.flush(timeout_s=5.0) == 1 and len(outbox) == 0
    with_learner.close()
