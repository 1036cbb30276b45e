"""The experiment report's computed parts: the edit-log digest and cost estimate, the spread skeleton."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from editor_service.prompt import build_prompt
from services.evaluate import read_results, write_results
from services.experiment.artefacts import (
    CHARS_PER_TOKEN,
    EXAMPLE_PRICES,
    GEMINI_IMAGE_TOKENS,
    RESTART_GAP_S,
    collect,
    edit_log_digest,
    estimated_cost_usd,
    training_wall,
)
from services.experiment.plan import ARTEFACTS, PlannedRun, collected
from services.experiment.report import differences_markdown, statement_skeleton, training_end
from services.experiment.stats import differences, seed_yardstick
from services.metrics_table import table
from tests.editor_service.test_backends import make_request
from tests.editor_service.test_replay import record
from tests.services.test_evaluate import result


def test_the_edit_log_digest_counts_edits_and_estimates_gemini_tokens(tmp_path: Path) -> None:
    """A log the real editor store wrote for real scripted edits (one of which the backend refuses)."""
    requests = [
        make_request("same_ahead", "sudden_brake", request_id="brake"),
        make_request("adjacent_right", "cut_in_right", request_id="cut"),
        make_request("crossing", "cut_in_left", request_id="no-fit"),
    ]
    log = tmp_path / "edits.jsonl"
    outcomes = record(log, requests)
    digest = edit_log_digest(log)
    statuses = [o.response.status for o in outcomes]
    assert digest["edits"] == 3 and digest["by_status"] == {s: statuses.count(s) for s in set(statuses)}
    assert digest["by_backend"] == {"scripted": 3}
    assert digest["recorded_total_tokens"] == 0 and digest["recorded_cost_usd"] == 0.0  # no VLM
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert all(r["request"]["bev"]["width_px"] <= 384 for r in rows)  # one 258-token image each
    prompt = sum(GEMINI_IMAGE_TOKENS + round(len(build_prompt(r)) / CHARS_PER_TOKEN) for r in requests)
    answers = sum(round(len(json.dumps(r["answer"])) / CHARS_PER_TOKEN) for r in rows if r["answer"])
    assert digest["estimated_prompt_tokens"] == prompt and prompt > 3 * GEMINI_IMAGE_TOKENS
    assert digest["estimated_completion_tokens"] == answers
    cost = estimated_cost_usd(digest, EXAMPLE_PRICES)
    assert cost == pytest.approx((prompt * 0.30 + answers * 2.50) / 1e6)
    assert edit_log_digest(tmp_path / "missing.jsonl")["edits"] == 0  # a run without edits (sac)


def test_differences_compare_the_means_with_the_seeds_spread() -> None:
    episodes = []
    for model, crashes in (("vilta-x2", (0, 1)), ("sac", (1, 1))):  # per run: crashed or not
        for run, crashed in enumerate(crashes):
            for map_name in ("town-a", "town-b"):
                episodes.append(
                    result(
                        model=model,
                        seed_run=f"{model}-{run}",
                        map=map_name,
                        traffic="challenging",
                        collided=bool(crashed),
                        collision_speed_kmh=10.0 * crashed,
                        edits_edited=1,
                    )
                )
    rows = table(episodes)
    by_metric = {d["metric"]: d for d in differences(rows, "vilta-x2", "sac", "Total", ("CR", "RC"))}
    cr = by_metric["CR"]
    # Total CR per run is the sum over the two maps: vilta-x2 runs 0 and 2, sac runs 2 and 2.
    assert (cr["candidate"], cr["baseline"], cr["delta"]) == (1.0, 2.0, -1.0)
    assert cr["relative"] == pytest.approx(-0.5)
    assert cr["spread"] == pytest.approx(math.hypot(1.0, 0.0)) and cr["ratio"] == pytest.approx(1.0)
    assert by_metric["RC"]["delta"] == 0.0 and by_metric["RC"]["ratio"] == 0.0
    text = "\n".join(statement_skeleton(rows, ["sac", "vilta-x2"], "town-a"))
    assert "**vilta-x2 against sac**" in text and "paper (x2 vs sac): -28.5%" in text
    assert (
        "| challenging | CR | 1.000 | 2.000 | -1.000 | -50.0% | 1.000 | 1.00 | better, 1-2x the spread"
        in text
    )
    assert (
        "3 of 4 differences are at least the seeds' spread: challenging CR (better), challenging CPM "
        "(better), challenging CS (better). In the direction alone, whatever the spread, vilta-x2 is "
        "worse than sac in: none." in text
    )
    assert "met the adversary: 100%" in text
    # the paper's table compares its x2 only: another configuration's rows carry no claim
    other = "\n".join(differences_markdown(list(by_metric.values()), "vilta", "sac"))
    assert "| challenging | CR |" in other and "paper (" not in other


def test_the_written_statement_is_flagged_when_runs_came_after_it(tmp_path: Path) -> None:
    from services.experiment.plan import PlannedRun
    from services.experiment.report import STATEMENT, written_statement

    a, b = PlannedRun("sac", 0, "exp-x-sac-s0"), PlannedRun("vilta-x2", 0, "exp-x-vilta-x2-s0")
    assert written_statement(tmp_path, [a]) == []  # none written: nothing shown
    (tmp_path / STATEMENT).write_text("<!-- runs: exp-x-sac-s0 -->\nOne seed: sac drives.\n")
    current = written_statement(tmp_path, [a])
    assert current[0] == "One seed: sac drives." and not any("⚠" in line for line in current)
    stale = written_statement(tmp_path, [a, b])
    assert "⚠" in stale[0] and "added since: exp-x-vilta-x2-s0" in stale[0]
    assert "One seed: sac drives." in stale


def test_the_statements_links_work_in_the_report_too(tmp_path: Path) -> None:
    """A statement links from its own folder (``<name>/statement.md``); inlined into ``<name>.md``
    one folder up, its relative links are rewritten to reach the same files."""
    from services.experiment.plan import PlannedRun
    from services.experiment.report import STATEMENT, written_statement

    out = tmp_path / "reports" / "experiments" / "x"
    out.mkdir(parents=True)
    run = PlannedRun("sac", 0, "exp-x-sac-s0")
    links = (
        "[archive](../comparison.md), [rule](../../../docs/experiments.md#the-rule), "
        "[a run](runs/exp-x-sac-s0/summary.json), [web](https://example.org/a.md), [here](#goals)"
    )
    (out / STATEMENT).write_text(f"<!-- runs: exp-x-sac-s0 -->\n{links}\n")
    text = written_statement(out, [run])[0]
    assert text == (
        "[archive](comparison.md), [rule](../../docs/experiments.md#the-rule), "
        "[a run](x/runs/exp-x-sac-s0/summary.json), [web](https://example.org/a.md), [here](#goals)"
    )
    before = ["../comparison.md", "../../../docs/experiments.md", "runs/exp-x-sac-s0/summary.json"]
    after = ["comparison.md", "../../docs/experiments.md", "x/runs/exp-x-sac-s0/summary.json"]
    for old, new in zip(before, after, strict=True):  # the same file, from either place
        assert os.path.normpath(out / old) == os.path.normpath(out.parent / new)


def test_a_resumed_run_trained_for_the_sum_of_its_segments() -> None:
    """Rows every 5 s; a stop at 30k steps, 20 min off, a resume from the 25k checkpoint."""
    first = [{"env_steps": 1_000 * i, "time": 100.0 + 5 * i} for i in range(31)]  # 150 s of rows
    second = [{"env_steps": 25_000 + 1_000 * i, "time": 1_500.0 + 5 * i} for i in range(11)]  # 50 s
    resumed = {"resumed": True, "wall_s": 60.0}
    assert training_wall(resumed, first + second) == (200.0, 2)
    # a long pause with no step back is a stop too (the rows come every few seconds)
    paused = [*first, {"env_steps": 31_000, "time": first[-1]["time"] + RESTART_GAP_S + 1}]
    assert training_wall(resumed, paused) == (150.0, 2)
    # a run that was never stopped reports its own wall, start-up included
    assert training_wall({"wall_s": 160.0}, first) == (160.0, 1)
    # a run paused but never resumed (its process tree stopped and continued) leaves the pause out too
    assert training_wall({"wall_s": 160.0 + RESTART_GAP_S + 1}, paused) == (150.0, 2)
    # rows without a time have no pause to find: the summary's wall stands
    assert training_wall({"wall_s": 70.0}, [{"env_steps": 1}, {"env_steps": 2}]) == (70.0, 1)


def test_the_precision_checks_bf16_is_compared_with_sac() -> None:
    """Every trained variant faces the baselines, not only the VILTA ones: sac-bf16 against sac."""
    episodes = [
        result(model=model, seed_run=f"{model}-{run}", map="town-a", traffic=traffic, collided=crashed)
        for model, crashes in (("sac-bf16", (0, 1)), ("sac", (1, 1)))
        for run, crashed in enumerate(crashes)
        for traffic in ("challenging", "normal")
    ]
    text = "\n".join(statement_skeleton(table(episodes), ["sac", "sac-bf16"], "town-a"))
    assert "**sac-bf16 against sac**" in text and "paper (" not in text
    assert "| normal | CR | 0.500 | 1.000 | -0.500 | -50.0% |" in text


def test_training_end_averages_the_last_tenth_of_each_runs_curves(tmp_path: Path) -> None:
    """Two runs of 100 rows: the table holds the mean over rows at >= 90% of the env steps, per run,
    then mean ± std (ddof 0) over the runs; a key no row has shows as a dash."""
    paths = []
    for run, offset in enumerate((0.0, 2.0)):
        path = tmp_path / f"run{run}"
        path.mkdir()
        rows = [
            {"env_steps": 1_000 * i, "episode.return": i + offset, "episode.route_completion": i / 100,
             "crash_rate.normal": None if i < 95 else 0.1 * run, "updates_per_s": 30.0}
            for i in range(1, 101)
        ]  # fmt: skip
        (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        paths.append(path)
    lines = training_end({"sac": paths, "cat": []})
    # rows 90..100 (>= 0.9 * 100k): return means 95 and 97, RC 0.95; crash rate from rows 95..100 only
    assert "| sac | 2 | 96.000 ± 1.000 | 0.950 ± 0.000 | 0.050 ± 0.050 | 30.000 ± 0.000 |" in lines
    assert "| cat | 0 | — | — | — | — |" in lines


def _collected_run(art: Path, config: str, steps: int, crashes: int, eval_meta: dict) -> None:
    """An artefact folder as `collect` and `evaluate_run` leave it: 4 challenging and 4 normal
    town-a episodes, ``crashes`` of the challenging ones crashed."""
    art.mkdir(parents=True)
    (art / "config.json").write_text(json.dumps({"settings": {"steps": steps}}))
    (art / "summary.json").write_text("{}")
    (art / "metrics.jsonl").write_text("")
    (art / "policy.bin").write_bytes(b"")
    (art / "provenance.json").write_text(json.dumps({"config": config}))
    episodes = [
        result(
            model=config,
            seed_run=art.name,
            traffic=traffic,
            index=i,
            collided=traffic == "challenging" and i < crashes,
        )
        for traffic in ("challenging", "normal")
        for i in range(4)
    ]
    write_results(episodes, art / "eval", {"eval": eval_meta})


def test_one_seed_ablations_are_read_against_the_references_spread_over_its_seeds(tmp_path: Path) -> None:
    """The ablations train one seed per configuration; the comparison's three seeds of vilta-x2 (at
    the same budget, evaluated the same way) give the spread their differences are measured by."""
    settings = {"maps": ["town-a"], "episodes": 4}
    runs = tmp_path / "comparison" / "runs"
    for seed, crashes in enumerate((1, 2, 3)):  # CR 0.25, 0.5, 0.75: std (ddof 0) 0.2041
        _collected_run(runs / f"exp-comparison-vilta-x2-s{seed}", "vilta-x2", 100, crashes, settings)
    # not the same run: another budget, another evaluation, a reused copy of seed 0
    _collected_run(runs / "exp-comparison-vilta-x2-s3", "vilta-x2", 200, 4, settings)
    _collected_run(runs / "exp-comparison-vilta-x2-s4", "vilta-x2", 100, 4, {"maps": ["town-b"]})
    ablation = tmp_path / "ablations" / "runs"
    _collected_run(ablation / "exp-ablations-vilta-x2-s0", "vilta-x2", 100, 1, settings)
    _collected_run(ablation / "exp-ablations-vilta-no-pp-s0", "vilta-no-pp", 100, 3, settings)

    yardstick = seed_yardstick(tmp_path, "vilta-x2", 100, settings)
    row = next(r for r in yardstick if (r.map, r.traffic) == ("town-a", "challenging"))
    std = float(np.std([0.25, 0.5, 0.75]))
    assert row.runs == 3 and row.mean["CR"] == pytest.approx(0.5) and row.std["CR"] == pytest.approx(std)
    assert seed_yardstick(tmp_path, "vilta-x2", 300, settings) == []  # no seeds at that budget

    episodes = [
        e for run in sorted(ablation.iterdir()) for e in read_results(run / "eval" / "results.json")[0]
    ]
    rows = table(episodes)
    alone = differences(rows, "vilta-no-pp", "vilta-x2", "town-a", ("CR",))
    assert [d["spread_seeds"] for d in alone] == [1, 1]  # one seed each, no yardstick: no spread
    diffs = differences(rows, "vilta-no-pp", "vilta-x2", "town-a", ("CR",), yardstick)
    cr = next(d for d in diffs if d["traffic"] == "challenging")
    assert cr["delta"] == pytest.approx(0.5) and cr["spread_seeds"] == 3
    assert cr["spread"] == pytest.approx(math.sqrt(2) * std) and cr["ratio"] == pytest.approx(
        0.5 / (math.sqrt(2) * std)
    )
    text = "\n".join(differences_markdown(diffs, "vilta-no-pp", "vilta-x2"))
    assert "vilta-x2's own between its 3 seeds" in text
    assert (
        f"| challenging | CR | 0.750 | 0.250 | +0.500 | +200.0% | {math.sqrt(2) * std:.3f} | 1.73 "
        "| worse, 1-2x the spread |" in text
    )
    plain = "\n".join(differences_markdown(alone, "vilta-no-pp", "vilta-x2"))
    assert "| — | — | worse, one seed: no spread to compare with |" in plain


def test_the_vlm_cost_is_estimated_per_configuration_without_cats_resampled_futures(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A VILTA run's scripted edits stand where the paper's VLM answers and are priced; CAT's
    resampled futures never go to a VLM and are left out; a 1M-step run is priced per configuration
    at its own edits per env step."""
    from services.experiment.plan import PlannedRun
    from services.experiment.report import runs_section

    for name in ("VILTA_PRICE_INPUT_PER_MTOK", "VILTA_PRICE_OUTPUT_PER_MTOK"):
        monkeypatch.delenv(name, raising=False)
    settings = {"maps": ["town-a"], "episodes": 4}
    done = [PlannedRun("vilta-x2", 0, "exp-x-vilta-x2-s0"), PlannedRun("cat", 0, "exp-x-cat-s0")]
    for run, backend, edits, prompt_tokens in (
        (done[0], "scripted", 10, 1_000_000),
        (done[1], "resample", 20, 2_000_000),
    ):
        art = tmp_path / "runs" / run.name
        _collected_run(art, run.config, 100, 0, settings)
        (art / "summary.json").write_text(json.dumps({"env_steps": 100_000, "wall_s": 60.0}))
        usage = {
            "edits": edits,
            "by_status": {"edited": edits},
            "by_backend": {backend: edits},
            "recorded_total_tokens": 0,
            "recorded_cost_usd": 0.0,
            "estimated_prompt_tokens": prompt_tokens,
            "estimated_completion_tokens": 0,
        }
        (art / "usage.json").write_text(json.dumps(usage))
    text = "\n".join(runs_section(done, tmp_path))
    per_mtok = EXAMPLE_PRICES["input_per_mtok"]  # 1M prompt tokens for vilta-x2's 10 edits
    assert f"for the same 10 edit requests, {per_mtok:.4f} USD over these runs" in text
    assert f"`vilta-x2` about {per_mtok * 10:.2f} USD (10 edits per run of ~100,000 steps)" in text
    assert "| exp-x-cat-s0 |" in text and "— (no VLM: resample)" in text and "`cat` about" not in text


