"""Shared fixtures: environments and a pinned episode on the training map."""

from __future__ import annotations

import gymnasium
import pytest

import actors  # noqa: F401  (registers vilta/Town-v0)
from actors.town.world import network_of
from proto.episode import EpisodeSpec


def make_env(**config):
    return gymnasium.make("vilta/Town-v0", config=config)


def straight_episode(map_name: str = "town-a", min_length: float = 60.0, seed: int = 3) -> EpisodeSpec:
    """An episode starting 5 m into a road lane at least ``min_length`` long."""
    network = network_of(map_name)
    start = next(k for k in network.road_lane_keys if network.get_lane(k).length >= min_length)
    destination = next(
        k
        for k in network.road_lane_keys
        if k[2] == start[2] and k[:2] != start[:2] and network.shortest_route(start[1], k[0], k[2])
    )
    return EpisodeSpec(
        episode_id="test",
        kind="normal",
        map=map_name,
        start=start,
        start_s=5.0,
        destination=destination,
        traffic_seed=seed,
    )


@pytest.fixture
def vector_env():
    env = make_env(map="town-a", obs="vector")
    yield env
    env.close()
