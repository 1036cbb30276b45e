"""The train bench's windows over a run's metrics rows (``benchmarks.train``)."""

from __future__ import annotations

from benchmarks.train import learning_window, training_window


def _rows(points: list[tuple[float, int, int]]) -> list[dict]:
    return [{"time": t, "env_steps": s, "updates": u} for t, s, u in points]


def test_the_learning_window_is_the_steady_part_before_the_budget() -> None:
    rows = _rows([(0, 0, 0), (1, 500, 0), (2, 600, 40), (3, 700, 140), (4, 800, 240), (5, 900, 340),
                  (6, 1000, 440), (7, 1000, 500)])  # fmt: skip
    a, b = learning_window(rows, steps=1000)
    assert (a["time"], b["time"]) == (3, 5)  # 20% of the learning phase dropped, the budget row out
    assert learning_window(rows[:3], steps=1000) is None


def test_the_training_window_spans_the_phases_when_rows_come_one_per_phase() -> None:
    rows = _rows([(0, 0, 0), (1, 300, 0), (80, 400, 64), (160, 560, 128), (240, 560, 192),
                  (320, 560, 256), (321, 560, 256)])  # fmt: skip
    assert learning_window(rows, steps=556) is None  # one learning row before the budget: too few
    a, b = training_window(rows, steps=556)
    assert (a["updates"], b["updates"], b["time"] - a["time"]) == (64, 256, 240)
    assert training_window(rows[:3], steps=556) is None
