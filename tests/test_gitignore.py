"""The artefacts that experiments and learning checks commit are not ignored by git."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
KEPT = [
    "reports/experiments/comparison/runs/exp-comparison-sac-s0/policy.bin",
    "reports/experiments/comparison/runs/exp-comparison-sac-s0/eval/results.json",
    "reports/experiments/comparison.md",
    "reports/learning/sac-fp32-s0/policy.bin",
    "reports/experiments/comparison-210k/analyze/summary.json",
]
IGNORED = [
    "runs/some-run/checkpoints/latest.pt",
    "bench/results.json",
    "reports/trajectory_analysis/x.png",
    "reports/experiments/comparison-210k/analyze/edits.jsonl",
]


def _ignored(path: str) -> bool:
    out = subprocess.run(["git", "check-ignore", "-q", "--no-index", path], cwd=ROOT)
    return out.returncode == 0


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="not a git checkout")
@pytest.mark.parametrize("path", KEPT)
def test_committed_artefacts_are_not_ignored(path: str) -> None:
    assert not _ignored(path), (
        f"{path} is ignored by .gitignore, so a finished run's artefacts would not be committed"
    )


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="not a git checkout")
@pytest.mark.parametrize("path", IGNORED)
def test_training_folders_and_scratch_output_stay_ignored(path: str) -> None:
    assert _ignored(path), (
        f"{path} should be ignored (replay buffers, checkpoints and scratch output stay local)"
    )
