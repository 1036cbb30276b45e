"""The train bench's windows over a run's metrics rows (``benchmarks.train``)."""

from __future__ import annotations

import multiprocessing
import os

import pytest

from benchmarks import train as bench_train
from benchmarks.train import learning_window, training_window
from proto.cpus import usable_cpus


def _rows(points: list[tuple[float, int, int]]) -> list[dict]:
    return [{"time": t, "env_steps": s, "updates": u} for t, s, u in points]


def test_the_learning_window_is_the_steady_part_before_the_budget() -> None:
    rows = _rows([(0, 0, 0), (1, 500, 0), (2, 600, 40), (3, 700, 140), (4, 800, 240), (5, 900, 340),
                  (6, 1000, 440), (7, 1000, 500)])  # fmt: skip
    a, b = learning_window(rows, steps=1000)
    assert (a["time"], b["time"]) == (3, 5)  # 20% of the learning phase dropped, the budget row out
    assert learning_window(rows[:3], steps=1000) is None


def test_the_learning_window_starts_after_the_helper_probes_first_choice_where_it_made_one() -> None:
    rows = _rows([(0, 0, 0), (1, 500, 0), (2, 600, 40), (3, 700, 140), (4, 800, 240), (5, 900, 340),
                  (6, 1000, 440), (7, 1100, 540), (8, 1200, 640), (9, 1200, 700)])  # fmt: skip
    for row, probes in zip(rows, [0, 0, 0, 0, 0, 1, 1, 1, 1, 1], strict=True):
        row["update_helper_probes"] = probes
    a, b = learning_window(rows, steps=1200)
    assert (a["time"], b["time"]) == (6, 7)  # from the choice (t 5), less 20% of its span; budget out
    plain = [{k: v for k, v in row.items() if k != "update_helper_probes"} for row in rows]
    for row in rows[7:]:
        row["update_helper_probes"] = 0  # a choice with too few rows after it: the whole phase
    times = [tuple(row["time"] for row in learning_window(r, steps=1200) or ()) for r in (rows, plain)]
    assert times[0] == times[1] == (3, 7)


def test_the_training_window_spans_the_phases_when_rows_come_one_per_phase() -> None:
    rows = _rows([(0, 0, 0), (1, 300, 0), (80, 400, 64), (160, 560, 128), (240, 560, 192),
                  (320, 560, 256), (321, 560, 256)])  # fmt: skip
    assert learning_window(rows, steps=556) is None  # one learning row before the budget: too few
    a, b = training_window(rows, steps=556)
    assert (a["updates"], b["updates"], b["time"] - a["time"]) == (64, 256, 240)
    assert training_window(rows[:3], steps=556) is None


@pytest.mark.skipif(len(usable_cpus()) < 2, reason="needs a core for the learner and one for the load")
def test_the_loaded_limit_times_the_learner_beside_real_env_stepping(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bench_train, "LIMIT_UPDATES", 30)
    own = os.sched_getaffinity(0)
    cpus = usable_cpus()
    # loaded_limit waits (at a barrier) until the load has made its env and stepped it, so a load
    # that cannot step the town fails here
    figures = bench_train.loaded_limit(str(cpus[0]), str(cpus[1]), processes=1)
    assert os.sched_getaffinity(0) == own  # the bench's own affinity is given back
    assert figures["learner_limit_updates_per_s.vector.pinned_idle"] > 0
    assert figures["learner_limit_updates_per_s.vector.loaded"] > 0
    assert figures["learner_loaded_vs_idle"] == pytest.approx(
        figures["learner_limit_updates_per_s.vector.loaded"]
        / figures["learner_limit_updates_per_s.vector.pinned_idle"]
    )
    assert not multiprocessing.active_children()  # the load processes are gone
