"""The paper's reward, ``alpha * R_style + beta * R_follow - gamma * P_safety``, as pure functions.

Every constant comes from the env config (:data:`REWARD_DEFAULTS`, units in the key names or in
the comments). ``R_style = r_speed * r_center * r_angle * r_stable`` as in VLM-RL, with its
constants; ``R_follow`` is the paper's piecewise formula; ``P_safety`` rises sharply as the nearest
car comes inside ``safety_distance_m``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

REWARD_DEFAULTS: dict[str, float] = {
    # R_style: VLM-RL's published constants (its reward_fn5 with "reward_fn_5_default")
    "reward_alpha": 1.0,  # weight of R_style [-]
    "reward_beta": 0.5,  # weight of R_follow [-]; 0 for the w/o-FR ablation
    "reward_gamma": 0.5,  # weight of P_safety [-]
    "speed_min_kmh": 20.0,  # r_speed rises linearly from 0 km/h to 1 at this speed
    "speed_target_kmh": 25.0,  # r_speed is 1 between speed_min_kmh and this speed
    "speed_max_kmh": 35.0,  # r_speed falls linearly through 0 at this speed (negative beyond)
    "center_max_m": 3.0,  # r_center falls linearly to 0 at this lateral offset from the route lane
    "angle_max_deg": 90.0,  # r_angle falls linearly to 0 at this heading error
    "stable_max_m": 0.4,  # r_stable falls linearly to 0 at this std of recent lateral offsets
    "stable_window_steps": 10,  # policy steps in the r_stable window: 2 s at 5 Hz (VLM-RL: 30 at 15 Hz)
    "offroute_max_m": 3.0,  # the episode ends (off_route) this far from the route lane's centre; 0 = never
    "follow_danger_m": 3.0,  # d_danger: R_follow is 0 at or below this gap to the leader
    "follow_standstill_m": 6.0,  # d_opt(v) = follow_standstill_m + follow_time_gap_s * v
    "follow_time_gap_s": 1.5,  # see follow_standstill_m; v in m/s
    "follow_range_m": 50.0,  # the leader is the nearest car on the route lanes within this range
    "safety_distance_m": 5.0,  # P_safety is 0 at or beyond this gap to the nearest car
    "safety_max": 2.0,  # P_safety's cap (reached at a gap of safety_distance_m / (1 + safety_max))
    "collision_penalty": 10.0,  # subtracted on the terminal step of a collision
    "offroad_penalty": 10.0,  # subtracted on the terminal step of leaving the road or the route
}
"""Every constant of the reward. R_style follows VLM-RL (Huang et al., its released reward_fn5):
speed band 20-25-35 km/h with the speed term going negative past 35 km/h, centring over 3 m,
heading over 90 degrees, lateral std over 0.4 m, and its training episodes' end 3 m off the lane
centre ("off-track", same -10 penalty). The one change is the r_stable window, 10 steps at our
5 Hz = the same 2 s as VLM-RL's 30 steps at 15 Hz."""


def r_speed(speed_kmh: float, c: Mapping[str, float]) -> float:
    lo, target, hi = c["speed_min_kmh"], c["speed_target_kmh"], c["speed_max_kmh"]
    if speed_kmh < lo:
        return max(0.0, speed_kmh / lo)
    if speed_kmh <= target:
        return 1.0
    return 1.0 - (speed_kmh - target) / (hi - target)  # VLM-RL: unclipped, < 0 past speed_max_kmh


def r_center(lateral_m: float, c: Mapping[str, float]) -> float:
    return max(0.0, 1.0 - abs(lateral_m) / c["center_max_m"])


def r_angle(heading_error_rad: float, c: Mapping[str, float]) -> float:
    return max(0.0, 1.0 - abs(math.degrees(heading_error_rad)) / c["angle_max_deg"])


def r_stable(recent_lateral_m: Sequence[float], c: Mapping[str, float]) -> float:
    n = len(recent_lateral_m)
    if n < 2:
        return 1.0
    mean = sum(recent_lateral_m) / n
    std = math.sqrt(sum((x - mean) ** 2 for x in recent_lateral_m) / n)
    return max(0.0, 1.0 - std / c["stable_max_m"])


def d_opt(speed_ms: float, c: Mapping[str, float]) -> float:
    """Optimal following gap at this speed [m]."""
    return c["follow_standstill_m"] + c["follow_time_gap_s"] * speed_ms


def r_follow(gap_m: float | None, speed_ms: float, c: Mapping[str, float]) -> float:
    """The paper's R_follow; 0 without a leader in range, the formula's limit as the gap grows.

    On a free road, then, standing still earns nothing (``R_style`` is 0 at standstill); why:
    docs/learning.md, "R_follow without a leader".
    """
    if gap_m is None:
        return 0.0
    opt, danger = d_opt(speed_ms, c), c["follow_danger_m"]
    if gap_m <= opt:
        return min(1.0, max(0.0, (gap_m - danger) / (opt - danger)))
    return opt / gap_m


def p_safety(gap_m: float | None, c: Mapping[str, float]) -> float:
    """0 beyond ``safety_distance_m``; ``d_safe / gap - 1`` inside it, capped at ``safety_max``."""
    if gap_m is None or gap_m >= c["safety_distance_m"]:
        return 0.0
    if gap_m <= 0:
        return c["safety_max"]
    return min(c["safety_max"], c["safety_distance_m"] / gap_m - 1.0)


def total_reward(
    *,
    speed_ms: float,
    lateral_m: float,
    heading_error_rad: float,
    recent_lateral_m: Sequence[float],
    leader_gap_m: float | None,
    nearest_gap_m: float | None,
    collided: bool,
    offroad: bool,
    c: Mapping[str, float],
) -> tuple[float, dict[str, float]]:
    """The step reward and its terms (for ``info["reward_terms"]``)."""
    terms = {
        "r_speed": r_speed(speed_ms * 3.6, c),
        "r_center": r_center(lateral_m, c),
        "r_angle": r_angle(heading_error_rad, c),
        "r_stable": r_stable(recent_lateral_m, c),
        "r_follow": r_follow(leader_gap_m, speed_ms, c),
        "p_safety": p_safety(nearest_gap_m, c),
    }
    terms["r_style"] = terms["r_speed"] * terms["r_center"] * terms["r_angle"] * terms["r_stable"]
    reward = (
        c["reward_alpha"] * terms["r_style"]
        + c["reward_beta"] * terms["r_follow"]
        - c["reward_gamma"] * terms["p_safety"]
    )
    if collided:
        reward -= c["collision_penalty"]
    if offroad:
        reward -= c["offroad_penalty"]
    return reward, terms
