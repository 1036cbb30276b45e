"""The scheduler's adaptive parts over a real Zenoh router: two actors report into one bandit, the
adaptive ratio moves by a ``ratio`` message on ``vilta/control``, and ``RESUME`` restores the state."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

from actors.config import ActorSettings
from actors.runner import Actor
from editor_service.backends import make_backend
from proto.bus import Bus, open_bus
from proto.chunks import ControlMessage
from proto.episode import EpisodeSpec
from proto.keys import CONTROL, SCHEDULE, outcomes_key
from proto.threats import EncounterOutcome, EpisodeOutcome
from services.scheduler import Schedule, SchedulerService, SchedulerSettings
from services.serial import LocalEditSource
from tests.proto.test_bus import router_endpoint, wait_for

__all__ = ["router_endpoint"]  # the fixture: a real Zenoh router on a free loopback port


def settings(state: Path, **more) -> SchedulerSettings:
    chosen = {"RATIO": 1, "SEED": 0, "SCHEDULER_STATE": str(state), "LEARNED_THREATS": True} | more
    return SchedulerSettings(**chosen)


def ask(bus: Bus, actor_id: str) -> EpisodeSpec | None:
    """The scheduler's next episode; None while no scheduler is served yet (zero replies)."""
    replies = bus.query(SCHEDULE, json.dumps({"actor_id": actor_id}).encode(), 10.0)
    return EpisodeSpec.model_validate_json(replies[0].payload) if replies else None


def test_two_real_actors_report_into_one_bandit_and_resume_restores_it(
    router_endpoint: str, tmp_path: Path
) -> None:
    config = tmp_path / "short.yaml"
    config.write_text("env:\n  duration: 12.0\n  vehicles_count: 12\n")
    state = tmp_path / "scheduler.json"
    scheduler_bus = open_bus(connect=[router_endpoint])
    service = SchedulerService(scheduler_bus, Schedule(settings(state))).start()
    stop = threading.Event()
    buses, threads = [], []
    with LocalEditSource(make_backend("scripted")) as editor:
        for actor_id in ("a0", "a1"):
            bus = open_bus(connect=[router_endpoint])
            actor = Actor(
                ActorSettings(actor_id=actor_id, config=str(config), envs_per_actor=1, chunk_steps=64),
                bus,
                edit_source=editor,
                stop=stop,
            )
            buses.append(bus)
            threads.append(threading.Thread(target=actor.run, daemon=True))
            threads[-1].start()

        def shared() -> bool:
            adaptive = service.schedule.stats()["adaptive"]
            by_actor = adaptive["reported_by_actor"]
            return min(by_actor.get("a0", 0), by_actor.get("a1", 0)) >= 2 and adaptive["threat_updates"] >= 2

        assert wait_for(shared, timeout_s=300.0), service.schedule.stats()
        stop.set()
        for thread in threads:
            thread.join(60)
    service.close()
    before = service.schedule.state_dict()
    stats = service.schedule.stats()["adaptive"]
    assert before["bandit"]["updates"] == stats["threat_updates"] >= 2
    assert stats["reported_episodes"] == sum(stats["reported_by_actor"].values())
    assert json.loads(state.read_text()) == before  # written after every report

    resumed = Schedule(settings(state, RESUME=str(tmp_path)))
    assert resumed.state_dict() == before
    assert resumed.bandit.probabilities() == service.schedule.bandit.probabilities()
    fresh = Schedule(settings(state))  # the same file, but not resumed: a new run starts uniform
    assert fresh.bandit.updates == 0
    for bus in [*buses, scheduler_bus]:
        bus.close()


def test_outcomes_from_two_actors_move_the_ratio_by_a_control_message_and_the_threats_by_their_failures(
    router_endpoint: str, tmp_path: Path
) -> None:
    state = tmp_path / "scheduler.json"
    chosen = settings(
        state, RATIO=8, ADAPTIVE_RATIO=True, RATIO_WINDOW=6, RATIO_MIN_CHALLENGING=3, RATIO_DECIDE_EVERY=3
    )
    scheduler_bus, a0, a1, operator = (open_bus(connect=[router_endpoint]) for _ in range(4))
    service = SchedulerService(scheduler_bus, Schedule(chosen)).start()
    ratios: list[int] = []
    operator.subscribe(
        CONTROL,
        lambda _k, payload: (
            ratios.append(m.ratio)
            if (m := ControlMessage.parse(payload)) is not None and m.command == "ratio"
            else None
        ),
    )
    assert wait_for(lambda: (spec := ask(a0, "a0")) is not None and spec.report_outcome, timeout_s=10.0)
    time.sleep(0.5)  # let the scheduler's subscription on vilta/outcomes/* reach the router
    brake = EncounterOutcome(
        relative_mode="same_ahead",
        maneuver="sudden_brake",
        requested=True,
        crashed=True,
        near_miss=True,
        avoidable=True,
        min_gap_m=0.0,
    )
    for k in range(24):  # normal driving holds, every challenging episode crashes at a sudden brake
        bus, actor_id = (a0, "a0") if k % 2 else (a1, "a1")
        challenging = k % 3 == 2
        outcome = EpisodeOutcome(
            actor_id=actor_id,
            episode_id=f"e{k}",
            kind="challenging" if challenging else "normal",
            route_completion=0.9,
            collided=challenging,
            encounters=[brake] if challenging else [],
        )
        bus.put(outcomes_key(actor_id), outcome.model_dump_json().encode())
    assert wait_for(lambda: service.schedule.stats()["adaptive"]["reported_episodes"] == 24, timeout_s=20.0)
    assert wait_for(lambda: service.schedule.ratio < 8, timeout_s=10.0)
    assert ratios and ratios[-1] == service.schedule.ratio  # the one mechanism: a ratio message
    assert service.schedule.stats()["adaptive"]["reported_by_actor"] == {"a0": 12, "a1": 12}
    weights = service.schedule.stats()["adaptive"]["threat_weights"]
    assert weights["same_ahead.sudden_brake"] == max(weights.values()) > 0.5
    assert min(weights.values()) >= 0.05
    # an unreadable report is logged and ignored; the scheduler keeps serving
    a0.put(outcomes_key("a0"), b"{not json")
    assert ask(a0, "a0") is not None
    service.close()
    resumed = Schedule(chosen.model_copy(update={"resume": str(tmp_path)}))
    assert resumed.ratio == service.schedule.ratio and resumed.controller.state_dict() == (
        service.schedule.controller.state_dict()
    )
    for bus in (scheduler_bus, a0, a1, operator):
        bus.close()


def test_with_both_parts_off_the_episodes_are_todays(tmp_path: Path) -> None:
    plain = Schedule(SchedulerSettings(RATIO=2, SEED=3, SCHEDULER_STATE=str(tmp_path / "s.json")))
    specs = [plain.next("a") for _ in range(9)]
    assert all(s.threats is None and not s.report_outcome for s in specs)
    assert "adaptive" not in plain.stats() and not (tmp_path / "s.json").exists()
    threats = Schedule(SchedulerSettings(RATIO=2, SEED=3, LEARNED_THREATS=True))
    drawn = [threats.next("a") for _ in range(9)]
    # the bandit draws on a stream of its own: the episodes themselves stay as they were
    assert [s.model_copy(update={"threats": None, "report_outcome": False}) for s in drawn] == specs
    assert all((s.threats is not None) == (s.kind == "challenging") for s in drawn)
