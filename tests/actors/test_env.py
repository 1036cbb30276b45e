import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from actors.env import TownEnv
from tests.conftest import make_env, straight_episode


@pytest.mark.parametrize("obs", ["vector", "bev"])
def test_check_env_passes(obs):
    env = make_env(map="town-b", obs=obs, vehicles_count=5)
    check_env(env.unwrapped, skip_render_check=True)


def test_registration_is_idempotent():
    import importlib

    import actors

    importlib.reload(actors)
    assert "vilta/Town-v0" in gymnasium.registry
    assert isinstance(gymnasium.make("vilta/Town-v0").unwrapped, TownEnv)


def _rollout(seed: int, steps: int = 40) -> list[np.ndarray]:
    env = make_env(map="town-a")
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-0.3, 1.0, size=2).astype(np.float32))
        out.append(obs)
    env.close()
    return out


def test_same_seed_same_trajectory():
    a, b, c = _rollout(4), _rollout(4), _rollout(5)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


@pytest.mark.parametrize(
    ("key", "value", "allowed"),
    [
        ("map", "town-z", "town-a"),
        ("vehicles_count", -1, ">= 0"),
        ("obs", "lidar", "vector"),
        ("action_smoothing", 1.5, "0 <= x < 1"),
        ("not_a_key", 1, "allowed"),
    ],
)
def test_bad_config_names_key_and_allowed_values(key, value, allowed):
    with pytest.raises(ValueError) as err:
        make_env(**{key: value})
    assert key in str(err.value) and allowed in str(err.value)


def test_pinned_episode_starts_where_it_says():
    spec = straight_episode()
    env = make_env(map="town-a")
    _obs, info = env.reset(seed=0, options={"episode": spec})
    world = env.unwrapped
    lane = world.road.network.get_lane(tuple(spec.start))
    assert np.allclose(world.vehicle.position, lane.position(spec.start_s, 0))
    assert info["episode_id"] == "test"
    first = [v.position.copy() for v in world.road.vehicles]
    env.reset(seed=99, options={"episode": spec.model_dump()})  # a dict works too, seed is irrelevant
    assert all(np.allclose(a, v.position) for a, v in zip(first, world.road.vehicles, strict=True))


def test_episode_for_another_map_is_a_clear_error():
    env = make_env(map="town-b")
    with pytest.raises(ValueError, match="town-a"):
        env.reset(options={"episode": straight_episode("town-a")})
    bad = straight_episode("town-b").model_copy(update={"start": ("nowhere", "x0y0.E.in", 0)})
    with pytest.raises(ValueError, match="not a road lane"):
        env.reset(options={"episode": bad})


def test_action_smoothing_and_no_reversing(vector_env):
    vector_env.reset(seed=1, options={"episode": straight_episode()})
    world = vector_env.unwrapped
    vector_env.step(np.array([1.0, 1.0], dtype=np.float32))
    assert np.allclose(world.applied_action, [0.25, 1.0])  # steer 0.75 * 0 + 0.25 * 1; throttle as given
    vector_env.step(np.array([1.0, 0.5], dtype=np.float32))
    assert np.allclose(world.applied_action, [0.4375, 0.5])  # as VLM-RL: only the steering is smoothed
    for _ in range(20):  # full brake from a crawl: the speed stops at zero
        vector_env.step(np.array([0.0, -1.0], dtype=np.float32))
        assert world.vehicle.speed >= 0.0
    assert world.vehicle.speed == 0.0


def test_vector_observation_layout(vector_env):
    obs, _ = vector_env.reset(seed=2, options={"episode": straight_episode(min_length=60.0)})
    world = vector_env.unwrapped
    k = world.config["neighbours_count"]
    assert obs.shape == (3 + 30 + 2 + 7 * k,)
    waypoints = obs[3:33].reshape(15, 2) * 50.0
    assert np.allclose(waypoints[:, 0], 3.0 * np.arange(1, 16), atol=1e-3)  # straight ahead, 3 m apart
    assert np.allclose(waypoints[:, 1], 0.0, atol=1e-3)
    presence = obs[35:].reshape(k, 7)[:, 0]
    assert set(np.unique(presence)) <= {0.0, 1.0}
