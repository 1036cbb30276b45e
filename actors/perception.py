"""What the ego perceives of its scene: the observation (vector and BEV) and the gaps the reward reads.

It plays the part of highway-env's ``envs/common/observation.py``: the env owns the world and its
stepping, this module owns how the world is seen. One :class:`Perception` is made per scene
(``TownEnv._build_scene``) over the env's :class:`~actors.worldview.WorldView`; the env's
``observe``/``leader_gap``/``boxes``/``bev`` hand over to it::

    perception = Perception(env)
    obs = perception.observe()                 # what the policy sees (vector, or dict with bev)
    perception.leader_gap(), perception.nearest_gap()   # what R_follow and P_safety read

The neighbourhood (other cars, positions, squared distances to the ego) is computed once per
simulation frame and shared by the reward, the observation and the route follower.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from actors.bev import Box
from actors.worldview import WorldView
from proto.observation import NEIGHBOUR_FEATURES

VECTOR_SCALE = {"speed": 10.0, "position": 50.0, "velocity": 10.0}
"""Normalisers of the vector observation (m/s, m, m/s)."""


class Perception:
    """The ego's view of one scene of a :class:`~actors.env.TownEnv`."""

    def __init__(self, env: WorldView) -> None:
        self.env = env
        self._key: tuple[int, int] | None = None
        self._cache: tuple[list, np.ndarray, np.ndarray] = ([], np.zeros((0, 2)), np.zeros(0))
        c = env.config
        self._episode_layers = env.raster.episode_layers(env.route.points) if c["obs"] == "bev" else None

    def others(self) -> list:
        env = self.env
        return [v for v in env.road.vehicles if v is not env.vehicle]

    def neighbourhood(self) -> tuple[list, np.ndarray, np.ndarray]:
        """(other cars, their positions, squared distances to the ego), computed once per frame."""
        env = self.env
        key = (env.steps, len(env.road.vehicles))
        if self._key != key:
            others = self.others()
            pos = np.array([v.position for v in others]).reshape(-1, 2)
            self._cache = (others, pos, np.sum((pos - env.vehicle.position) ** 2, axis=1))
            self._key = key
        return self._cache

    def leader_gap(self) -> float | None:
        """Bumper gap to the nearest car ahead on the route lanes within ``follow_range_m``."""
        env = self.env
        others, pos, d2 = self.neighbourhood()
        if not others:
            return None
        rng = env.config["follow_range_m"]
        near = np.flatnonzero(d2 < (rng + 5) ** 2)
        if len(near) == 0:
            return None
        arc, dist = env.route.locate(pos[near], rng + 5)
        best = None
        for k, a, d in zip(near, arc, dist, strict=True):
            if d > 2.5:
                continue
            gap = a - env.route.progress - (others[k].LENGTH + env.vehicle.LENGTH) / 2
            if gap < -env.vehicle.LENGTH / 2 or gap > rng:
                continue
            if best is None or gap < best:
                best = max(gap, 0.0)
        return best

    def nearest_gap(self) -> float | None:
        """Approximate bumper gap to the nearest car in any direction (centre distance - 5 m)."""
        others, _, d2 = self.neighbourhood()
        if not others:
            return None
        return max(0.0, float(np.sqrt(np.min(d2))) - self.env.vehicle.LENGTH)

    def _ego_frame(self) -> np.ndarray:
        """The rotation from the world frame to the ego's (x forward, y left)."""
        heading = self.env.vehicle.heading
        ch, sh = math.cos(heading), math.sin(heading)
        return np.array([[ch, sh], [-sh, ch]])

    def ego_state(self, rot: np.ndarray | None = None) -> np.ndarray:
        """The ego's own state: applied steer and throttle, speed, the route's waypoints ahead in
        its frame (``proto.observation``: the vector beside ``bev``'s raster, and the head of
        ``vector``)."""
        env = self.env
        c = env.config
        ego = env.vehicle
        rot = self._ego_frame() if rot is None else rot
        wp = (env.route.waypoints_ahead(c["route_waypoints"], c["waypoint_spacing_m"]) - ego.position) @ rot.T
        head = [env.applied_action[0], env.applied_action[1], ego.speed / VECTOR_SCALE["speed"]]
        state = np.concatenate([head, (wp / VECTOR_SCALE["position"]).ravel()])
        return np.clip(state, -10.0, 10.0).astype(np.float32)

    def vector(self) -> np.ndarray:
        """The vector observation: the ego's state, its lateral and heading offsets, K neighbours."""
        env = self.env
        c = env.config
        ego = env.vehicle
        rot = self._ego_frame()
        k = c["neighbours_count"]
        neighbours = np.zeros((k, NEIGHBOUR_FEATURES))
        others, _, d2 = self.neighbourhood()
        if others and k:
            order = [i for i in np.argsort(d2, kind="stable")[:k] if d2[i] <= c["neighbours_range_m"] ** 2]
            for row, i in enumerate(order):
                v = others[i]
                rel = rot @ (v.position - ego.position)
                vel = rot @ (v.velocity - ego.velocity)
                dh = v.heading - ego.heading
                neighbours[row] = [
                    1.0,
                    rel[0] / VECTOR_SCALE["position"],
                    rel[1] / VECTOR_SCALE["position"],
                    vel[0] / VECTOR_SCALE["velocity"],
                    vel[1] / VECTOR_SCALE["velocity"],
                    math.cos(dh),
                    math.sin(dh),
                ]
        offsets = [env.lateral / 2.0, env.heading_error / math.pi]
        rest = np.clip(np.concatenate([offsets, neighbours.ravel()]), -10.0, 10.0).astype(np.float32)
        return np.concatenate([self.ego_state(rot), rest])

    def boxes(self, risky_vehicle=None) -> tuple[Box, list[Box], Box | None]:
        """Footprints of the ego, the other cars and the risky car (``risky_vehicle``, by default the
        encounter's, if any)."""
        env = self.env
        risky_vehicle = risky_vehicle or env.risky_vehicle
        ego = env.vehicle
        ego_box = Box(ego.position[0], ego.position[1], ego.heading, ego.LENGTH, ego.WIDTH)
        others, risky = [], None
        for v in self.others():
            box = Box(v.position[0], v.position[1], v.heading, v.LENGTH, v.WIDTH)
            if v is risky_vehicle:
                risky = box
            else:
                others.append(box)
        return ego_box, others, risky

    def bev(self) -> np.ndarray:
        """The policy's raster: the risky car is drawn as any car (the policy is not told which)."""
        env = self.env
        c = env.config
        if self._episode_layers is None:
            self._episode_layers = env.raster.episode_layers(env.route.points)
        ego, others, risky = self.boxes()
        cars = others if risky is None else [*others, risky]
        return env.raster.observation(
            ego, cars, self._episode_layers, tuple(c["bev_size"]), c["bev_ego_row"], c["bev_scale_m"]
        )

    def observe(self) -> Any:
        """``vector``: :meth:`vector`; ``bev``: the raster and the ego's own state beside it, no
        neighbour state (the paper's input; ``proto.observation``)."""
        if self.env.config["obs"] == "vector":
            return self.vector()
        return {"bev": self.bev(), "vector": self.ego_state()}
