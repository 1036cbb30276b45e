"""``make experiment`` end to end (issue 6, "Proving the commands"), at a test-sized budget.

``make experiment CONFIGS=sac,vilta SEEDS=2 STEPS=1000 LEARNING_STARTS=250`` trains four runs through
the real launcher (``services.train`` -> ``services.up`` on ``docker-compose.yml``), keeps each run's
small artefacts under ``<REPORTS_DIR>/sac-vilta/runs/``, evaluates them on the same fixed routes and
writes the report. A second call retrains and re-evaluates nothing and writes the same report; so does
a call after the training folders are gone (another machine, with only the committed artefacts), and
``make eval`` runs on an artefact folder. Runs, report and ports are the test's own (``RUNS_DIR``,
``REPORTS_DIR``, free ``ZENOH_PORT`` / ``EDITOR_PORT``); evaluation is one route of ``town-a`` per
traffic kind, 20 s episodes (``EPISODES``, ``MAPS``, ``EVAL_DURATION``).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RUNS = [f"exp-sac-vilta-{config}-s{seed}" for config in ("sac", "vilta") for seed in (0, 1)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _make_experiment(
    env: dict[str, str], timeout_s: float, *extra: str, seeds: int = 2
) -> subprocess.CompletedProcess[str]:
    command = ["make", "--no-print-directory", "experiment"]
    command += ["CONFIGS=sac,vilta", f"SEEDS={seeds}", "STEPS=1000", "LEARNING_STARTS=250", *extra]
    return subprocess.run(
        command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s, check=False
    )


@pytest.mark.slow
@pytest.mark.timeout(3600)  # four ~45 s trainings on 2 cores; minutes each when the machine is shared
@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_experiment_trains_evaluates_reports_and_resumes(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in {"CONFIG", "RUN_ID", "RESUME", "RATIO", "NAME"}}
    env |= {
        "RUNS_DIR": str(tmp_path / "runs"),
        "REPORTS_DIR": str(tmp_path / "reports"),
        "ZENOH_PORT": str(_free_port()),
        "EDITOR_PORT": str(_free_port()),
        "EPISODES": "1",
        "MAPS": "town-a",
        "EVAL_DURATION": "20",
        "PROGRESS": "0",
    }
    first = _make_experiment(env, timeout_s=3000)
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-4000:]
    for name in RUNS:
        run = tmp_path / "runs" / name
        assert (run / "summary.json").is_file() and (run / "policy.bin").is_file(), name
        assert f"training {name}" in first.stdout

    report = tmp_path / "reports" / "sac-vilta.md"
    assert report.is_file(), first.stdout[-2000:]
    text = report.read_text()
    assert "**Runs done: 4 of 4 planned**" in text
    # The paper's table: both models, both traffic kinds, the Total rows; two seeds pooled per model.
    for model in ("sac", "vilta"):
        for traffic in ("Challenging", "Normal"):
            assert f"| town-a | {traffic} | {model} | 2 |" in text
            assert f"| Total | {traffic} | {model} | 2 |" in text
    assert "| Total | Challenging | vilta | 2 | 2 |" in text  # 1 episode x 1 map x 2 seeds
    assert "RC 2.38 = .93 + .77 + .68" in text and "## Ablation shape: town-a" in text
    assert "A small budget" in text and "of the paper's 1,000,000" in text
    assert "## What the numbers show" in text and "**vilta against sac**" in text
    png = tmp_path / "reports" / "sac-vilta" / "learning_curves.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "](sac-vilta/learning_curves.png)" in text
    hardware = text.split("## Runs, hardware and cost", 1)[1]
    assert "cores" in hardware and "torch" in hardware and "Training wall time" in hardware
    assert "Estimated VLM cost" in hardware
    for name in ("results.md", "results.csv", "results.json"):
        assert (tmp_path / "reports" / "sac-vilta" / name).is_file()

    # Each run's small artefacts, and nothing big: no checkpoints, no replay.
    for name in RUNS:
        art = tmp_path / "reports" / "sac-vilta" / "runs" / name
        files = {p.relative_to(art).as_posix() for p in art.rglob("*") if p.is_file()}
        assert {"config.json", "summary.json", "metrics.jsonl", "policy.bin"} <= files, name
        assert {"usage.json", "provenance.json", "eval/results.json"} <= files, name
        assert not any("checkpoint" in f or "replay" in f for f in files), files
        usage = json.loads((art / "usage.json").read_text())
        log = tmp_path / "runs" / name / "edits.jsonl"
        logged = len(log.read_text().splitlines()) if log.is_file() else 0
        assert usage["edits"] == logged, name
        assert (usage["estimated_prompt_tokens"] > 0) == (logged > 0), name
        assert (art / "policy.bin").read_bytes() == (tmp_path / "runs" / name / "policy.bin").read_bytes()

    # Again: every run's artefacts are there, so none is retrained or re-evaluated: the same report.
    stamps = {name: (tmp_path / "runs" / name / "summary.json").stat().st_mtime_ns for name in RUNS}
    start = time.monotonic()
    second = _make_experiment(env, timeout_s=300)
    elapsed = time.monotonic() - start
    assert second.returncode == 0, second.stdout[-4000:] + second.stderr[-4000:]
    for name in RUNS:
        assert f"{name} finished before, not retrained" in second.stdout
        assert f"training {name}" not in second.stdout and f"evaluating {name}" not in second.stdout
        assert (tmp_path / "runs" / name / "summary.json").stat().st_mtime_ns == stamps[name]
    assert elapsed < 120, f"the second call took {elapsed:.0f} s: something was retrained"
    assert report.read_text() == text

    # Another machine: only the committed artefacts, no training folders. Still nothing to train.
    shutil.rmtree(tmp_path / "runs")
    third = _make_experiment(env, timeout_s=300)
    assert third.returncode == 0, third.stdout[-4000:] + third.stderr[-4000:]
    assert "training" not in third.stdout and "evaluating" not in third.stdout
    assert report.read_text() == text and not (tmp_path / "runs").exists()
    # A larger plan reports what is done out of what is planned (REPORT_ONLY trains nothing).
    partial = _make_experiment(env, 120, "REPORT_ONLY=1", seeds=3)
    assert partial.returncode == 0, partial.stdout[-4000:] + partial.stderr[-4000:]
    assert "**Runs done: 4 of 6 planned**" in report.read_text()
    assert "exp-sac-vilta-sac-s2, exp-sac-vilta-vilta-s2" in report.read_text()
    # Another experiment over the same configs, seeds and STEPS takes those runs instead of training.
    again = _make_experiment(env, 300, "NAME=again")
    assert again.returncode == 0, again.stdout[-4000:] + again.stderr[-4000:]
    assert "training" not in again.stdout and again.stdout.count(" reuses ") == 4, again.stdout[-2000:]
    reused = tmp_path / "reports" / "again" / "runs" / "exp-again-vilta-s1"
    assert json.loads((reused / "provenance.json").read_text())["reused_from"].endswith(
        "exp-sac-vilta-vilta-s1"
    )
    assert "**Runs done: 4 of 4 planned**" in (tmp_path / "reports" / "again.md").read_text()

    # `make eval` on an artefact folder (policy.bin and config.json, no checkpoints), moved elsewhere.
    moved = tmp_path / "moved" / RUNS[2]
    shutil.copytree(tmp_path / "reports" / "sac-vilta" / "runs" / RUNS[2], moved)
    shutil.rmtree(moved / "eval")
    evaluated = subprocess.run(
        ["make", "--no-print-directory", "eval", f"RUN={moved}", "EPISODES=1", "MAPS=town-a"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert evaluated.returncode == 0, evaluated.stdout[-4000:] + evaluated.stderr[-4000:]
    assert "| town-a | Challenging | vilta | 1 | 1 |" in evaluated.stdout
    assert (moved / "eval" / "results.json").is_file()


def test_a_training_stopped_before_its_budget_is_not_finished(tmp_path: Path) -> None:
    """A run cut off by SIGTERM writes its summary and policy too; it is resumed, not collected."""
    from services.experiment import has_end_files, reached_budget

    run = tmp_path / "exp-x-vilta-s0"
    run.mkdir()
    assert not has_end_files(run) and not reached_budget(run)
    (run / "policy.bin").write_bytes(b"weights")
    (run / "summary.json").write_text(json.dumps({"stop_reason": "SIGTERM", "env_steps": 10214}))
    assert has_end_files(run) and not reached_budget(run)
    (run / "summary.json").write_text(json.dumps({"stop_reason": "finished", "env_steps": 100115}))
    assert reached_budget(run)
    (run / "summary.json").write_text(json.dumps({"stop_reason": "finished (drain incomplete)"}))
    assert reached_budget(run)
