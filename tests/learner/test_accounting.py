"""The learner's accounting on its own: policy lag, episodes, metrics windows, its checkpoint state."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import torch

from learner.accounting import Accounting, Counters
from proto.chunks import EpisodeSummary, TransitionChunk


def _chunk(seq: int, steps: int, policy_version: int = 0, episodes: int = 0) -> TransitionChunk:
    """A chunk of ``steps`` zero transitions from actor 0, ending ``episodes`` episodes."""
    ends = [
        EpisodeSummary(
            episode_id=f"ep{seq}-{k}", kind="challenging" if k % 2 else "normal", map="town-a",
            actor_id="0", episode_return=float(seq + k), steps=steps, route_completion=0.5,
            distance_m=10.0, collided=bool(k % 2), collision_speed_kmh=0.0, avg_speed_kmh=10.0,
            end_reason="time", edits={"edited": 1} if k % 2 else {}, policy_version=policy_version,
        )
        for k in range(episodes)
    ]  # fmt: skip
    return TransitionChunk(
        actor_id="0", incarnation="inc", seq=seq, policy_version=policy_version,
        obs={"vector": np.zeros((steps + 1, 3), np.float32)}, action=np.zeros((steps, 2), np.float32),
        reward=np.zeros(steps, np.float32), terminated=np.zeros(steps, bool),
        truncated=np.zeros(steps, bool), episodes=ends,
    )  # fmt: skip


def test_policy_lag_is_weighed_by_steps_and_windowed_per_row() -> None:
    acc = Accounting()
    for chunk in (_chunk(0, 10), _chunk(1, 30)):  # acted with version 0 at version 0
        assert acc.admit(chunk)
        acc.ingested(chunk)
    acc.counters.version = 3
    for chunk in (_chunk(2, 20), _chunk(3, 40, policy_version=1)):  # lags 3 and 2
        acc.ingested(chunk)
    row = acc.metrics({"replay_transitions": 0})
    assert row["policy_lag.mean_total"] == acc.counters.lag_mean == (3 * 20 + 2 * 40) / 100
    assert row["policy_lag.max"] == 3 and row["policy_lag.mean"] == 5 / 4  # the row's window: per chunk
    assert row["env_steps"] == 100 and row["chunks"] == 4 and row["replay_transitions"] == 0
    acc.record({"loss_qvalue": 2.0})
    row = acc.metrics({})
    assert "policy_lag.mean" not in row and row["loss_qvalue"] == 2.0  # windows restart at each row
    assert not acc.admit(_chunk(0, 10)) and acc.summary()["duplicates"] == 1
    assert acc.summary()["acted_version_max"] == 1


def test_the_state_round_trips_with_the_counters_whole() -> None:
    acc = Accounting()
    for seq in range(4):
        acc.ingested(_chunk(seq, 16, episodes=seq % 3))
    acc.counters.updates, acc.counters.version, acc.counters.train_seconds = 40, 2, 1.5
    acc.announce("0", {"inc": 6}, dropped=2)
    acc.metrics({})  # the windows of the row in progress are not state: empty them
    state = acc.state_dict()
    assert state["counters"] == dataclasses.asdict(acc.counters)
    buffer = io.BytesIO()  # through torch.save and torch.load, as in a checkpoint
    torch.save(state, buffer)
    buffer.seek(0)
    restored = Accounting()
    restored.load_state_dict(torch.load(buffer, weights_only=False))
    assert isinstance(restored.counters, Counters) and restored.counters == acc.counters
    assert restored.summary() == acc.summary() and restored.summary()["episodes"]["challenging"]
    assert restored.stream_steps() == acc.stream_steps() == {"0/inc": 64}
    assert restored.missing() == acc.missing() == 2
    rates = {"sps": 0.0, "updates_per_s": 0.0}  # per second since the last row: not state either
    assert restored.metrics({}) | rates == acc.metrics({}) | rates


def test_the_metrics_row_counts_the_streams_that_delivered() -> None:
    acc = Accounting()
    assert acc.metrics({})["streams"] == 0
    for incarnation, seq in (("a", 0), ("b", 0), ("a", 1)):
        chunk = dataclasses.replace(_chunk(seq, 5), incarnation=incarnation)
        assert acc.admit(chunk)
        acc.ingested(chunk)
    assert acc.metrics({})["streams"] == 2  # a replica scaled in adds its own stream
