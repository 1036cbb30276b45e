"""``make analyze K=2``'s joint figures: one joint encounter's threat over all its agents
(:func:`joint_figures`), the reference driver's crash rate against k = 1 (:func:`reference_k1`), and
the joint goals (:data:`JOINT_GOALS`). :mod:`services.analyze` runs the encounters and reports.
"""

from __future__ import annotations

import math

import numpy as np

from editor_service.postprocess import motion_limit_report
from proto.edit import CoAgent, EditRequest, EditResponse, Trajectory
from proto.threat_measure import (
    Footprints,
    Threat,
    footprint_gap,
    headings_along,
    jointly_avoidable,
    threat,
)

JOINT_GOALS: dict[str, tuple[str, float]] = {
    "edited.conflict_rate": (">=", 0.85),
    "edited.avoidable_share": (">=", 0.80),
    "edited.adversary_contacts": ("<=", 0.0),
    "edited.limit_exceed_share": ("<=", 0.0),
    "reference.crash_rate_over_k1": (">", 0.0),
}
"""The multi-agent issue's goals over 100 joint encounters (``--k 2``), over :data:`GOALS`: the joint
plan's conflict rate and avoidable share, no two adversaries in contact, no T_final beyond the motion
limits, and the reference driver crashing more often than at k = 1 (the difference of the rates)."""


def co_final(response: EditResponse, co: CoAgent) -> Trajectory:
    """A co-agent's ``T_final`` in ``response``; its ``T_base`` where the answer has no entry for it
    (it drives itself on)."""
    try:
        return response.co_edit(co.agent_id).t_final
    except KeyError:
        return co.t_base


def headings_of(t: Trajectory, initial: float) -> np.ndarray:
    """A trajectory's headings: its own where given, else read off its positions from ``initial``."""
    if t.heading is not None:
        return np.asarray(t.heading, float)
    return headings_along(t.xy(), initial, t.fps)


def joint_figures(
    ego: np.ndarray,
    deceleration: float,
    fps: float,
    request: EditRequest,
    r1: tuple[np.ndarray, np.ndarray, object],
    r1_threat: Threat,
    scene: dict,
    kind: str,
) -> dict:
    """One joint encounter's figures for one kind (see the module docstring): ``r1`` is R1's
    positions, headings and motion-limit report and ``r1_threat`` its threat to ``ego`` (the caller
    has it already for R1's own figures), the co-agents' trajectories come from ``scene``.
    R1's own conflict is kept as ``r1_conflict``."""
    agents = [r1]
    for co, trajectories in zip(request.co_agents, scene["co_agents"], strict=True):
        t: Trajectory = trajectories[kind]
        report = motion_limit_report(t, initial_heading=co.state.heading, spec=co.spec)
        agents.append((t.xy(), headings_of(t, co.state.heading), report))
    threats = [r1_threat] + [threat(ego[:, :2], ego[:, 2], xy, heading, fps) for xy, heading, _ in agents[1:]]
    ttcs = [m.min_ttc_s for m in threats if math.isfinite(m.min_ttc_s)]
    boxes = [Footprints.of(xy, heading) for xy, heading, _ in agents]
    contacts = sum(
        bool(footprint_gap(a, b).min() <= 0.0) for i, a in enumerate(boxes) for b in boxes[i + 1 :]
    )
    # The ego of both avoidability judgements: its driven path, heading and speed at frame 0, its brake.
    braking_ego = (ego[:, :2], float(ego[0, 2]), float(ego[0, 3]), deceleration)
    poses = [(xy, heading) for xy, heading, _ in agents]
    return {
        "r1_conflict": threats[0].conflict,
        "conflict": any(m.conflict for m in threats),
        "agents_in_conflict": sum(m.conflict for m in threats),
        "min_gap_m": min(m.min_gap_m for m in threats),
        "min_ttc_s": min(ttcs) if ttcs else None,
        "min_distance_m": min(float(np.min(np.linalg.norm(xy - ego[:, :2], axis=1))) for xy, _, _ in agents),
        "avoidable": jointly_avoidable(*braking_ego, poses, fps),
        "avoidable_with_steering": jointly_avoidable(*braking_ego, poses, fps, swerve=True),
        "touches_limit": any(r.touches_any for _, _, r in agents),
        "exceeds_limit": any(r.exceeds_any for _, _, r in agents),
        "max_abs_steer": max(float(r.peaks["max_abs_steer"]) for _, _, r in agents),
        "adversary_contacts": contacts,
    }


def reference_k1(reference: list[dict], rate: float) -> dict:
    """The reference driver's challenging crash rate with one risky agent on the same routes, and
    how much higher the joint one is (nothing where the runs had one agent anyway)."""
    if "challenging_k1" not in reference[0]:
        return {}
    k1 = float(np.mean([r["challenging_k1"]["collided"] for r in reference]))  # reference is not empty
    return {"reference.crash_rate.challenging_k1": k1, "reference.crash_rate_over_k1": rate - k1}