def test_the_report_shows_the_evaluation_noise_and_the_checkpoint_curves(tmp_path: Path) -> None:
    """A run with ``checkpoints.json`` (evaluated while its training folder was there) gets its
    configuration's checkpoint curve; every report gets the evaluation-noise table of its Totals."""
    from services.evaluate import eval_settings
    from services.experiment.plan import PlannedRun
    from services.experiment.report import build_report

    settings = eval_settings(["town-a"], 4, None)
    planned = [PlannedRun("sac", s, f"exp-study-sac-s{s}") for s in range(2)]
    for seed, run in enumerate(planned):
        art = tmp_path / "study" / "runs" / run.name
        _collected_run(art, "sac", 100, seed + 1, settings)
        points = [
            {
                "updates": u,
                "env_steps": u + 50,
                "RC": 0.1 * k,
                "CR": 0.5,
                "AS": 5.0,
                "arrived": 0.0,
                "challenging": {"RC": 0.05 * k, "CR": 0.6, "AS": 4.0, "arrived": 0.0},
            }
            for k, u in enumerate((100, 200), start=1)
        ]
        (art / "checkpoints.json").write_text(json.dumps({"eval": {}, "points": points}))
    report = build_report("study", planned, tmp_path, settings).read_text()
    assert "**Runs done: 2 of 2 planned**" in report
    assert "## Evaluation noise against the seeds' spread (Total rows)" in report
    assert "| Challenging | sac | CR | 2 | 4 |" in report
    assert "](study/checkpoint_curves.png)" in report
    png = tmp_path / "study" / "checkpoint_curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_single_sac_run_with_checkpoints_gets_the_budget_rule_with_its_final_policy(tmp_path: Path) -> None:
    """The budget study's report: `sac`'s checkpoints and its final evaluation (same routes, as many
    episodes) make the rule's curve, and the section names B once that curve reaches 300k."""
    from services.evaluate import eval_settings
    from services.experiment.plan import PlannedRun
    from services.experiment.report import build_report

    settings = eval_settings(["town-a"], 4, None)
    planned = [PlannedRun("sac", 0, "exp-budget-sac-s0")]
    art = tmp_path / "budget" / "runs" / planned[0].name
    _collected_run(art, "sac", 300_000, 1, settings)  # final: 4 normal episodes, RC 1, AS 20 km/h
    (art / "summary.json").write_text(json.dumps({"env_steps": 300_112, "stop_reason": "finished"}))
    curve = ((60_000, 0.5, 10.0), (110_000, 0.8, 16.0), (210_000, 0.99, 19.9), (260_000, 0.98, 19.8))
    points = [
        {"updates": s - 10_000, "env_steps": s, "RC": rc, "CR": 0.1, "AS": speed, "arrived": 0.0}
        for s, rc, speed in curve
    ]
    checkpoint_eval = settings | {"traffic": ["normal", "challenging"]}
    (art / "checkpoints.json").write_text(json.dumps({"eval": checkpoint_eval, "points": points}))
    report = build_report("budget", planned, tmp_path, settings).read_text()
    assert "## The budget B (the rule on `sac`'s checkpoints, town-a, normal traffic)" in report
    assert "| 300,112 | 1.00 | 0.00 | 20.00 | — | — | — |" in report  # the final policy's point
    assert "**B = 210,000 env steps**: flat from 210,000 env steps" in report
    # a final evaluation with other episodes is not on the curve: it ends at 260k, B waits
    checkpoint_eval["episodes"] = 8
    (art / "checkpoints.json").write_text(json.dumps({"eval": checkpoint_eval, "points": points}))
    report = build_report("budget", planned, tmp_path, settings).read_text()
    assert "**B is not decided yet**: the curve reaches 260,000 of 300,000 env steps" in report
    # a campaign's `sac`, trained to B, has no curve past B: no budget section
    campaign = [PlannedRun("sac", 0, "exp-campaign-sac-s0")]
    art = tmp_path / "campaign" / "runs" / campaign[0].name
    _collected_run(art, "sac", 210_000, 1, settings)
    (art / "checkpoints.json").write_text(json.dumps({"eval": checkpoint_eval, "points": points}))
    report = build_report("campaign", campaign, tmp_path, settings).read_text()
    assert "](campaign/checkpoint_curves.png)" in report
    assert "## The budget B" not in report


