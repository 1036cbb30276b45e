"""Learned threat selection and the adaptive ratio on the wire: the scheduler's draw, the actors'
outcome reports, and the figures the scheduler publishes.

A *threat* is a (relative mode, maneuver) pair of the maneuver table. The scheduler owns one bandit
over the threats and one ratio controller (``services/threat_bandit.py``,
``services/adaptive_ratio.py``); the actors only carry out draws and report what happened::

    scheduler --reply-->  vilta/schedule             EpisodeSpec(threats=(ThreatDraw, ...), report_outcome)
    actor     --put-->    vilta/outcomes/{actor_id}  EpisodeOutcome (route completion, crash, encounters)
    scheduler --put-->    vilta/stats/scheduler/0    {"ratio": R, "adaptive": {...}}  -> adaptive_metrics()

An encounter's *failure* is the ego's: it crashed into the risky car, or came within a near miss
(footprint gap under 1 m or time-to-collision under 1.5 s, ``proto.threat_measure``). The bandit
counts it only where the encounter was *avoidable*: the ego, braking as hard as it can from the
trigger along the path it drove, would have kept clear (the measure ``make analyze`` reports).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from proto.maneuvers import Maneuver, RelativeMode


def threat_key(relative_mode: str, maneuver: str) -> str:
    """``same_ahead.sudden_brake``: how a threat is named in stats, metrics and the bandit's state."""
    return f"{relative_mode}.{maneuver}"


class ThreatDraw(BaseModel):
    """One threat of the scheduler's draw for a challenging episode."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    relative_mode: RelativeMode
    maneuver: Maneuver
    probability: float = Field(ge=0.0, le=1.0, description="The bandit's probability of it at the draw.")

    @property
    def key(self) -> str:
        return threat_key(self.relative_mode, self.maneuver)


class EncounterOutcome(BaseModel):
    """What one encounter did to the ego (see the module docstring for failure and avoidable)."""

    model_config = ConfigDict(extra="forbid")

    relative_mode: RelativeMode
    """Where the risky car stood at the trigger."""
    maneuver: Maneuver
    """What it performed."""
    requested: bool
    """Whether the maneuver is the scheduler's draw (False: the table's, where the scene had moved on)."""
    crashed: bool
    """The ego collided with the risky car."""
    near_miss: bool
    """Footprint gap under 1 m or time-to-collision under 1.5 s."""
    avoidable: bool
    """The ego braking hard from the trigger would have kept clear."""
    min_gap_m: float = Field(ge=0.0)
    min_ttc_s: float | None = Field(None, ge=0.0, description="None: never on a collision course.")

    @property
    def key(self) -> str:
        return threat_key(self.relative_mode, self.maneuver)

    @property
    def failure(self) -> bool:
        """The bandit's reward: the ego failed an encounter it could have come through."""
        return (self.crashed or self.near_miss) and self.avoidable


class EpisodeOutcome(BaseModel):
    """One ended episode, as the actor reports it to the scheduler on ``vilta/outcomes/{actor_id}``
    (only for episodes whose spec says ``report_outcome``)."""

    model_config = ConfigDict(extra="forbid")

    actor_id: str
    episode_id: str
    kind: str
    route_completion: float = Field(ge=0.0, le=1.0)
    collided: bool
    encounters: list[EncounterOutcome] = Field(default_factory=list)


def adaptive_metrics(schedule_stats: dict[str, Any]) -> dict[str, float]:
    """The scalars of the scheduler's stats that a training run logs (``metrics.jsonl`` and
    TensorBoard): ``schedule.ratio`` and ``schedule.threat_p.<threat>``; empty while neither learned
    threat selection nor the adaptive ratio is on."""
    adaptive = schedule_stats.get("adaptive")
    if not isinstance(adaptive, dict):
        return {}
    out = {"schedule.ratio": float(schedule_stats.get("ratio", 0))}
    for key, p in (adaptive.get("threat_weights") or {}).items():
        out[f"schedule.threat_p.{key}"] = float(p)
    return out
