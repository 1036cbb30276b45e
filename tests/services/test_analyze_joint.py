"""make analyze K=2: the threat figures of joint encounters (two risky agents), per joint maneuver,
on the real town env with the scripted backend in process."""

import json

import pytest

from services.analyze import JOINT_GOALS, Scenes, meets
from services.analyze import main as analyze_main


def test_analyze_k2_reports_the_joint_plan_per_joint_maneuver(tmp_path):
    assert (
        analyze_main(["--n", "4", "--reference", "2", "--seed", "1", "--k", "2", "--out", str(tmp_path)]) == 0
    )
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["k"] == 2 and summary["encounters"] == 4
    rows = summary["rows"]
    assert any(r["agents"] == 2 for r in rows), "no encounter had two agents"
    for row in rows:
        assert row["maneuver"].count("+") == row["agents"] - 1  # the joint maneuver names every agent
        assert len(row["co_status"]) == row["agents"] - 1
        for kind in ("original", "edited", "generated"):
            f = row[kind]
            assert f["conflict"] >= f["r1_conflict"]  # any agent in conflict, R1 among them
            assert f["agents_in_conflict"] <= row["agents"]
            assert f["avoidable_with_steering"] >= f["avoidable"]  # braking alone is one of its options
            assert f["adversary_contacts"] >= 0 and f["min_gap_m"] <= f["min_distance_m"]
    joint = [m for m in summary["per_maneuver"] if "+" in m]
    assert joint and all("edited.adversary_contacts" in summary["per_maneuver"][m] for m in joint)
    assert summary["edited"]["adversary_contacts"] == sum(r["edited"]["adversary_contacts"] for r in rows)
    assert set(JOINT_GOALS) <= set(summary["goals"])  # every joint goal beside its figure
    rates = summary["reference.crash_rate.challenging"], summary["reference.crash_rate.challenging_k1"]
    assert summary["reference.crash_rate_over_k1"] == pytest.approx(rates[0] - rates[1])
    assert all("challenging_k1" in r for r in summary["reference_rows"])


def test_a_bad_k_is_refused_naming_the_allowed_values(capsys):
    with pytest.raises(SystemExit):
        analyze_main(["--n", "4", "--k", "9"])
    assert "--k must be an integer from 1 to 4" in capsys.readouterr().err
    with pytest.raises(ValueError, match="k=0 is invalid; allowed: an integer from 1 to 4"):
        Scenes(k=0)


def test_the_strict_goal_is_strict():
    assert meets(0.1, (">", 0.0)) and not meets(0.0, (">", 0.0))


def test_inspect_k2_draws_each_agents_original_and_edited_paths(tmp_path):
    import cv2
    import numpy as np

    from actors.bev import COLOR_CO_RISKY
    from editor_service.overlay import COLOURS
    from services.inspect import main as inspect_main

    args = ["--map", "town-a", "--seed", "3", "--episodes", "3", "--k", "2", "--out", str(tmp_path)]
    assert inspect_main(args) == 0
    index = json.loads((tmp_path / "index.json").read_text())
    joint = [row for row in index if "+" in row["maneuver"]]
    assert joint, f"no joint encounter in three episodes: {index}"
    request = json.loads((tmp_path / f"{joint[0]['file']}.request.json").read_text())
    (co,) = request["co_agents"]
    picture = cv2.imread(str(tmp_path / f"{joint[0]['file']}.png")).astype(int)
    side = picture.shape[0]
    scale = request["bev"]["scale_m_per_px"]
    col = round((co["state"]["x"] - request["ego"]["x"]) / scale + side / 2)
    row = round(-(co["state"]["y"] - request["ego"]["y"]) / scale + side / 2)
    assert tuple(picture[row, col]) == COLOR_CO_RISKY["R2"]  # R2 marked in its colour
    # R2's T_base (cyan) is drawn along its first metres, where R1's T_base is not
    xs, ys = np.array(co["t_base"]["x"][10:30]), np.array(co["t_base"]["y"][10:30])
    cols = np.round((xs - request["ego"]["x"]) / scale + side / 2).astype(int)
    rows = np.round(-(ys - request["ego"]["y"]) / scale + side / 2).astype(int)
    inside = (cols >= 0) & (cols < side) & (rows >= 0) & (rows < side)
    colours = {tuple(picture[r, c]) for r, c in zip(rows[inside], cols[inside], strict=True)}
    assert colours & {tuple(COLOURS["t_base"]), COLOR_CO_RISKY["R2"]}, colours
    # R2's T_final is drawn in R2's own colour (the one its car is filled with), not R1's pink
    response = json.loads((tmp_path / f"{joint[0]['file']}.response.json").read_text())
    (edit,) = [e for e in response["co_agents"] if e["agent_id"] == "R2"]
    xs, ys = np.array(edit["t_final"]["x"][5:]), np.array(edit["t_final"]["y"][5:])
    cols = np.round((xs - request["ego"]["x"]) / scale + side / 2).astype(int)
    rows = np.round(-(ys - request["ego"]["y"]) / scale + side / 2).astype(int)
    inside = (cols >= 0) & (cols < side) & (rows >= 0) & (rows < side)
    drawn = [tuple(picture[r, c]) for r, c in zip(rows[inside], cols[inside], strict=True)]
    assert drawn.count(COLOR_CO_RISKY["R2"]) > drawn.count(tuple(COLOURS["t_final"])), drawn