def test_the_runner_adds_seeds_3_and_4_where_the_sequential_rule_sends_a_pair_on(tmp_path: Path) -> None:
    """`vilta-x2` and `cat-x2` with 3 evaluated seeds each (challenging crashes of 4 episodes: 1,2,1
    and 2,1,2): under 2 spreads apart, so both get seeds 3 and 4; the report reads the rule and
    compares VILTA with CAT at x2."""
    from services.evaluate import eval_settings
    from services.experiment.plan import plan
    from services.experiment.report import build_report
    from services.experiment.stats import sequential_runs

    settings = eval_settings(["town-a"], 4, None)
    planned = plan("camp", ["sac", "vilta-x2", "cat-x2"], 3)
    assert sequential_runs("camp", planned, tmp_path, settings) == []  # nothing evaluated yet
    crashes = {"sac": (3, 3, 3), "vilta-x2": (1, 2, 1), "cat-x2": (2, 1, 2)}
    for run in planned:
        _collected_run(
            tmp_path / "camp" / "runs" / run.name, run.config, 1000, crashes[run.config][run.seed], settings
        )
    added = sequential_runs("camp", planned, tmp_path, settings)
    assert [r.name for r in added] == [f"exp-camp-{c}-s{s}" for s in (3, 4) for c in ("vilta-x2", "cat-x2")]
    assert sequential_runs("camp", planned + added, tmp_path, settings) == []  # planned: not added twice
    report = build_report("camp", planned + added, tmp_path, settings).read_text()
    assert "**Runs done: 9 of 13 planned**" in report
    assert "## The sequential rule (Total challenging CR)" in report
    assert "| vilta-x2 against cat-x2 | -0.083 |" in report and "3 of 5 seeds so far" in report
    assert "**vilta-x2 against cat-x2**:" in report
    # the runner plans them itself (`make experiment ... SEQUENTIAL=1`), here without training
    from services.experiment.cli import main

    argv = ["--name", "camp", "--configs", "sac,vilta-x2,cat-x2", "--seeds", "3", "--maps", "town-a"]
    assert (
        main([*argv, "--episodes", "4", "--reports-dir", str(tmp_path), "--report-only", "--sequential"]) == 0
    )
    assert "**Runs done: 9 of 13 planned**" in (tmp_path / "camp.md").read_text()
    # clearly apart: no seeds added
    for seed in range(3):
        run = f"exp-camp-cat-x2-s{seed}"
        (tmp_path / "camp" / "runs" / run).rename(tmp_path / f"old-{seed}")
        _collected_run(tmp_path / "camp" / "runs" / run, "cat-x2", 1000, 4 - seed % 2, settings)
    assert sequential_runs("camp", planned, tmp_path, settings) == []


