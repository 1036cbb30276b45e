"""The actor process loop over an in-memory bus: episodes, weights, chunks, edits, drain, buffering."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from actors.config import ActorSettings
from actors.runner import Actor
from editor_service.backends import make_backend
from proto.bus import MemoryBus
from proto.chunks import ControlMessage, TransitionChunk
from proto.keys import CONTROL, DRAINED_ALL, POLICY, TRANSITIONS_ALL, drained_key
from proto.policy import PolicyNet, WeightsHeader, encode_weights
from services.scheduler import Schedule, SchedulerService, SchedulerSettings
from services.serial import LocalEditSource, serve_edits


@pytest.fixture
def short_config(tmp_path: Path) -> str:
    path = tmp_path / "short.yaml"
    path.write_text("env:\n  duration: 12.0\n  vehicles_count: 12\n")
    return str(path)


class FakeLearner:
    """Just enough learner: alive, collects chunks and the drained report (on its own key), and
    leaves at the first report, as the real one does once every actor has reported."""

    def __init__(self, bus: MemoryBus) -> None:
        self.bus = bus
        self.chunks: list[TransitionChunk] = []
        self.drained: list[ControlMessage] = []
        self.token = bus.declare_alive("learner", "test")
        bus.subscribe(
            TRANSITIONS_ALL, lambda key, payload: self.chunks.append(TransitionChunk.decode(payload))
        )
        bus.subscribe(DRAINED_ALL, self._drained)

    def _drained(self, key: str, payload: bytes) -> None:
        message = ControlMessage.model_validate_json(payload)
        assert key == drained_key(message.actor_id) and message.command == "drained"
        self.drained.append(message)
        self.token.close()

    def broadcast(self, spec, version: int, learning: bool) -> None:
        header = WeightsHeader(version=version, learning=learning, layout_hash=spec.layout_hash, spec=spec)
        self.bus.put(POLICY, encode_weights(PolicyNet(spec), header))


def start_actor(bus: MemoryBus, config: str, **settings) -> tuple[Actor, threading.Thread, dict]:
    actor = Actor(ActorSettings(actor_id="a0", config=config, chunk_steps=16, **settings), bus)
    result: dict = {}
    thread = threading.Thread(target=lambda: result.setdefault("counters", actor.run()), daemon=True)
    thread.start()
    return actor, thread, result


def wait_for(condition, timeout_s: float = 120.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not condition():
        time.sleep(0.02)
    return condition()


def test_actor_streams_contiguous_chunks_with_versions_and_drains(short_config: str) -> None:
    bus = MemoryBus()
    scheduler = SchedulerService(bus, Schedule(SchedulerSettings(RATIO=1, SEED=3))).start()
    with LocalEditSource(make_backend("scripted")) as editor:
        serve_edits(bus, editor)
        learner = FakeLearner(bus)
        actor, thread, result = start_actor(bus, short_config)
        assert wait_for(lambda: len(learner.chunks) >= 4)
        learner.broadcast(actor.policy.spec, version=1, learning=True)
        assert wait_for(lambda: any(c.policy_version == 1 for c in learner.chunks))
        assert wait_for(lambda: sum(len(c.episodes) for c in learner.chunks) >= 3)
        bus.put(CONTROL, ControlMessage(command="drain").model_dump_json().encode())
        thread.join(120)
    assert not thread.is_alive()
    scheduler.close()
    drained = learner.drained[0]
    assert all(d == drained for d in learner.drained)  # repeated until the learner left, never changed
    assert drained.sent == {actor.incarnation: len(learner.chunks)}  # every chunk made was delivered
    assert [c.seq for c in learner.chunks] == list(range(len(learner.chunks)))
    for chunk in learner.chunks:
        assert chunk.obs["vector"].shape[0] == chunk.steps + 1 <= 17
        assert chunk.action.shape == (chunk.steps, 2) and np.all(np.abs(chunk.action) <= 1)
        assert not (chunk.terminated[:-1].any() or chunk.truncated[:-1].any())
    episodes = [e for c in learner.chunks for e in c.episodes]
    assert {e.kind for e in episodes} <= {"normal", "challenging"}
    # each finished episode ends its chunk, and its steps add up over that episode's chunks
    ends = [c for c in learner.chunks if c.episodes]
    assert all(c.terminated[-1] or c.truncated[-1] for c in ends)
    assert result["counters"].episodes == len(episodes)


def test_without_a_learner_chunks_are_held_then_the_oldest_dropped(short_config: str) -> None:
    bus = MemoryBus()
    scheduler = SchedulerService(bus, Schedule(SchedulerSettings(RATIO=0, SEED=1))).start()
    actor, thread, _ = start_actor(bus, short_config, max_buffered_chunks=3)
    assert wait_for(lambda: actor.counters.chunks_dropped >= 2)
    assert actor.counters.chunks_sent == 0 and len(actor.outbox) == 3
    learner = FakeLearner(bus)  # the learner comes: what is held goes out
    assert wait_for(lambda: len(learner.chunks) >= 3)
    seqs = [c.seq for c in learner.chunks[:3]]
    assert seqs == sorted(seqs) and seqs[0] >= 2  # the oldest went; the learner will see the gap
    actor.stop.set()
    thread.join(60)
    scheduler.close()


def test_actor_waits_for_the_scheduler_and_says_so(short_config: str, caplog) -> None:
    caplog.set_level(logging.INFO, logger="actors.runner")
    bus = MemoryBus()
    actor, thread, _ = start_actor(bus, short_config)
    assert wait_for(lambda: "waiting for episodes (no scheduler on vilta/schedule)" in caplog.text, 30)
    actor.stop.set()
    thread.join(30)
    assert not thread.is_alive()


def test_the_actor_pauses_when_its_data_runs_ahead_of_training(short_config: str) -> None:
    bus = MemoryBus()
    actor = Actor(ActorSettings(actor_id="a0", config=short_config, envs_per_actor=1), bus)
    spec = actor.policy.spec
    stream = f"a0/{actor.incarnation}"

    def header(**kw) -> WeightsHeader:
        base = dict(version=3, learning=True, layout_hash=spec.layout_hash, spec=spec, max_policy_lag=4)
        return WeightsHeader(**(base | kw))

    actor.bus.declare_alive("actor", "a0")
    actor.header = header(env_steps=1000, trained_steps=1000, stream_steps={stream: 900})
    actor.counters.steps = 900 + 300  # 300 steps the learner has not seen: more than 4 phases of 64
    assert not actor._lagging()  # but no learner is alive: nobody to wait for
    learner = bus.declare_alive("learner", "run")
    assert actor._lagging()
    actor.counters.steps = 900 + 100  # within 4 phases
    assert not actor._lagging()
    bus.declare_alive("actor", "a1")  # another actor: it makes as much again
    actor.counters.steps = 900 + 150
    assert actor._lagging()
    actor.header = header(env_steps=1000, trained_steps=1000, stream_steps={stream: 900}, learning=False)
    assert not actor._lagging()  # before learning starts the actors run free
    learner.close()
    for slot in actor.slots:
        slot.env.close()


def test_a_paused_actor_sends_every_step_it_made_even_those_in_flight(short_config: str) -> None:
    """The pause waits for the learner to train on this actor's data, so all of it must go out,
    including the partial chunk of an env whose step was still running when the pause began: held
    back, it would leave the learner short of a phase and the actor paused for good."""
    bus = MemoryBus()
    scheduler = SchedulerService(bus, Schedule(SchedulerSettings(RATIO=0, SEED=4))).start()
    learner = FakeLearner(bus)
    actor = Actor(ActorSettings(actor_id="a0", config=short_config, chunk_steps=64, envs_per_actor=2), bus)
    slow = actor.slots[1].env
    real_step = slow.step

    def slow_step(action):  # the other env makes ~50 steps in the time of one of these
        time.sleep(0.3)
        return real_step(action)

    slow.step = slow_step
    spec = actor.policy.spec
    # Learning, nothing of this actor's ingested or trained on yet: it pauses past one phase of 64.
    actor.header = WeightsHeader(
        version=1, learning=True, layout_hash=spec.layout_hash, spec=spec, max_policy_lag=1, train_every=64
    )
    thread = threading.Thread(target=actor.run, daemon=True)
    thread.start()
    assert wait_for(lambda: actor.counters.paused_s > 1.0, 60)
    assert wait_for(lambda: sum(c.steps for c in learner.chunks) == actor.counters.steps, 5), (
        f"paused with {actor.counters.steps - sum(c.steps for c in learner.chunks)} steps unsent"
    )
    assert all(slot.pending is None and not slot.actions for slot in actor.slots)
    actor.stop.set()
    thread.join(60)
    scheduler.close()


def test_an_env_that_raises_costs_its_episode_not_the_actor(short_config: str) -> None:
    bus = MemoryBus()
    scheduler = SchedulerService(bus, Schedule(SchedulerSettings(RATIO=0, SEED=2))).start()
    learner = FakeLearner(bus)
    actor = Actor(ActorSettings(actor_id="a0", config=short_config, chunk_steps=16), bus)
    env = actor.slots[0].env
    real_step, calls = env.step, {"n": 0}

    def flaky_step(action):
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("simulated simulator bug")
        return real_step(action)

    env.step = flaky_step
    thread = threading.Thread(target=actor.run, daemon=True)
    thread.start()
    assert wait_for(lambda: sum(c.steps for c in learner.chunks) >= 120)
    actor.stop.set()
    thread.join(60)
    scheduler.close()
    assert actor.counters.env_errors == 1
    cut = next(c for c in learner.chunks if c.truncated[-1] and not c.episodes)
    assert cut.steps == 4  # the four steps before the failure, cut as truncated


class StayingLearner(FakeLearner):
    """A learner that goes on after the report (an actor scaled down, a stop in compose's order).
    To the first report it answers only with receipts meant for others (another actor, an older
    incarnation); to the second, with the right one where ``answer`` says."""

    def __init__(self, bus: MemoryBus, answer: bool) -> None:
        super().__init__(bus)
        self.answer = answer

    def _drained(self, key: str, payload: bytes) -> None:
        message = ControlMessage.model_validate_json(payload)
        self.drained.append(message)
        if len(self.drained) == 1:
            for actor_id, sent in (("other", message.sent), (message.actor_id, {"old-incarnation": 1})):
                wrong = ControlMessage(command="received", actor_id=actor_id, sent=sent)
                self.bus.put(CONTROL, wrong.model_dump_json().encode())  # not ours: ignored
        elif self.answer:
            receipt = ControlMessage(command="received", actor_id=message.actor_id, sent=message.sent)
            self.bus.put(CONTROL, receipt.model_dump_json().encode())


@pytest.mark.parametrize("answer", [True, False])
def test_a_drained_actor_repeats_its_report_until_the_learner_answers(
    short_config: str, answer: bool
) -> None:
    bus = MemoryBus()
    scheduler = SchedulerService(bus, Schedule(SchedulerSettings(RATIO=0, SEED=5))).start()
    learner = StayingLearner(bus, answer)
    actor, thread, _ = start_actor(bus, short_config)
    actor.DRAINED_REPEAT_S = 2.0  # without an answer: repeats every 0.5 s for this long
    assert wait_for(lambda: len(learner.chunks) >= 2)
    actor.draining.set()
    thread.join(120)
    assert not thread.is_alive()
    scheduler.close()
    assert bus.alive("learner")  # it never left: only the receipt (or the bound) ended the repeats
    assert all(d == learner.drained[0] for d in learner.drained)
    if answer:
        assert len(learner.drained) == 2  # the wrong receipts changed nothing; the right one ended it
    else:
        assert len(learner.drained) >= 3  # repeated every 0.5 s until DRAINED_REPEAT_S


def test_a_signalled_actor_drains_first_and_stops_on_a_second_signal(short_config: str) -> None:
    """``docker service scale`` down sends SIGTERM: the actor announces every chunk it sent."""
    from actors.__main__ import drain_then_stop

    draining, stop = threading.Event(), threading.Event()
    on_signal = drain_then_stop(draining, stop)
    on_signal()
    assert draining.is_set() and not stop.is_set()
    on_signal()
    assert stop.is_set()

    bus = MemoryBus()
    scheduler = SchedulerService(bus, Schedule(SchedulerSettings(RATIO=0, SEED=4))).start()
    learner = FakeLearner(bus)
    draining = threading.Event()
    actor = Actor(ActorSettings(actor_id="a0", config=short_config, chunk_steps=16), bus, draining=draining)
    thread = threading.Thread(target=actor.run, daemon=True)
    thread.start()
    assert wait_for(lambda: len(learner.chunks) >= 3)
    drain_then_stop(draining, threading.Event())()  # the first SIGTERM
    thread.join(120)
    assert not thread.is_alive()
    scheduler.close()
    assert learner.drained and learner.drained[0].sent == {actor.incarnation: len(learner.chunks)}
    assert sum(c.steps for c in learner.chunks) == actor.counters.steps  # the partial chunk went out
