"""Scene figures: building an EditRequest (states, T_base, lanes, the VLM picture as PNG)."""

from __future__ import annotations

import time

import gymnasium
import numpy as np

import actors  # noqa: F401  (registers vilta/Town-v0)
from actors.adversary.scene import build_request
from actors.driver import RouteFollower

TARGETS = {"scene_build_ms.p50": ("<=", 10.0)}


def run(quick: bool = False) -> dict[str, float]:
    env = gymnasium.make("vilta/Town-v0", config={"map": "town-a"})
    world = env.unwrapped
    times: list[float] = []
    seed = 0
    while len(times) < (20 if quick else 200) and seed < 200:
        env.reset(seed=seed)
        seed += 1
        driver = RouteFollower(world)
        for _ in range(150):
            _, _, terminated, truncated, _ = env.step(driver.action())
            if terminated or truncated:
                break
            choice = world.adversary.choose()
            if choice is None:
                continue
            start = time.perf_counter()
            build_request(world, choice, request_id="bench", horizon=40)
            times.append((time.perf_counter() - start) * 1e3)
    times = times[1:]  # the first build draws the map at the VLM's resolution (cached after)
    return {
        "scene_build_ms.p50": float(np.percentile(times, 50)),
        "scene_build_ms.p99": float(np.percentile(times, 99)),
    }
