"""Joint encounters (``max_risky_agents``): k = 1 is today's single-agent adversary bit for bit, and
k = 2 plants, triggers and replays two risky agents together on real highway-env.

The k = 1 fixture ``data/k1_encounters.json`` was recorded with the code of commit 83c1cc2 (the
joint wire format, before the actors knew joint encounters) by :func:`record_k1_encounters`, the
generator below: 3 challenging episodes of town-a, the scripted backend in process, the route
follower driving, as ``tests/actors/test_engagement.py`` runs them. Per encounter it keeps the
maneuver, the trigger time, a sha256 of the response's ``T_final`` arrays and one of the risky car's
executed states over the edit horizon from the trigger.

Regenerate it with ``VILTA_REGENERATE_K1=1 .venv/bin/python -m pytest tests/actors/test_joint_encounter.py``
only where a change is meant to change the single-agent encounters: a change of the editor's
post-processing (B-spline, fusion, LQR) or of the scripted backend changes every ``T_final``, and
must regenerate this fixture in the same commit (saying so in its message).
"""

from __future__ import annotations

import hashlib
import json
import os
from concurrent.futures import Future
from pathlib import Path

import numpy as np
import pytest

from actors.driver import RouteFollower
from editor_service.backends import make_backend
from proto.edit import EditRequest, EditResponse, Trajectory
from services.serial import LocalEditSource
from tests.conftest import make_env

FIXTURE = Path(__file__).parent / "data" / "k1_encounters.json"
K1_SEEDS = (0, 1, 5)
TRAJECTORY_FIELDS = ("x", "y", "heading", "speed", "steering", "acceleration")


class Recording:
    """An edit source that answers by ``source`` and keeps every request and response."""

    def __init__(self, source: LocalEditSource) -> None:
        self.source = source
        self.requests: dict[str, EditRequest] = {}
        self.responses: dict[str, EditResponse] = {}

    def submit(self, request: EditRequest) -> Future[EditResponse]:
        self.requests[request.request_id] = request
        future = self.source.submit(request)
        future.add_done_callback(lambda f: self.responses.__setitem__(request.request_id, f.result()))
        return future


def trajectory_sha(t: Trajectory) -> str:
    """sha256 of a trajectory's arrays (float64 bytes, field by field; an absent field hashes as
    its name alone)."""
    h = hashlib.sha256()
    for name in TRAJECTORY_FIELDS:
        h.update(name.encode())
        values = getattr(t, name)
        if values is not None:
            h.update(np.asarray(values, dtype=np.float64).tobytes())
    return h.hexdigest()


def states_sha(rows: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(rows, dtype=np.float64).tobytes()).hexdigest()


def run_episode(source, seed: int, **config) -> tuple[object, dict, dict[int, list[tuple[float, ...]]]]:
    """One challenging episode of town-a (20 s, the route follower) and every car's state per frame
    (x, y, heading, speed, read before each frame's motion), by ``vehicle_id``."""
    env = make_env(map="town-a", **({"duration": 20.0} | config))
    world = env.unwrapped
    world.edit_source = source
    spec = world.random_episode(np.random.default_rng(seed), kind="challenging")
    states: dict[int, list[tuple[float, ...]]] = {}

    def record_frame() -> None:
        for v in world.road.vehicles:
            row = (float(v.position[0]), float(v.position[1]), float(v.heading), float(v.speed))
            states.setdefault(v.vehicle_id, []).append(row)

    world.before_frame = record_frame
    env.reset(seed=seed, options={"episode": spec})
    driver = RouteFollower(world)
    info: dict = {}
    while True:
        _, _, terminated, truncated, info = env.step(driver.action())
        if terminated or truncated:
            break
    env.close()
    return world, info, states


def executed_states(world, states, event: dict, vehicle_id: int) -> np.ndarray:
    """A car's states over the edit horizon from the encounter's trigger frame (fewer where the
    episode ended first)."""
    fps = world.config["simulation_frequency"]
    start = round(event["time_s"] * fps)
    rows = np.array(states[vehicle_id], dtype=float)
    return rows[start : start + int(world.config["edit_horizon"])]


def record_k1_encounters(local: LocalEditSource, **config) -> list[dict]:
    """The generator of ``data/k1_encounters.json`` (see the module docstring)."""
    out = []
    for seed in K1_SEEDS:
        source = Recording(local)
        world, info, states = run_episode(source, seed, **config)
        for event in info["adversary_events"]:
            response = source.responses.get(event["request_id"])
            out.append(
                {
                    "seed": seed,
                    "request_id": event["request_id"],
                    "maneuver": event["maneuver"],
                    "time_s": event["time_s"],
                    "status": event["status"],
                    "t_final_sha256": trajectory_sha(response.t_final) if response is not None else None,
                    "risky_states_sha256": states_sha(
                        executed_states(world, states, event, event["risky_id"])
                    ),
                }
            )
    return out


@pytest.fixture(scope="module")
def local():
    with LocalEditSource(make_backend("scripted")) as s:
        yield s


def test_k1_reproduces_todays_encounters_bit_for_bit(local) -> None:
    """Same seeds, same maneuvers, trigger times, T_finals and executed states as commit 83c1cc2."""
    recorded = record_k1_encounters(local)
    if os.environ.get("VILTA_REGENERATE_K1"):
        FIXTURE.parent.mkdir(exist_ok=True)
        FIXTURE.write_text(json.dumps(recorded, indent=1) + "\n")
    expected = json.loads(FIXTURE.read_text())
    assert len(expected) >= 3 and all(e["t_final_sha256"] for e in expected), "the fixture has no edits"
    assert recorded == expected, (
        f"k = 1 encounters differ from {FIXTURE.name} (recorded at commit 83c1cc2); regenerate it only "
        "where the single-agent encounters are meant to change (see the module docstring)"
    )


def test_the_k1_comparison_can_fail(local) -> None:
    """The fixture tells encounters apart: a different edit horizon changes the recording."""
    expected = json.loads(FIXTURE.read_text())
    changed = record_k1_encounters(local, edit_horizon=45)
    assert changed != expected
