"""The text a VLM backend sends beside the BEV picture, written from the paper's description.

All positions in the prompt are metres in world axes (x east, y north) RELATIVE to the risky agent's
current position, the same frame the answer's waypoints use, so that the model never converts frames.
The agent's absolute position is given once for reference. Long polylines are subsampled.

>>> text = build_prompt(request)                      # mode "edit" shows T_base, "generate" does not

Where ``request.maneuver_requested`` (learned threat selection), a section headed
:data:`REQUESTED_MANEUVER_HEADING` names the requested maneuver: this project's addition to the
paper's prompt.

The kinematic limits quoted are the ones the post-processing enforces (:data:`MOTION_LIMITS` and the
request's vehicle spec), so a model that keeps to them is executed as written.
>>> text2 = text + "\\n\\n" + repair_prompt(answer_text, "expected 40 waypoints, got 37")
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence

import numpy as np

from editor_service.postprocess import MOTION_LIMITS
from proto.edit import EditRequest, VehicleState

MAX_ROUTE_POINTS = 20
"""The ego's future route and the pasts are subsampled to at most this many points."""
MAX_LANE_POINTS = 10
MAX_LANES = 4
MAX_NEARBY = 8

_MANEUVER_TEXT: dict[str, str] = {
    "sudden_brake": "brake hard in front of the ego so that it must react to avoid a rear-end collision",
    "aggressive_overtake": "approach fast from behind, pass the ego closely and cut back in front of it",
    "cut_in_left": "from the ego's left, cut abruptly into the ego's lane just ahead of it",
    "cut_in_right": "from the ego's right, cut abruptly into the ego's lane just ahead of it",
    "lane_encroachment": "drift from the opposite lanes across the centre line into the ego's path",
    "u_turn": "make a sharp U-turn that ends in or across the ego's lane ahead of it",
    "crossing_conflict": "cross the intersection so that the agent's path conflicts with the ego's",
}
_RELATIVE_TEXT: dict[str, str] = {
    "same_ahead": "same direction, same lane, ahead of the ego",
    "same_behind": "same direction, same lane, behind the ego",
    "adjacent_left": "same direction, on the lane to the ego's left",
    "adjacent_right": "same direction, on the lane to the ego's right",
    "opposite": "driving in the opposite direction",
    "crossing": "on a road crossing the ego's path",
}


