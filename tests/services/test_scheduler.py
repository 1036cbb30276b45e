"""The scheduler: the ratio rule, reproducibility from the seed, the control message, bad queries."""

from __future__ import annotations

import json

import pytest

from proto.bus import MemoryBus
from proto.chunks import ControlMessage
from proto.episode import EpisodeSpec
from proto.keys import CONTROL, SCHEDULE
from services.scheduler import Schedule, SchedulerService, SchedulerSettings


@pytest.mark.parametrize("ratio", [0, 1, 2, 8, 16])
def test_one_challenging_episode_per_ratio_normal_ones(ratio: int) -> None:
    schedule = Schedule(SchedulerSettings(RATIO=ratio, SEED=0))
    kinds = [schedule.next("a").kind for _ in range(3 * (ratio + 1))]
    expected = ["challenging" if ratio and k % (ratio + 1) == ratio else "normal" for k in range(len(kinds))]
    assert kinds == expected
    stats = schedule.stats()
    assert stats["challenging"] == (3 if ratio else 0)
    assert stats["challenging_share"] == pytest.approx(stats["target_share"])


def test_the_sequence_is_reproducible_from_the_seed_whoever_asks() -> None:
    a = Schedule(SchedulerSettings(RATIO=2, SEED=5))
    b = Schedule(SchedulerSettings(RATIO=2, SEED=5))
    first = [a.next("actor-0") for _ in range(6)]
    second = [b.next(f"actor-{k % 3}") for k in range(6)]
    assert first == second
    other = Schedule(SchedulerSettings(RATIO=2, SEED=6)).next("x")
    assert other != first[0]


def test_unknown_map_is_refused_with_the_known_ones() -> None:
    with pytest.raises(ValueError, match="known: town-a"):
        SchedulerSettings(MAPS="town-z")


def test_settings_take_the_named_config_where_the_environment_is_silent(tmp_path, monkeypatch) -> None:
    config = tmp_path / "four.yaml"
    config.write_text("scheduler:\n  ratio: 4\n  maps: [town-b]\n")
    monkeypatch.setenv("CONFIG", str(config))
    monkeypatch.delenv("RATIO", raising=False)
    settings = SchedulerSettings.load()
    assert (settings.ratio, settings.maps) == (4, ["town-b"])
    monkeypatch.setenv("RATIO", "2")  # set explicitly: the environment wins
    assert SchedulerSettings.load().ratio == 2


def test_service_answers_queries_follows_ratio_changes_and_refuses_bad_payloads() -> None:
    bus = MemoryBus()
    service = SchedulerService(bus, Schedule(SchedulerSettings(RATIO=1, SEED=0))).start()
    ask = json.dumps({"actor_id": "7"}).encode()
    [reply] = bus.query(SCHEDULE, ask, 5.0)
    assert reply.ok and EpisodeSpec.model_validate_json(reply.payload).kind == "normal"
    bus.put(CONTROL, ControlMessage(command="ratio", ratio=0).model_dump_json().encode())
    kinds = [EpisodeSpec.model_validate_json(bus.query(SCHEDULE, ask, 5.0)[0].payload).kind for _ in range(4)]
    assert kinds == ["normal"] * 4
    [bad] = bus.query(SCHEDULE, b"\xff not json", 5.0)
    assert not bad.ok and b"must be JSON" in bad.payload
    assert service.schedule.stats()["by_actor"] == {"7": 5}
    bus.put(CONTROL, ControlMessage(command="stop").model_dump_json().encode())
    assert service.stopped.is_set()
    service.close()
    assert bus.query(SCHEDULE, ask, 5.0) == []


def test_route_bounds_come_from_the_env_config_the_actors_use() -> None:
    """One source of truth: the scheduler's episodes follow the run's env route bounds."""
    from actors.route import Route
    from actors.town.world import network_of

    schedule = Schedule(
        SchedulerSettings(RATIO=0, SEED=0), env_config={"min_route_m": 300.0, "max_route_m": 350.0}
    )
    network = network_of("town-a", "fast")
    for _ in range(5):
        spec = schedule.next("x")
        length = Route(network, tuple(spec.start), spec.start_s, tuple(spec.destination)).length
        assert 300.0 <= length <= 350.0


def test_training_episodes_start_in_motion_on_the_routes_they_would_have_from_rest() -> None:
    """Exploring starts: a drawn start speed, drawn last, so route and traffic are unchanged."""
    import gymnasium

    import actors  # noqa: F401 - registers the env

    moving = [Schedule(SchedulerSettings(RATIO=0, SEED=3)).episode(k) for k in range(20)]
    resting = [
        Schedule(SchedulerSettings(RATIO=0, SEED=3, START_SPEED_MAX_KMH=0)).episode(k) for k in range(20)
    ]
    speeds = [e.start_speed_kmh for e in moving]
    assert all(0.0 <= v <= 25.0 for v in speeds) and len(set(speeds)) == 20
    assert all(e.start_speed_kmh == 0.0 for e in resting)
    assert [e.model_copy(update={"start_speed_kmh": 0.0}) for e in moving] == resting
    env = gymnasium.make("vilta/Town-v0", config={"map": "town-a"}, disable_env_checker=True)
    env.reset(seed=0, options={"episode": moving[0]})
    assert env.unwrapped.vehicle.speed == pytest.approx(speeds[0] / 3.6)
