"""Faults (issue "Faults"): each kills one real process of a running ``make train`` with SIGKILL and
checks what the design promises. Every test is bounded; waits are on conditions, never on timing.

- editor killed mid-run: training goes on, encounters fall back (and are counted), the launcher
  restarts the editor (``restart: on-failure``) and edits resume by themselves;
- an actor killed: the learner goes on, the launcher restarts the actor (a new incarnation), the run
  finishes with exit 0, and the summary accounts for every chunk of every incarnation;
- the learner killed, then ``make train RESUME=<run>``: it continues from the last checkpoint and the
  summary says how many transitions were lost;
- the router killed and restarted by the launcher: every service reconnects by itself and the run
  finishes with exit 0, training on after the restart.
"""

from __future__ import annotations

import re
import socket
import time
import urllib.request

import pytest
import torch

from tests.e2e.stack import Stack, read_jsonl, write_fault_config

pytestmark = pytest.mark.e2e

FINAL_LINE = re.compile(
    r"\[actor\.(?P<replica>\d+)\] [^\n]*?actor \S+: \d+ steps, \d+ episodes, (?P<sent>\d+) chunks sent"
)


def restarted(stack: Stack, label: str, old_pid: int) -> int | None:
    """The new pid of ``label`` once the launcher has restarted it (None before)."""
    replica = stack.replica(label)
    pid = stack.running_pid(label)
    return pid if replica.get("restarts", 0) >= 1 and pid not in (None, old_pid) else None


def last_row(stack: Stack) -> dict:
    rows = stack.metrics()
    return rows[-1] if rows else {}


def edits_after(stack: Stack, since: float, status: str = "edited") -> list[dict]:
    """Edits the editor logged (``edits.jsonl``) after ``since`` with the given status."""
    return [
        row
        for row in read_jsonl(stack.run_dir / "edits.jsonl")
        if row.get("time", 0) > since and (row.get("response") or {}).get("status") == status
    ]


def check_accounting(summary: dict, lost_in_transit: int = 0) -> None:
    """The chunk counts add up: per stream, and streams to totals; lost/dropped are integers.

    ``lost_in_transit``: chunks a drained stream may have lost on the wire (a router that dies takes
    the puts of the moment before its clients notice with it); they must be counted as lost."""
    streams = summary["per_stream"]
    for key in (
        "chunks",
        "lost_chunks",
        "dropped_by_actors",
        "announced_chunks",
        "lost_transitions_on_resume",
    ):
        assert isinstance(summary[key], int) and summary[key] >= 0, (key, summary[key])
    assert summary["chunks"] == sum(s["received"] for s in streams)
    assert summary["lost_chunks"] == sum(s["lost"] for s in streams)
    assert summary["announced_chunks"] == sum(s["announced"] or 0 for s in streams)
    for s in streams:
        if s["announced"] is not None:  # drained: the learner waited for every announced chunk
            assert s["received"] + s["lost"] == s["announced"] and s["lost"] <= lost_in_transit, s


UNAVAILABLE = re.compile(r"fell back to T_base: (editor unavailable|no_editor)")
"""An actor's log line for an encounter that found no editor (zero replies, or the query failed)."""