def test_the_report_names_the_commit_its_runs_trained_at_and_labels_an_archive(tmp_path: Path) -> None:
    """Every report says which commit its runs trained at (their ``provenance.json``); an archived
    experiment's says so at the top and points to the campaign that superseded it."""
    from services.evaluate import eval_settings
    from services.experiment.archive import archived_by
    from services.experiment.plan import PlannedRun
    from services.experiment.report import build_report

    settings = eval_settings(["town-a"], 4, None)
    for name in ("study", "comparison"):
        planned = [PlannedRun("sac", s, f"exp-{name}-sac-s{s}") for s in range(3)]
        for seed, run in enumerate(planned):
            art = tmp_path / name / "runs" / run.name
            _collected_run(art, "sac", 100, seed + 1, settings)
            commit = "abc1234" if seed < 2 else "def5678"
            (art / "provenance.json").write_text(json.dumps({"config": "sac", "commit": commit}))
        report = build_report(name, planned, tmp_path, settings).read_text()
        assert "`abc1234` (2 runs), `def5678` (1 run)" in report
        successor = archived_by("comparison")
        assert successor is not None and archived_by("study") is None
        assert ("> **Archive.**" in report and f"]({successor}.md)" in report) == (name == "comparison")


def test_a_report_before_its_first_run_names_the_adversary_it_will_train_against(tmp_path: Path) -> None:
    """The campaign's ``make analyze`` is made before its first run: the report shows it from the start."""
    from services.evaluate import eval_settings
    from services.experiment.plan import PlannedRun
    from services.experiment.report import build_report
    from services.threat_summary import analyze_once

    settings = eval_settings(["town-a"], 4, None)
    planned = [PlannedRun("sac", 0, "exp-fresh-sac-s0")]
    assert "## The adversary" not in build_report("fresh", planned, tmp_path, settings).read_text()
    assert analyze_once(tmp_path / "fresh" / "analyze", n=2)
    report = build_report("fresh", planned, tmp_path, settings).read_text()
    assert "**Runs done: 0 of 1 planned**" in report
    assert "## The adversary it trains against" in report and "The reference driver" in report


