"""The issue's end-to-end check: ``make train RATIO=2 STEPS=<small> ACTORS=2 LEARNING_STARTS=<small>``.

Through the compose file and the launcher, as a user runs it: exit code 0; the run's files exist; at
least one gradient update ran and the actors acted with a broadcast policy version; the learner
ingested every chunk the actors sent (0 lost, and the count agrees with what each actor announced
and logged); the realised challenging share follows the ratio exactly; at least one edit came back
``edited``.
"""

from __future__ import annotations

import os
import re

import pytest

from proto.cpus import cpu_split, learner_threads, parse_cpu_list, usable_cpus
from tests.e2e.stack import read_jsonl

pytestmark = pytest.mark.e2e

RATIO = 2
STEPS = 2500
"""Small, but long enough that a few challenging episodes finish (each may hold an edit)."""
FINAL_LINE = re.compile(
    r"actor (?P<id>\S+): \d+ steps, \d+ episodes, (?P<sent>\d+) chunks sent, (?P<dropped>\d+)"
)


def actor_totals(log: str) -> dict[str, int]:
    """Chunks each actor says it sent, from its last log line (``N chunks sent``)."""
    return {m["id"]: int(m["sent"]) for m in FINAL_LINE.finditer(log)}


@pytest.mark.timeout(420)
def test_make_train_end_to_end(stacks) -> None:
    stack = stacks("e2e-train", RATIO=RATIO, STEPS=STEPS, ACTORS=2, LEARNING_STARTS=400, SEED=0)
    # PIN_CPUS=auto: on a CPU learner with a core to spare, the learner has cores of its own
    split = cpu_split(learner_threads(), usable_cpus())
    if split is not None:
        learner = stack.wait_for(lambda: stack.running_pid("learner"), "the learner to run")
        actor = stack.wait_for(lambda: stack.running_pid("actor.1"), "actor 1 to run")
        assert sorted(os.sched_getaffinity(learner)) == parse_cpu_list(split[0])
        assert sorted(os.sched_getaffinity(actor)) == parse_cpu_list(split[1])
    code = stack.wait_exit(limit_s=360)
    assert code == 0, stack.tail()
    run = stack.run_dir

    # files
    for name in ("config.json", "checkpoints/latest.pt", "policy.bin", "summary.json"):
        assert (run / name).is_file(), f"{name} missing\n{stack.tail()}"
    assert read_jsonl(run / "metrics.jsonl"), "metrics.jsonl is empty"
    assert list((run / "tb").glob("events.out.tfevents.*")), "no TensorBoard event file"
    for service in ("router", "editor", "scheduler", "learner", "actor", "up"):
        assert stack.log(service), f"logs/{service}.log missing or empty"

    summary = stack.summary()
    assert summary["stop_reason"] == "finished", summary
    assert summary["env_steps"] >= STEPS
    assert summary["updates"] >= 1
    assert summary["acted_version_max"] >= 1, "the actors never acted with a broadcast version"
    assert summary["resumed"] is False

    # every chunk sent was ingested: none lost, each actor's announced total received in full
    assert summary["lost_chunks"] == 0, summary["per_stream"]
    assert summary["dropped_by_actors"] == 0
    streams = summary["per_stream"]
    assert len(streams) == 2 and all(s["announced"] is not None for s in streams), streams
    assert all(s["received"] == s["announced"] and s["lost"] == 0 for s in streams), streams
    assert summary["chunks"] == summary["announced_chunks"] == sum(s["received"] for s in streams)
    logged = actor_totals(stack.log("actor"))
    assert len(logged) == 2, stack.log("actor")[-2000:]
    assert sum(logged.values()) == summary["chunks"], (logged, summary["chunks"])
    assert {s["actor_id"]: s["announced"] for s in streams} == logged

    # the realised share follows the ratio exactly: episode k is challenging iff k % (R+1) == R
    schedule = summary["schedule"]
    assert schedule["ratio"] == RATIO
    assert schedule["issued"] >= 4
    assert schedule["challenging"] == schedule["issued"] // (RATIO + 1), schedule
    assert sum(schedule["by_actor"].values()) == schedule["issued"]
    assert summary["episodes"]["challenging"]["episodes"] >= 1, summary["episodes"]

    # the edit path works end to end
    assert summary["edits"].get("edited", 0) >= 1, (summary["edits"], stack.log("editor")[-2000:])
    assert (run / "edits.jsonl").is_file()
