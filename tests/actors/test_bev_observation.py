"""``OBS=bev`` is the paper's input: the raster and the ego's steer, throttle, speed and route
waypoints beside it, and no neighbour state."""

import numpy as np

from proto.observation import OBSERVATION_DEFAULTS, observation_shapes
from tests.conftest import make_env, straight_episode


def _scene(obs: str):
    spec = straight_episode(min_length=60.0)
    env = make_env(map="town-a", obs=obs, vehicles_count=0)
    env.reset(seed=0, options={"episode": spec})
    world = env.unwrapped
    world.add_parked_car(tuple(spec.start), spec.start_s + 10.0)  # a neighbour 10 m ahead
    return env, world


def _moved_neighbour(world) -> np.ndarray:
    """The observation once the neighbour has moved 3 m sideways and picked up speed."""
    neighbour = world.road.vehicles[-1]
    neighbour.position = neighbour.position + np.array([0.0, 3.0])
    neighbour.speed = 8.0
    world.perception._key = None  # the neighbourhood is cached per frame: this frame changed
    return world.perception.observe()


def test_the_bev_observation_holds_the_ego_state_and_no_neighbour_state() -> None:
    env, world = _scene("bev")
    waypoints = OBSERVATION_DEFAULTS["route_waypoints"]
    assert env.observation_space["vector"].shape == (3 + 2 * waypoints,)
    assert observation_shapes(None, "bev")[0] == 3 + 2 * waypoints  # what the learner sizes for
    before = world.perception.observe()
    assert before["vector"].shape == (33,)
    after = _moved_neighbour(world)
    assert np.array_equal(before["vector"], after["vector"])  # nothing of the neighbour in it
    assert not np.array_equal(before["bev"][3], after["bev"][3])  # the raster shows where it went


def test_the_vector_observation_keeps_its_neighbours_and_shares_the_ego_state() -> None:
    env, world = _scene("vector")
    before = world.perception.observe()
    assert before.shape == (observation_shapes(None, "vector")[0],) == env.observation_space.shape
    after = _moved_neighbour(world)
    assert not np.array_equal(before, after)  # the neighbour block moved with the car
    assert np.array_equal(before[:33], world.perception.ego_state())  # the head is bev's vector
