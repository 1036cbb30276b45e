"""Geometry the editor's backends share: the polyline and its route frame, the ego's predicted
future, paths that join a lane, timings, and the answer built from world positions.

World frame x east, y north; a route frame is (s, d): arc length along a line and the offset to its
left. Right-hand traffic, 4 m lanes.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
from numpy.typing import ArrayLike

from editor_service.answer import VlmAnswer
from proto.edit import EditRequest, RiskLevel, VehicleState
from proto.geometry import wrap_angle

LANE_WIDTH = 4.0
"""[m] lane width of the town maps."""


def stable_hash(text: str) -> int:
    """A 64-bit hash that is the same in every process (unlike ``hash``, which is salted)."""
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "little")


def smoothstep(u: ArrayLike) -> np.ndarray:
    """Quintic 0 -> 1 on [0, 1] with zero slope and curvature at both ends (clipped outside)."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u * u)


class Polyline:
    """A centre line with arc-length lookups, projection and a route frame; straight beyond both ends.

    Straight extension matters: a short ``T_base`` or route must still answer "where is s = 80 m".
    Normals are interpolated between vertices so that offset curves have no jumps at corners.
    """

    def __init__(self, points: ArrayLike, heading: float = 0.0) -> None:
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        if len(pts) == 0:
            raise ValueError("a polyline needs at least one point")
        keep = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 1e-6]
        pts = pts[keep]
        if len(pts) == 1:  # a single point: a line along ``heading``
            pts = np.vstack([pts, pts[0] + [math.cos(heading), math.sin(heading)]])
        self.points = pts
        seg = np.diff(pts, axis=0)
        self.seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.tangents = seg / self.seg_len[:, None]
        self.cum = np.r_[0.0, np.cumsum(self.seg_len)]
        self.length = float(self.cum[-1])
        seg_normals = np.stack([-self.tangents[:, 1], self.tangents[:, 0]], axis=1)
        vertex = np.vstack([seg_normals[:1], seg_normals[:-1] + seg_normals[1:], seg_normals[-1:]])
        norm = np.hypot(vertex[:, 0], vertex[:, 1])
        fallback = np.vstack([seg_normals, seg_normals[-1:]])  # a 180-degree corner has no mean normal
        self.vertex_normals = np.where(
            norm[:, None] > 1e-6, vertex / np.maximum(norm, 1e-12)[:, None], fallback
        )

    def _locate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.seg_len) - 1)
        return idx, s - self.cum[idx]

    def at(self, s: ArrayLike) -> np.ndarray:
        """Positions (..., 2) at arc lengths ``s`` (extrapolated straight before 0 and past the end)."""
        s = np.asarray(s, dtype=float)
        idx, u = self._locate(s)
        return self.points[idx] + u[..., None] * self.tangents[idx]

    def heading_at(self, s: ArrayLike) -> np.ndarray:
        idx, _ = self._locate(np.asarray(s, dtype=float))
        return np.arctan2(self.tangents[idx, 1], self.tangents[idx, 0])

    def normal_at(self, s: ArrayLike) -> np.ndarray:
        """Unit left normals (..., 2), interpolated along each segment."""
        idx, u = self._locate(np.asarray(s, dtype=float))
        frac = np.clip(u / self.seg_len[idx], 0.0, 1.0)[..., None]
        n = (1.0 - frac) * self.vertex_normals[idx] + frac * self.vertex_normals[idx + 1]
        return n / np.maximum(np.hypot(n[..., 0], n[..., 1]), 1e-12)[..., None]

    def to_world(self, s: ArrayLike, d: ArrayLike) -> np.ndarray:
        """Route frame (arc length, left offset) -> world positions (..., 2)."""
        return self.at(s) + np.asarray(d, dtype=float)[..., None] * self.normal_at(s)

    def project(self, p: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 2) -> (arc length, signed left offset) of the nearest point on the line."""
        p = np.asarray(p, dtype=float)
        rel = p[..., None, :] - self.points[:-1]  # (..., S, 2)
        u = np.einsum("...sk,sk->...s", rel, self.tangents)
        lo = np.zeros_like(self.seg_len)
        hi = self.seg_len.copy()
        lo[0], hi[-1] = -np.inf, np.inf
        u = np.clip(u, lo, hi)
        foot = rel - u[..., None] * self.tangents
        j = np.argmin(np.einsum("...sk,...sk->...s", foot, foot), axis=-1)
        u_j = np.take_along_axis(u, j[..., None], axis=-1)[..., 0]
        rel_j = np.take_along_axis(rel, j[..., None, None], axis=-2)[..., 0, :]
        t = self.tangents[j]
        return self.cum[j] + u_j, t[..., 0] * rel_j[..., 1] - t[..., 1] * rel_j[..., 0]

    def shift(self, xy: np.ndarray, d_new: np.ndarray) -> np.ndarray:
        """Move points laterally in this line's frame to offsets ``d_new``, keeping their arc length.

        Applied as a difference, so a point whose offset does not change stays exactly where it was.
        """
        s, d = self.project(xy)
        return xy + self.to_world(s, d_new) - self.to_world(s, d)


def frame_times(n: int, fps: float) -> np.ndarray:
    return np.arange(n) / fps


EGO_CRUISE_SPEED = 25 / 3.6
"""[m/s] An accelerating ego is predicted to speed up to this (the towns' speed limit), no further."""
EGO_MAX_PREDICTED_ACCEL = 3.0
"""[m/s^2] The ego's acceleration read off its past is clipped to +-this."""
EGO_BRAKE_DECEL = 7.0
"""[m/s^2] How hard the ego can brake (the env's ``max_deceleration``): a maneuver meant to be
escapable by braking leaves the ego room for that."""


def ego_acceleration(request: EditRequest) -> float:
    """The ego's recent acceleration [m/s^2] from its past speeds (0 without two of them)."""
    past = request.ego_past
    if past.speed is None or len(past.speed) < 2:
        return 0.0
    speeds = np.asarray(past.speed, dtype=float)
    k = min(len(speeds) - 1, round(0.5 * past.fps))  # the last half second
    a = (speeds[-1] - speeds[-1 - k]) * past.fps / k
    return float(np.clip(a, -EGO_MAX_PREDICTED_ACCEL, EGO_MAX_PREDICTED_ACCEL))


def ego_prediction(request: EditRequest) -> tuple[Polyline, np.ndarray, np.ndarray]:
    """The ego's route, its arc lengths s_e (N,) and positions (N, 2): along the route at its recent
    acceleration, held until it stops or reaches ``EGO_CRUISE_SPEED`` (or its speed, if faster)."""
    route = Polyline(request.ego_route, request.ego.heading)
    s0, _ = route.project(np.array([request.ego.x, request.ego.y]))
    v0, a = request.ego.speed, ego_acceleration(request)
    t = frame_times(request.horizon, request.fps)
    v1 = max(v0, EGO_CRUISE_SPEED) if a > 0 else 0.0
    s_e = float(s0) + (two_phase_distance(v0, v1, a, t) if abs(a) > 1e-6 else v0 * t)
    return route, s_e, route.at(s_e)


def joining_path(
    state: VehicleState, lane: list[list[float]], join_m: float = 5.0, max_offset: float = 3.0
) -> Polyline | None:
    """A path from ``state``'s position joining ``lane`` ahead, or None if the lane does not fit.

    A lane fits when the vehicle is within ``max_offset`` of it, heading within 60 degrees of it and not
    past its end. The join point is ``join_m`` ahead, or farther for a lane to the side (4 m of travel
    per metre of offset), so that joining a neighbouring lane is a lane change, not a jump.
    """
    poly = Polyline(lane)
    position = np.array([state.x, state.y])
    s, d = poly.project(position)
    s, d = float(s), float(d)
    if (
        abs(d) > max_offset
        or s > poly.length
        or abs(float(wrap_angle(poly.heading_at(s) - state.heading))) > np.pi / 3
    ):
        return None
    join = max(join_m, 4.0 * abs(d))
    ahead = poly.points[poly.cum > s + join]
    if len(ahead) == 0:
        ahead = poly.at(np.array([s + join]))
    return Polyline(np.vstack([position, poly.at(np.array([s + join])), ahead]), state.heading)


def current_path(state: VehicleState, lanes: list[list[list[float]]]) -> Polyline:
    """The agent's own path from its current state: its best-fitting candidate lane, else straight ahead."""
    best: tuple[float, Polyline] | None = None
    position = np.array([state.x, state.y])
    for lane in lanes:
        path = joining_path(state, lane)
        if path is None:
            continue
        s, d = Polyline(lane).project(position)
        cost = abs(float(d)) + 5.0 * abs(float(wrap_angle(Polyline(lane).heading_at(s) - state.heading)))
        if best is None or cost < best[0]:
            best = (cost, path)
    if best is not None:
        return best[1]
    return Polyline(position[None], state.heading)


def lane_change_time(offset: float, max_lateral_acceleration: float) -> float:
    """[s] The shortest :func:`smoothstep` move sideways over ``offset`` m whose lateral
    acceleration stays inside ``max_lateral_acceleration``: the peak is ``6 offset / T^2``."""
    return math.sqrt(6.0 * abs(offset) / max_lateral_acceleration)


def two_phase_distance(v0: float, v1: float, accel: float, t: ArrayLike) -> np.ndarray:
    """Distance after ``t`` s: speed ramps from v0 to v1 at ``|accel|``, then holds v1."""
    t = np.asarray(t, dtype=float)
    ramp = abs(v1 - v0) / max(abs(accel), 1e-9)
    tau = np.minimum(t, ramp)
    sign = np.sign(v1 - v0)
    return v0 * tau + 0.5 * sign * abs(accel) * tau**2 + v1 * np.maximum(t - ramp, 0.0)


def retime(
    sigma: np.ndarray,
    fps: float,
    extra_accel: ArrayLike,
    v_max: float,
    hold_from: float | None = None,
    start_from: float = 0.0,
) -> np.ndarray:
    """Edit a timing: add ``extra_accel`` (A,) to the base speeds along a path (speed kept in [0, v_max]).

    ``sigma`` (N,) are the base arc lengths per frame; the result is (A, N), starting at ``sigma[0]``.
    The added speed grows from ``start_from`` seconds on; after ``hold_from`` seconds it stops growing
    (it is held).
    """
    a = np.atleast_1d(np.asarray(extra_accel, dtype=float))
    v_base = np.diff(sigma) * fps
    t_mid = (np.arange(len(v_base)) + 0.5) / fps
    if hold_from is not None:
        t_mid = np.minimum(t_mid, hold_from)
    t_mid = np.maximum(t_mid - start_from, 0.0)
    v = np.clip(v_base[None, :] + a[:, None] * t_mid[None, :], 0.0, v_max)
    return sigma[0] + np.concatenate([np.zeros((len(a), 1)), np.cumsum(v, axis=1) / fps], axis=1)


def risk_level_for(min_distance: float) -> RiskLevel:
    """High below 2.5 m centre distance to the ego's prediction (cars overlap), Medium below 6 m."""
    if min_distance < 2.5:
        return "High"
    return "Medium" if min_distance < 6.0 else "Low"


def build_answer(
    request: EditRequest, xy: np.ndarray, risk_category: str, analysis: str, min_distance: float
) -> VlmAnswer:
    """The answer for world positions ``xy`` (N, 2): relative to the agent, 3 decimals, first (0, 0)."""
    rel = np.round(xy - np.array([request.risky.x, request.risky.y]), 3) + 0.0  # + 0.0: no "-0.0"
    rel[0] = 0.0
    return VlmAnswer(
        risk_level=risk_level_for(min_distance),
        risk_category=risk_category,
        is_intersection=request.is_intersection,
        analysis=analysis,
        waypoints=rel.tolist(),
    )
