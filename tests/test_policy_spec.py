"""The actors and the learner build the same ``PolicySpec`` (``proto.policy.policy_spec_for``) for
every observation type and run configuration, and it fits the env's own observation space."""

from __future__ import annotations

from pathlib import Path

import gymnasium
import pytest
import yaml

import actors  # noqa: F401 - registers vilta/Town-v0
from actors.config import ActorSettings
from actors.runner import env_overrides, policy_spec_of
from learner.config import load_settings, policy_spec
from proto.observation import OBS_TYPES
from proto.runconfig import available_configs

SHAPES = {"route_waypoints": 5, "neighbours_count": 3, "bev_size": [64, 48]}
"""An env section that changes every observation shape from its default."""


@pytest.fixture
def shaped_config(tmp_path: Path) -> str:
    path = tmp_path / "shaped.yaml"
    path.write_text(yaml.safe_dump({"env": SHAPES}))
    return str(path)


def specs(obs: str, config: str) -> tuple:
    """The actor's spec and the learner's, each from its own settings (no env made)."""
    actor = policy_spec_of(ActorSettings(actor_id="a0", obs=obs, config=config))
    settings, run = load_settings(obs=obs, config=config)
    return actor, policy_spec(settings, run.env)


@pytest.mark.parametrize("config", ["", *available_configs()])
@pytest.mark.parametrize("obs", OBS_TYPES)
def test_actor_and_learner_build_the_same_spec(obs: str, config: str) -> None:
    actor, learner = specs(obs, config)
    assert actor.obs_type == obs
    assert actor.interface == learner.interface
    assert actor == learner.model_copy(update={"features": actor.features, "hidden": actor.hidden})


@pytest.mark.parametrize("obs", OBS_TYPES)
def test_shaped_config_changes_both_specs_alike(obs: str, shaped_config: str) -> None:
    actor, learner = specs(obs, shaped_config)
    default, _ = specs(obs, "")
    assert actor.interface == learner.interface
    assert actor.vector_dim != default.vector_dim
    if obs == "bev":
        assert actor.bev_shape == (4, 64, 48) and actor.vector_dim == 3 + 2 * 5
    else:
        assert actor.vector_dim == 3 + 2 * 5 + 2 + 7 * 3


@pytest.mark.parametrize("shaped", [False, True])
@pytest.mark.parametrize("obs", OBS_TYPES)
def test_spec_fits_the_envs_observation_space(obs: str, shaped: bool, shaped_config: str) -> None:
    settings = ActorSettings(actor_id="a0", obs=obs, config=shaped_config if shaped else "")
    spec = policy_spec_of(settings)
    env = gymnasium.make(
        "vilta/Town-v0", config={**env_overrides(settings), "obs": obs}, disable_env_checker=True
    )
    try:
        space = env.observation_space
        if obs == "bev":
            assert space["vector"].shape == (spec.vector_dim,)
            assert space["bev"].shape == spec.bev_shape
        else:
            assert space.shape == (spec.vector_dim,)
    finally:
        env.close()
