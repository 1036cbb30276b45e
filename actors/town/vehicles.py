"""Vehicles of the town: background IDM cars and the ego, each in a reference and a fast version.

The reference classes add to stock highway-env only what the town needs (ids, who hit whom,
re-planning to random goals, a continuous ego that never reverses). The ``Fast*`` classes change
how, never what: they give the same trajectories as the reference ones (see the exactness test).
"""

from __future__ import annotations

import itertools
import math
from collections import deque

import numpy as np
from highway_env import utils
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from proto.geometry import wrap_angle


class CrashRecordMixin:
    """Remembers the first object a vehicle collided with, and its own speed at that moment."""

    vehicle_id: int = -1
    crashed_with: int | None = None
    crash_speed: float = 0.0

    def handle_collisions(self, other: RoadObject, dt: float = 0) -> None:
        super().handle_collisions(other, dt)  # type: ignore[misc]
        # A collision is either an overlap now (crashed) or one within dt (an impact is applied
        # at the next step, which then sets crashed).
        if self.crashed_with is None and (self.crashed or self.impact is not None):
            self.crashed_with = getattr(other, "vehicle_id", -1)
            self.crash_speed = float(self.speed)
        if (
            isinstance(other, CrashRecordMixin)
            and other.crashed_with is None
            and (other.crashed or getattr(other, "impact", None) is not None)
        ):
            other.crashed_with = self.vehicle_id
            other.crash_speed = float(other.speed)


class TownCar(CrashRecordMixin, IDMVehicle):
    """A background car: IDM + MOBIL that always has somewhere to go.

    When fewer than ``PLAN_AHEAD`` lanes of its route remain, it draws a new goal (a random road
    lane, from the road's random generator) and appends the shortest route to it.
    """

    PLAN_AHEAD = 3
    waited_s = 0.0
    """How long the car has been standing still [s] (the right-of-way rule reads it)."""
    scripted: deque | None = None
    """Future states (x, y, heading, speed) the car replays, one per frame, instead of driving
    itself (the risky agent driving ``T_final``); None when it drives itself."""

    @property
    def obeys_rules(self) -> bool:
        """The intersection manager may hold this car at a stop line (see :mod:`actors.town.road`);
        a car replaying a script obeys nothing."""
        return self.scripted is None

    def drive_script(self, states: list[tuple[float, float, float, float]]) -> None:
        """Replay ``states`` (one per frame from the next frame on), then drive itself again."""
        self.scripted = deque(states)
        self.must_wait = False

    must_wait = False
    """Set by the intersection manager: stop at the end of the current lane."""
    STOP_OFFSET = 7.0
    """[m] A waiting car brakes for a virtual stopped car this far past the stop line (IDM keeps
    DISTANCE_WANTED = 10 m centre to centre, so its front stops about half a metre before the line)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("enable_lane_change", False)  # town traffic keeps its lane, like CARLA's autopilot
        super().__init__(*args, **kwargs)

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed or self.scripted is not None:
            return
        self.extend_route()
        super().act(action)
        if self.must_wait:
            self.action["acceleration"] = max(
                -self.ACC_MAX, min(self.action["acceleration"], self.stop_line_acceleration())
            )

    def stop_line_acceleration(self) -> float:
        """IDM's braking for a stopped car :attr:`STOP_OFFSET` beyond the end of the lane."""
        lane = self.road.network.get_lane(self.target_lane_index)
        distance = lane.length - lane.local_coordinates(self.position)[0] + self.STOP_OFFSET
        speed = max(self.speed, 0.0)
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        gap = self.DISTANCE_WANTED + speed * self.TIME_WANTED + speed * speed / (2 * math.sqrt(ab))
        return -self.COMFORT_ACC_MAX * (gap / max(distance, 0.01)) ** 2

    def step(self, dt: float) -> None:
        if self.scripted is not None:
            if not self.crashed:
                self._replay_frame(dt)
                return
            self.scripted = None  # a crashed car's script is over; it stops as crashed cars do
        # Stock IDM cars reverse a little when told to stop (target speed 0); town cars stop.
        self.clip_actions()
        if self.speed + self.action["acceleration"] * dt < 0:
            self.action["acceleration"] = -self.speed / dt
        super().step(dt)
        self.waited_s = self.waited_s + dt if self.speed < 0.5 else 0.0

    def _replay_frame(self, dt: float) -> None:
        x, y, heading, speed = self.scripted.popleft()
        self.timer += dt
        self.position = np.array([x, y], dtype=np.float64)
        self.heading, self.speed = heading, max(0.0, speed)
        if self.impact is not None:  # a collision predicted last frame still applies
            self.position = self.position + self.impact
            self.crashed = True
            self.impact = None
        self.on_state_update()
        if not self.scripted:  # back to IDM from where the script left it
            self.scripted = None
            self.target_lane_index = self.lane_index
            self.route = [self.lane_index]
            self.target_speed = self.lane.speed_limit
            self.extend_route()

    def extend_route(self) -> None:
        route = self.route or [self.lane_index]
        if len(route) >= self.PLAN_AHEAD:
            return
        network = self.road.network
        roads = network.road_lane_keys
        last = route[-1]
        for _ in range(100):  # the town is strongly connected: the first draw almost always works
            if len(route) >= self.PLAN_AHEAD:
                break
            goal = roads[int(self.road.np_random.integers(len(roads)))]
            nodes = network.shortest_route(last[1], goal[0], self.lane_index[2])
            if goal[:2] == last[:2] or not nodes:
                continue
            nodes.append(goal[1])
            route = route + [(a, b, None) for a, b in itertools.pairwise(nodes)]
            last = route[-1]
        self.route = route


