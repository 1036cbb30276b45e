"""The actor process: ``python -m actors`` runs M envs with the latest policy and streams transitions.

The loop, per actor::

    episodes from the scheduler (vilta/schedule)  ->  M envs, each stepped on its own worker thread
    weights from the learner (vilta/policy)       ->  one batched policy forward for the ready envs
    chunks of T steps                             ->  vilta/transitions/{actor_id}, while the learner lives
    edits in challenging episodes                 ->  queries on vilta/edit/{actor_id}

An env that waits for an edit blocks only its own worker thread (its simulation frozen at the
trigger frame; docs/architecture.md, "The flow of one edit"); the actor keeps stepping its other
envs, so VLM latency costs throughput only when all M wait. Without a learner the actor keeps its
last weights and holds up to ``MAX_BUFFERED_CHUNKS`` chunks, then drops the oldest and counts them
(the learner sees the gap in the sequence numbers as lost chunks). When the learner falls behind by more than
``max_policy_lag`` versions' worth of steps, the actor pauses. A ``drain`` on ``vilta/control``
ends the run: finish the steps in flight, flush, report ``drained`` with what was sent, exit.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
import zlib
from collections import Counter, deque
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np

import actors  # noqa: F401 - registers vilta/Town-v0
from actors.config import ActorSettings
from actors.edit_source import BusEditSource
from actors.env import episode_metrics
from proto.bus import Bus
from proto.chunks import ControlMessage, EpisodeSummary, TransitionChunk
from proto.episode import EpisodeSpec
from proto.keys import (
    CONTROL,
    POLICY,
    SCHEDULE,
    drained_key,
    outcomes_key,
    stats_key,
    transitions_key,
)
from proto.policy import PolicyRunner, PolicySpec, policy_spec_for
from proto.runconfig import load_run_config
from proto.threats import EncounterOutcome, EpisodeOutcome

log = logging.getLogger(__name__)

BINARY_OBS = ("bev",)
"""Observation keys that hold only 0/255 (bit-packed on the wire)."""


def make_env(obs: str, overrides: dict[str, Any], edit_source, actor_id: str) -> gymnasium.Env:
    env = gymnasium.make("vilta/Town-v0", config={**overrides, "obs": obs}, disable_env_checker=True)
    env.unwrapped.edit_source = edit_source
    env.unwrapped.actor_id = actor_id
    return env


def env_overrides(settings: ActorSettings) -> dict[str, Any]:
    """The env config of this actor's envs, over the env's defaults: its run configuration's ``env``
    section and the edit deadline."""
    run_config = load_run_config(settings.config)
    return dict(run_config.env) | {"edit_deadline_s": settings.edit_deadline_s}


def policy_spec_of(settings: ActorSettings) -> PolicySpec:
    """The policy architecture for this actor's envs, from its settings alone (no env is made);
    ``learner.config.policy_spec`` builds the same for the learner's."""
    return policy_spec_for(settings.obs, env_overrides(settings))


def as_obs_dict(obs: Any) -> dict[str, np.ndarray]:
    return dict(obs) if isinstance(obs, dict) else {"vector": obs}


@dataclass
class EnvSlot:
    """One env and the chunk it is filling."""

    index: int
    env: gymnasium.Env
    episode: EpisodeSpec | None = None
    obs: list[dict[str, np.ndarray]] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    versions: list[int] = field(default_factory=list)
    episode_return: float = 0.0
    pending: Future | None = None
    edit_events: int = 0  # encounters of this episode already seen (and logged)

    def start_segment(self, first_obs: dict[str, np.ndarray]) -> None:
        self.obs, self.actions, self.rewards, self.versions = [first_obs], [], [], []


