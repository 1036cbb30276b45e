"""The plot of the adaptive parts from metrics rows as the learner writes them."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image

from proto.threats import adaptive_metrics
from services.adaptive_plots import adaptive_curves, adaptive_markdown
from services.threat_bandit import ThreatBandit


def test_the_ratio_and_the_weights_are_plotted_from_metrics_rows(tmp_path: Path) -> None:
    bandit = ThreatBandit()
    rows = []
    for k in range(12):
        bandit.update("same_ahead.sudden_brake", failure=True)
        stats = {"ratio": 2 if k < 6 else 1, "adaptive": bandit.stats()}
        rows.append({"env_steps": 1000 * k, "sps": 1.0} | adaptive_metrics(stats))
    assert rows[-1]["schedule.ratio"] == 1.0 and rows[-1]["schedule.threat_p.same_ahead.sudden_brake"] > 0.5
    out = tmp_path / "adaptive.png"
    assert adaptive_curves(rows, out)
    assert matplotlib.image.imread(out).shape[0] > 400  # two panels


def test_a_run_without_the_adaptive_parts_has_nothing_to_plot(tmp_path: Path) -> None:
    assert adaptive_metrics({"ratio": 8, "issued": 3}) == {}
    assert not adaptive_curves([{"env_steps": 10, "sps": 1.0}], tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()


def test_a_report_section_tells_what_the_adaptive_parts_chose(tmp_path: Path) -> None:
    bandit = ThreatBandit()
    adaptive_rows = []
    for k in range(12):
        bandit.update("opposite.u_turn", failure=True)
        stats = {"ratio": [2, 4, 1][k // 4], "adaptive": bandit.stats()}
        adaptive_rows.append({"env_steps": 1000 * k} | adaptive_metrics(stats))
    metrics = {"auto-s0": adaptive_rows, "plain-s0": [{"env_steps": 10, "sps": 1.0}]}
    summaries = {"auto-s0": {"episodes": {"challenging": {"episodes": 30}, "normal": {"episodes": 90}}}}
    lines = adaptive_markdown(metrics, summaries, tmp_path, "exp")
    (row,) = [ln for ln in lines if ln.startswith("| auto-s0 |")]
    assert "x2 / x1 (x1-x4)" in row and "25% (30 of 120)" in row
    assert row.split("|")[4].strip().startswith("opposite.u_turn")  # the failing threat weighs most
    assert not any("plain-s0" in ln for ln in lines)  # a run without the adaptive parts has no row
    assert "![auto-s0: the adaptive parts](exp/adaptive-auto-s0.png)" in lines
    assert (tmp_path / "adaptive-auto-s0.png").is_file()
    assert adaptive_markdown({"plain-s0": metrics["plain-s0"]}, {}, tmp_path, "exp") == []