class FastTownCar(TownCar):
    """A :class:`TownCar` with IDM and the lane-keeping controller in scalar math instead of numpy
    calls on scalars (the same formulas as stock ``IDMVehicle.act`` and ``steering_control``)."""

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed or self.scripted is not None:
            return
        if self.enable_lane_change:  # MOBIL: stock path
            super().act(action)
            return
        self.extend_route()
        self.follow_road()
        steering = self.steering_control(self.target_lane_index)
        front, rear = self.road.neighbour_vehicles(self, self.lane_index)
        acceleration = self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear)
        if self.lane_index != self.target_lane_index:
            front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
            acceleration = min(
                acceleration,
                self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear),
            )
        acceleration = max(-self.ACC_MAX, min(self.ACC_MAX, acceleration))
        if self.must_wait:
            acceleration = max(-self.ACC_MAX, min(acceleration, self.stop_line_acceleration()))
        self.action = {"steering": steering, "acceleration": acceleration}

    def steering_control(self, target_lane_index) -> float:
        lane = self.road.network.get_lane(target_lane_index)
        longitudinal, lateral = lane.local_coordinates(self.position)
        future_heading = lane.heading_at(longitudinal + self.speed * self.TAU_PURSUIT)
        speed = utils.not_zero(self.speed)
        lateral_speed = -self.KP_LATERAL * lateral
        heading_command = math.asin(max(-1.0, min(1.0, lateral_speed / speed)))
        quarter = math.pi / 4
        heading_ref = future_heading + max(-quarter, min(quarter, heading_command))
        error = wrap_angle(heading_ref - self.heading)
        heading_rate = self.KP_HEADING * error
        slip = math.asin(max(-1.0, min(1.0, self.LENGTH / 2 / speed * heading_rate)))
        steering = math.atan(2 * math.tan(slip))
        limit = self.MAX_STEERING_ANGLE
        return float(max(-limit, min(limit, steering)))

    def acceleration(
        self,
        ego_vehicle: Vehicle | None,
        front_vehicle: RoadObject | None = None,
        rear_vehicle: RoadObject | None = None,
    ) -> float:
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        target = getattr(ego_vehicle, "target_speed", 0)
        lane = ego_vehicle.lane
        if lane and lane.speed_limit is not None:
            target = min(max(target, 0), lane.speed_limit)
        speed = ego_vehicle.speed
        acc = self.COMFORT_ACC_MAX * (1 - math.pow(max(speed, 0) / abs(utils.not_zero(target)), self.DELTA))
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            gap = self.desired_gap(ego_vehicle, front_vehicle)
            acc -= self.COMFORT_ACC_MAX * (gap / utils.not_zero(d)) ** 2
        return acc

    def desired_gap(
        self, ego_vehicle: Vehicle, front_vehicle: RoadObject | None = None, projected: bool = True
    ) -> float:
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        speed = ego_vehicle.speed
        if projected:
            h = ego_vehicle.heading
            c, s = math.cos(h), math.sin(h)
            ov = front_vehicle.speed
            oh = front_vehicle.heading
            dv = (speed * c - ov * math.cos(oh)) * c + (speed * s - ov * math.sin(oh)) * s
        else:
            dv = speed - front_vehicle.speed
        return self.DISTANCE_WANTED + speed * self.TIME_WANTED + speed * dv / (2 * math.sqrt(ab))


class EgoVehicle(CrashRecordMixin, Vehicle):
    """The learner's car: steering angle and acceleration commands; it never drives backwards."""

    MIN_SPEED = 0.0
    vehicle_id = 0

    def step(self, dt: float) -> None:
        self.clip_actions()
        if self.speed + self.action["acceleration"] * dt < 0:
            self.action["acceleration"] = -self.speed / dt
        super().step(dt)


class ParkedCar(CrashRecordMixin, Vehicle):
    """A car standing still (it never acts): an obstacle with an id, for scenarios and tests."""

    def act(self, action: dict | str | None = None) -> None:
        self.action = {"steering": 0.0, "acceleration": 0.0}
