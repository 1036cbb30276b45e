"""The whole topology in containers on one host: ``docker-compose.yml`` as ``docker compose up`` runs it.

The check, on a real Docker engine (the image built first by ``tests.compose``)::

    up -d (small STEPS, free ports, no UID/GID: the caller's own checkout names its owner)
    router, editor healthchecks  -> healthy
    POST /edit on the published editor port  -> 200, status edited
    env steps moving -> SIGKILL the editor container -> env steps still moving without it
    editor started again -> healthy again
    docker compose wait learner -> 0, the learner's exit code
    runs/<id>/summary.json: the steps, no lost chunks
    checkpoints, policy, edit log, summary on the host, owned by the caller's uid
    down -> no container of the project left
"""

from __future__ import annotations

import base64
import json
import os
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

from tests.compose.harness import (
    COMPOSE,
    REPO,
    STEPS,
    CheckFailed,
    Project,
    check_owned,
    free_port,
    say,
    wait_for,
)
from tests.editor_service.test_backends import make_request


def edit_body(request_id: str) -> dict:
    """A real edit request (the editor's own test scene) with a small BEV picture."""
    data = make_request("same_ahead", "sudden_brake", request_id=request_id).model_dump(mode="json")
    png = base64.b64encode(cv2.imencode(".png", np.full((64, 64, 3), 128, np.uint8))[1].tobytes()).decode()
    data["bev"] = data["bev"] | {"png_base64": png, "width_px": 64, "height_px": 64}
    return data


def env_steps(run_dir: Path) -> int:
    """The learner's env steps as far as its last ``metrics.jsonl`` row shows (0 before the first)."""
    metrics = run_dir / "metrics.jsonl"
    if not metrics.is_file():
        return 0
    lines = metrics.read_text().splitlines()
    for line in reversed(lines):
        try:
            return int(json.loads(line)["env_steps"])
        except (ValueError, KeyError):
            continue
    return 0


def run(env: dict[str, str]) -> dict:
    """The one-host check; returns its figures (raises CheckFailed on the first thing that is wrong)."""
    run_id = f"compose-test-{time.strftime('%Y%m%d-%H%M%S')}"
    editor_port = free_port()
    env = env | {
        "STEPS": str(STEPS),
        "LEARNING_STARTS": str(STEPS // 5),
        "RUN_ID": run_id,
        "ZENOH_PORT": str(free_port()),
        "EDITOR_PORT": str(editor_port),
        "ACTORS": "2",
        "ENVS_PER_ACTOR": "2",
        "RATIO": "2",  # every other episode challenging: the editor is asked during the run
        "EDIT_DEADLINE_S": "5",
    }
    if COMPOSE.stat().st_uid == os.getuid():
        # As a plain `docker compose up` sees it (bash exports no UID): the entrypoint has to find
        # the caller by itself, from the files of the checkout.
        env = {k: v for k, v in env.items() if k not in ("UID", "GID")}
    run_dir = REPO / "runs" / run_id
    project = Project(f"vilta-ct-{os.getpid()}", [COMPOSE], env)
    figures: dict = {"run_id": run_id, "steps": STEPS}
    started = time.monotonic()
    say(f"{project.name}: up, STEPS={STEPS}, run {run_id}")
    with project.running():
        figures["healthy_s"] = round(project.wait_healthy(["router", "editor"]), 1)
        say(f"router and editor healthy after {figures['healthy_s']} s")

        answer = httpx.post(
            f"http://127.0.0.1:{editor_port}/edit", json=edit_body("compose-test-1"), timeout=60
        )
        if answer.status_code != 200 or answer.json().get("status") != "edited":
            raise CheckFailed(f"POST /edit on the published port: {answer.status_code} {answer.text[:300]}")
        say(
            f"POST /edit on 127.0.0.1:{editor_port}: 200 "
            f"{answer.json()['status']} ({answer.json()['backend']})"
        )

        wait_for("env steps past a fifth of the run", lambda: env_steps(run_dir) >= STEPS // 5 or None, 600)
        project.compose("kill", "-s", "SIGKILL", "editor")
        at_kill = env_steps(run_dir)
        state = [c.get("State") for c in project.service("editor")]
        say(f"editor container killed (SIGKILL) at {at_kill} env steps; its state: {state}")
        wait_for(
            "env steps moving without the editor", lambda: env_steps(run_dir) >= at_kill + 128 or None, 600
        )
        figures["steps_without_editor"] = env_steps(run_dir) - at_kill
        state = [c.get("State") for c in project.service("editor")]
        say(f"training went on: {at_kill} -> {env_steps(run_dir)} env steps; editor state now {state}")
        project.compose("start", "editor")
        project.wait_healthy(["editor"])
        say("editor started again and healthy")

        # What the README's finite run does: `docker compose wait` returns the learner's exit code.
        code = project.compose("wait", "learner", check=False, timeout_s=1800).returncode
        if code != 0 or project.exit_code("learner") != 0:
            raise CheckFailed(f"the learner exited with {project.exit_code('learner')} (wait: {code})")
        figures["run_s"] = round(time.monotonic() - started, 1)
        say(f"learner exited 0 after {figures['run_s']} s")

    summary_path = run_dir / "summary.json"
    check_owned(
        [run_dir, run_dir / "checkpoints", summary_path, run_dir / "policy.bin", run_dir / "edits.jsonl"]
    )
    summary = json.loads(summary_path.read_text())
    if summary.get("lost_chunks") != 0:
        raise CheckFailed(f"summary.json reports {summary.get('lost_chunks')} lost chunks")
    if int(summary.get("env_steps", 0)) < STEPS:
        raise CheckFailed(f"summary.json: {summary.get('env_steps')} env steps, fewer than STEPS={STEPS}")
    edits = [json.loads(line) for line in (run_dir / "edits.jsonl").read_text().splitlines() if line]
    figures |= {
        "env_steps": summary["env_steps"],
        "chunks": summary.get("chunks"),
        "lost_chunks": summary["lost_chunks"],
        # Chunks the actors' `drained` reports announced (None: no report reached the learner).
        "announced": {s["actor_id"]: s.get("announced") for s in summary.get("per_stream", [])},
        "edits_logged": len(edits),
        "summary_edits": summary.get("edits"),
        "uid": os.getuid(),
    }
    say(
        f"summary.json: {summary['env_steps']} env steps, {summary.get('chunks')} chunks, "
        f"{summary['lost_chunks']} lost; {len(edits)} edits in edits.jsonl; files owned by uid {os.getuid()}"
    )
    return figures
