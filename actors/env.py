"""``vilta/Town-v0``: an ego car on a route through a highway-env town with IDM traffic.

>>> import gymnasium, actors
>>> env = gymnasium.make("vilta/Town-v0", config={"map": "town-a", "obs": "vector"})
>>> obs, info = env.reset(seed=0)
>>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Configuration follows highway-env: :meth:`TownEnv.default_config` lists every key, ``config=``
overrides some. Episodes can be pinned with ``reset(options={"episode": EpisodeSpec(...)})``.
"""

from __future__ import annotations

import math
from collections import deque
from functools import lru_cache
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.road import LaneIndex

from actors.adversary.encounter import ADVERSARY_DEFAULTS, Adversary
from actors.bev import Box, TownRaster, map_picture
from actors.episodes import ROUTE_DEFAULTS, random_episode
from actors.perception import Perception
from actors.reward import REWARD_DEFAULTS, total_reward
from actors.route import Route
from actors.town.layout import MAPS
from actors.town.road import TownRoad
from actors.town.vehicles import EgoVehicle, ParkedCar
from actors.town.world import CLASS_SETS, layout_of, network_of, spawn_traffic
from proto.edit import EditSource
from proto.episode import EpisodeSpec
from proto.geometry import wrap_angle
from proto.observation import BEV_CHANNELS, OBSERVATION_DEFAULTS, vector_size

OBS_TYPES = ("vector", "bev")


def episode_metrics(info: dict[str, Any]) -> dict[str, Any]:
    """The paper's per-episode metrics from a final step's ``info`` (training summaries and
    evaluation rows both take them from here)."""
    return {
        "route_completion": float(info["route_completion"]),
        "distance_m": float(info["distance_m"]),
        "collided": bool(info["collided"]),
        "collision_speed_kmh": float(info["collision_speed_kmh"]),
        "avg_speed_kmh": float(info["avg_speed_kmh"]),
        "end_reason": info.get("end_reason"),
    }


@lru_cache(maxsize=16)
def raster_of(map_name: str, scale: float) -> TownRaster:
    return TownRaster(layout_of(map_name), scale=scale)


