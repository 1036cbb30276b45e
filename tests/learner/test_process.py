"""The learner process over a MemoryBus with a fake actor: trains, broadcasts, drains, resumes."""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path

from learner.process import LearnerProcess
from proto.bus import MemoryBus
from proto.chunks import ControlMessage, TransitionChunk
from proto.keys import CONTROL, POLICY, drained_key, transitions_key
from proto.policy import decode_weights
from proto.runconfig import RunConfig
from proto.source import source_commit
from tests.learner.conftest import small_settings


class FakeActor:
    """Sends recorded chunks while the learner is alive, paced like a real actor; answers `drain`."""

    def __init__(
        self, bus: MemoryBus, chunks: list[TransitionChunk], incarnation: str, lose: int | None = None
    ) -> None:
        self.bus, self.chunks, self.incarnation = bus, chunks, incarnation
        self.lose = lose  # this sequence number is "sent" but never arrives (lost in transit)
        self.versions: list[int] = []
        self.header = None
        self.drain = threading.Event()
        self.sent = 0
        self.subs = [bus.subscribe(POLICY, self._on_policy), bus.subscribe(CONTROL, self._on_control)]
        self.token = bus.declare_alive("actor", "0")
        self.steps_since_version = 0

    def _on_policy(self, _key: str, payload: bytes) -> None:
        header, _ = decode_weights(payload)
        if not self.versions or header.version != self.versions[-1]:
            self.steps_since_version = 0
        self.versions.append(header.version)
        self.header = header

    def _on_control(self, _key: str, payload: bytes) -> None:
        if ControlMessage.model_validate_json(payload).command == "drain":
            self.drain.set()

    def run(self) -> None:
        i = 0
        while not self.drain.is_set():
            header = self.header
            if header is None or not self.bus.alive("learner"):
                self.drain.wait(0.01)
                continue
            if header.learning and self.steps_since_version > header.max_policy_lag * header.train_every:
                self.drain.wait(0.005)  # the learner is behind: pause
                continue
            chunk = dataclasses.replace(
                self.chunks[i % len(self.chunks)],
                seq=self.sent,
                incarnation=self.incarnation,
                policy_version=header.version,
            )
            if self.sent != self.lose:
                self.bus.put(transitions_key("0"), chunk.encode())
            self.drain.wait(0.002)  # ~an env's pace, not a flood
            self.sent += 1
            self.steps_since_version += chunk.steps
            i += 1
        message = ControlMessage(command="drained", actor_id="0", sent={self.incarnation: self.sent})
        self.bus.put(drained_key("0"), message.model_dump_json().encode())
        self.token.close()
        for sub in self.subs:
            sub.close()


def _run(
    bus: MemoryBus,
    chunks: list[TransitionChunk],
    incarnation: str,
    lose: int | None = None,
    **settings: object,
) -> tuple[int, FakeActor]:
    actor = FakeActor(bus, chunks, incarnation, lose)
    thread = threading.Thread(target=actor.run, daemon=True)
    thread.start()
    process = LearnerProcess(small_settings(**settings), RunConfig(), bus)
    rc = process.run()
    thread.join(timeout=10)
    assert not thread.is_alive()
    return rc, actor


def test_process_trains_broadcasts_drains_and_resumes(
    vector_chunks: list[TransitionChunk], tmp_path: Path
) -> None:
    common = {"runs_dir": str(tmp_path), "log_every_s": 0.2, "checkpoint_every": 32, "drain_grace_s": 10.0}
    bus = MemoryBus()
    messages: list[ControlMessage] = []
    bus.subscribe(CONTROL, lambda _k, payload: messages.append(ControlMessage.model_validate_json(payload)))
    rc, actor = _run(bus, vector_chunks, "inc-1", steps=300, run_id="t1", **common)
    assert rc == 0
    commands = [m.command for m in messages]
    assert commands[0] == "drain" and commands[-1] == "stop"  # a finished run tells every service to exit
    # the actor's report is answered, so it need not repeat it until the learner has gone
    receipts = [(m.actor_id, m.sent) for m in messages if m.command == "received"]
    assert receipts == [("0", {"inc-1": actor.sent})]
    run = tmp_path / "t1"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env_steps"] >= 300 and summary["updates"] > 0 and summary["versions"] > 0
    assert summary["lost_chunks"] == 0 and summary["chunks"] == actor.sent
    assert summary["stop_reason"] == "finished"
    assert max(actor.versions) > 0  # the actor acted with a broadcast policy version
    config = json.loads((run / "config.json").read_text())
    assert config["policy_spec"]["obs_type"] == "vector" and config["settings"]["steps"] == 300
    assert config["commit"] == source_commit()  # the source that trained it, recorded at the start
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert (rows and "loss_qvalue" in rows[-1]) or any("loss_qvalue" in r for r in rows)
    assert (run / "checkpoints" / "latest.pt").is_file() and any((run / "tb").iterdir())
    # RESUME continues the counters and the replay with a larger budget
    rc, actor2 = _run(bus, vector_chunks, "inc-2", steps=500, resume=str(run), **common)
    assert rc == 0
    resumed = json.loads((run / "summary.json").read_text())
    assert resumed["resumed"] and resumed["env_steps"] >= 500 and resumed["updates"] > summary["updates"]
    assert resumed["lost_chunks"] == 0 and resumed["chunks"] == summary["chunks"] + actor2.sent
    bus.close()


def test_a_chunk_lost_in_transit_is_counted_not_waited_for(
    vector_chunks: list[TransitionChunk], tmp_path: Path
) -> None:
    common = {"runs_dir": str(tmp_path), "log_every_s": 0.2, "drain_grace_s": 120.0}
    rc, actor = _run(MemoryBus(), vector_chunks, "inc-1", lose=3, steps=300, run_id="lossy", **common)
    summary = json.loads((tmp_path / "lossy" / "summary.json").read_text())
    assert rc == 0 and summary["stop_reason"] == "finished"  # not "drain incomplete" after the grace
    assert summary["lost_chunks"] == 1 and summary["chunks"] == actor.sent - 1


def test_a_stop_in_the_middle_of_a_long_phase_checkpoints_without_finishing_it(
    vector_chunks: list[TransitionChunk], tmp_path: Path
) -> None:
    """Ctrl-C during a phase (a bev phase on a CPU takes minutes, past the launcher's 10 s grace):
    the phase ends with the update in hand, and the run still writes its checkpoint and summary."""
    phase = 50_000  # one phase of 50,000 updates: minutes on any CPU
    settings = small_settings(
        runs_dir=str(tmp_path), run_id="long-phase", gradient_steps=phase, train_every=16, log_every_s=0.2
    )
    bus = MemoryBus()
    actor = FakeActor(bus, vector_chunks, "inc-1")
    threading.Thread(target=actor.run, daemon=True).start()
    process = LearnerProcess(settings, RunConfig(), bus)

    def stop_once_training() -> None:
        while getattr(process, "learner", None) is None or process.learner.counters.updates < 10:
            threading.Event().wait(0.01)
        process.stop_reason = "SIGINT"
        process.stop.set()  # what the signal handler does

    threading.Thread(target=stop_once_training, daemon=True).start()
    assert process.run() == 0
    actor.drain.set()
    summary = json.loads((tmp_path / "long-phase" / "summary.json").read_text())
    assert summary["stop_reason"] == "SIGINT" and 10 <= summary["updates"] < phase
    assert (tmp_path / "long-phase" / "checkpoints" / "latest.pt").is_file()
    bus.close()