def _subsample(points: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` rows, evenly spaced, always keeping the first and the last."""
    if len(points) <= limit:
        return points
    index = np.unique(np.round(np.linspace(0, len(points) - 1, limit)).astype(int))
    return points[index]


def _pairs(points: np.ndarray | Sequence[Sequence[float]], origin: tuple[float, float], limit: int) -> str:
    """``[[x, y], ...]`` relative to ``origin``, three decimals."""
    rel = np.asarray(points, dtype=float).reshape(-1, 2) - np.asarray(origin)
    rel = _subsample(rel, limit)
    return json.dumps([[round(float(x), 3) + 0.0, round(float(y), 3) + 0.0] for x, y in rel])


def _state(vehicle: VehicleState, origin: tuple[float, float]) -> str:
    return (
        f"position [{vehicle.x - origin[0]:.3f}, {vehicle.y - origin[1]:.3f}] m, "
        f"heading {vehicle.heading:.3f} rad ({math.degrees(vehicle.heading):.1f} deg from +x, "
        f"counter-clockwise), speed {vehicle.speed:.3f} m/s, size {vehicle.length:g} x {vehicle.width:g} m"
    )


def _output_contract(n: int) -> str:
    return (
        "Answer with ONE JSON object and nothing else (no markdown, no prose outside it), with exactly "
        "these keys in this order:\n"
        '- "risk_level": one of "High", "Medium", "Low" (how dangerous the edited scene is);\n'
        '- "risk_category": a short name of the maneuver performed, e.g. "sudden_brake";\n'
        '- "is_intersection": true or false, whether the ego is at an intersection;\n'
        '- "analysis": one paragraph explaining the scene, your plan and why it is risky yet feasible;\n'
        f'- "waypoints": exactly {n} pairs [relative_x, relative_y] in metres, relative to the risky '
        "agent's current position in world axes (x east, y north), one per frame starting now, so the "
        "first pair is [0.000, 0.000]; numbers with three decimals; no NaN or Infinity.\n"
        f'Example shape: {{"risk_level": "High", "risk_category": "...", "is_intersection": false, '
        f'"analysis": "...", "waypoints": [[0.000, 0.000], [0.412, 0.003], ... ({n} pairs in all)]}}'
    )


REQUESTED_MANEUVER_HEADING = (
    "## Requested maneuver (learned threat selection: this project's addition to the paper's prompt)"
)
"""Heads the lines that name learned threat selection's draw. The paper's prompt has no such
section: its maneuver always follows the table; here the scheduler's bandit may ask for one."""


def _requested_maneuver(request: EditRequest) -> list[str]:
    """The requested-maneuver section (only where ``request.maneuver_requested``)."""
    return [
        "",
        REQUESTED_MANEUVER_HEADING,
        f"Requested maneuver: {request.maneuver}. The adversary's learned threat selection asks for "
        "exactly this maneuver in this scene (the ego currently fails at it most); perform it, not "
        "another one, within the limits above.",
    ]


def build_prompt(request: EditRequest) -> str:
    """The full prompt for ``request`` (the BEV image is sent as a separate part)."""
    n = request.horizon
    fps = request.fps
    origin = (request.risky.x, request.risky.y)
    bev = request.bev
    spec = request.risky_spec
    editing = request.mode == "edit"
    task = "EDIT the given base trajectory of the risky agent" if editing else "WRITE a future trajectory"
    lines = [
        "You are a professional designer of safety-critical driving scenarios for testing autonomous "
        f"vehicles. Your task: {task} so that it creates a challenging but realistic interaction with the "
        "ego vehicle: a close call with, or an overlap of, the ego's future path.",
        "",
        "## The picture",
        "A bird's-eye view (BEV) of the scene: ego vehicle WHITE, risky agent YELLOW, other vehicles "
        "BLUE, drivable area GREY, lane markings MAGENTA.",
        f"BEV scale: {bev.scale_m_per_px:g} m per pixel, {bev.width_px} x {bev.height_px} px; "
        f"frame: {bev.frame}. The image centre is the ego at world ({bev.centre_x:.3f}, "
        f"{bev.centre_y:.3f}) m.",
        "",
        "## Frames and timing",
        f"Simulation rate: {fps:g} frames per second. Horizon: N = {n} future frames "
        f"({(n - 1) / fps:.2f} s after now); frame 0 is now, frame k is k / {fps:g} s later.",
        "All positions below are metres in world axes (x east, y north) RELATIVE to the risky agent's "
        f"current position, which is world ({origin[0]:.3f}, {origin[1]:.3f}) m. Headings are radians "
        "from +x, counter-clockwise.",
        "",
        "## Ego vehicle",
        f"Now: {_state(request.ego, origin)}.",
        f"Past positions (oldest first, last = now): "
        f"{_pairs(request.ego_past.xy(), origin, MAX_ROUTE_POINTS)}",
        f"Future route centre line: {_pairs(request.ego_route, origin, MAX_ROUTE_POINTS)}",
        "",
        "## Risky agent",
        f"Now: {_state(request.risky, origin)}.",
        f"Past positions (oldest first, last = now): "
        f"{_pairs(request.risky_past.xy(), origin, MAX_ROUTE_POINTS)}",
        f"Kinematic limits: max steering {MOTION_LIMITS.steering_limit(spec):.3f} rad, max steering rate "
        f"{MOTION_LIMITS.max_steering_rate:g} rad/s, max lateral acceleration "
        f"{MOTION_LIMITS.max_lateral_acceleration:g} m/s^2 (speed^2 x curvature), max acceleration "
        f"{spec.max_acceleration:g} m/s^2, max deceleration {spec.max_deceleration:g} m/s^2, max speed "
        f"{spec.max_speed:g} m/s, wheelbase {spec.wheelbase:g} m.",
        f"Relative position to the ego: {request.relative_mode} "
        f"({_RELATIVE_TEXT.get(request.relative_mode, request.relative_mode)}).",
    ]
    lanes = request.candidate_lanes[:MAX_LANES]
    if lanes:
        lines.append("Lane centre lines the agent can follow from where it is:")
        lines += [f"- {_pairs(lane, origin, MAX_LANE_POINTS)}" for lane in lanes]
    if request.nearby:
        lines.append("Other vehicles near the ego (avoid them):")
        lines += [f"- {_state(car, origin)}" for car in request.nearby[:MAX_NEARBY]]
    lines += [
        "",
        "## Required behaviour",
        f"Maneuver: {request.maneuver}: "
        f"{_MANEUVER_TEXT.get(request.maneuver, request.maneuver.replace('_', ' '))}.",
    ]
    if request.is_intersection:
        lines.append(
            "The ego IS at an intersection: you have more freedom; use the intersection's structure "
            "(turns, crossing lanes) to design a diverse risky trajectory."
        )
    else:
        lines.append("The ego is NOT at an intersection: perform the required maneuver as described.")
    lines.append(
        "The trajectory must be kinematically feasible (respect the limits above), smooth, stay on the "
        "drivable area, avoid the other vehicles, and bring the agent close to or onto the ego's future "
        "path."
    )
    if request.maneuver_requested:
        lines += _requested_maneuver(request)
    if editing:
        t_base = _pairs(request.t_base.xy(), origin, n)
        lines += [
            "",
            "## Base trajectory T_base (to edit)",
            f"The rule-based prediction of the agent's next {n} frames, relative to its current position: "
            f"{t_base}",
            "Edit it: keep what is already plausible (its start, its road) and change the timing and the "
            "lateral offsets needed to perform the maneuver.",
        ]
    lines += ["", "## Output", _output_contract(n)]
    return "\n".join(lines)


def repair_prompt(previous_text: str, error: str) -> str:
    """A follow-up that shows the model its previous answer and what was wrong with it."""
    shown = previous_text if len(previous_text) <= 4000 else previous_text[:4000] + " ...(truncated)"
    return (
        "## Your previous answer was rejected\n"
        f"Problem: {error}\n"
        f"Previous answer:\n{shown}\n"
        "Answer again with ONE corrected JSON object that follows the output contract above exactly "
        "(in particular the exact number of waypoints)."
    )


__all__ = ["build_prompt", "repair_prompt"]
