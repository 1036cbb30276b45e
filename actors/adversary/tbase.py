"""``T_base``: the risky agent's rule-based future (the paper's algorithm "Trajectory Fusion via
Linear Weighting").

A CTRV (constant turn rate and velocity) prediction from its recent states, linearly fused with
the waypoints of the lane path it is on: ``p_i = (1 - i/N) * T_model[i] + (i/N) * T_map[i]``, so
the near future follows its motion and the far future follows the road. Frame 0 is now.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.road import LaneIndex

from actors.town.network import TownNetwork

SAMPLE = 1.0
"""[m] Spacing of lane path samples."""


def estimate_yaw_rate(headings: np.ndarray, fps: float) -> float:
    """Least-squares slope of the (unwrapped) recent headings [rad/s]; 0 with fewer than 2."""
    if len(headings) < 2:
        return 0.0
    h = np.unwrap(np.asarray(headings, dtype=float))
    t = np.arange(len(h)) / fps
    return float(np.polyfit(t, h, 1)[0])


def ctrv(x: float, y: float, heading: float, speed: float, yaw_rate: float, n: int, fps: float) -> np.ndarray:
    """(n, 2) CTRV positions; frame k at k / fps seconds."""
    t = np.arange(n) / fps
    if abs(yaw_rate) < 1e-4:
        return np.stack([x + speed * t * math.cos(heading), y + speed * t * math.sin(heading)], axis=1)
    h = heading + yaw_rate * t
    r = speed / yaw_rate
    return np.stack(
        [x + r * (np.sin(h) - math.sin(heading)), y - r * (np.cos(h) - math.cos(heading))], axis=1
    )


def along(polyline: np.ndarray, speed: float, n: int, fps: float) -> np.ndarray:
    """(n, 2) positions moving along ``polyline`` from its first point at constant ``speed``
    (continuing straight past its end)."""
    steps = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    s = speed * np.arange(n) / fps
    x = np.interp(s, arc, polyline[:, 0])
    y = np.interp(s, arc, polyline[:, 1])
    beyond = s > arc[-1]
    if beyond.any() and len(polyline) >= 2:
        direction = polyline[-1] - polyline[-2]
        direction = direction / max(np.linalg.norm(direction), 1e-9)
        extra = s[beyond] - arc[-1]
        x[beyond] = polyline[-1, 0] + extra * direction[0]
        y[beyond] = polyline[-1, 1] + extra * direction[1]
    return np.stack([x, y], axis=1)


def fuse(t_model: np.ndarray, t_map: np.ndarray) -> np.ndarray:
    n = len(t_model)
    w = (np.arange(n) / n)[:, None]
    return (1 - w) * t_model + w * t_map


def lane_path(
    network: TownNetwork, lanes: list[LaneIndex], position: np.ndarray, length: float
) -> np.ndarray:
    """Centre line from the projection of ``position`` on ``lanes[0]`` along ``lanes``, ``length`` m."""
    points = [position.astype(float)]
    remaining = length
    start_s = network.get_lane(lanes[0]).local_coordinates(position)[0]
    for k, index in enumerate(lanes):
        lane = network.get_lane(index)
        s0 = max(0.0, start_s) if k == 0 else 0.0
        s_values = np.arange(s0 + SAMPLE, lane.length, SAMPLE)
        for s in s_values:
            points.append(lane.position(float(s), 0))
        remaining -= lane.length - s0
        if remaining <= 0:
            break
        points.append(lane.position(lane.length, 0))
    return np.array(points)


def route_lanes(
    network: TownNetwork, lane_index: LaneIndex, route: list | None, count: int = 4
) -> list[LaneIndex]:
    """The agent's current lane and the next ``count - 1`` lanes of its route (same lane number)."""
    lanes = [lane_index]
    here = lane_index
    for step in route or []:
        if len(lanes) >= count:
            break
        if step[0] != here[1]:
            continue
        nxt = (step[0], step[1], here[2] if here[2] < len(network.graph[step[0]][step[1]]) else 0)
        lanes.append(nxt)
        here = nxt
    return lanes


def candidate_paths(
    network: TownNetwork, lane_index: LaneIndex, position: np.ndarray, length: float
) -> list[np.ndarray]:
    """Every lane path the agent could take from where it is: one per next edge (then straight on)."""
    _from, _to, _id = lane_index
    paths = []
    for nxt, lanes in sorted(network.graph.get(_to, {}).items()):
        k = _id if _id < len(lanes) else 0
        sequence = [lane_index, (_to, nxt, k)]
        after = sorted(network.graph.get(nxt, {}))
        if after:
            follow = after[0]
            sequence.append((nxt, follow, k if k < len(network.graph[nxt][follow]) else 0))
        paths.append(lane_path(network, sequence, position, length))
    if not paths:
        paths.append(lane_path(network, [lane_index], position, length))
    return paths


def t_base(
    x: float,
    y: float,
    heading: float,
    speed: float,
    past_headings: np.ndarray,
    map_polyline: np.ndarray,
    n: int,
    fps: float,
) -> np.ndarray:
    """The paper's fusion algorithm: CTRV from the recent headings, fused with the map path; (n, 2),
    frame 0 = now."""
    model = ctrv(x, y, heading, speed, estimate_yaw_rate(past_headings, fps), n, fps)
    return fuse(model, along(map_polyline, speed, n, fps))
