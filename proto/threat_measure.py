"""How much an encounter threatens the ego: footprint gaps, time-to-collision, avoidability.

Every figure is between *footprints* (oriented rectangles, ``length x width`` around the centre),
never between centres: two cars side by side in neighbouring lanes are 4 m apart centre to centre
but 2 m apart body to body, and a car 3 m ahead is touching.

>>> a = Footprints.of(ego_xy, ego_heading)              # (N, 2), (N,): a trajectory's boxes
>>> b = Footprints.of(agent_xy, agent_heading)
>>> gap = footprint_gap(a, b)                            # (N,) metres, 0 where they overlap
>>> ttc = time_to_collision(a, b, fps)                   # (N,) seconds, inf if never within TTC_HORIZON_S
>>> measure = threat(ego_xy, ego_heading, agent_xy, agent_heading, fps)  # min gap, min TTC, conflict?
>>> jointly_avoidable(ego_path, h0, v0, decel, [(r1_xy, r1_h), (r2_xy, r2_h)], fps, swerve=False)
>>> planned = route_aligned_threat(along, across, half_length, half_width, fps)  # the same, quicker

Time-to-collision at frame k extrapolates both cars from frame k at their frame-k velocities (the
usual constant-velocity TTC) and is the first time their footprints overlap. :func:`threat` is what
the trajectory analysis (``services.analyze``), the adversary benchmark and the encounter log
report. :func:`route_aligned_threat` is what the scripted adversary's planners score their
candidates with, many per answer: the same definition and the same conflict thresholds, with the
boxes aligned with the ego's route and the TTC solved in closed form rather than searched.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

CAR_LENGTH = 5.0
"""[m] highway-env's ``Vehicle.LENGTH``: every town car's footprint."""
CAR_WIDTH = 2.0
"""[m] highway-env's ``Vehicle.WIDTH``."""
CONFLICT_GAP_M = 1.0
"""[m] An encounter whose footprints come closer than this is a conflict (a close call)."""
CONFLICT_TTC_S = 1.5
"""[s] An encounter whose time-to-collision drops below this is a conflict."""
TTC_HORIZON_S = 5.0
"""[s] Time-to-collision looks this far ahead; beyond it the TTC is inf."""
TTC_STEP_S = 0.05
"""[s] Resolution of the time-to-collision search."""
STOPPED_MS = 0.3
"""[m/s] Below this a trajectory's heading is held from the last moving frame (a standing car's
position jitter has no direction)."""


@dataclass(frozen=True)
class Footprints:
    """Oriented rectangles, one per frame: centres (N, 2), headings (N,), and their size."""

    xy: np.ndarray
    heading: np.ndarray
    length: float = CAR_LENGTH
    width: float = CAR_WIDTH

    @classmethod
    def of(
        cls, xy: ArrayLike, heading: ArrayLike, length: float = CAR_LENGTH, width: float = CAR_WIDTH
    ) -> Footprints:
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        h = np.broadcast_to(np.asarray(heading, dtype=float), (len(xy),)).copy()
        return cls(xy, h, float(length), float(width))

    def corners(self) -> np.ndarray:
        """(N, 4, 2) corners, counter-clockwise from front-left."""
        c, s = np.cos(self.heading), np.sin(self.heading)
        forward = np.stack([c, s], axis=-1) * (self.length / 2)
        left = np.stack([-s, c], axis=-1) * (self.width / 2)
        signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float)
        return (
            self.xy[:, None, :]
            + signs[None, :, 0, None] * forward[:, None, :]
            + signs[None, :, 1, None] * left[:, None, :]
        )


def headings_along(xy: ArrayLike, initial_heading: float, fps: float) -> np.ndarray:
    """Headings (N,) of a trajectory from its positions: the direction of travel, held where it
    stands still (from ``initial_heading`` until it first moves)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    d = np.gradient(xy, axis=0) if len(xy) > 1 else np.zeros_like(xy)
    moving = np.hypot(d[:, 0], d[:, 1]) * fps > STOPPED_MS
    raw = np.arctan2(d[:, 1], d[:, 0])
    out = np.empty(len(xy))
    last = initial_heading
    for k in range(len(xy)):
        if moving[k]:
            last = float(raw[k])
        out[k] = last
    return out


def _segment_point_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (...,) from points p to segments a-b (all (..., 2))."""
    ab = b - a
    u = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0.0, 1.0)
    foot = a + u[..., None] * ab
    return np.linalg.norm(p - foot, axis=-1)


def _overlap(ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """Separating-axis test for rectangles given by corners (..., 4, 2): True where they overlap."""
    overlap = np.ones(ca.shape[:-2], dtype=bool)
    for corners in (ca, cb):
        for k in (0, 1):  # a rectangle's two edge directions are its candidate axes
            edge = corners[..., k + 1, :] - corners[..., k, :]
            axis = np.stack([-edge[..., 1], edge[..., 0]], axis=-1)
            pa = np.einsum("...ck,...k->...c", ca, axis)
            pb = np.einsum("...ck,...k->...c", cb, axis)
            overlap &= (pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1))
    return overlap


