"""Beyond one machine: actors of a second compose project train the learner of the first.

Two projects, two Docker networks that Docker keeps apart; the only way between them is the router's
port, published on the host, as it would be on a main host that actor machines dial::

    project "main"  (docker-compose.yml + docker-compose.prod.yml, ACTORS=0)
        router (auth + ACL) --published--> host:ZENOH_PORT
        editor, scheduler, learner                  ^
    project "remote" (docker-compose.actors.yml)    |
        actor x2 --ZENOH_CONNECT=tcp/host.docker.internal:ZENOH_PORT, user vilta-actor

It checks that a remote container cannot reach the router's container address (the networks are
really apart), that the remote actors' chunks make the run (learner exit 0, no lost chunks, chunks
from the remote actors only), and that both projects come down with no container left.
"""

from __future__ import annotations

import json
import os
import secrets
import tempfile
import time
from pathlib import Path

from tests.compose.harness import (
    ACTORS,
    COMPOSE,
    PROD,
    REPO,
    STEPS,
    CheckFailed,
    Project,
    check_owned,
    free_port,
    say,
    wait_for,
)


def router_address(project: Project) -> str:
    """The router container's IP on its project's network."""
    container = project.service("router")[0]["Name"]
    result = project.compose(
        "exec",
        "-T",
        "router",
        "python",
        "-c",
        "import socket; print(socket.gethostbyname(socket.gethostname()))",
    )
    address = result.stdout.strip()
    if not address:
        raise CheckFailed(f"no address for {container}")
    return address


def reachable(project: Project, host: str, port: int) -> bool:
    """Whether a one-off container of ``project`` opens a TCP connection to ``host:port`` in 3 s."""
    probe = (
        "import socket, sys\n"
        f"s = socket.socket(); s.settimeout(3)\n"
        f"sys.exit(0 if s.connect_ex(({host!r}, {port})) == 0 else 1)\n"
    )
    result = project.compose(
        "run", "--rm", "--no-deps", "-T", "--entrypoint", "python", "actor", "-c", probe, check=False
    )
    if result.returncode not in (0, 1):  # the probe itself did not run
        raise CheckFailed(f"the reachability probe failed (exit {result.returncode}): {result.stderr}")
    return result.returncode == 0


def run(env: dict[str, str]) -> dict:
    """The two-project check; returns its figures (CheckFailed on the first thing that is wrong)."""
    run_id = f"compose-remote-{time.strftime('%Y%m%d-%H%M%S')}"
    zenoh_port = free_port()
    service_password, actor_password = secrets.token_urlsafe(18), secrets.token_urlsafe(18)
    with tempfile.TemporaryDirectory(prefix="vilta-ct-") as secrets_dir:
        credentials = Path(secrets_dir) / "zenoh_credentials"
        credentials.write_text(f"vilta-service:{service_password}\nvilta-actor:{actor_password}\n")
        credentials.chmod(0o600)
        common = env | {"STEPS": str(STEPS), "ENVS_PER_ACTOR": "2", "RATIO": "2", "EDIT_DEADLINE_S": "5"}
        main = Project(
            f"vilta-main-{os.getpid()}",
            [COMPOSE, PROD],
            common
            | {
                "RUN_ID": run_id,
                "LEARNING_STARTS": str(STEPS // 5),
                "ACTORS": "0",
                "ZENOH_PORT": str(zenoh_port),
                "EDITOR_PORT": str(free_port()),
                "ZENOH_CREDENTIALS_FILE": str(credentials),
                "ZENOH_SERVICE_PASSWORD": service_password,
                "ZENOH_ACTOR_PASSWORD": actor_password,
            },
        )
        remote = Project(
            f"vilta-remote-{os.getpid()}",
            [ACTORS],
            common
            | {
                "ACTORS": "2",
                "ZENOH_CONNECT": f"tcp/host.docker.internal:{zenoh_port}",
                "ZENOH_ACTOR_PASSWORD": actor_password,
            },
        )
        run_dir = REPO / "runs" / run_id
        figures: dict = {"run_id": run_id, "steps": STEPS}
        started = time.monotonic()
        say(f"{main.name}: router (auth + ACL), editor, scheduler, learner; no actors; run {run_id}")
        with main.running():
            main.wait_healthy(["router", "editor"])
            address = router_address(main)
            say(f"{main.name} healthy; router container at {address}:{zenoh_port}, published on the host")
            if reachable(remote, address, zenoh_port):
                raise CheckFailed(f"{remote.name} reaches the router container {address} directly")
            if not reachable(remote, "host.docker.internal", zenoh_port):
                raise CheckFailed(f"{remote.name} cannot reach the router's published port {zenoh_port}")
            say(f"{remote.name}: router container address unreachable, published port reachable")
            with remote.running():
                say(
                    f"{remote.name}: 2 actors up as vilta-actor, "
                    f"ZENOH_CONNECT=tcp/host.docker.internal:{zenoh_port}"
                )
                code = wait_for("the learner to exit", lambda: main.exit_code("learner"), 1800, every_s=2)
                if code != 0:
                    raise CheckFailed(f"the learner exited with {code}")
                figures["run_s"] = round(time.monotonic() - started, 1)
                actor_codes = [c.get("ExitCode") for c in remote.service("actor")]
                say(f"learner exited 0 after {figures['run_s']} s; remote actors' exit codes {actor_codes}")
    # UID/GID exported here (make compose-test): the path of a user who sets them.
    check_owned([run_dir, run_dir / "checkpoints", run_dir / "summary.json", run_dir / "policy.bin"])
    summary = json.loads((run_dir / "summary.json").read_text())
    streams = {s["actor_id"] for s in summary.get("per_stream", [])}
    if summary.get("lost_chunks") != 0:
        raise CheckFailed(f"summary.json reports {summary.get('lost_chunks')} lost chunks")
    if int(summary.get("env_steps", 0)) < STEPS:
        raise CheckFailed(f"summary.json: {summary.get('env_steps')} env steps, fewer than STEPS={STEPS}")
    if len(streams) != 2:
        raise CheckFailed(f"chunks came from {sorted(streams)}, not the 2 remote actors")
    figures |= {
        "env_steps": summary["env_steps"],
        "chunks": summary.get("chunks"),
        "lost_chunks": summary["lost_chunks"],
        # Chunks the actors' `drained` reports announced (None: no report reached the learner).
        "announced": {s["actor_id"]: s.get("announced") for s in summary.get("per_stream", [])},
        "actors": sorted(streams),
    }
    say(
        f"summary.json: {summary['env_steps']} env steps, {summary.get('chunks')} chunks from "
        f"{sorted(streams)}, {summary['lost_chunks']} lost"
    )
    return figures