class TownEnv(AbstractEnv):
    """The driving world of VILTA. See :meth:`default_config` for every setting and its unit."""

    edit_source: EditSource | None = None
    """Where challenging episodes get their edits (set it before reset; see ``actors.adversary``)."""
    actor_id: str = "local"
    """Names this env's actor in edit request ids."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 5}

    @classmethod
    def default_config(cls) -> dict[str, Any]:
        config = super().default_config()
        config.update(
            {
                "map": "town-a",  # town-a (training), town-b, town-c (held out)
                "vehicles_count": 20,  # background IDM cars
                "obs": "vector",  # "vector" or "bev" (dict of raster + vector)
                "simulation_frequency": 15,  # [Hz]
                "policy_frequency": 5,  # [Hz]
                "duration": 120.0,  # episode time limit [s] (truncation)
                "action_smoothing": 0.75,  # steer = s * previous + (1 - s) * action (throttle: as given)
                "max_steering_deg": 35.0,  # steer = 1 commands this front-wheel angle
                "max_acceleration": 3.0,  # throttle_brake = +1 [m/s^2]
                "max_deceleration": 7.0,  # throttle_brake = -1 [m/s^2]
                **ROUTE_DEFAULTS,  # random episodes' route lengths (the scheduler reads the same keys)
                "route_waypoints": OBSERVATION_DEFAULTS["route_waypoints"],  # waypoints in the observation
                "waypoint_spacing_m": 3.0,  # between observed waypoints
                "neighbours_count": OBSERVATION_DEFAULTS["neighbours_count"],  # K nearest cars (vector obs)
                "neighbours_range_m": 50.0,  # cars farther than this are absent
                "bev_size": list(
                    OBSERVATION_DEFAULTS["bev_size"]
                ),  # raster [rows, cols]; the paper's 80x120 transposed:
                # rows run along the ego's heading (more view ahead than to the sides)
                "bev_scale_m": 0.5,  # raster resolution [m/px]
                "bev_ego_row": 90,  # the ego's row: 45 m visible ahead, 15 m behind
                "implementation": "fast",  # "fast", or "reference" (stock highway-env mechanics)
                **REWARD_DEFAULTS,
                **ADVERSARY_DEFAULTS,
            }
        )
        return config

    def configure(self, config: dict | None) -> None:
        super().configure(config)
        self._validate_config()

    def _validate_config(self) -> None:
        c = self.config
        unknown = sorted(set(c) - set(self.default_config()))
        if unknown:
            raise ValueError(f"unknown config key(s) {unknown}; allowed: {sorted(self.default_config())}")
        if c["map"] not in MAPS:
            raise ValueError(f"config 'map'={c['map']!r} is unknown; allowed: {sorted(MAPS)}")
        if c["obs"] not in OBS_TYPES:
            raise ValueError(f"config 'obs'={c['obs']!r} is unknown; allowed: {list(OBS_TYPES)}")
        if c["implementation"] not in CLASS_SETS:
            raise ValueError(
                f"config 'implementation'={c['implementation']!r} is unknown; allowed: {sorted(CLASS_SETS)}"
            )
        if not isinstance(c["vehicles_count"], int) or c["vehicles_count"] < 0:
            raise ValueError(
                f"config 'vehicles_count'={c['vehicles_count']!r} is invalid; allowed: an integer >= 0"
            )
        for key in ("simulation_frequency", "policy_frequency"):
            if not isinstance(c[key], int) or c[key] <= 0:
                raise ValueError(f"config {key!r}={c[key]!r} is invalid; allowed: an integer > 0")
        if c["simulation_frequency"] % c["policy_frequency"]:
            raise ValueError(
                "config 'simulation_frequency' must be a multiple of 'policy_frequency'; got "
                f"{c['simulation_frequency']} and {c['policy_frequency']}"
            )
        if not 0.0 <= c["action_smoothing"] < 1.0:
            raise ValueError(
                f"config 'action_smoothing'={c['action_smoothing']!r} is invalid; allowed: 0 <= x < 1"
            )
        if c["edit_mode"] not in ("edit", "generate"):
            raise ValueError(
                f"config 'edit_mode'={c['edit_mode']!r} is unknown; allowed: ['edit', 'generate']"
            )
        if c["duration"] <= 0:
            raise ValueError(f"config 'duration'={c['duration']!r} is invalid; allowed: > 0 seconds")

    # -- spaces ---------------------------------------------------------------------------------
    @property
    def vector_size(self) -> int:
        c = self.config
        return vector_size(c["route_waypoints"], c["neighbours_count"], c["obs"])

    def define_spaces(self) -> None:
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        vector = spaces.Box(-10.0, 10.0, shape=(self.vector_size,), dtype=np.float32)
        if self.config["obs"] == "vector":
            self.observation_space = vector
        else:
            h, w = self.config["bev_size"]
            self.observation_space = spaces.Dict(
                {
                    "bev": spaces.Box(0, 255, shape=(len(BEV_CHANNELS), h, w), dtype=np.uint8),
                    "vector": vector,
                }
            )

    # -- episodes -------------------------------------------------------------------------------
    def random_episode(self, rng: np.random.Generator, kind: str = "normal") -> EpisodeSpec:
        """A random (start, destination, traffic seed) on this env's map (see ``actors.episodes``)."""
        c = self.config
        return random_episode(
            c["map"],
            rng,
            kind,  # type: ignore[arg-type]
            min_route_m=c["min_route_m"],
            max_route_m=c["max_route_m"],
            implementation=c["implementation"],
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict[str, Any]]:
        super(AbstractEnv, self).reset(seed=seed)  # gymnasium.Env.reset: seeds self.np_random
        if options and "config" in options:
            self.configure(options["config"])
            self.define_spaces()
        spec = options.get("episode") if options else None
        if spec is None:
            spec = self.random_episode(self.np_random)
        elif isinstance(spec, dict):
            spec = EpisodeSpec.model_validate(spec)
        if spec.map != self.config["map"]:
            raise ValueError(
                f"episode {spec.episode_id!r} is for map {spec.map!r} but this env runs "
                f"{self.config['map']!r}; make the env with config={{'map': {spec.map!r}}}"
            )
        self.episode = spec
        self.time = self.steps = 0
        self.done = False
        self._build_scene(spec)
        obs = self._observe()
        return obs, self._info(obs, None)

    def _reset(self) -> None:  # AbstractEnv's hook; our reset builds the scene itself
        self._build_scene(self.random_episode(self.np_random))

    def _build_scene(self, spec: EpisodeSpec) -> None:
        c = self.config
        classes = CLASS_SETS[c["implementation"]]
        network = network_of(c["map"], c["implementation"])
        for name, lane in (("start", spec.start), ("destination", spec.destination)):
            if tuple(lane) not in network.road_lane_keys:
                raise ValueError(
                    f"episode {name} {tuple(lane)} is not a road lane of {c['map']}; "
                    f"allowed: any of network.road_lane_keys (e.g. {network.road_lane_keys[0]})"
                )
        start: LaneIndex = tuple(spec.start)  # type: ignore[assignment]
        destination: LaneIndex = tuple(spec.destination)  # type: ignore[assignment]
        self.route = Route(network, start, spec.start_s, destination)
        traffic_rng = np.random.default_rng(spec.traffic_seed)
        self.road: TownRoad = classes.road(network, np_random=traffic_rng)
        lane = network.get_lane(start)
        s = min(spec.start_s, lane.length - 1.0)
        ego = classes.ego(self.road, lane.position(s, 0), lane.heading_at(s), spec.start_speed_kmh / 3.6)
        self.road.vehicles.append(ego)
        self.vehicle = ego
        spawn_traffic(self.road, classes.car, c["vehicles_count"], traffic_rng, [ego.position.copy()])
        self.raster = raster_of(c["map"], c["bev_scale_m"])
        self.applied_action = np.zeros(2)
        self.recent_lateral: deque[float] = deque(maxlen=int(c["stable_window_steps"]))
        self.metrics = {
            "distance_m": 0.0,
            "speed_sum": 0.0,
            "steps": 0,
        }
        self.risky_vehicle = None  # set by the adversary (challenging episodes)
        self.perception = Perception(self)  # a new scene: nothing cached from the last one
        self.end_reason: str | None = None
        self.history: dict[int, deque[tuple[float, float, float, float]]] = {}
        self._record_history()
        self.adversary = Adversary(self, self.edit_source, self.actor_id)
        self._update_route_state()

    # -- stepping -------------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self.road is None or self.vehicle is None:
            raise RuntimeError("call reset() before step()")
        c = self.config
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        # VLM-RL smooths the steering only; throttle and brake apply as commanded. Smoothing both damped
        # each throttle action to a quarter of its effect, which left the critic's Q almost flat in
        # the action (docs/learning.md, "The action mapping").
        s = c["action_smoothing"]
        self.applied_action = np.array([s * self.applied_action[0] + (1.0 - s) * action[0], action[1]])
        steer, throttle = self.applied_action
        acceleration = throttle * (c["max_acceleration"] if throttle >= 0 else c["max_deceleration"])
        self.adversary.before_step()  # may pause here, the frame frozen, for an edit
        self.vehicle.act(
            {
                "steering": float(steer) * math.radians(c["max_steering_deg"]),
                "acceleration": float(acceleration),
            }
        )
        self._simulate()
        self.time += 1 / c["policy_frequency"]
        self.metrics["steps"] += 1
        self.metrics["speed_sum"] += self.vehicle.speed
        self._update_route_state()
        obs = self._observe()
        collided = bool(self.vehicle.crashed)
        offroad = not self.raster.is_drivable(*self.vehicle.position)
        offroute = 0 < c["offroute_max_m"] < abs(self.lateral)  # VLM-RL's off-track end
        arrived = self.route.progress >= self.route.length - 2.0
        reward, terms = total_reward(
            speed_ms=self.vehicle.speed,
            lateral_m=self.lateral,
            heading_error_rad=self.heading_error,
            recent_lateral_m=list(self.recent_lateral),
            leader_gap_m=self.leader_gap(),
            nearest_gap_m=self.perception.nearest_gap(),
            collided=collided,
            offroad=(offroad or offroute) and not collided,
            c=c,
        )
        terminated = collided or offroad or offroute or arrived
        truncated = not terminated and self.time >= c["duration"] - 1e-9
        if terminated or truncated:
            self.end_reason = (
                "collision"
                if collided
                else "off_road"
                if offroad
                else "off_route"
                if offroute
                else "arrived"
                if arrived
                else "time_limit"
            )
            self.adversary.finish()  # an encounter still under way is measured for its outcome
        info = self._info(obs, action)
        info["reward_terms"] = terms
        return obs, float(reward), terminated, truncated, info

    def _simulate(self, action: Any = None) -> None:
        frames = self.config["simulation_frequency"] // self.config["policy_frequency"]
        dt = 1 / self.config["simulation_frequency"]
        ego = self.vehicle
        for _ in range(frames):
            before = ego.position.copy()
            self.before_frame()
            self.road.act()
            self.road.step(dt)
            self.steps += 1
            self.metrics["distance_m"] += float(np.linalg.norm(ego.position - before))
            self._record_history()
            self.adversary.after_frame()

    HISTORY_S = 1.0
    """Seconds of past states kept per vehicle (the scene's past trajectories, T_base's yaw rate)."""

    def _record_history(self) -> None:
        keep = int(self.HISTORY_S * self.config["simulation_frequency"]) + 1
        for v in self.road.vehicles:
            past = self.history.get(v.vehicle_id)
            if past is None:
                past = self.history[v.vehicle_id] = deque(maxlen=keep)
            past.append((float(v.position[0]), float(v.position[1]), float(v.heading), float(v.speed)))

    def past(self, vehicle) -> np.ndarray:
        """(T, 4) recent (x, y, heading, speed) of a vehicle, oldest first, the last row now."""
        return np.array(self.history.get(vehicle.vehicle_id, ()), dtype=float).reshape(-1, 4)

    def before_frame(self) -> None:
        """Hook run before every simulation frame (the adversary drives the risky car here)."""

    def _update_route_state(self) -> None:
        _, lateral, heading = self.route.update(self.vehicle.position)
        self.lateral = lateral
        self.heading_error = float(wrap_angle(self.vehicle.heading - heading))
        self.recent_lateral.append(lateral)

    def add_parked_car(self, lane_index: LaneIndex, longitudinal: float) -> int:
        """Park a car on a lane (centred, along it) and return its vehicle id."""
        lane = self.road.network.get_lane(lane_index)
        car = ParkedCar(self.road, lane.position(longitudinal, 0), lane.heading_at(longitudinal), 0.0)
        car.vehicle_id = 1 + max((getattr(v, "vehicle_id", 0) for v in self.road.vehicles), default=0)
        self.road.vehicles.append(car)
        return car.vehicle_id

    # -- perception (actors/perception.py) ------------------------------------------------------
    def others(self) -> list:
        return self.perception.others()

    def leader_gap(self) -> float | None:
        return self.perception.leader_gap()

    def boxes(self, risky_vehicle=None) -> tuple[Box, list[Box], Box | None]:
        return self.perception.boxes(risky_vehicle)

    def bev(self) -> np.ndarray:
        return self.perception.bev()

    def _observe(self) -> Any:
        return self.perception.observe()

    def vlm_raster(self, scale: float = 0.25) -> TownRaster:
        """The map drawn at the VLM picture's resolution (cached per map and scale)."""
        return raster_of(self.config["map"], scale)

    # -- metrics --------------------------------------------------------------------------------
    def _info(self, obs: Any, action: Any = None) -> dict[str, Any]:
        m = self.metrics
        ego: EgoVehicle = self.vehicle
        steps = m["steps"]
        return {
            "episode_id": self.episode.episode_id,
            "kind": self.episode.kind,
            "map": self.config["map"],
            "route_completion": float(self.route.completed),
            "route_length_m": self.route.length,
            "distance_m": float(m["distance_m"]),
            "collided": bool(ego.crashed),
            "collision_speed_kmh": float(ego.crash_speed * 3.6) if ego.crashed else 0.0,
            "collided_with": ego.crashed_with if ego.crashed else None,
            "avg_speed_kmh": float(m["speed_sum"] / steps * 3.6) if steps else 0.0,
            "speed_kmh": float(ego.speed * 3.6),
            "steps": int(steps),
            "end_reason": self.end_reason,
            "adversary_events": self.adversary.report(),
        }

    # -- pictures -------------------------------------------------------------------------------
    def render(self) -> np.ndarray:
        """The whole map with the cars and the route, RGB."""
        ego, others, risky = self.boxes()
        image = map_picture(self.raster, ego, others, risky, self.route.points)
        return image[:, :, ::-1].copy()

    def close(self) -> None:
        self.road = None
