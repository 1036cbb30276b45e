"""World figures: the fast town against the reference (stock highway-env mechanics), and raw rates."""

from __future__ import annotations

import time

import gymnasium
import numpy as np

import actors  # noqa: F401  (registers vilta/Town-v0)
from actors.driver import RouteFollower

TARGETS = {
    "sim_speedup": (">=", 8.0),
    "env_steps_per_s.vector": (">=", 100.0),
    "env_steps_per_s.bev": (">=", 80.0),
    "bev_raster_ms.p50": ("<=", 0.5),
}


class _Runner:
    """Steps one env with the route follower, resetting with successive seeds."""

    def __init__(self, **config) -> None:
        self.env = gymnasium.make("vilta/Town-v0", config=config)
        self.seed = 0
        self.env.reset(seed=self.seed)
        self.driver = RouteFollower(self.env.unwrapped)

    def run(self, steps: int) -> float:
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = self.env.step(self.driver.action())
            if terminated or truncated:
                self.seed += 1
                self.env.reset(seed=self.seed)
        return time.perf_counter() - start


def run(quick: bool = False) -> dict[str, float]:
    rounds = 2 if quick else 6
    fast, reference = _Runner(map="town-a"), _Runner(map="town-a", implementation="reference")
    fast.run(20)
    reference.run(3)
    t_fast = t_ref = 0.0
    n_fast = n_ref = 0
    for _ in range(rounds):  # interleaved, so that both see the same machine load
        t_fast += fast.run(50)
        n_fast += 50
        t_ref += reference.run(10)
        n_ref += 10
    figures = {
        "sim_speedup": (n_fast / t_fast) / (n_ref / t_ref),
        "sim_steps_per_s.fast": n_fast / t_fast,
        "sim_steps_per_s.reference": n_ref / t_ref,
    }
    for obs in ("vector", "bev"):
        runner = _Runner(map="town-a", obs=obs)
        runner.run(20)
        steps = 100 if quick else 400
        figures[f"env_steps_per_s.{obs}"] = steps / runner.run(steps)
    world = _Runner(map="town-a", obs="bev").env.unwrapped
    times = []
    for _ in range(50 if quick else 500):
        start = time.perf_counter()
        world.bev()
        times.append((time.perf_counter() - start) * 1e3)
    figures["bev_raster_ms.p50"] = float(np.percentile(times, 50))
    figures["bev_raster_ms.p99"] = float(np.percentile(times, 99))
    return figures
