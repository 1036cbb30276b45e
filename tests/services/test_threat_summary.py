"""An experiment's report names the adversary it trained against: ``make analyze`` run once at the
experiment's commit, its threat figures in the report."""

from __future__ import annotations

import json
from pathlib import Path

from proto.source import source_commit
from services.threat_summary import analyze_once, threat_markdown


def test_analyze_runs_once_and_the_section_names_its_commit_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "analyze"
    assert "No `make analyze` summary" in threat_markdown(out)
    assert analyze_once(out, n=2)
    summary = json.loads((out / "summary.json").read_text())
    text = threat_markdown(out)
    assert f"at commit {source_commit()}" in text
    assert f"edited {summary['edited']['conflict_rate']:.0%}" in text
    assert f"{summary['edited']['avoidable_share']:.0%} of the edits" in text
    assert "The reference driver" in text
    assert "Joint encounters" not in text and "K=" not in text  # k = 1: the paper's one risky car
    for maneuver in summary["maneuvers"]:
        assert maneuver in text
    stamp = (out / "summary.json").stat().st_mtime_ns
    assert not analyze_once(out, n=2)  # there already: not made again
    assert (out / "summary.json").stat().st_mtime_ns == stamp


def test_a_joint_analysis_names_its_k_and_the_joint_figures(tmp_path: Path) -> None:
    out = tmp_path / "analyze"
    assert analyze_once(out, n=2, k=2)
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads((out / "provenance.json").read_text())["k"] == summary["k"] == 2
    text = threat_markdown(out)
    assert "`make analyze N=2 K=2`" in text
    assert "Joint encounters, up to 2 risky cars" in text
    for size, count in summary["agents_per_encounter"].items():
        assert f"{size} in {count}" in text
    contacts = int(summary["edited"]["adversary_contacts"])
    assert f"{contacts} T_finals with two adversaries in contact" in text