def _gap(ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """Distances (...,) between rectangles given by corners (..., 4, 2); 0 where they overlap."""
    best = np.full(ca.shape[:-2], np.inf)
    for p, q in ((ca, cb), (cb, ca)):
        for i in range(4):
            for j in range(4):
                best = np.minimum(
                    best, _segment_point_distance(p[..., i, :], q[..., j, :], q[..., (j + 1) % 4, :])
                )
    return np.where(_overlap(ca, cb), 0.0, best)


def footprint_gap(a: Footprints, b: Footprints) -> np.ndarray:
    """Body-to-body distance per frame (N,) [m]: 0 where the rectangles touch or overlap."""
    if len(a.xy) != len(b.xy):
        raise ValueError(f"footprint_gap needs trajectories of equal length, got {len(a.xy)} and {len(b.xy)}")
    return _gap(a.corners(), b.corners())


def velocities(xy: np.ndarray, fps: float) -> np.ndarray:
    """(N, 2) velocities by finite differences (one-sided at the ends)."""
    return np.gradient(xy, axis=0) * fps if len(xy) > 1 else np.zeros_like(xy)


def time_to_collision(
    a: Footprints, b: Footprints, fps: float, horizon_s: float = TTC_HORIZON_S, step_s: float = TTC_STEP_S
) -> np.ndarray:
    """Constant-velocity time-to-collision per frame (N,) [s]; 0 where they already overlap, inf
    where extrapolating both from that frame does not make them overlap within ``horizon_s``."""
    if len(a.xy) != len(b.xy):
        raise ValueError(
            f"time_to_collision needs trajectories of equal length, got {len(a.xy)} and {len(b.xy)}"
        )
    taus = np.arange(0.0, horizon_s + 1e-9, step_s)
    va, vb = velocities(a.xy, fps), velocities(b.xy, fps)
    ca, cb = a.corners(), b.corners()  # (N, 4, 2)
    shifted_a = ca[:, None] + (taus[None, :, None] * va[:, None, :])[:, :, None, :]  # (N, T, 4, 2)
    shifted_b = cb[:, None] + (taus[None, :, None] * vb[:, None, :])[:, :, None, :]
    hit = _overlap(shifted_a, shifted_b)  # (N, T)
    return np.where(hit.any(axis=1), taus[np.argmax(hit, axis=1)], np.inf)


@dataclass(frozen=True)
class Threat:
    """What one encounter did to the ego."""

    min_gap_m: float
    """Closest approach between the footprints [m] (0: they touched)."""
    min_ttc_s: float
    """Smallest constant-velocity time-to-collision [s] (inf: never on a collision course)."""

    @property
    def conflict(self) -> bool:
        """A close call: a gap under :data:`CONFLICT_GAP_M` or a TTC under :data:`CONFLICT_TTC_S`."""
        return self.min_gap_m < CONFLICT_GAP_M or self.min_ttc_s < CONFLICT_TTC_S

    def as_dict(self) -> dict[str, float | bool | None]:
        return {
            "min_gap_m": self.min_gap_m,
            "min_ttc_s": self.min_ttc_s if math.isfinite(self.min_ttc_s) else None,
            "conflict": self.conflict,
        }


def threat(
    ego_xy: ArrayLike,
    ego_heading: ArrayLike,
    agent_xy: ArrayLike,
    agent_heading: ArrayLike,
    fps: float,
    ego_size: tuple[float, float] = (CAR_LENGTH, CAR_WIDTH),
    agent_size: tuple[float, float] = (CAR_LENGTH, CAR_WIDTH),
) -> Threat:
    """The closest footprint gap and the smallest TTC between two equally long trajectories."""
    a = Footprints.of(ego_xy, ego_heading, *ego_size)
    b = Footprints.of(agent_xy, agent_heading, *agent_size)
    return Threat(float(footprint_gap(a, b).min()), float(time_to_collision(a, b, fps).min()))


def braking_path(path_xy: ArrayLike, speed: float, deceleration: float, n: int, fps: float) -> np.ndarray:
    """(n, 2) positions of a car braking at ``deceleration`` from ``speed`` along ``path_xy`` (the
    path it would have driven, from frame 0), standing still once stopped."""
    path = np.asarray(path_xy, dtype=float).reshape(-1, 2)
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(path, axis=0).T))]
    t = np.arange(n) / fps
    stop = speed / max(deceleration, 1e-9)
    tau = np.minimum(t, stop)
    s = np.minimum(speed * tau - 0.5 * deceleration * tau**2, arc[-1])
    return np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], axis=1)


