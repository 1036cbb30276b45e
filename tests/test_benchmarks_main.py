"""``python -m benchmarks``: a suite that raises costs only its own figures."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest

import benchmarks.__main__ as bench


def test_a_failing_suite_keeps_the_others_figures(monkeypatch, tmp_path: Path, capsys) -> None:
    def broken(quick: bool = False) -> dict[str, float]:
        raise RuntimeError("make train failed (exit 130):\nthe log tail")

    suites = {
        "good": SimpleNamespace(
            run=lambda quick=False: {"good_per_s": 2.0}, TARGETS={"good_per_s": (">=", 1.0)}
        ),
        "broken": SimpleNamespace(run=broken, TARGETS={}),
    }
    monkeypatch.setattr(bench, "SUITES", suites)
    out = tmp_path / "results.json"
    assert bench.main(["--out", str(out), "--only", "broken", "--only", "good"]) == 1
    results = json.loads(out.read_text())
    assert results["good_per_s"] == pytest.approx(2.0)
    assert results["broken.error"] == "RuntimeError: make train failed (exit 130):"
    captured = capsys.readouterr()
    assert "suites that failed (see their tracebacks above): broken" in captured.err
    assert "good_per_s" in captured.out and "ok" in captured.out


def test_a_suite_that_breaks_part_way_keeps_what_it_measured(monkeypatch, tmp_path: Path) -> None:
    def part_way(quick: bool = False) -> dict[str, float]:
        raise bench.PartlyMeasured("the bev stack: too few rows", {"train_vs_learner_limit": 0.9})

    monkeypatch.setattr(bench, "SUITES", {"train": SimpleNamespace(run=part_way, TARGETS={})})
    out = tmp_path / "results.json"
    assert bench.main(["--out", str(out)]) == 1
    results = json.loads(out.read_text())
    assert results["train_vs_learner_limit"] == pytest.approx(0.9)
    assert results["train.error"] == "PartlyMeasured: the bev stack: too few rows"