@pytest.mark.timeout(300)
def test_editor_killed_mid_run_falls_back_and_resumes(stacks, tmp_path) -> None:
    config = write_fault_config(tmp_path)  # short episodes, frequent encounters
    # UTD 1/4: a cheaper learner leaves the CPU to the simulation, so encounters come often.
    env = {"GRADIENT_STEPS": "16"}
    stack = stacks("e2e-editor", RATIO=1, STEPS=0, ACTORS=1, LEARNING_STARTS=300, CONFIG=config, env=env)
    stack.wait_for(lambda: edits_after(stack, 0.0), "a first edit served over Zenoh")
    before = stack.wait_for(lambda: last_row(stack), "a metrics row")

    # Kill the editor; the launcher restarts it. An encounter during the outage falls back; the
    # outage is short, so kill again (the restart backoff doubles) until one did, at most 4 times.
    for kills in range(1, 5):
        old = stack.kill("editor")
        stack.wait_for(
            lambda: restarted(stack, "editor", old) and stack.replica("editor")["restarts"] == kills,  # noqa: B023
            "the launcher to restart the editor",
        )
        restart_time = time.time()
        stack.wait_for(lambda: edits_after(stack, restart_time), "an edit by the restarted editor")  # noqa: B023
        if UNAVAILABLE.search(stack.log("actor")):
            break
    assert UNAVAILABLE.search(stack.log("actor")), f"no encounter fell back in {kills} outages"
    assert "restarting editor" in stack.log("up")

    # the fallbacks are counted, and the actor gets edits again after them, by itself
    stack.wait_for(lambda: last_row(stack).get("edits.fallback", 0) >= 1, "the learner to count a fallback")
    stack.wait_for(
        lambda: "edits resumed" in stack.log("actor")[UNAVAILABLE.search(stack.log("actor")).end() :],
        "the actor to get edits again after the fallback",
    )
    # training went on all along
    stack.wait_for(
        lambda: (
            last_row(stack).get("updates", 0) > before.get("updates", 0)
            and last_row(stack)["env_steps"] > before["env_steps"]
        ),
        "training to go on",
    )
    assert stack.replica("editor")["restarts"] == kills

    stack.interrupt()  # an unbounded run (STEPS=0) ends with Ctrl-C: the learner checkpoints
    code = stack.wait_exit()
    summary = stack.summary()
    assert summary, f"no summary.json after the Ctrl-C (make train exited {code})\n{stack.tail()}"
    assert summary["edits"].get("fallback", 0) >= 1 and summary["edits"].get("edited", 0) >= 1, summary[
        "edits"
    ]
    assert (stack.run_dir / "checkpoints" / "latest.pt").is_file()


@pytest.mark.timeout(300)
def test_actor_killed_is_restarted_and_the_run_finishes(stacks) -> None:
    steps = 1800
    stack = stacks("e2e-actor", RATIO=2, STEPS=steps, ACTORS=2, LEARNING_STARTS=300)
    stack.wait_for(lambda: last_row(stack).get("env_steps", 0) >= 300, "the actors to stream transitions")

    old = stack.kill("actor.1")
    at_kill = last_row(stack)
    stack.wait_for(lambda: restarted(stack, "actor.1", old), "the launcher to restart actor.1")
    assert "restarting actor.1" in stack.log("up")
    assert stack.wait_exit() == 0, stack.tail()

    summary = stack.summary()
    assert summary["stop_reason"] == "finished" and summary["env_steps"] >= steps
    assert summary["env_steps"] > at_kill["env_steps"] and summary["updates"] > at_kill["updates"]
    check_accounting(summary)
    replica1 = f"{socket.gethostname()}-1"
    streams = summary["per_stream"]
    killed = [s for s in streams if s["announced"] is None]
    assert len(killed) == 1 and killed[0]["actor_id"] == replica1, streams  # it never said `drained`
    new_incarnation = [s for s in streams if s["actor_id"] == replica1 and s["announced"] is not None]
    assert len(new_incarnation) == 1, streams  # the restarted actor: a new incarnation, drained
    assert new_incarnation[0]["incarnation"] != killed[0]["incarnation"]
    assert len(streams) == 3, streams
    # lost chunks come only from the killed incarnation (gaps in what it sent before it died)
    assert summary["lost_chunks"] == killed[0]["lost"]
    logged = {int(m["replica"]): int(m["sent"]) for m in FINAL_LINE.finditer(stack.log("actor"))}
    assert logged[1] == new_incarnation[0]["announced"], logged  # the killed one printed nothing
    assert sum(logged.values()) == summary["announced_chunks"], (logged, summary["announced_chunks"])


