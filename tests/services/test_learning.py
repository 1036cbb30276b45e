"""``make learning``: checkpoints chosen and placed on the env-step axis, a real evaluation of a run's
policies written where it can be committed, and reused when run again."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from proto.policy import PolicyNet, PolicySpec, WeightsHeader, encode_weights
from services import checkpoints, learning
from services.checkpoints import checkpoint_files, env_steps_at
from services.learning import drives


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"")
    return path


def test_one_checkpoint_per_multiple_of_every(tmp_path: Path) -> None:
    for updates in (5056, 10048, 15040, 20032, 25024, 27712):
        _touch(tmp_path / "checkpoints" / f"policy-{updates}.bin")
    _touch(tmp_path / "checkpoints" / "latest.pt")
    assert [u for u, _ in checkpoint_files(tmp_path, 10000)] == [10048, 20032]
    assert [u for u, _ in checkpoint_files(tmp_path, 5000)] == [5056, 10048, 15040, 20032, 25024]


def test_env_steps_of_a_checkpoint_come_from_the_metrics_rows() -> None:
    rows = [
        {"updates": 0, "env_steps": 9000},
        {"updates": 640, "env_steps": 10700},
        {"updates": 5100, "env_steps": 15200},
    ]
    assert env_steps_at(rows, 640) == 10700
    assert env_steps_at(rows, 5056) == 15200
    assert env_steps_at(rows, 99999) == 15200  # past the last row: the last row


def test_the_goal_needs_both_completion_and_safety() -> None:
    assert drives({"RC": 0.85, "CR": 0.1})
    assert not drives({"RC": 0.85, "CR": 0.25})
    assert not drives({"RC": 0.5, "CR": 0.0})


def _fake_run(run: Path) -> None:
    """A run folder as the learner leaves it, with an untrained policy at two checkpoints."""
    spec = PolicySpec(obs_type="vector", vector_dim=77, action_dim=2, hidden=[32, 32])
    torch.manual_seed(0)
    weights = encode_weights(
        PolicyNet(spec), WeightsHeader(version=1, layout_hash=spec.layout_hash, spec=spec)
    )
    run.mkdir(parents=True)
    (run / "policy.bin").write_bytes(weights)
    for updates in (100, 200):
        (run / "checkpoints").mkdir(exist_ok=True)
        (run / "checkpoints" / f"policy-{updates}.bin").write_bytes(weights)
    settings = {"config": "sac", "seed": 0, "steps": 300, "precision": "fp32"}
    (run / "config.json").write_text(json.dumps({"obs": "vector", "settings": settings}))
    (run / "summary.json").write_text(
        json.dumps({"env_steps": 300, "updates": 250, "device": "cpu", "wall_s": 60})
    )
    rows = [{"env_steps": 150 * k, "updates": 100 * k, "episode.route_completion": 0.1} for k in range(1, 4)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_make_learning_evaluates_the_checkpoints_once(tmp_path: Path, monkeypatch) -> None:
    run, out = tmp_path / "runs" / "sac-s0", tmp_path / "reports"
    _fake_run(run)
    argv = ["--run", str(run), "--every", "100", "--episodes", "1", "--workers", "1", "--out", str(out)]
    assert learning.main(argv) == 0
    art = out / "sac-s0"
    for name in ("policy.bin", "config.json", "metrics.jsonl", "README.md", "learning_curve.png"):
        assert (art / name).is_file(), name
    points = json.loads((art / "checkpoints.json").read_text())["points"]
    assert [(p["updates"], p["env_steps"]) for p in points] == [(100, 150), (200, 300)]
    assert all(0.0 <= p["RC"] <= 1.0 and sum(p["end_reasons"].values()) == 1 for p in points)
    episodes = json.loads((art / "eval" / "results.json").read_text())["episodes"]
    assert sorted(e["traffic"] for e in episodes) == ["challenging", "normal"]
    assert "| final (policy.bin) | 300 | 250 |" in (art / "README.md").read_text()

    evaluated = []
    monkeypatch.setattr(checkpoints, "evaluate_models", lambda *a, **k: evaluated.append(a) or [])
    assert learning.main(argv) == 0  # everything is there: nothing is evaluated again
    assert evaluated == []


def test_an_unfinished_run_is_refused_with_what_to_do(tmp_path: Path, capsys) -> None:
    (tmp_path / "run").mkdir()
    assert learning.main(["--run", str(tmp_path / "run")]) == 2
    assert "make train RESUME=" in capsys.readouterr().err


def test_checkpoints_in_both_traffic_kinds_for_the_budget_study(tmp_path: Path) -> None:
    run, out = tmp_path / "runs" / "sac-s0", tmp_path / "reports"
    _fake_run(run)
    argv = ["--run", str(run), "--every", "200", "--episodes", "1", "--workers", "1", "--out", str(out)]
    assert learning.main([*argv, "--traffic", "normal,challenging"]) == 0
    art = out / "sac-s0"
    cache = json.loads((art / "checkpoints.json").read_text())
    assert cache["eval"]["traffic"] == ["normal", "challenging"]
    (point,) = cache["points"]
    for figures in (point, point["challenging"]):
        assert sum(figures["end_reasons"].values()) == 1
        assert figures["arrived"] == figures["end_reasons"].get("arrived", 0)
    readme = (art / "README.md").read_text()
    assert "Challenging traffic, the same routes:" in readme
    assert "| final (policy.bin) | 300 | 250 |" in readme.split("Challenging traffic")[1]


def test_a_paused_run_says_its_pauses_were_left_out(tmp_path: Path) -> None:
    run, out = tmp_path / "runs" / "sac-s0", tmp_path / "reports"
    _fake_run(run)
    # rows 5 s apart, then a pause of 20 min (a stopped process tree), never resumed from a checkpoint
    times = [0.0, 5.0, 5.0 + 1200.0]
    rows = [
        {"env_steps": 150 * k, "updates": 100 * k, "episode.route_completion": 0.1, "time": t}
        for k, t in zip(range(1, 4), times, strict=True)
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    argv = ["--run", str(run), "--every", "200", "--episodes", "1", "--workers", "1", "--out", str(out)]
    assert learning.main(argv) == 0
    readme = (out / "sac-s0" / "README.md").read_text()
    assert "trained in 0 min (2 segments: paused, the pauses not counted)." in readme


def test_checkpoint_traffic_must_include_normal(tmp_path: Path, capsys) -> None:
    run = tmp_path / "runs" / "sac-s0"
    _fake_run(run)
    argv = ["--run", str(run), "--episodes", "1", "--out", str(tmp_path / "r"), "--traffic", "challenging"]
    assert learning.main(argv) == 2
    assert "'normal', optionally with 'challenging'" in capsys.readouterr().err


def test_a_run_with_the_adaptive_adversary_gets_its_plot(tmp_path: Path) -> None:
    run, out = tmp_path / "runs" / "auto-s0", tmp_path / "reports"
    _fake_run(run)
    rows = [
        {
            "env_steps": 150 * k,
            "updates": 100 * k,
            "schedule.ratio": 2 if k < 2 else 1,
            "schedule.threat_p.same_ahead.sudden_brake": 0.2 + 0.1 * k,
        }
        for k in range(1, 4)
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    summary = json.loads((run / "summary.json").read_text())
    summary["schedule"] = {"adaptive": {"ratio": 1}}
    (run / "summary.json").write_text(json.dumps(summary))
    argv = ["--run", str(run), "--every", "200", "--episodes", "1", "--workers", "1", "--out", str(out)]
    assert learning.main(argv) == 0
    readme = (out / "auto-s0" / "README.md").read_text()
    assert "![adaptive adversary](adaptive.png)" in readme and '`{"ratio": 1}`' in readme
    assert (out / "auto-s0" / "adaptive.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
