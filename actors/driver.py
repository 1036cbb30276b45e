"""A scripted driver for the ego: pure pursuit along the route and a speed controller.

It is used for videos, for the metric tests and as a sanity baseline; it is not a learner.

>>> driver = RouteFollower(env.unwrapped)
>>> obs, info = env.reset(seed=0)
>>> obs, reward, terminated, truncated, info = env.step(driver.action())
"""

from __future__ import annotations

import math

import numpy as np

from actors.worldview import WorldView
from proto.geometry import wrap_angle


class RouteFollower:
    """Steers to a look-ahead point on the route; holds ``speed_kmh``, slower in bends.

    With ``keep_distance`` it also brakes for the leader on the route (a crude car-follower).
    """

    def __init__(self, env: WorldView, speed_kmh: float = 22.0, keep_distance: bool = True) -> None:
        self.env = env
        self.speed = speed_kmh / 3.6
        self.keep_distance = keep_distance

    def action(self) -> np.ndarray:
        env = self.env
        ego, route, c = env.vehicle, env.route, env.config
        v = max(ego.speed, 0.0)
        lookahead = 4.0 + 0.6 * v
        target = route.waypoints_ahead(1, lookahead)[0]
        dx, dy = target - ego.position
        alpha = math.atan2(dy, dx) - ego.heading
        curvature = 2.0 * math.sin(alpha) / max(math.hypot(dx, dy), 1e-3)
        beta = math.asin(max(-1.0, min(1.0, curvature * ego.LENGTH / 2)))
        delta = math.atan(2.0 * math.tan(beta))
        steer = delta / math.radians(c["max_steering_deg"])
        # Slow down where the route bends within the next 15 m.
        ahead = route.waypoints_ahead(5, 3.0)
        headings = np.arctan2(np.diff(ahead[:, 1]), np.diff(ahead[:, 0]))
        bend = float(np.max(np.abs(wrap_angle(headings - ego.heading))))
        target_speed = self.speed * (0.6 if bend > 0.5 else 1.0)
        if self.keep_distance:
            gap = env.leader_gap()
            if gap is not None:
                target_speed = min(target_speed, max(0.0, (gap - 4.0) / 1.5))
        throttle = 0.8 * (target_speed - v)
        return np.clip(np.array([steer, throttle], dtype=np.float32), -1.0, 1.0)
