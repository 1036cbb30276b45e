"""Evaluation: metrics against hand-computed episodes, fixed routes, reproducibility, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from proto.policy import PolicyNet, PolicySpec, WeightsHeader, encode_weights
from services.evaluate import eval_episodes, evaluate, load_model, tasks_for, write_results
from services.metrics_table import (
    MIN_KM,
    PAPER_METRICS,
    EpisodeResult,
    ablation_markdown,
    cell_metrics,
    markdown,
    table,
)


def result(**kw) -> EpisodeResult:
    base = dict(
        model="m",
        seed_run="r0",
        map="town-a",
        traffic="normal",
        index=0,
        route_completion=1.0,
        distance_m=1000.0,
        collided=False,
        collision_speed_kmh=0.0,
        avg_speed_kmh=20.0,
    )
    return EpisodeResult(**(base | kw))


def test_cell_metrics_match_a_hand_computation() -> None:
    clean = result(route_completion=1.0, distance_m=500.0, avg_speed_kmh=24.0)
    crash = result(
        route_completion=0.25, distance_m=250.0, collided=True, collision_speed_kmh=18.0, avg_speed_kmh=12.0
    )
    m = cell_metrics([clean, crash])
    assert m["RC"] == pytest.approx(0.625)
    assert m["TD"] == pytest.approx(750.0)  # the paper's TD: the sum over the cell's episodes
    assert m["TD_per_episode"] == pytest.approx(375.0)
    assert m["CR"] == pytest.approx(0.5)
    assert m["CS"] == pytest.approx(9.0)  # (0 + 18) / 2: clean episodes count as 0 km/h
    assert m["AS"] == pytest.approx(18.0)
    assert m["CPM"] == pytest.approx((0 / 0.5 + 1 / 0.25) / 2)  # per-episode mean: 2 per km
    assert m["CPM_pooled"] == pytest.approx(1 / 0.75)
    early = result(distance_m=2.0, collided=True, collision_speed_kmh=5.0)  # a crash at the start
    assert cell_metrics([early])["CPM"] == pytest.approx(1 / MIN_KM)


def two_runs_two_maps() -> list[EpisodeResult]:
    """Normal traffic, runs r0 and r1 of model m, two episodes per map (hand-computed below)."""
    return [
        # r0 town-a: RC .75, TD 750, CR .5, CPM (0 + 1/.25)/2 = 2, CS 9, AS 18
        result(seed_run="r0", route_completion=1.0, distance_m=500.0, avg_speed_kmh=24.0),
        result(
            seed_run="r0",
            route_completion=0.5,
            distance_m=250.0,
            collided=True,
            collision_speed_kmh=18.0,
            avg_speed_kmh=12.0,
        ),
        # r0 town-b: RC .3, TD 400, CR .5, CPM (1/.1 + 0)/2 = 5, CS 5, AS 15
        result(
            seed_run="r0",
            map="town-b",
            route_completion=0.2,
            distance_m=100.0,
            collided=True,
            collision_speed_kmh=10.0,
            avg_speed_kmh=10.0,
        ),
        result(seed_run="r0", map="town-b", route_completion=0.4, distance_m=300.0, avg_speed_kmh=20.0),
        # r1 town-a: RC 1, TD 2000, CR 0, CPM 0, CS 0, AS 30
        result(seed_run="r1", route_completion=1.0, distance_m=1000.0, avg_speed_kmh=30.0),
        result(seed_run="r1", route_completion=1.0, distance_m=1000.0, avg_speed_kmh=30.0),
        # r1 town-b: RC .5, TD 1000, CR 0, CPM 0, CS 0, AS 20
        result(seed_run="r1", map="town-b", route_completion=0.6, distance_m=600.0, avg_speed_kmh=20.0),
        result(seed_run="r1", map="town-b", route_completion=0.4, distance_m=400.0, avg_speed_kmh=20.0),
    ]


def test_total_rows_sum_the_maps_as_the_paper_does() -> None:
    """The comparison table's Total is the sum of the towns (2.38 = .93 + .77 + .68), per run, then
    mean +- std."""
    rows = table(two_runs_two_maps())
    assert [(r.map, r.traffic) for r in rows] == [
        ("town-a", "normal"),
        ("town-b", "normal"),
        ("Total", "normal"),
    ]
    total = rows[-1]
    assert (total.runs, total.episodes) == (2, 8)
    # r0 Total: RC 1.05, TD 1150, CR 1.0, CPM 7, CS 14, AS 33; r1: RC 1.5, TD 3000, CR 0, CPM 0, CS 0, AS 50.
    expected_mean = {"RC": 1.275, "TD": 2075.0, "CR": 0.5, "CPM": 3.5, "CS": 7.0, "AS": 41.5}
    expected_std = {"RC": 0.225, "TD": 925.0, "CR": 0.5, "CPM": 3.5, "CS": 7.0, "AS": 8.5}
    for m in PAPER_METRICS:
        assert total.mean[m] == pytest.approx(expected_mean[m]), m
        assert total.std[m] == pytest.approx(expected_std[m]), m
    # Pooled columns pool the episodes of both maps: r0 RC (1 + .5 + .2 + .4)/4, r1 (1 + 1 + .6 + .4)/4.
    assert total.mean["RC_pooled"] == pytest.approx((0.525 + 0.75) / 2)
    assert total.mean["CR_pooled"] == pytest.approx((0.5 + 0.0) / 2)
    assert total.mean["TD_per_episode"] == pytest.approx((287.5 + 750.0) / 2)
    assert total.mean["CPM_pooled"] == pytest.approx((2 / 1.15 + 0.0) / 2)
    town_a = rows[0]
    assert town_a.mean["TD"] == pytest.approx((750.0 + 2000.0) / 2) and town_a.std["CR"] == pytest.approx(
        0.25
    )
    text = markdown(rows)
    total_line = next(line for line in text.splitlines() if line.startswith("| Total | Normal | m | 2 | 8 |"))
    assert "| 2075.0 ± 925.0 | 0.50 ± 0.50 | 3.50 ± 3.50 | 7.00 ± 7.00 | 41.50 ± 8.50 |" in total_line
    assert "RC 2.38 = .93 + .77 + .68" in text and "CPM_pooled" in text and "pooled (not the paper's)" in text
    ablation = ablation_markdown(rows, "town-a")
    assert "| N | m | 2 | 0.88 ± 0.12 | 0.25 ± 0.25 | 1.00 ± 1.00 |" in ablation


def test_a_total_needs_every_map_of_every_run() -> None:
    episodes = [e for e in two_runs_two_maps() if not (e.seed_run == "r1" and e.map == "town-b")]
    with pytest.raises(ValueError, match=r"run r1 .* evaluated on \['town-a'\].*needs all of them"):
        table(episodes)


def test_challenging_cells_count_encounters_and_flag_none() -> None:
    episodes = [
        result(traffic="challenging", edits_edited=2, edits_fallback=1),
        result(traffic="challenging", index=1),
        result(traffic="challenging", map="town-b"),
        result(traffic="challenging", map="town-b", index=1),
        result(map="town-a"),
        result(map="town-b"),
    ]
    rows = {(r.map, r.traffic): r for r in table(episodes)}
    a = rows["town-a", "challenging"].encounters
    assert (a.edited, a.fallback, a.engaged_episodes, a.episodes) == (2, 1, 1, 2)
    assert rows["town-b", "challenging"].encounters.total == 0
    assert rows["town-a", "normal"].encounters is None
    text = markdown(list(rows.values()))
    assert "| 2 / 1 | 1/2 |" in text
    assert "| 0 / 0 ⚠ no encounter | 0/2 |" in text
    assert text.count("⚠ no encounter") == 2  # the town-b row, and the definition under the table


def make_run(path: Path, obs: str = "vector", config_obs: str | None = None) -> Path:
    path.mkdir(parents=True)
    spec = PolicySpec(obs_type="vector", vector_dim=77)
    header = WeightsHeader(version=3, learning=True, layout_hash=spec.layout_hash, spec=spec)
    (path / "policy.bin").write_bytes(encode_weights(PolicyNet(spec), header))
    config = {"obs": config_obs or obs, "config": "vilta", "env": {"reward_beta": 0.0}}
    (path / "config.json").write_text(json.dumps(config))
    return path


def test_every_model_meets_the_same_episodes(tmp_path: Path) -> None:
    a, b = load_model(make_run(tmp_path / "a")), load_model(make_run(tmp_path / "b"))
    tasks = tasks_for([a, b], ["town-a", "town-b"], 2, None)
    by_model = {m.run: [t.spec for t in tasks if t.model.run == m.run] for m in (a, b)}
    assert by_model[a.run] == by_model[b.run] and len(by_model[a.run]) == 2 * 2 * 2
    assert eval_episodes("town-a", 3) == eval_episodes("town-a", 3)
    specs = [t.spec for t in tasks if t.model.run == a.run and t.index == 0 and t.spec.map == "town-a"]
    normal, challenging = specs
    assert (normal.kind, challenging.kind) == ("normal", "challenging")
    assert (normal.start, normal.destination, normal.traffic_seed) == (
        challenging.start,
        challenging.destination,
        challenging.traffic_seed,
    )


def test_evaluation_is_reproducible_and_writes_its_files(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run")
    first = evaluate([str(run)], ["town-a"], 1, workers=1, progress=False, env={"duration": 8.0})
    second = evaluate([str(run)], ["town-a"], 1, workers=1, progress=False, env={"duration": 8.0})
    assert first == second and len(first) == 2
    assert {r.traffic for r in first} == {"normal", "challenging"}
    text = write_results(first, tmp_path / "out", {"summary": "test"})
    for name in ("results.md", "results.csv", "results.json"):
        assert (tmp_path / "out" / name).is_file()
    assert "| town-a | Challenging | vilta |" in text
    data = json.loads((tmp_path / "out" / "results.json").read_text())
    assert len(data["episodes"]) == 2 and "CPM" in data["definitions"]


def test_evaluation_episodes_are_not_cut_off_track_as_training_ones_are(tmp_path: Path) -> None:
    """VLM-RL ends a training episode 3 m off the lane centre, never an evaluation one."""
    import gymnasium
    import torch

    import actors  # noqa: F401 - registers the env

    run = make_run(tmp_path / "run")
    net = PolicyNet(PolicySpec(obs_type="vector", vector_dim=77))
    with torch.no_grad():  # a policy that steers hard left and drives on, whatever it sees
        for p in net.parameters():
            p.zero_()
        net.mlp[-1].bias[:2] = torch.tensor([3.0, 1.0])
    spec = PolicySpec(obs_type="vector", vector_dim=77)
    header = WeightsHeader(version=3, learning=True, layout_hash=spec.layout_hash, spec=spec)
    (run / "policy.bin").write_bytes(encode_weights(net, header))
    episode = [
        r for r in evaluate([str(run)], ["town-a"], 1, workers=1, progress=False) if r.traffic == "normal"
    ]
    assert episode[0].end_reason in ("off_road", "collision", "time_limit")  # not off_route

    env = gymnasium.make("vilta/Town-v0", config={"map": "town-a"}, disable_env_checker=True)
    env.reset(seed=0, options={"episode": eval_episodes("town-a", 1)[0]})
    info: dict = {}
    for _ in range(200):
        _, _, terminated, truncated, info = env.step([1.0, 1.0])
        if terminated or truncated:
            break
    assert info["end_reason"] == "off_route"  # the training env's default ends it there


def test_bad_input_is_refused_before_any_episode(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        evaluate([str(tmp_path / "nope")], ["town-a"], 1)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no checkpoint"):
        evaluate([str(empty)], ["town-a"], 1)
    run = make_run(tmp_path / "run")
    with pytest.raises(ValueError, match="unknown map"):
        evaluate([str(run)], ["town-q"], 1)
    mismatched = make_run(tmp_path / "bev", config_obs="bev")
    with pytest.raises(ValueError, match="takes 'vector'"):
        evaluate([str(mismatched)], ["town-a"], 1)


def test_seeds_of_one_config_share_a_row_label(tmp_path: Path) -> None:
    """The learner's config.json names the config under settings/run_config, not at the top: two
    seeds of ``sac`` must both be model ``sac`` (pooled into mean +- std), not two folder names."""
    names = []
    for seed in (0, 1):
        run = make_run(tmp_path / f"exp-x-sac-s{seed}")
        config = json.loads((run / "config.json").read_text())
        del config["config"]
        config |= {"settings": {"config": "sac", "seed": seed}, "run_config": {"name": "sac"}}
        (run / "config.json").write_text(json.dumps(config))
        names.append(load_model(run).name)
    assert names == ["sac", "sac"]
    bare = make_run(tmp_path / "bare")
    config = json.loads((bare / "config.json").read_text())
    del config["config"]
    (bare / "config.json").write_text(json.dumps(config))
    assert load_model(bare).name == "bare"  # no configuration named: the folder labels the row


def test_video_records_the_first_episode_of_each_cell(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run")
    videos = tmp_path / "videos"
    evaluate([str(run)], ["town-a"], 2, workers=1, progress=False, video_dir=videos, env={"duration": 2.0})
    files = sorted(p.name for p in videos.glob("*.mp4"))
    assert files == ["vilta-run-town-a-challenging.mp4", "vilta-run-town-a-normal.mp4"]
    assert all((videos / name).stat().st_size > 1000 for name in files)


def test_the_route_follower_drives_the_same_episodes_as_a_trained_model(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run")
    results = evaluate(
        ["follower", str(run)], ["town-a"], 1, workers=1, progress=False, env={"duration": 8.0}
    )
    by_model = {(r.model, r.traffic): r for r in results}
    assert set(by_model) == {(m, t) for m in ("route-follower", "vilta") for t in ("normal", "challenging")}
    follower = by_model["route-follower", "normal"]
    # pure pursuit at up to 22 km/h: in 8 s it is well on its way along the route, and on it
    assert follower.distance_m > 15.0 and follower.route_completion > 0.0
    assert follower.end_reason not in ("off_road", "collision")
    rows = {(row.model, row.map) for row in table(results)}
    assert ("route-follower", "Total") in rows  # one more row of the same table