def avoidable_by_braking(
    ego_path_xy: ArrayLike,
    ego_heading: float,
    ego_speed: float,
    ego_deceleration: float,
    agent_xy: ArrayLike,
    agent_heading: ArrayLike,
    fps: float,
) -> bool:
    """Would the ego, braking as hard as it can from frame 0 along the path it drove, have kept its
    footprint clear of the agent's over the whole trajectory? (:func:`jointly_avoidable` of one agent.)"""
    agents = [(agent_xy, agent_heading)]
    return jointly_avoidable(ego_path_xy, ego_heading, ego_speed, ego_deceleration, agents, fps)


def _overlap_window(position: np.ndarray, velocity: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the times ``tau >= 0`` (first, last) at which ``|position + velocity tau| < half``;
    first > last where there are none."""
    inside = np.abs(position) < half
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (-half - position) / velocity, (half - position) / velocity
    still = velocity == 0.0
    first = np.where(still, np.where(inside, 0.0, np.inf), np.maximum(np.minimum(a, b), 0.0))
    last = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(a, b))
    return first, last


def route_aligned_threat(
    along: ArrayLike,
    across: ArrayLike,
    half_length: float,
    half_width: float,
    fps: float,
    horizon_s: float = TTC_HORIZON_S,
) -> Threat:
    """The closest gap and the smallest time-to-collision of a car whose offsets from the ego, per
    frame, are ``along`` and ``across`` its route, both cars as boxes aligned with the route.

    ``half_length`` and ``half_width`` are the half-sums of the two cars' lengths and widths (boxes
    closer than both along and across touch). The time-to-collision at a frame extrapolates the
    offsets at their velocities then: inf when they would not touch within ``horizon_s``.
    """
    along, across = np.asarray(along, dtype=float), np.asarray(across, dtype=float)
    gap = np.hypot(np.maximum(np.abs(along) - half_length, 0.0), np.maximum(np.abs(across) - half_width, 0.0))
    start, end = _overlap_window(along, np.gradient(along) * fps, half_length)
    start_d, end_d = _overlap_window(across, np.gradient(across) * fps, half_width)
    first, last = np.maximum(start, start_d), np.minimum(end, end_d)
    ttc = np.where((first <= last) & (first <= horizon_s), first, np.inf)
    return Threat(float(gap.min()), float(ttc.min()))


SWERVE_LATERAL_ACCELERATION = 4.0
"""[m/s^2] The sideways acceleration of the swerve in :func:`jointly_avoidable`
(below the 6 m/s^2 lateral limit every ``T_final`` keeps)."""
SWERVE_MAX_OFFSET_M = 3.5
"""[m] The swerve moves the ego at most one lane width aside."""
SWERVE_OFFSET_PER_METRE = 0.5
"""The swerve moves the ego aside at most this much per metre it travels (a heading change of
about 27 degrees: a car does not move sideways without moving forwards)."""


def jointly_avoidable(
    ego_path_xy: ArrayLike,
    ego_heading: float,
    ego_speed: float,
    ego_deceleration: float,
    agents: Sequence[tuple[ArrayLike, ArrayLike]],
    fps: float,
    *,
    swerve: bool = False,
) -> bool:
    """A joint encounter's avoidability: would the ego, braking as hard as it can from frame 0 along
    the path it drove (as :func:`avoidable_by_braking`), have kept its footprint clear of every
    agent's trajectory? ``agents`` holds each agent's (positions (N, 2), headings (N,)), all N long;
    no agents is trivially avoidable.

    With ``swerve``, failing that, the ego also brakes along the same path while moving to its left
    or to its right by ``min(a t^2 / 2, SWERVE_MAX_OFFSET_M, SWERVE_OFFSET_PER_METRE s)`` (``a`` =
    :data:`SWERVE_LATERAL_ACCELERATION`, ``s`` the distance braked); avoidable when one of the three
    keeps clear."""
    if not agents:
        return True
    n = len(np.asarray(agents[0][0], dtype=float).reshape(-1, 2))
    others = []
    for k, (xy, heading) in enumerate(agents):
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if len(xy) != n:
            raise ValueError(f"agent {k} has {len(xy)} frames, agent 0 has {n}; all must be equally long")
        others.append(Footprints.of(xy, heading))
    braking = braking_path(ego_path_xy, ego_speed, ego_deceleration, n, fps)
    heading = headings_along(braking, ego_heading, fps)
    paths = [braking]
    if swerve:
        t = np.arange(n) / fps
        travelled = np.r_[0.0, np.cumsum(np.hypot(*np.diff(braking, axis=0).T))]
        offset = np.minimum.reduce(
            [
                0.5 * SWERVE_LATERAL_ACCELERATION * t**2,
                np.full(n, SWERVE_MAX_OFFSET_M),
                SWERVE_OFFSET_PER_METRE * travelled,
            ]
        )
        left = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
        paths += [braking + side * offset[:, None] * left for side in (1.0, -1.0)]
    for i, xy in enumerate(paths):
        ego = Footprints.of(xy, heading if i == 0 else headings_along(xy, ego_heading, fps))
        if all(footprint_gap(ego, other).min() > 0.0 for other in others):
            return True
    return False
