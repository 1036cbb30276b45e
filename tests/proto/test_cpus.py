"""The CPU split the launcher pins and the learner sizes its threads by (proto/cpus.py)."""

from __future__ import annotations

import os

import pytest
from hypothesis import given
from hypothesis import strategies as st

from proto.cpus import cpu_split, format_cpu_list, learner_threads, parse_cpu_list, usable_cpus


@pytest.mark.parametrize(
    ("text", "cpus"),
    [("0", [0]), ("1-3", [1, 2, 3]), ("0-2,5", [0, 1, 2, 5]), (" 4 , 0-1 ", [0, 1, 4]), ("2,2", [2])],
)
def test_cpu_lists_parse(text: str, cpus: list[int]) -> None:
    assert parse_cpu_list(text) == cpus


@pytest.mark.parametrize(
    ("text", "message"),
    [("", "'' is not a CPU id"), ("a", "'a' is not a CPU id"), ("3-1", "runs backwards"), ("0,-1", "'-1'")],
)
def test_bad_cpu_lists_name_the_fault(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_cpu_list(text)


@given(st.sets(st.integers(0, 300), min_size=1))
def test_format_is_the_inverse_of_parse(cpus: set[int]) -> None:
    text = format_cpu_list(list(cpus))
    assert parse_cpu_list(text) == sorted(cpus)
    assert text.count(",") < len(cpus)  # runs are written as ranges


def test_the_learner_gets_the_first_cores_and_the_others_the_rest() -> None:
    assert cpu_split(1, [0, 1]) == ("0", "1")
    assert cpu_split(8, list(range(16))) == ("0-7", "8-15")
    assert cpu_split(2, [2, 3, 6, 7]) == ("2-3", "6-7")


@pytest.mark.parametrize(("threads", "cpus"), [(1, [0]), (2, [0, 1]), (4, [0, 1, 2]), (0, [0, 1])])
def test_no_split_that_leaves_a_side_without_a_core(threads: int, cpus: list[int]) -> None:
    assert cpu_split(threads, cpus) is None


def test_learner_threads_default_is_half_the_cores() -> None:
    assert learner_threads(3) == 3
    assert learner_threads(0) == max(1, (os.cpu_count() or 2) // 2)


def test_usable_cpus_are_this_process_affinity() -> None:
    assert usable_cpus() == sorted(os.sched_getaffinity(0))
