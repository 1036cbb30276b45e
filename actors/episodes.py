"""Random episodes (start, destination, traffic seed) on a map, for the env and the scheduler."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from actors.route import Route
from actors.town.world import network_of
from proto.episode import EpisodeKind, EpisodeSpec

ROUTE_DEFAULTS: dict[str, float] = {
    "min_route_m": 120.0,  # random episodes: shortest route length [m]
    "max_route_m": 600.0,  # random episodes: longest route length [m]
}
"""The env config keys that bound random routes. The scheduler draws the training episodes and the
env draws its own when none is given: both read these keys of the same env config."""


def route_bounds(env_config: Mapping[str, Any] | None = None) -> tuple[float, float]:
    """``(min_route_m, max_route_m)`` of an env config (overrides of the env's defaults)."""
    c = ROUTE_DEFAULTS | dict(env_config or {})
    return float(c["min_route_m"]), float(c["max_route_m"])


def random_episode(
    map_name: str,
    rng: np.random.Generator,
    kind: EpisodeKind = "normal",
    *,
    episode_id: str | None = None,
    min_route_m: float = ROUTE_DEFAULTS["min_route_m"],
    max_route_m: float = ROUTE_DEFAULTS["max_route_m"],
    implementation: str = "fast",
    start_speed_max_kmh: float = 0.0,
) -> EpisodeSpec:
    """A random (start, destination, traffic seed) whose shortest route length lies in the range.

    Deterministic in ``rng``: the scheduler draws episode ``k`` from ``default_rng([seed, k])``.
    With ``start_speed_max_kmh`` > 0 the ego starts at a speed drawn uniformly below it, drawn last
    so that the route and traffic are those of the same ``rng`` without it.
    """
    network = network_of(map_name, implementation)
    roads = network.road_lane_keys
    for _ in range(1000):
        start = roads[int(rng.integers(len(roads)))]
        destination = roads[int(rng.integers(len(roads)))]
        start_s = float(rng.uniform(5.0, network.get_lane(start).length * 0.5))
        if destination[:2] == start[:2]:
            continue
        try:
            length = Route(network, start, start_s, destination).length
        except ValueError:  # not reachable under the lane discipline
            continue
        if min_route_m <= length <= max_route_m:
            break
    return EpisodeSpec(
        episode_id=episode_id or f"random-{int(rng.integers(1 << 62))}",
        kind=kind,
        map=map_name,
        start=start,
        start_s=start_s,
        destination=destination,
        traffic_seed=int(rng.integers(1 << 31)),
        start_speed_kmh=float(rng.uniform(0.0, start_speed_max_kmh)) if start_speed_max_kmh > 0 else 0.0,
    )
