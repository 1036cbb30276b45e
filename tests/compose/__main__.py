"""``make compose-test``: the compose files in real containers, where a Docker engine answers.

    python -m tests.compose                 # build the image once, then both checks
    python -m tests.compose --only stack    # one host: docker-compose.yml (tests/compose/stack.py)
    python -m tests.compose --only remote   # two projects, remote actors (tests/compose/remote.py)
    python -m tests.compose --only swarm    # a stack on a single-node swarm, actors scaled 1 -> 3 -> 1

Build settings come from the environment as compose reads them (BASE_IMAGE, TORCH_INDEX_URL,
PIP_FIND_LINKS, BUILD_NETWORK, DOCKER_BUILDKIT; on these machines ``eval "$(docker-engine.sh env)"``).
COMPOSE_TEST_STEPS sets the run length. Not part of the default ``pytest`` run (no ``test_`` files
here): it needs a Docker engine, and minutes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from tests.compose import remote, stack, swarm
from tests.compose.harness import CheckFailed, build_env, build_image, docker_answers, say

CHECKS = {"stack": stack.run, "remote": remote.run, "swarm": swarm.run}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.compose", description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=sorted(CHECKS), action="append", help="run only this check")
    parser.add_argument("--no-build", action="store_true", help="use the image as it is")
    args = parser.parse_args(argv)
    if not docker_answers():
        print(
            "compose-test: no Docker engine answers (docker info) or no Compose v2; nothing run",
            file=sys.stderr,
        )
        return 2
    env = build_env()
    started = time.monotonic()
    results: dict[str, object] = {}
    try:
        if not args.no_build:
            results["build_s"] = round(build_image(env), 1)
            say(f"image built in {results['build_s']} s")
        for name in args.only or list(CHECKS):
            check_started = time.monotonic()
            results[name] = CHECKS[name](env)
            say(f"{name}: passed in {time.monotonic() - check_started:.0f} s")
    except CheckFailed as failure:
        say(f"FAILED: {failure}")
        return 1
    results["wall_s"] = round(time.monotonic() - started, 1)
    say(f"all passed in {results['wall_s']} s: {json.dumps(results)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