def test_the_campaign_sets_itself_beside_the_archive_it_superseded(tmp_path: Path) -> None:
    """comparison-210k's report: the archive's settings beside its own, and the Total rows of the
    configurations both trained, the archive's read from its committed results.json."""
    from services.evaluate import eval_settings
    from services.experiment.plan import PlannedRun
    from services.experiment.report import build_report

    settings = eval_settings(["town-a"], 4, None)
    archive = [PlannedRun(c, s, f"exp-comparison-{c}-s{s}") for c in ("sac", "cat") for s in range(3)]
    for run in archive:  # sac: 1, 2, 3 challenging crashes of 4: CR 0.50 ± 0.20 over the seeds
        _collected_run(tmp_path / "comparison" / "runs" / run.name, run.config, 100, run.seed + 1, settings)
    build_report("comparison", archive, tmp_path, settings)
    planned = [PlannedRun(c, s, f"exp-comparison-210k-{c}-s{s}") for c in ("sac", "cat-x2") for s in range(3)]
    report = build_report("comparison-210k", planned, tmp_path, settings).read_text()
    assert "## Against the 100k archive ([comparison](comparison.md))" in report
    assert "| configurations | sac, cat | sac, cat-x2 |" in report
    assert "Total rows of the configurations in both" not in report  # no run of its own yet
    for seed in range(2):  # two sac seeds, 2 crashes each: CR 0.50 ± 0.00
        _collected_run(tmp_path / "comparison-210k" / "runs" / planned[seed].name, "sac", 210, 2, settings)
    report = build_report("comparison-210k", planned, tmp_path, settings).read_text()
    assert "| sac | challenging CR | 0.50 ± 0.20 (3) | 0.50 ± 0.00 (2) |" in report
    assert "| cat |" not in report and "| cat-x2 |" not in report  # only in one of the two