@pytest.mark.timeout(360)
def test_learner_killed_then_resumed_from_its_checkpoint(stacks) -> None:
    env = {"CHECKPOINT_EVERY": "128"}  # a checkpoint every other training phase (64 updates each)
    stack = stacks("e2e-learner", RATIO=2, STEPS=0, ACTORS=1, LEARNING_STARTS=300, env=env)
    checkpoint = stack.run_dir / "checkpoints" / "latest.pt"
    # Kill it one phase after a checkpoint, so that it dies with data the checkpoint does not hold.
    stack.wait_for(
        lambda: last_row(stack).get("updates", 0) >= 192 and last_row(stack)["updates"] % 128 == 64,
        "a checkpoint, then one more training phase",
    )
    stack.kill("learner")
    code = stack.wait_exit()  # the launcher stops the stack when the learner dies (--exit-code-from)
    assert code != 0
    assert stack.status()["result"] == 137, stack.status()
    assert not stack.leftovers(), "the launcher left processes behind"
    assert checkpoint.is_file()
    counters = torch.load(checkpoint, map_location="cpu", weights_only=False)["accounting"]["counters"]
    logged_before = stack.metrics()[-1]["env_steps"]  # the dead learner's last row
    assert counters["updates"] >= 64 and logged_before >= counters["env_steps"]

    more = counters["env_steps"] + 600
    resumed = stacks("e2e-learner", RESUME=stack.run_dir, STEPS=more, ACTORS=1, LEARNING_STARTS=300, env=env)
    assert resumed.wait_exit() == 0, resumed.tail()
    summary = resumed.summary()
    assert summary["resumed"] is True and summary["stop_reason"] == "finished"
    assert summary["resumed_from"]["env_steps"] == counters["env_steps"]
    assert summary["resumed_from"]["updates"] == counters["updates"]
    assert summary["env_steps"] >= more > counters["env_steps"]
    assert summary["updates"] > counters["updates"]
    # the report says what was lost: what the dead learner ingested after its last checkpoint
    assert summary["lost_transitions_on_resume"] == logged_before - counters["env_steps"]
    check_accounting(summary)
    assert "transitions" in resumed.log("learner") and "are lost" in resumed.log("learner")


def episodes_done(row: dict) -> int:
    return int(row.get("episodes.normal", 0)) + int(row.get("episodes.challenging", 0))


def editor_ready(stack: Stack) -> bool:
    """The editor's ``/readyz`` says 200 (its Zenoh session has a router)."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{stack.editor_port}/readyz", timeout=5) as answer:
            return answer.status == 200
    except OSError:
        return False


@pytest.mark.timeout(300)
def test_router_restarted_every_service_reconnects(stacks, tmp_path) -> None:
    steps, actors, envs = 2000, 2, 2
    config = write_fault_config(tmp_path)  # short episodes, frequent encounters: every path is busy
    stack = stacks(
        "e2e-router",
        RATIO=1,
        STEPS=steps,
        ACTORS=actors,
        ENVS_PER_ACTOR=envs,
        LEARNING_STARTS=300,
        CONFIG=config,
    )
    stack.wait_for(lambda: last_row(stack).get("updates", 0) >= 64, "training under way")

    at_kill = last_row(stack)
    old = stack.kill("router")
    stack.wait_for(lambda: restarted(stack, "router", old), "the launcher to restart the router")
    restart_time = time.time()
    # everyone reconnects by itself:
    stack.wait_for(  # actors -> learner (transitions, liveliness) and the learner trains on
        lambda: (
            last_row(stack).get("env_steps", 0) > at_kill["env_steps"] + 256
            and last_row(stack).get("updates", 0) > at_kill["updates"] + 64
        ),
        "transitions and updates after the router restart",
    )
    stack.wait_for(lambda: edits_after(stack, restart_time), "an edit query answered after the restart")
    stack.wait_for(  # episodes that began after the restart have ended: the scheduler answers
        lambda: episodes_done(last_row(stack)) > episodes_done(at_kill) + actors * envs,
        "episodes scheduled after the restart",
    )
    if stack.running:
        assert stack.wait_for(lambda: editor_ready(stack) or not stack.running, "the editor's /readyz")
    assert stack.wait_exit() == 0, stack.tail()

    summary = stack.summary()
    assert summary["stop_reason"] == "finished" and summary["env_steps"] >= steps
    assert summary["acted_version_max"] > at_kill["version"], "no policy broadcast reached the actors"
    check_accounting(summary, lost_in_transit=1)  # a put racing the router's death is lost, and counted
    assert all(s["announced"] is not None for s in summary["per_stream"]), summary["per_stream"]
    assert stack.replica("router")["restarts"] == 1
    for label in ("editor", "scheduler", "actor.1", "actor.2"):
        assert stack.replica(label)["restarts"] == 0, (label, stack.replica(label))
