"""The learner's accounting: its counters, the chunk streams, the policy lag, the finished episodes,
and the metrics rows and the summary made of them. No torch: the numbers a run reports and a
checkpoint carries, apart from the training itself (``learner.core``).

Lost chunks (docs/architecture.md, "The flow of one transition chunk"): per ``(actor_id,
incarnation)`` stream, sequence numbers start at 0;
``lost = (highest seq seen + 1) - chunks received``, plus, once an actor announces how many it sent
(its ``drained`` message), whatever of those never came.

Policy lag: a chunk acted with version ``v`` and ingested at version ``V`` lags ``max(0, V - v)``
versions; the means weigh each chunk by its env steps.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import defaultdict, deque
from typing import Any

import numpy as np

from proto.chunks import EpisodeSummary, TransitionChunk

EPISODE_WINDOW = 20  # episodes behind the windowed means of metrics rows (~6k steps: a curve, not a blur)


@dataclasses.dataclass
class Counters:
    """The learner's running totals, checkpointed and restored as one object."""

    env_steps: int = 0
    """Env steps ingested (retransmissions not counted)."""
    updates: int = 0
    """Gradient steps done."""
    version: int = 0
    """Policy versions broadcast after version 0 (one per training phase)."""
    chunks: int = 0
    """Chunks ingested."""
    lag_sum: int = 0
    """Policy lag summed over the ingested env steps."""
    lag_count: int = 0
    """The env steps ``lag_sum`` covers."""
    lag_max: int = 0
    """The largest policy lag of any ingested chunk."""
    acted_version_max: int = 0
    """The newest policy version any ingested chunk was acted with (0 = the initial weights)."""
    train_seconds: float = 0.0
    """Wall time spent inside training phases."""

    @property
    def lag_mean(self) -> float:
        return self.lag_sum / max(self.lag_count, 1)


@dataclasses.dataclass
class Stream:
    """One ``(actor_id, incarnation)`` sequence of chunks."""

    seqs: set[int] = dataclasses.field(default_factory=set)
    announced: int | None = None
    """Chunks the actor says it sent (from its ``drained`` message)."""
    duplicates: int = 0
    steps: int = 0
    """Env steps ingested: the actor paces itself by it (``WeightsHeader.stream_steps``)."""

    @property
    def received(self) -> int:
        return len(self.seqs)

    @property
    def expected(self) -> int:
        top = max(self.seqs) + 1 if self.seqs else 0
        return max(top, self.announced or 0)

    @property
    def lost(self) -> int:
        return self.expected - self.received


