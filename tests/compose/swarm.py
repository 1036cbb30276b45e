"""The topology on Docker Swarm: the compose file deployed as a stack, the actors scaled mid-run.

The check, on a real engine (a single-node swarm; the image built first by ``tests.compose``)::

    docker swarm init (unless this engine is in a swarm already; left again at the end)
    python -m services.up.swarm -f docker-compose.yml -f docker-compose.swarm.yml > stack.yml
    docker stack deploy -c stack.yml       (1 actor, a small STEPS, free ports)
    env steps moving -> docker service scale actor=3 -> the learner sees 3 actors' streams
    docker service scale actor=1 -> the two removed actors flush and announce their chunks
    the learner's task completes -> runs/<id>/summary.json: every replica's stream, 0 lost
    docker stack rm -> no task of the stack left
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from tests.compose.harness import COMPOSE, REPO, STEPS, CheckFailed, free_port, say, wait_for
from tests.compose.stack import env_steps

SWARM = REPO / "docker-compose.swarm.yml"


def docker(
    *args: str, env: dict[str, str] | None = None, check: bool = True
) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(["docker", *args], capture_output=True, text=True, env=env, timeout=600)
    if check and result.returncode != 0:
        raise CheckFailed(
            f"docker {' '.join(args)}: exit {result.returncode}: {result.stderr.strip()[-800:]}"
        )
    return result


def swarm_state() -> str:
    return docker("info", "--format", "{{.Swarm.LocalNodeState}}").stdout.strip()


def tasks(stack: str, service: str) -> list[str]:
    """The current states of the service's tasks that Swarm still wants (``Running 5 seconds ago``...)."""
    out = docker(
        "service",
        "ps",
        f"{stack}_{service}",
        "--filter",
        "desired-state=running",
        "--format",
        "{{.CurrentState}}",
    ).stdout
    return [line for line in out.splitlines() if line.strip()]


def streams_seen(run_dir: Path) -> int:
    """The actor streams that had delivered chunks at the learner's last ``metrics.jsonl`` row."""
    metrics = run_dir / "metrics.jsonl"
    for line in reversed(metrics.read_text().splitlines() if metrics.is_file() else []):
        try:
            return int(json.loads(line).get("streams", 0))
        except ValueError:  # a row being written
            continue
    return 0


def learner_done(stack: str) -> bool:
    out = docker("service", "ps", f"{stack}_learner", "--format", "{{.CurrentState}}").stdout
    states = [line for line in out.splitlines() if line.strip()]
    if any(s.startswith(("Failed", "Rejected")) for s in states):
        raise CheckFailed(f"the learner's task failed: {states}")
    return any(s.startswith("Complete") for s in states)


def run(env: dict[str, str]) -> dict:
    """The swarm check; returns its figures (raises CheckFailed on the first thing that is wrong)."""
    joined = False
    if swarm_state() != "active":
        docker("swarm", "init", "--advertise-addr", "127.0.0.1")
        joined = True
        say("single-node swarm initialised")
    stack = f"vilta-st-{int(time.time()) % 100000}"
    run_id = f"swarm-test-{time.strftime('%Y%m%d-%H%M%S')}"
    steps = STEPS
    env = env | {
        "STEPS": str(steps),
        "LEARNING_STARTS": str(steps // 5),
        "RUN_ID": run_id,
        "ZENOH_PORT": str(free_port()),
        "EDITOR_PORT": str(free_port()),
        "ACTORS": "1",
        "ENVS_PER_ACTOR": "2",
        "RATIO": "2",
        "EDIT_DEADLINE_S": "5",
    }
    run_dir = REPO / "runs" / run_id
    stack_file = REPO / "runs" / f"{stack}.yml"
    stack_file.parent.mkdir(exist_ok=True)
    rendered = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.up.swarm",
            "-f",
            str(COMPOSE),
            "-f",
            str(SWARM),
            "-o",
            str(stack_file),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
    )
    if rendered.returncode != 0:
        raise CheckFailed(f"services.up.swarm: {rendered.stderr.strip()}")
    figures: dict = {"stack": stack, "run_id": run_id, "steps": steps}
    started = time.monotonic()
    try:
        docker("stack", "deploy", "-c", str(stack_file), stack, env=env)
        say(f"stack {stack} deployed (1 actor), run {run_id}, STEPS={steps}")
        wait_for("env steps past a fifth of the run", lambda: env_steps(run_dir) >= steps // 5 or None, 900)
        at_up = env_steps(run_dir)
        docker("service", "scale", "--detach", f"{stack}_actor=3")
        wait_for(
            "3 actor tasks running",
            lambda: sum(s.startswith("Running") for s in tasks(stack, "actor")) == 3 or None,
            600,
        )
        say(f"scaled to 3 actors at {at_up} env steps")
        wait_for("chunks from 3 actor streams", lambda: streams_seen(run_dir) >= 3 or None, 600)
        at_down = env_steps(run_dir)
        docker("service", "scale", "--detach", f"{stack}_actor=1")
        wait_for("1 actor task left", lambda: len(tasks(stack, "actor")) == 1 or None, 300)
        say(f"scaled back to 1 actor at {at_down} env steps")
        wait_for("the learner's task to complete", lambda: learner_done(stack) or None, 1800, every_s=3)
        figures["run_s"] = round(time.monotonic() - started, 1)
        say(f"learner completed after {figures['run_s']} s")
    finally:
        docker("stack", "rm", stack, check=False)
        wait_for(
            "no container of the stack left",
            lambda: (
                not docker(
                    "ps", "-aq", "--filter", f"label=com.docker.stack.namespace={stack}"
                ).stdout.strip()
                or None
            ),
            300,
            every_s=2,
        )
        stack_file.unlink(missing_ok=True)
        if joined:
            docker("swarm", "leave", "--force", check=False)

    summary = json.loads((run_dir / "summary.json").read_text())
    streams = summary.get("per_stream", [])
    actors = {s["actor_id"] for s in streams if s["received"] > 0}
    if len(actors) < 3:
        raise CheckFailed(f"the learner saw {len(actors)} actor replicas' streams, not 3: {streams}")
    if summary.get("lost_chunks") != 0 or any(s["lost"] for s in streams):
        raise CheckFailed(f"chunks lost across the scaling: {summary.get('lost_chunks')}, streams {streams}")
    silent = [s for s in streams if s["announced"] is None]
    if silent:
        raise CheckFailed(f"replicas whose drain never reached the learner: {silent}")
    if int(summary.get("env_steps", 0)) < steps:
        raise CheckFailed(f"summary.json: {summary.get('env_steps')} env steps, fewer than STEPS={steps}")
    figures |= {
        "env_steps": summary["env_steps"],
        "scaled_up_at": at_up,
        "scaled_down_at": at_down,
        "streams": [{k: s[k] for k in ("actor_id", "received", "announced", "lost")} for s in streams],
        "lost_chunks": summary["lost_chunks"],
    }
    say(
        f"summary.json: {summary['env_steps']} env steps from {len(actors)} replicas' streams, "
        f"{summary['lost_chunks']} lost; every stream announced: "
        + ", ".join(f"{s['actor_id']} {s['received']}/{s['announced']}" for s in streams)
    )
    return figures
