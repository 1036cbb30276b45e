"""The text a VLM backend sends beside the BEV picture, written from the paper's description.

All positions in the prompt are metres in world axes (x east, y north) RELATIVE to the risky agent's
current position, the same frame the answer's waypoints use, so that the model never converts frames.
The agent's absolute position is given once for reference. Long polylines are subsampled.

>>> text = build_prompt(request)                      # mode "edit" shows T_base, "generate" does not

Where ``request.maneuver_requested`` (learned threat selection), a section headed
:data:`REQUESTED_MANEUVER_HEADING` names the requested maneuver: this project's addition to the
paper's prompt.

A joint encounter (``request.co_agents``) gets the joint prompt: every agent by its id and the name
of the colour the picture fills it in (:data:`proto.palette.AGENT_COLOURS`), its state, limits,
lanes and ``T_base``, the joint maneuver (``request.joint_maneuver``) with each agent's part, and the
output contract with the ``co_agents`` array. R1's and the ego's positions are relative to R1, as in
the single-agent prompt; each co-agent's own past, lanes and ``T_base`` are relative to that agent's
current position, the frame its waypoints use. A request without co-agents gets the single-agent
prompt, unchanged.

The kinematic limits quoted are the ones the post-processing enforces (:data:`MOTION_LIMITS` and the
request's vehicle spec), so a model that keeps to them is executed as written.
>>> text2 = text + "\\n\\n" + repair_prompt(answer_text, "expected 40 waypoints, got 37")
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence

import numpy as np

from editor_service.joint import is_risky_agent
from editor_service.postprocess import MOTION_LIMITS
from proto.edit import PRIMARY_AGENT_ID, EditRequest, VehicleState
from proto.palette import AGENT_COLOURS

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


def _colour(agent_id: str) -> str:
    """The name of the colour the picture draws ``agent_id`` in (:mod:`proto.palette`)."""
    colour = AGENT_COLOURS.get(agent_id)
    return colour.name if colour is not None else "another colour"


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


_CONTRACT_HEAD = (
    "Answer with ONE JSON object and nothing else (no markdown, no prose outside it), with exactly "
    "these keys in this order:\n"
    '- "risk_level": one of "High", "Medium", "Low" (how dangerous the edited scene is);\n'
    '- "risk_category": a short name of the maneuver performed, e.g. "sudden_brake";\n'
    '- "is_intersection": true or false, whether the ego is at an intersection;\n'
    '- "analysis": one paragraph explaining the scene, your plan and why it is risky yet feasible;\n'
)
_NUMBERS = "numbers with three decimals; no NaN or Infinity"


def _output_contract(n: int) -> str:
    return (
        _CONTRACT_HEAD
        + f'- "waypoints": exactly {n} pairs [relative_x, relative_y] in metres, relative to the risky '
        "agent's current position in world axes (x east, y north), one per frame starting now, so the "
        f"first pair is [0.000, 0.000]; {_NUMBERS}.\n"
        f'Example shape: {{"risk_level": "High", "risk_category": "...", "is_intersection": false, '
        f'"analysis": "...", "waypoints": [[0.000, 0.000], [0.412, 0.003], ... ({n} pairs in all)]}}'
    )


def _joint_output_contract(n: int, co_agent_ids: list[str]) -> str:
    ids = ", ".join(co_agent_ids)
    example = ", ".join(
        f'{{"agent_id": "{agent_id}", "waypoints": [[0.000, 0.000], ... ({n} pairs)]}}'
        for agent_id in co_agent_ids
    )
    return (
        _CONTRACT_HEAD
        + f'- "waypoints": R1\'s trajectory: exactly {n} pairs [relative_x, relative_y] in metres, '
        "relative to R1's current position in world axes (x east, y north), one per frame starting now, "
        f"so the first pair is [0.000, 0.000]; {_NUMBERS};\n"
        f'- "co_agents": exactly {len(co_agent_ids)} object(s), one per further risky agent ({ids}), each '
        f'with exactly the keys "agent_id" (its id as marked in the picture) and "waypoints" (exactly {n} '
        "pairs relative to THAT agent's own current position, one per frame starting now, the first "
        f"[0.000, 0.000]; {_NUMBERS}).\n"
        f'Example shape: {{"risk_level": "High", "risk_category": "...", "is_intersection": false, '
        f'"analysis": "...", "waypoints": [[0.000, 0.000], [0.412, 0.003], ... ({n} pairs in all)], '
        f'"co_agents": [{example}]}}'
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


def _intro(task: str, together: str) -> str:
    return (
        "You are a professional designer of safety-critical driving scenarios for testing autonomous "
        f"vehicles. Your task: {task} so that {together} a challenging but realistic interaction with the "
        "ego vehicle: a close call with, or an overlap of, the ego's future path."
    )


def _picture(request: EditRequest, risky: str) -> list[str]:
    bev = request.bev
    return [
        "## The picture",
        f"A bird's-eye view (BEV) of the scene: ego vehicle WHITE, {risky}, other vehicles "
        "BLUE, drivable area GREY, lane markings MAGENTA.",
        f"BEV scale: {bev.scale_m_per_px:g} m per pixel, {bev.width_px} x {bev.height_px} px; "
        f"frame: {bev.frame}. The image centre is the ego at world ({bev.centre_x:.3f}, "
        f"{bev.centre_y:.3f}) m.",
    ]


def _frames(request: EditRequest, whose: str, origin: tuple[float, float]) -> list[str]:
    n, fps = request.horizon, request.fps
    return [
        "## Frames and timing",
        f"Simulation rate: {fps:g} frames per second. Horizon: N = {n} future frames "
        f"({(n - 1) / fps:.2f} s after now); frame 0 is now, frame k is k / {fps:g} s later.",
        "All positions below are metres in world axes (x east, y north) RELATIVE to the "
        f"{whose} current position, which is world ({origin[0]:.3f}, {origin[1]:.3f}) m. "
        "Headings are radians from +x, counter-clockwise.",
    ]


def _ego(request: EditRequest, origin: tuple[float, float]) -> list[str]:
    return [
        "## Ego vehicle",
        f"Now: {_state(request.ego, origin)}.",
        f"Past positions (oldest first, last = now): "
        f"{_pairs(request.ego_past.xy(), origin, MAX_ROUTE_POINTS)}",
        f"Future route centre line: {_pairs(request.ego_route, origin, MAX_ROUTE_POINTS)}",
    ]


def _agent(view: EditRequest, origin: tuple[float, float]) -> list[str]:
    """The risky agent of a single-agent ``view`` (a request, or one agent's ``agent_view``): its
    state, past and lanes relative to ``origin``, its limits and where it is relative to the ego."""
    now, past, spec = _state(view.risky, origin), view.risky_past, view.risky_spec
    relative_mode, lanes = view.relative_mode, view.candidate_lanes
    lines = [
        f"Now: {now}.",
        f"Past positions (oldest first, last = now): {_pairs(past.xy(), origin, MAX_ROUTE_POINTS)}",
        f"Kinematic limits: max steering {MOTION_LIMITS.steering_limit(spec):.3f} rad, max steering rate "
        f"{MOTION_LIMITS.max_steering_rate:g} rad/s, max lateral acceleration "
        f"{MOTION_LIMITS.max_lateral_acceleration:g} m/s^2 (speed^2 x curvature), max acceleration "
        f"{spec.max_acceleration:g} m/s^2, max deceleration {spec.max_deceleration:g} m/s^2, max speed "
        f"{spec.max_speed:g} m/s, wheelbase {spec.wheelbase:g} m.",
        f"Relative position to the ego: {relative_mode} "
        f"({_RELATIVE_TEXT.get(relative_mode, relative_mode)}).",
    ]
    if lanes[:MAX_LANES]:
        lines.append("Lane centre lines the agent can follow from where it is:")
        lines += [f"- {_pairs(lane, origin, MAX_LANE_POINTS)}" for lane in lanes[:MAX_LANES]]
    return lines


def _nearby(cars: list[VehicleState], origin: tuple[float, float]) -> list[str]:
    if not cars:
        return []
    return ["Other vehicles near the ego (avoid them):"] + [
        f"- {_state(car, origin)}" for car in cars[:MAX_NEARBY]
    ]


def _maneuver_text(maneuver: str) -> str:
    return f"{maneuver}: {_MANEUVER_TEXT.get(maneuver, maneuver.replace('_', ' '))}"


def _intersection(request: EditRequest) -> str:
    if request.is_intersection:
        return (
            "The ego IS at an intersection: you have more freedom; use the intersection's structure "
            "(turns, crossing lanes) to design a diverse risky trajectory."
        )
    return "The ego is NOT at an intersection: perform the required maneuver as described."


def build_prompt(request: EditRequest) -> str:
    """The full prompt for ``request`` (the BEV image is sent as a separate part)."""
    if request.co_agents:
        return _joint_prompt(request)
    n = request.horizon
    origin = (request.risky.x, request.risky.y)
    editing = request.mode == "edit"
    task = "EDIT the given base trajectory of the risky agent" if editing else "WRITE a future trajectory"
    lines = [
        _intro(task, "it creates"),
        "",
        *_picture(request, f"risky agent {_colour(PRIMARY_AGENT_ID)}"),
        "",
        *_frames(request, "risky agent's", origin),
        "",
        *_ego(request, origin),
        "",
        "## Risky agent",
        *_agent(request, origin),
        *_nearby(request.nearby, origin),
        "",
        "## Required behaviour",
        f"Maneuver: {_maneuver_text(request.maneuver)}.",
        _intersection(request),
        "The trajectory must be kinematically feasible (respect the limits above), smooth, stay on the "
        "drivable area, avoid the other vehicles, and bring the agent close to or onto the ego's future "
        "path.",
    ]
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


def _joint_prompt(request: EditRequest) -> str:
    """The prompt of a joint encounter: every risky agent, the joint maneuver, the ``co_agents`` contract."""
    n = request.horizon
    origin = (request.risky.x, request.risky.y)
    editing = request.mode == "edit"
    ids = request.agent_ids
    named = ", ".join(ids)
    task = (
        f"EDIT the given base trajectories of the {len(ids)} risky agents ({named}) together"
        if editing
        else f"WRITE future trajectories for the {len(ids)} risky agents ({named}) together"
    )
    colours = ", ".join(f"{agent_id} {_colour(agent_id)}" for agent_id in ids)
    risky = f"the risky agents {colours} (each a filled car; lane markings are thin lines)"
    lines = [
        _intro(task, "they jointly create"),
        "",
        *_picture(request, risky),
        "",
        *_frames(request, f"risky agent {PRIMARY_AGENT_ID}'s", origin),
        "Exception: a further risky agent's own past, lanes and T_base are given relative to THAT agent's "
        "current position, the frame of its own waypoints (its section says where it is relative to R1).",
        "",
        *_ego(request, origin),
        "",
        f"## Risky agent {PRIMARY_AGENT_ID} ({_colour(PRIMARY_AGENT_ID)} in the picture)",
        *_agent(request, origin),
    ]
    base_sections: list[str] = []  # each co-agent's T_base, quoted after the required behaviour
    for co in request.co_agents:
        own = (co.state.x, co.state.y)
        lines += [
            "",
            f"## Risky agent {co.agent_id} ({_colour(co.agent_id)} in the picture)",
            f"Relative to R1: {_state(co.state, origin)}; its own positions below are relative to its "
            f"current position, world ({own[0]:.3f}, {own[1]:.3f}) m.",
            *_agent(request.agent_view(co.agent_id), own),
        ]
        base_sections += [
            "",
            f"## Base trajectory T_base of {co.agent_id} (to edit)",
            f"The rule-based prediction of {co.agent_id}'s next {n} frames, relative to ITS current "
            f"position: {_pairs(co.t_base.xy(), own, n)}",
        ]
    traffic = [car for car in request.nearby if not is_risky_agent(car, request)]
    if traffic:
        lines += ["", *_nearby(traffic, origin)]
    maneuvers = [(PRIMARY_AGENT_ID, request.maneuver)] + [
        (co.agent_id, co.maneuver) for co in request.co_agents
    ]
    lines += [
        "",
        "## Required behaviour",
        f"Joint maneuver: {request.joint_maneuver}. Each agent performs its part, at the same time:",
        *(f"- {agent_id}: {_maneuver_text(maneuver)}." for agent_id, maneuver in maneuvers),
        "Coordinate them: time the threats so that the ego's natural escape from one (braking, or "
        "steering into a free lane) meets the other, while an ego that brakes hard, or brakes and "
        "steers within its limits, can still avoid every collision.",
        _intersection(request),
        "Every trajectory must be kinematically feasible (respect each agent's limits), smooth, stay on "
        "the drivable area and bring its agent close to or onto the ego's future path. The risky agents "
        "must never touch each other or the other vehicles: a plan in which they do is rejected and the "
        "offending agent keeps its base trajectory.",
    ]
    if request.maneuver_requested:
        lines += _requested_maneuver(request)
    if editing:
        lines += [
            "",
            f"## Base trajectory T_base of {PRIMARY_AGENT_ID} (to edit)",
            f"The rule-based prediction of R1's next {n} frames, relative to its current position: "
            f"{_pairs(request.t_base.xy(), origin, n)}",
        ]
        lines += base_sections
        lines.append(
            "Edit them: keep what is already plausible (each start, each road) and change the timing and "
            "the lateral offsets needed to perform the joint maneuver."
        )
    lines += ["", "## Output", _joint_output_contract(n, ids[1:])]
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