class Accounting:
    """What the learner counts about its data and its training, and the rows it logs from that.

    The learner asks :meth:`admit` before storing a chunk and calls :meth:`ingested` once the
    replay holds it; it counts updates and versions in :attr:`counters` and hands each phase's mean
    losses to :meth:`record`."""

    def __init__(self) -> None:
        self.counters = Counters()
        self.streams: dict[tuple[str, str], Stream] = defaultdict(Stream)
        self.dropped_by_actors: dict[str, int] = {}
        self.episodes_total: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.edits_total: dict[str, int] = defaultdict(int)
        self.recent_episodes: deque[EpisodeSummary] = deque(maxlen=EPISODE_WINDOW)
        self._window: dict[str, list[float]] = defaultdict(list)
        self._rate_mark = (time.monotonic(), 0, 0)

    # -- data -------------------------------------------------------------------------------------
    def admit(self, chunk: TransitionChunk) -> bool:
        """Whether ``chunk`` is new data; a retransmission of one already ingested is counted as a
        duplicate and refused."""
        stream = self.streams[(chunk.actor_id, chunk.incarnation)]
        if chunk.seq in stream.seqs:
            stream.duplicates += 1
            return False
        return True

    def ingested(self, chunk: TransitionChunk) -> None:
        """Count a chunk the replay now holds: its stream, env steps, policy lag (against the
        current version) and finished episodes."""
        c = self.counters
        stream = self.streams[(chunk.actor_id, chunk.incarnation)]
        stream.seqs.add(chunk.seq)
        stream.steps += chunk.steps
        c.chunks += 1
        c.env_steps += chunk.steps
        lag = max(0, c.version - chunk.policy_version)
        c.lag_sum += lag * chunk.steps
        c.lag_count += chunk.steps
        c.lag_max = max(c.lag_max, lag)
        c.acted_version_max = max(c.acted_version_max, chunk.policy_version)
        self._window["policy_lag"].append(lag)
        for episode in chunk.episodes:
            self._episode(episode)

    def _episode(self, episode: EpisodeSummary) -> None:
        total = self.episodes_total[episode.kind]
        total["episodes"] += 1
        total["return"] += episode.episode_return
        total["route_completion"] += episode.route_completion
        total["crashes"] += float(episode.collided)
        total["steps"] += episode.steps
        for status, n in episode.edits.items():
            self.edits_total[status] += n
        self.recent_episodes.append(episode)

    def announce(self, actor_id: str, sent: dict[str, int], dropped: int = 0) -> None:
        """An actor's ``drained``: how many chunks each of its incarnations sent."""
        for incarnation, n in sent.items():
            self.streams[(actor_id, incarnation)].announced = int(n)
        self.dropped_by_actors[actor_id] = int(dropped)

    def missing(self) -> int:
        """Announced chunks not received yet (the drain waits for 0)."""
        return sum(s.lost for s in self.streams.values() if s.announced is not None)

    @property
    def lost_chunks(self) -> int:
        return sum(s.lost for s in self.streams.values())

    def stream_steps(self) -> dict[str, int]:
        """Env steps ingested per stream, keyed ``actor_id/incarnation`` (``WeightsHeader``)."""
        return {f"{a}/{i}": s.steps for (a, i), s in self.streams.items()}

    # -- logging ----------------------------------------------------------------------------------
    def record(self, means: dict[str, float]) -> None:
        """A training phase's mean losses, for the next metrics row's windowed means."""
        for key, value in means.items():
            self._window[key].append(value)

    def metrics(self, learner: dict[str, float | int]) -> dict[str, float | int]:
        """One metrics row, with the ``learner``'s own figures (replay size, lr); the windowed
        figures cover the time since the previous row."""
        c = self.counters
        now = time.monotonic()
        t0, steps0, updates0 = self._rate_mark
        dt = max(now - t0, 1e-9)
        row: dict[str, float | int] = {
            "env_steps": c.env_steps,
            "updates": c.updates,
            "version": c.version,
            "chunks": c.chunks,
            **learner,
            "sps": (c.env_steps - steps0) / dt,
            "updates_per_s": (c.updates - updates0) / dt,
            "lost_chunks": self.lost_chunks,
            # actor streams that delivered a chunk: how many replicas feed the run (scaling shows here)
            "streams": sum(1 for s in self.streams.values() if s.seqs),
            "policy_lag.mean_total": c.lag_mean,
            "policy_lag.max": c.lag_max,
        }
        for key, values in self._window.items():
            if values:
                row[key if key != "policy_lag" else "policy_lag.mean"] = float(np.mean(values))
        self._window.clear()
        self._rate_mark = (now, c.env_steps, c.updates)
        recent = list(self.recent_episodes)
        if recent:
            row["episode.return"] = float(np.mean([e.episode_return for e in recent]))
            row["episode.route_completion"] = float(np.mean([e.route_completion for e in recent]))
            row["episode.steps"] = float(np.mean([e.steps for e in recent]))
        for kind in ("normal", "challenging"):
            of_kind = [e for e in recent if e.kind == kind]
            if of_kind:
                row[f"crash_rate.{kind}"] = float(np.mean([e.collided for e in of_kind]))
            row[f"episodes.{kind}"] = (
                int(self.episodes_total[kind]["episodes"]) if kind in self.episodes_total else 0
            )
        for status, n in self.edits_total.items():
            row[f"edits.{status}"] = n
        return row

    def summary(self) -> dict[str, Any]:
        """The run's totals (``summary.json``'s learner part)."""
        c = self.counters
        kinds = {}
        for kind, total in self.episodes_total.items():
            n = max(total["episodes"], 1)
            kinds[kind] = {
                "episodes": int(total["episodes"]),
                "mean_return": total["return"] / n,
                "route_completion": total["route_completion"] / n,
                "crash_rate": total["crashes"] / n,
            }
        return {
            "env_steps": c.env_steps,
            "updates": c.updates,
            "versions": c.version,
            "chunks": c.chunks,
            "lost_chunks": self.lost_chunks,
            "dropped_by_actors": sum(self.dropped_by_actors.values()),
            "duplicates": sum(s.duplicates for s in self.streams.values()),
            "streams": len(self.streams),
            "episodes": kinds,
            "edits": dict(self.edits_total),
            "policy_lag_mean": c.lag_mean,
            "policy_lag_max": c.lag_max,
            "acted_version_max": c.acted_version_max,
            "train_seconds": c.train_seconds,
        }

    # -- checkpoints ------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Plain data: the counters whole, the streams as rows, the episodes as JSON."""
        return {
            "counters": dataclasses.asdict(self.counters),
            "streams": [
                [a, i, sorted(s.seqs), s.announced, s.duplicates, s.steps]
                for (a, i), s in self.streams.items()
            ],
            "dropped_by_actors": dict(self.dropped_by_actors),
            "episodes_total": {k: dict(v) for k, v in self.episodes_total.items()},
            "edits_total": dict(self.edits_total),
            "recent_episodes": json.dumps([e.model_dump(mode="json") for e in self.recent_episodes]),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.counters = Counters(**state["counters"])
        self.streams.clear()
        for actor, incarnation, seqs, announced, duplicates, steps in state["streams"]:
            self.streams[(actor, incarnation)] = Stream(set(seqs), announced, duplicates, int(steps))
        self.dropped_by_actors = dict(state["dropped_by_actors"])
        self.episodes_total.clear()
        for kind, total in state["episodes_total"].items():
            self.episodes_total[kind].update(total)
        self.edits_total.clear()
        self.edits_total.update(state["edits_total"])
        self.recent_episodes.clear()
        self.recent_episodes.extend(
            EpisodeSummary.model_validate(e) for e in json.loads(state["recent_episodes"])
        )
        self._window.clear()
        self._rate_mark = (time.monotonic(), self.counters.env_steps, self.counters.updates)


def accounting_before_format_4(checkpoint: dict[str, Any]) -> dict[str, Any]:
    """The accounting of a format-2 or format-3 checkpoint (counters field by field, the lag as a
    ``[sum, count, max]`` triple, the rest at the checkpoint's top level) as
    :meth:`Accounting.state_dict` writes it."""
    old = checkpoint["counters"]
    lag_sum, lag_count, lag_max = old["lag"]
    counters = Counters(
        env_steps=old["env_steps"],
        updates=old["updates"],
        version=old["version"],
        chunks=old["chunks"],
        lag_sum=lag_sum,
        lag_count=lag_count,
        lag_max=lag_max,
        acted_version_max=int(old.get("acted_version_max", 0)),
        train_seconds=old["train_seconds"],
    )
    streams = []
    for actor, incarnation, seqs, announced, duplicates, *steps in checkpoint["streams"]:
        streams.append([actor, incarnation, seqs, announced, duplicates, steps[0] if steps else 0])
    keys = ("dropped_by_actors", "episodes_total", "edits_total", "recent_episodes")
    return {"counters": dataclasses.asdict(counters), "streams": streams} | {k: checkpoint[k] for k in keys}
