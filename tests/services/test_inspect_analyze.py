"""The looking-at-it tools, end to end with the scripted backend (serial wiring)."""

import json

import cv2
import numpy as np

from services.analyze import main as analyze_main
from services.export import main as export_main
from services.inspect import main as inspect_main


def test_inspect_writes_request_response_and_overlay(tmp_path):
    assert inspect_main(["--map", "town-a", "--seed", "3", "--episodes", "2", "--out", str(tmp_path)]) == 0
    index = json.loads((tmp_path / "index.json").read_text())
    assert index, "no edit happened in two challenging episodes"
    first = index[0]["file"]
    request = json.loads((tmp_path / f"{first}.request.json").read_text())
    response = json.loads((tmp_path / f"{first}.response.json").read_text())
    assert response["request_id"] == request["request_id"]
    assert response["backend"] == "scripted"
    picture = cv2.imread(str(tmp_path / f"{first}.png"))
    assert picture is not None
    # T_final is drawn in pink (BGR 180, 105, 255).
    assert (np.abs(picture.astype(int) - (180, 105, 255)).sum(axis=-1) < 60).sum() > 10


def test_analyze_compares_the_three_kinds_on_the_same_scenes(tmp_path):
    assert analyze_main(["--n", "8", "--reference", "2", "--seed", "1", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["encounters"] == 8 and len(summary["rows"]) == 8
    for row in summary["rows"]:  # all three start where the risky car was
        assert row["original"]["min_distance_m"] > 0
        for kind in ("original", "edited", "generated"):
            assert row[kind]["min_gap_m"] <= row[kind]["min_distance_m"]  # bodies, not centres
    # The edits are maneuvers, not T_base: harder braking or steering than the rule-based future,
    # and closer to the ego.
    assert summary["edited"]["max_abs_acc.median"] > summary["original"]["max_abs_acc.median"]
    assert summary["edited"]["conflict_rate"] > summary["original"]["conflict_rate"]
    drop = summary["edited_vs_original"]["median_min_gap_drop_m"]
    assert drop == summary["original"]["min_gap_m.median"] - summary["edited"]["min_gap_m.median"]
    assert sum(summary["maneuvers"].values()) == 8 and set(summary["per_maneuver"]) == set(
        summary["maneuvers"]
    )
    # every goal is reported beside its figure, the reference driver's included
    assert {"edited.conflict_rate", "reference.crash_ratio", "engagement.edited_share.random"} <= set(
        summary["goals"]
    )
    assert len(summary["reference_rows"]) == 2
    assert cv2.imread(str(tmp_path / "figure.png")) is not None
    # its encounters as the editor logs them, which `make export LOG=` turns into scenarios
    logged = [json.loads(line) for line in (tmp_path / "edits.jsonl").read_text().splitlines()]
    assert len(logged) >= 8 and {e["transport"] for e in logged} == {"analyze"}
    assert export_main(["--log", str(tmp_path / "edits.jsonl"), "--out", str(tmp_path / "sd")]) == 0
    edited = sum(e["response"]["status"] == "edited" for e in logged)
    assert edited > 0 and len(list((tmp_path / "sd").glob("sd_*.pkl"))) == edited


def test_engagement_runs_count_each_challenging_episode_once():
    from services.analyze import engagement_runs

    engaged = engagement_runs(3, "town-a", 0, "scripted", progress=False)
    assert len(engaged) == 3 and all(isinstance(e, bool) for e in engaged)
    assert all(engaged), engaged  # a random policy meets its risky agent (issue 11: >= 90 %)