@pytest.mark.parametrize("adaptive", [True, False])
def test_collect_keeps_the_adaptive_state_where_the_run_wrote_it(tmp_path: Path, adaptive: bool) -> None:
    work, art = tmp_path / "runs" / "exp-x-vilta-auto-s0", tmp_path / "art"
    work.mkdir(parents=True)
    (work / "config.json").write_text(json.dumps({"commit": "abc1234"}))
    (work / "summary.json").write_text(json.dumps({"device": "cpu", "schedule": {"ratio": 2}}))
    (work / "metrics.jsonl").write_text("{}\n")
    (work / "policy.bin").write_bytes(b"weights")
    state = {"ratio": 1, "controller": {"decisions": {"raise_share": 47, "lower_share": 0, "hold": 0}}}
    if adaptive:
        (work / "scheduler.json").write_text(json.dumps(state))
    collect(work, art, PlannedRun("vilta-auto", 0, work.name), "town-a")
    assert all((art / name).read_bytes() == (work / name).read_bytes() for name in ARTEFACTS)
    assert collected(art)  # with or without the adaptive state, the run is complete
    assert json.loads((art / "provenance.json").read_text())["commit"] == "abc1234"
    if adaptive:
        assert json.loads((art / "scheduler.json").read_text()) == state
    else:
        assert not (art / "scheduler.json").exists()
