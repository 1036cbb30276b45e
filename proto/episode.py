"""The episode contract: what the scheduler and the evaluation hand to an environment."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from proto.threats import ThreatDraw

EpisodeKind = Literal["normal", "challenging"]

LaneId = tuple[str, str, int]
"""A lane of the road network: (from node, to node, lane number; 0 is next to the centre line)."""


class EpisodeSpec(BaseModel):
    """One episode, pinned: the env given this spec always builds the same start state.

    >>> spec = EpisodeSpec(episode_id="ep-1", kind="normal", map="town-a",
    ...                    start=("x0y0.E.out", "x1y0.W.in", 1), start_s=10.0,
    ...                    destination=("x2y1.N.out", "x2y2.S.in", 1), traffic_seed=7)
    >>> env.reset(seed=0, options={"episode": spec})  # doctest: +SKIP
    """

    model_config = ConfigDict(
        frozen=True,
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "episode_id": "ep-000001",
                    "kind": "challenging",
                    "map": "town-a",
                    "start": ["x0y0.E.out", "x1y0.W.in", 1],
                    "start_s": 12.5,
                    "destination": ["x2y1.N.out", "x2y2.S.in", 1],
                    "traffic_seed": 1234,
                }
            ]
        },
    )

    episode_id: str = Field(description="Unique id of the episode (scheduler-assigned).")
    kind: EpisodeKind = Field(description="`normal` traffic, or `challenging` (a risky agent).")
    map: str = Field(description="Map name, e.g. `town-a`.")
    start: LaneId = Field(description="Road lane the ego starts on.")
    start_s: float = Field(ge=0.0, description="Distance along the start lane [m].")
    destination: LaneId = Field(description="Road lane whose end is the ego's destination.")
    traffic_seed: int = Field(ge=0, description="Seed of the background traffic.")
    start_speed_kmh: float = Field(
        0.0,
        ge=0.0,
        le=100.0,
        description="Ego speed at the start [km/h]: 0 in evaluation; drawn for training episodes "
        "(exploring starts, the scheduler's START_SPEED_MAX_KMH).",
    )
    threats: tuple[ThreatDraw, ...] | None = Field(
        None,
        description="Learned threat selection's draw for a challenging episode: the threats in the "
        "order to try, the bandit's draw first; the adversary plants the first one the scene allows "
        "(None: the table's placement weights).",
    )
    report_outcome: bool = Field(
        False, description="Report the ended episode to the scheduler on `vilta/outcomes/{actor_id}`."
    )