class ChunkOutbox:
    """Encoded transition chunks on their way to ``vilta/transitions/{actor_id}``: sent while a
    learner is alive, held while none is, the oldest dropped beyond ``capacity``::

        outbox = ChunkOutbox(bus, transitions_key(actor_id), capacity=2000)
        dropped = outbox.add(chunk.encode())  # each chunk made; how many old ones made room for it
        sent = outbox.send()                  # each pass of the loop: all it holds, if a learner lives
        sent = outbox.flush(timeout_s=30.0)   # at the drain: until empty, the learner gone, or timeout
        len(outbox)                           # chunks held
    """

    def __init__(self, bus: Bus, key: str, capacity: int) -> None:
        self.bus, self.key, self.capacity = bus, key, capacity
        self._chunks: deque[bytes] = deque()

    def __len__(self) -> int:
        return len(self._chunks)

    def add(self, payload: bytes) -> int:
        """Hold ``payload``; returns the number of the oldest chunks dropped to stay in capacity."""
        self._chunks.append(payload)
        dropped = 0
        while len(self._chunks) > self.capacity:
            self._chunks.popleft()
            dropped += 1
        return dropped

    def send(self) -> int:
        """Put every held chunk on the bus, in order, if a learner is alive; returns how many."""
        if not self._chunks or not self.bus.alive("learner"):
            return 0
        sent = 0
        while self._chunks:
            self.bus.put(self.key, self._chunks.popleft())
            sent += 1
        return sent

    def flush(self, timeout_s: float) -> int:
        """Send until nothing is held, no learner is alive, or ``timeout_s`` has passed; returns how
        many went out."""
        deadline = time.monotonic() + timeout_s
        sent = 0
        while self._chunks and time.monotonic() < deadline and self.bus.alive("learner"):
            sent += self.send()
            time.sleep(0.05)
        return sent


@dataclass
class ActorCounters:
    """The actor's running totals, published on ``vilta/stats/actor/{actor_id}`` and returned by
    :meth:`Actor.run`."""

    steps: int = 0
    """Env steps taken, over all envs (the learner's ``stream_steps`` is measured against it)."""
    episodes: int = 0
    """Episodes ended (terminated or truncated)."""
    episodes_by_kind: Counter[str] = field(default_factory=Counter)
    """Ended episodes by kind (``normal``, ``challenging``)."""
    edits: Counter[str] = field(default_factory=Counter)
    """Encounters of the ended episodes by status (``edited``, ``fallback``)."""
    fallback_reasons: Counter[str] = field(default_factory=Counter)
    """Encounters that fell back to T_base, by reason (``editor unavailable``, ``late``, ...)."""
    env_errors: int = 0
    """Steps that raised: each cost its episode (cut as truncated), not the actor."""
    chunks_made: int = 0
    """Transition chunks encoded into the outbox."""
    chunks_sent: int = 0
    """Chunks put on ``vilta/transitions/{actor_id}``."""
    chunks_dropped: int = 0
    """Chunks dropped unsent, the oldest first, while the outbox held more than ``max_buffered_chunks``."""
    paused_s: float = 0.0
    """Wall time spent paused because the data ran ahead of the learner (``max_policy_lag``)."""


