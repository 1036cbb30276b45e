"""The comparison issue's goals, read off a table: each bound on both sides, and the follower's rows."""

from __future__ import annotations

from pathlib import Path

from services.evaluate import FOLLOWER_MODEL, write_results
from services.experiment import goals
from services.metrics_table import EpisodeResult, table
from tests.services.test_evaluate import result

MAPS = ["town-a", "town-b"]
SETTINGS = {
    "maps": MAPS,
    "episodes": 4,
    "duration_s": None,
    "eval_seed": 20260101,
    "env": {"offroute_max_m": 0.0},
    "editor_backend": "scripted",
}


def cells(model: str, run: str, crashes: dict[str, int], rc: float = 1.0, n: int = 4) -> list[EpisodeResult]:
    """``n`` episodes per map and traffic kind; ``crashes[traffic]`` of each cell's crash."""
    return [
        result(
            model=model,
            seed_run=run,
            map=m,
            traffic=t,
            index=i,
            collided=i < crashes[t],
            route_completion=rc,
        )
        for m in MAPS
        for t in ("normal", "challenging")
        for i in range(n)
    ]


def rows_of(challenging_vilta: tuple[int, int], rc_vilta: float = 1.0) -> list:
    episodes = []
    for seed in range(2):
        episodes += cells("sac", f"sac-s{seed}", {"normal": 0, "challenging": 2 + seed})
        episodes += cells(
            "vilta-x2", f"vx-s{seed}", {"normal": 0, "challenging": challenging_vilta[seed]}, rc=rc_vilta
        )
    return table(episodes)


def goal_row(lines: list[str], start: str) -> str:
    return next(line for line in lines if line.startswith(start))


def test_the_crash_cut_needs_both_the_share_and_the_spreads() -> None:
    follower = ([], "not evaluated yet")
    configs = ["sac", "vilta-x2"]
    # sac crashes in 2 and 3 of 4 per map (Total CR 1.0 and 1.5); vilta-x2 in 0 of 4: -100%, far apart
    met = goals.goals_markdown(rows_of((0, 0)), follower, configs, "town-a")
    assert goal_row(met, "| `vilta-x2` against `sac`").endswith("| yes |")
    # 1 and 2 of 4 (Total 0.5 and 1.0): -40%, but the seeds spread as widely as the gap is
    wide = goals.goals_markdown(rows_of((1, 2)), follower, configs, "town-a")
    assert "-40%" in goal_row(wide, "| `vilta-x2` against `sac`")
    assert goal_row(wide, "| `vilta-x2` against `sac`").endswith("| no |")
    # normal RC 0.96 of sac's 1.0 per map: -4%, outside the 3%; 0.98 is within
    assert goal_row(
        goals.goals_markdown(rows_of((0, 0), 0.96), follower, configs, "town-a"), "| `vilta-x2` keeps"
    ).endswith("| no |")
    assert goal_row(
        goals.goals_markdown(rows_of((0, 0), 0.98), follower, configs, "town-a"), "| `vilta-x2` keeps"
    ).endswith("| yes |")


def test_the_reading_names_each_sides_seeds_where_they_differ() -> None:
    """`sac` with a third seed, `vilta-x2` with two: the row says 2 and 3, not the fewer of the two."""
    configs = ["sac", "vilta-x2"]
    episodes = cells("sac", "sac-s2", {"normal": 0, "challenging": 4})
    for seed in range(2):
        episodes += cells("sac", f"sac-s{seed}", {"normal": 0, "challenging": 2 + seed})
        episodes += cells("vilta-x2", f"vx-s{seed}", {"normal": 0, "challenging": 0})
    third = goals.goals_markdown(table(episodes), ([], ""), configs, "town-a")
    assert "(2 and 3 seeds)" in goal_row(third, "| `vilta-x2` against")
    two = goals.goals_markdown(rows_of((0, 0)), ([], ""), configs, "town-a")
    assert "(2 seeds of each)" in goal_row(two, "| `vilta-x2` against")


def test_one_seed_is_not_read_against_a_spread() -> None:
    episodes = cells("sac", "sac-s0", {"normal": 0, "challenging": 3}) + cells(
        "vilta-x2", "vx-s0", {"normal": 0, "challenging": 0}
    )
    lines = goals.goals_markdown(table(episodes), ([], ""), ["sac", "vilta-x2"], "town-a")
    assert goal_row(lines, "| `vilta-x2` against `sac`").endswith("| not read |")


def test_the_follower_bounds_and_its_rows_from_a_longer_evaluation(tmp_path: Path) -> None:
    assert goals.applies(["sac", "vilta-x2", "cat-x2"], MAPS) and not goals.applies(
        ["sac", "vilta-x2"], ["town-a"]
    )
    missing = goals.follower_rows(tmp_path, SETTINGS)
    assert missing[0] == [] and "make eval RUN=follower" in missing[1]
    # the follower evaluated on 8 episodes per cell: it crashes in episodes 4-7 of each normal cell only
    follower = [
        result(
            model=FOLLOWER_MODEL,
            seed_run="follower",
            map=m,
            traffic=t,
            index=i,
            collided=t == "normal" and i >= 4,
        )
        for m in MAPS
        for t in ("normal", "challenging")
        for i in range(8)
    ]
    write_results(
        follower, tmp_path / goals.FOLLOWER_DIR, {"eval": SETTINGS | {"episodes": 8}, "commit": "abc1234"}
    )
    rows, source = goals.follower_rows(tmp_path, SETTINGS)
    normal = next(r for r in rows if (r.map, r.traffic) == ("town-a", "normal"))
    assert normal.episodes == 4 and normal.mean["CR"] == 0.0  # its first 4, this report's episodes
    assert "abc1234" in source and "16 of its 32 episodes" in source
    other = goals.follower_rows(tmp_path, SETTINGS | {"editor_backend": "resample"})
    assert other[0] == [] and "editor_backend" in other[1]
    fewer = goals.follower_rows(tmp_path, SETTINGS | {"episodes": 9})
    assert fewer[0] == [] and "8 episodes per cell" in fewer[1]
    # a policy meeting every bound on town-a, and sac missing the challenging one
    policy = cells("vilta-x2", "vx-s0", {"normal": 0, "challenging": 1})  # CR 0.25: on the bound
    policy += cells("sac", "sac-s0", {"normal": 0, "challenging": 2})
    lines = goals.goals_markdown(table(policy), (rows, source), ["sac", "vilta-x2"], "town-a")
    assert goal_row(lines, "| vilta-x2 |").endswith("| yes |")
    alone = goals.goals_markdown(table(policy[-16:]), (rows, source), ["sac", "vilta-x2"], "town-a")
    assert "None read yet" in "\n".join(alone) and goal_row(alone, "| sac |")  # sac's runs only
    assert goal_row(lines, "| sac |").endswith("| no |")
    assert goal_row(lines, f"| {FOLLOWER_MODEL} |").startswith(f"| {FOLLOWER_MODEL} | 1 | 1.00 | 0.00 |")
