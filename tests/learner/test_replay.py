"""Frame replay: sampled transitions are exactly what was ingested; memory per BEV transition."""

from __future__ import annotations

import numpy as np

from learner.replay import FrameReplay
from proto.chunks import TransitionChunk
from proto.observation import BEV_CHANNELS


def _replay(chunks: list[TransitionChunk], capacity: int = 1_000, **kw: object) -> FrameReplay:
    first = chunks[0]
    shapes = {k: v.shape[1:] for k, v in first.obs.items()}
    dtypes = {k: v.dtype for k, v in first.obs.items()}
    replay = FrameReplay(capacity, shapes, dtypes, first.binary, nominal_chunk=16, **kw)  # type: ignore[arg-type]
    for chunk in chunks:
        replay.extend(chunk)
    return replay


def _where(chunks: list[TransitionChunk]) -> dict[int, tuple[int, int]]:
    """slot -> (chunk index, step) for a replay that has not wrapped."""
    out, slot = {}, 0
    for c, chunk in enumerate(chunks):
        for t in range(chunk.steps):
            out[slot + t] = (c, t)
        slot += chunk.steps + 1
    return out


def _check(replay: FrameReplay, chunks: list[TransitionChunk], where: dict[int, tuple[int, int]]) -> None:
    idx = replay.sample_indices(64)
    batch = replay.gather(idx)
    for row, slot in enumerate(idx):
        c, t = where[int(slot)]
        chunk = chunks[c]
        for key in chunk.obs:
            assert np.array_equal(batch["observation", key][row].numpy(), chunk.obs[key][t])
            assert np.array_equal(batch["next", "observation", key][row].numpy(), chunk.obs[key][t + 1])
        assert np.array_equal(batch["action"][row].numpy(), chunk.action[t])
        assert batch["next", "reward"][row, 0].item() == chunk.reward[t]
        assert bool(batch["next", "terminated"][row, 0]) == bool(chunk.terminated[t])
        assert bool(batch["next", "done"][row, 0]) == bool(chunk.terminated[t] or chunk.truncated[t])


def test_vector_round_trip(vector_chunks: list[TransitionChunk]) -> None:
    replay = _replay(vector_chunks)
    assert len(replay) == sum(c.steps for c in vector_chunks)
    _check(replay, vector_chunks, _where(vector_chunks))


def test_bev_round_trip_bits_exact(bev_chunks: list[TransitionChunk]) -> None:
    replay = _replay(bev_chunks)
    assert replay.frames["bev"].shape[1] == len(BEV_CHANNELS) * 120 * 80 // 8  # bit-packed
    _check(replay, bev_chunks, _where(bev_chunks))
    batch = replay.sample(8)
    assert batch["observation", "bev"].dtype.is_floating_point is False
    assert set(np.unique(batch["observation", "bev"].numpy())) <= {0, 255}


def test_ring_overwrites_oldest_without_mixing_chunks(vector_chunks: list[TransitionChunk]) -> None:
    replay = _replay(vector_chunks, capacity=40)  # far fewer frames than ingested: wraps
    assert replay.written > replay.frames_capacity
    # every valid slot's next frame belongs to the same chunk: check against the newest chunks
    last = {}
    for chunk in vector_chunks:
        for t in range(chunk.steps):
            last[chunk.obs["vector"][t].tobytes()] = chunk.obs["vector"][t + 1]
    batch = replay.sample(128)
    for obs, nxt in zip(
        batch["observation", "vector"].numpy(), batch["next", "observation", "vector"].numpy(), strict=True
    ):
        assert np.array_equal(last[obs.tobytes()], nxt)


def test_bytes_per_bev_transition() -> None:
    replay = FrameReplay(
        10_000,
        {"bev": (len(BEV_CHANNELS), 120, 80), "vector": (77,)},
        {"bev": np.uint8, "vector": np.float32},
        ("bev",),
    )
    assert replay.bytes_per_transition <= 15_000, replay.bytes_per_transition


def test_state_dict_round_trip(vector_chunks: list[TransitionChunk]) -> None:
    a = _replay(vector_chunks, seed=3)
    b = _replay(vector_chunks[:2], seed=9)
    b.load_state_dict(a.state_dict())
    assert np.array_equal(a.sample_indices(32), b.sample_indices(32))
