"""The transition chunk codec: exact round trip (bit-packed BEV too), malformed payloads, properties."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proto.chunks import ControlMessage, EpisodeSummary, TransitionChunk


def _episode() -> EpisodeSummary:
    return EpisodeSummary(
        episode_id="e1", kind="challenging", map="town-a", actor_id="3", episode_return=1.5, steps=7,
        route_completion=0.4, distance_m=12.0, collided=True, collision_speed_kmh=20.0,
        avg_speed_kmh=15.0, end_reason="collision", edits={"edited": 1}, policy_version=2,
    )  # fmt: skip


def _chunk(steps: int = 4, bev: bool = True, seed: int = 0) -> TransitionChunk:
    rng = np.random.default_rng(seed)
    obs = {"vector": rng.normal(size=(steps + 1, 77)).astype(np.float32)}
    if bev:
        obs["bev"] = (rng.random((steps + 1, 5, 12, 8)) > 0.5).astype(np.uint8) * 255
    terminated = np.zeros(steps, bool)
    terminated[-1] = True
    return TransitionChunk(
        actor_id="3", incarnation="abc", seq=7, policy_version=2, obs=obs,
        action=rng.uniform(-1, 1, (steps, 2)).astype(np.float32),
        reward=rng.normal(size=steps).astype(np.float32), terminated=terminated,
        truncated=np.zeros(steps, bool), episodes=[_episode()], binary=("bev",) if bev else (),
    )  # fmt: skip


def _same(a: TransitionChunk, b: TransitionChunk) -> None:
    assert (a.actor_id, a.incarnation, a.seq, a.policy_version) == (
        b.actor_id,
        b.incarnation,
        b.seq,
        b.policy_version,
    )
    assert sorted(a.obs) == sorted(b.obs) and set(a.binary) == set(b.binary)
    for key in a.obs:
        assert a.obs[key].dtype == b.obs[key].dtype
        assert np.array_equal(a.obs[key], b.obs[key])
    for name in ("action", "reward", "terminated", "truncated"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert a.episodes == b.episodes


def test_round_trip_with_bit_packed_bev() -> None:
    chunk = _chunk()
    payload = chunk.encode()
    _same(chunk, TransitionChunk.decode(payload))
    plain = _chunk(bev=True)
    plain.binary = ()
    assert len(payload) < len(plain.encode()) - 0.8 * plain.obs["bev"].nbytes  # ~8x fewer BEV bytes


def test_round_trip_real_bev_size() -> None:
    chunk = _chunk(steps=64)
    chunk.obs["bev"] = (np.random.default_rng(1).random((65, 5, 120, 80)) > 0.7).astype(np.uint8) * 255
    payload = chunk.encode()
    assert len(payload) < 65 * (6000 + 77 * 4) + 64 * 16 + 4000
    _same(chunk, TransitionChunk.decode(payload))


def _header_and_body(payload: bytes) -> tuple[dict, bytes]:
    (size,) = struct.unpack_from("<I", payload, 0)
    return json.loads(payload[4 : 4 + size]), payload[4 + size :]


def _with_header(header: dict, body: bytes) -> bytes:
    head = json.dumps(header).encode()
    return struct.pack("<I", len(head)) + head + body


@pytest.mark.parametrize(
    ("mangle", "message"),
    [
        (lambda p: p[:2], "shorter than its 4-byte"),
        (lambda p: struct.pack("<I", 10**9) + p[4:], "runs past"),
        (lambda p: p[:4] + b"#" + p[5:], "not JSON"),
        (lambda p: p[:-3], "truncated in array"),
        (lambda p: p + b"xx", "trailing bytes"),
        (
            lambda p: _with_header(_header_and_body(p)[0] | {"format": 99}, _header_and_body(p)[1]),
            "format 99",
        ),
    ],
)
def test_malformed_payloads_name_the_problem(mangle, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=message):
        TransitionChunk.decode(mangle(_chunk().encode()))


def test_invalid_chunks_refuse_to_encode() -> None:
    chunk = _chunk()
    chunk.reward = chunk.reward[:-1]
    with pytest.raises(ValueError, match="reward has shape"):
        chunk.encode()
    chunk = _chunk()
    chunk.obs["vector"] = chunk.obs["vector"][:-1]
    with pytest.raises(ValueError, match="frames"):
        chunk.encode()
    chunk = _chunk()
    chunk.binary = ("nope",)
    with pytest.raises(ValueError, match="binary key"):
        chunk.encode()
    chunk = _chunk(bev=False)
    chunk.binary = ("vector",)
    with pytest.raises(ValueError, match="uint8"):
        chunk.encode()


def test_control_message_round_trip() -> None:
    msg = ControlMessage(command="drained", actor_id="1", sent={"abc": 12}, dropped=2)
    assert ControlMessage.model_validate_json(msg.model_dump_json()) == msg
    with pytest.raises(ValueError):
        ControlMessage.model_validate_json('{"command": "explode"}')


def test_control_message_parse_ignores_what_it_cannot_read() -> None:
    msg = ControlMessage(command="stop", reason="test")
    assert ControlMessage.parse(msg.model_dump_json().encode()) == msg
    for bad in (b'{"command": "explode"}', b"not json", b'{"command": "ratio", "ratio": -1}', b""):
        assert ControlMessage.parse(bad) is None


@settings(max_examples=40, deadline=None)
@given(
    steps=st.integers(1, 20),
    shape=st.tuples(st.integers(1, 3), st.integers(1, 9), st.integers(1, 9)),
    seed=st.integers(0, 2**31 - 1),
    seq=st.integers(0, 2**40),
    actor=st.text(min_size=1, max_size=8),
)
def test_round_trip_property(
    steps: int, shape: tuple[int, int, int], seed: int, seq: int, actor: str
) -> None:
    rng = np.random.default_rng(seed)
    chunk = TransitionChunk(
        actor_id=actor, incarnation="i", seq=seq, policy_version=int(rng.integers(0, 100)),
        obs={
            "vector": rng.normal(size=(steps + 1, 5)).astype(np.float32),
            "bev": (rng.random((steps + 1, *shape)) > 0.5).astype(np.uint8) * 255,
        },
        action=rng.uniform(-1, 1, (steps, 2)).astype(np.float32),
        reward=rng.normal(size=steps).astype(np.float32),
        terminated=rng.random(steps) > 0.8, truncated=rng.random(steps) > 0.8,
        binary=("bev",),
    )  # fmt: skip
    _same(chunk, TransitionChunk.decode(chunk.encode()))