class Actor:
    """One actor process's loop (see the module docstring)::

    actor = Actor(settings, bus)
    actor.run()            # until drained or stopped; returns the counters
    """

    def __init__(
        self,
        settings: ActorSettings,
        bus: Bus,
        *,
        edit_source: Any | None = None,
        stop: threading.Event | None = None,
        draining: threading.Event | None = None,
    ) -> None:
        self.settings, self.bus = settings, bus
        self.incarnation = uuid.uuid4().hex[:12]
        self.seq = 0
        self.counters = ActorCounters()
        self.stop = stop or threading.Event()
        # Set by the learner's `drain` or by the process's first SIGTERM (`docker service scale`
        # down, `docker compose stop`): finish, flush, announce what was sent, exit.
        self.draining = draining or threading.Event()
        self._report_received = threading.Event()  # the learner's `received` for our `drained`
        self.outbox = ChunkOutbox(bus, transitions_key(settings.actor_id), settings.max_buffered_chunks)
        self.rng = np.random.default_rng([settings.seed, zlib.crc32(settings.actor_id.encode())])
        self.env_overrides = env_overrides(settings)
        self.edit_source = edit_source or BusEditSource(bus, settings.actor_id, settings.edit_deadline_s)
        self.slots = [
            EnvSlot(i, make_env(settings.obs, self.env_overrides, self.edit_source, settings.actor_id))
            for i in range(settings.envs_per_actor)
        ]
        self.policy = PolicyRunner(policy_spec_of(settings), seed=int(self.rng.integers(1 << 31)))
        self.header = None  # the newest WeightsHeader, None until the first broadcast
        self._latest_weights: bytes | None = None
        self._weights_lock = threading.Lock()
        self._pool = ThreadPoolExecutor(len(self.slots), thread_name_prefix="env")
        self._handles: list = []
        self._edit_state: str | None = None  # the last encounter's outcome, logged when it changes

    # -- transport callbacks (transport threads: only hand over) ---------------------------------
    def _on_policy(self, key: str, payload: bytes) -> None:
        with self._weights_lock:
            self._latest_weights = payload

    def _on_control(self, key: str, payload: bytes) -> None:
        match ControlMessage.parse(payload):  # None (unreadable) matches none
            case ControlMessage(command="drain"):
                self.draining.set()
            case ControlMessage(command="stop"):
                self.stop.set()
            case ControlMessage(command="received", actor_id=actor_id, sent=sent):
                if actor_id == self.settings.actor_id and self.incarnation in sent:
                    self._report_received.set()

    # -- the loop --------------------------------------------------------------------------------
    def run(self) -> ActorCounters:
        self._handles = [
            self.bus.subscribe(POLICY, self._on_policy),
            self.bus.subscribe(CONTROL, self._on_control),
            self.bus.declare_alive("actor", self.settings.actor_id),
        ]
        try:
            for slot in self.slots:
                self._begin_episode(slot)
            last_stats = time.monotonic()
            while not self.stop.is_set() and not self.draining.is_set():
                self._apply_weights()
                if self._lagging():
                    # Steps that were in flight when the pause began finish here and go out with the
                    # rest: an unsent partial chunk would hold back the very data the learner needs
                    # to train and lift the pause (a deadlock with slow envs or a small allowance).
                    self._finish_completed()
                    self._flush_partial()
                    self._send()
                    pause = time.monotonic()
                    time.sleep(0.02)  # a training phase takes ~1 s: no need to poll faster
                    self.counters.paused_s += time.monotonic() - pause
                    continue
                self._launch_ready()
                busy = [s.pending for s in self.slots if s.pending is not None]
                wait(busy, timeout=0.05, return_when=FIRST_COMPLETED)
                self._finish_completed()
                self._send()
                if time.monotonic() - last_stats >= self.settings.stats_every_s:
                    self._publish_stats()
                    last_stats = time.monotonic()
            self._drain()
        except InterruptedError:  # stopped before the first episode came
            pass
        finally:
            self._publish_stats()
            for handle in self._handles:
                handle.close()
            self._pool.shutdown(wait=False, cancel_futures=True)
            close = getattr(self.edit_source, "close", None)
            if close is not None:
                close()
            for slot in self.slots:
                slot.env.close()
        return self.counters

    def _begin_episode(self, slot: EnvSlot) -> None:
        spec = self._next_episode()
        obs, _ = slot.env.reset(seed=spec.traffic_seed, options={"episode": spec})
        slot.episode, slot.episode_return, slot.edit_events = spec, 0.0, 0
        slot.start_segment(as_obs_dict(obs))

    def _next_episode(self) -> EpisodeSpec:
        """The scheduler's next episode; waits (and says so) while no scheduler answers."""
        payload = json.dumps({"actor_id": self.settings.actor_id}).encode()
        warned = False
        while not self.stop.is_set():
            replies = self.bus.query(SCHEDULE, payload, self.settings.schedule_timeout_s)
            if replies and replies[0].ok:
                return EpisodeSpec.model_validate_json(replies[0].payload)
            if not warned:
                why = "no scheduler on vilta/schedule" if not replies else replies[0].payload.decode()
                log.info("actor %s: waiting for episodes (%s)", self.settings.actor_id, why)
                warned = True
            time.sleep(0.2)
        raise InterruptedError("stopped while waiting for the scheduler")

    def _apply_weights(self) -> None:
        with self._weights_lock:
            payload, self._latest_weights = self._latest_weights, None
        if payload is None:
            return
        try:
            self.header = self.policy.load(payload)
        except ValueError as err:  # weights for another architecture: say so, keep the old ones
            log.warning("actor %s: ignored weights: %s", self.settings.actor_id, err)
            return

    def _lagging(self) -> bool:
        """Hold the update-to-data ratio: pause while the data runs more than ``max_policy_lag``
        training phases ahead of what the learner has trained on (see ``WeightsHeader``)."""
        h = self.header
        if h is None or not h.learning or not self.bus.alive("learner"):
            return False
        ingested = h.stream_steps.get(f"{self.settings.actor_id}/{self.incarnation}", 0)
        unseen = self.counters.steps - ingested  # in flight, queued, or in unfinished chunks
        produced = h.env_steps + max(1, len(self.bus.alive("actor"))) * unseen
        return produced - h.trained_steps > h.max_policy_lag * h.train_every

    def _launch_ready(self) -> None:
        ready = [s for s in self.slots if s.pending is None]
        if not ready:
            return
        version = self.header.version if self.header is not None else 0
        if self.header is None or not self.header.learning:
            actions = self.policy.random(len(ready), self.rng)
        else:
            batch = {k: np.stack([s.obs[-1][k] for s in ready]) for k in ready[0].obs[-1]}
            actions = self.policy.act(batch, deterministic=False)
        for slot, action in zip(ready, actions, strict=True):
            slot.actions.append(action)
            slot.versions.append(version)
            slot.pending = self._pool.submit(slot.env.step, action)

    def _finish_step(self, slot: EnvSlot, next_episode: bool = True) -> None:
        future, slot.pending = slot.pending, None
        try:
            obs, reward, terminated, truncated, info = future.result()
        except Exception:  # one env's failure costs its episode, not the actor and its other envs
            self._env_failed(slot, next_episode)
            return
        slot.obs.append(as_obs_dict(obs))
        slot.rewards.append(float(reward))
        slot.episode_return += float(reward)
        self.counters.steps += 1
        self._note_encounters(slot, info.get("adversary_events", []))
        ended = terminated or truncated
        if ended or len(slot.actions) >= self.settings.chunk_steps:
            summary = None
            if ended:
                summary = self._episode_summary(slot, info)
                self._count_episode(summary)
                self._report_outcome(slot, info)
            self._emit(slot, terminated=terminated, truncated=truncated, summary=summary)
            if ended and next_episode:
                self._begin_episode(slot)
            else:
                slot.start_segment(slot.obs[-1])

    def _note_encounters(self, slot: EnvSlot, events: list[dict]) -> None:
        """Count fallbacks by reason as they happen; log when edits start falling back or resume."""
        for event in events[slot.edit_events :]:
            if event["status"] == "edited":
                state = "edited"
            else:
                reason = str(event.get("reason") or "unknown").split(":")[0]
                self.counters.fallback_reasons[reason] += 1
                state = f"fallback ({reason})"
            if state != self._edit_state:
                if state == "edited":
                    what = "edits resumed" if self._edit_state is not None else "first edit"
                    log.info("actor %s: %s: %s edited", self.settings.actor_id, what, event["request_id"])
                else:
                    log.warning(
                        "actor %s: encounter %s fell back to T_base: %s",
                        self.settings.actor_id,
                        event["request_id"],
                        event.get("reason"),
                    )
                self._edit_state = state
        slot.edit_events = len(events)

    def _env_failed(self, slot: EnvSlot, next_episode: bool) -> None:
        self.counters.env_errors += 1
        episode = slot.episode.episode_id if slot.episode is not None else "?"
        log.exception("actor %s: env %s failed in episode %s:", self.settings.actor_id, slot.index, episode)
        slot.actions.pop()  # the step that raised has no outcome
        slot.versions.pop()
        self._emit(slot, terminated=False, truncated=True, summary=None)  # what came before is valid
        if next_episode:
            self._begin_episode(slot)

    def _episode_summary(self, slot: EnvSlot, info: dict) -> EpisodeSummary:
        """The ended episode of ``slot`` as its last chunk carries it (no side effects)."""
        edits: dict[str, int] = {}
        for event in info.get("adversary_events", []):
            edits[event["status"]] = edits.get(event["status"], 0) + 1
        return EpisodeSummary(
            episode_id=slot.episode.episode_id,
            kind=slot.episode.kind,
            map=slot.episode.map,
            actor_id=self.settings.actor_id,
            episode_return=slot.episode_return,
            steps=int(info["steps"]),
            **episode_metrics(info),
            edits=edits,
            policy_version=min(slot.versions) if slot.versions else 0,
        )

    def _report_outcome(self, slot: EnvSlot, info: dict) -> None:
        """An ended episode's outcome to the scheduler, where its spec asks (learned threat
        selection and the adaptive ratio, ``proto/threats.py``): route completion, crash, and each
        measured encounter."""
        if slot.episode is None or not slot.episode.report_outcome:
            return
        metrics = episode_metrics(info)
        outcome = EpisodeOutcome(
            actor_id=self.settings.actor_id,
            episode_id=slot.episode.episode_id,
            kind=slot.episode.kind,
            route_completion=min(max(metrics["route_completion"], 0.0), 1.0),
            collided=metrics["collided"],
            encounters=[
                EncounterOutcome(
                    relative_mode=e["relative_mode"],
                    maneuver=e["maneuver"],
                    requested=e["requested"],
                    crashed=e["ego_crashed_into_risky"],
                    near_miss=e["near_miss"],
                    avoidable=e["avoidable"],
                    min_gap_m=e["min_gap_m"] if e["min_gap_m"] is not None else 0.0,
                    min_ttc_s=e["min_ttc_s"],
                )
                for e in info.get("adversary_events", [])
                if e.get("avoidable") is not None
            ],
        )
        self.bus.put(outcomes_key(self.settings.actor_id), outcome.model_dump_json().encode())

    def _count_episode(self, summary: EpisodeSummary) -> None:
        """An ended episode in the actor's counters: episodes (by kind) and edits by status."""
        self.counters.episodes += 1
        self.counters.episodes_by_kind[summary.kind] += 1
        for status, count in summary.edits.items():
            self.counters.edits[status] += count

    def _emit(
        self, slot: EnvSlot, *, terminated: bool, truncated: bool, summary: EpisodeSummary | None
    ) -> None:
        steps = len(slot.actions)
        if steps == 0:
            return
        done = np.zeros(steps, dtype=bool)
        chunk = TransitionChunk(
            actor_id=self.settings.actor_id,
            incarnation=self.incarnation,
            seq=self.seq,
            policy_version=min(slot.versions),
            obs={k: np.stack([o[k] for o in slot.obs]) for k in slot.obs[0]},
            action=np.stack(slot.actions).astype(np.float32),
            reward=np.asarray(slot.rewards, dtype=np.float32),
            terminated=np.concatenate([done[:-1], [terminated]]),
            truncated=np.concatenate([done[:-1], [truncated]]),
            episodes=[summary] if summary is not None else [],
            binary=tuple(k for k in BINARY_OBS if k in slot.obs[0]),
        )
        self.counters.chunks_dropped += self.outbox.add(chunk.encode())
        self.seq += 1
        self.counters.chunks_made += 1

    def _finish_completed(self) -> None:
        """Collect the env steps that have completed, without launching new ones."""
        for slot in self.slots:
            if slot.pending is not None and slot.pending.done():
                self._finish_step(slot)

    def _flush_partial(self) -> None:
        """Send what the envs hold so far (a chunk may end anywhere inside an episode)."""
        for slot in self.slots:
            if slot.pending is None and slot.actions:
                self._emit(slot, terminated=False, truncated=False, summary=None)
                slot.start_segment(slot.obs[-1])

    def _send(self) -> None:
        self.counters.chunks_sent += self.outbox.send()

    DRAINED_REPEAT_S = 5.0
    """How long a drained actor keeps repeating its report while the learner is alive and has not
    answered ``received``: well under the 10 s that ``services.up`` and compose grant a stopping
    service (closing the session and the interpreter take 1-2 s more), so that an actor whose learner
    is in a long phase (``bev`` on a CPU) still exits by itself."""

    def _drain(self) -> None:
        """Finish the steps in flight, flush every chunk, tell the learner what was sent."""
        for slot in self.slots:
            if slot.pending is not None:
                try:
                    slot.pending.result(timeout=60)
                    self._finish_step(slot, next_episode=False)
                except Exception:  # an env that failed while stopping: its partial chunk is lost
                    slot.pending = None
        if self.stop.is_set():
            return
        self._flush_partial()
        self.counters.chunks_sent += self.outbox.flush(timeout_s=30.0)
        report = (
            ControlMessage(
                command="drained",
                actor_id=self.settings.actor_id,
                sent={self.incarnation: self.seq},
                dropped=self.counters.chunks_dropped + len(self.outbox),
            )
            .model_dump_json()
            .encode()
        )
        # Repeated until the learner answers `received` or has gone (it leaves once every actor has
        # reported), at most DRAINED_REPEAT_S: a single put just before this process closes its
        # session can be lost.
        until = time.monotonic() + self.DRAINED_REPEAT_S
        while True:
            self.bus.put(drained_key(self.settings.actor_id), report)
            if time.monotonic() >= until or not self.bus.alive("learner"):
                break
            if self._wait_for_receipt(0.5):
                break

    def _wait_for_receipt(self, timeout_s: float) -> bool:
        """Whether the learner's ``received`` came (or a stop) within ``timeout_s``; polled in short
        waits, so that a second signal ends the repeats at once as well."""
        deadline = time.monotonic() + timeout_s
        while not self.stop.is_set():
            if self._report_received.wait(min(0.05, max(0.0, deadline - time.monotonic()))):
                return True
            if time.monotonic() >= deadline:
                return False
        return True

    def _publish_stats(self) -> None:
        c = self.counters
        stats = {
            "actor_id": self.settings.actor_id,
            "incarnation": self.incarnation,
            "steps": c.steps,
            "episodes": c.episodes,
            "episodes_by_kind": c.episodes_by_kind,
            "edits": c.edits,
            "fallback_reasons": c.fallback_reasons,
            "chunks_made": c.chunks_made,
            "chunks_sent": c.chunks_sent,
            "chunks_dropped": c.chunks_dropped,
            "env_errors": c.env_errors,
            "buffered": len(self.outbox),
            "paused_s": round(c.paused_s, 3),
            "policy_version": self.header.version if self.header is not None else None,
        }
        self.bus.put(stats_key("actor", self.settings.actor_id), json.dumps(stats).encode(), best_effort=True)


def run_actor(
    settings: ActorSettings,
    bus: Bus,
    stop: threading.Event | None = None,
    draining: threading.Event | None = None,
) -> ActorCounters:
    """Build the actor on ``bus`` and run it to the end (drain or stop)."""
    return Actor(settings, bus, stop=stop, draining=draining).run()
