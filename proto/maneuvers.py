"""The maneuver table's vocabulary: the risky behaviours and where the risky agent stands (its own
module so that the episode contract and the edit contract can both name them)."""

from __future__ import annotations

from typing import Literal

Maneuver = Literal[
    "sudden_brake",
    "aggressive_overtake",
    "cut_in_left",
    "cut_in_right",
    "lane_encroachment",
    "u_turn",
    "crossing_conflict",
]
"""The risky behaviours (the paper's maneuver table, "Agent's hazardous maneuver selection rule",
plus ``crossing_conflict`` for crossing traffic at an intersection, which that table has no row for)."""

RelativeMode = Literal["same_ahead", "same_behind", "adjacent_left", "adjacent_right", "opposite", "crossing"]
"""Where the risky agent is relative to the ego (the maneuver table's `risk_category` input)."""
