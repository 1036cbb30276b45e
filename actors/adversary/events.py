"""What an encounter reports: ``EncounterEvent`` (and ``CoAgentEvent`` for each further agent of a
joint one), as ``info["adversary_events"]`` lists them (:func:`events_report`).

>>> event = EncounterEvent(request_id="local/ep-1/enc-0", risky_id=7, ...)
>>> info["adversary_events"] = events_report([event])   # dicts, distances to the millimetre
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from proto.edit import EditStatus, Maneuver, RelativeMode, Trajectory


@dataclass(kw_only=True)
class CoAgentEvent:
    """A further risky agent of a joint encounter, as ``EncounterEvent.co_agents`` reports it."""

    agent_id: str
    """``R2``, ``R3``, ...: its id in the request and the response."""
    risky_id: int
    """The car's ``vehicle_id``."""
    planned_mode: RelativeMode | None
    """Where it was put at reset (None: a car chosen by the closest-car rule)."""
    relative_mode: RelativeMode
    maneuver: Maneuver
    status: EditStatus
    """``edited``; ``fallback`` (the editor's, or no entry for it in the answer: it drove itself)."""
    reason: str | None
    min_distance_m: float
    """Closest approach between its centre and the ego's while the encounter lasted [m]."""
    min_gap_m: float
    """Closest approach between its footprint and the ego's [m]."""
    ego_crashed_into: bool = False
    """Whether the ego collided with it."""


NO_ENTRY_REASON = "no answer for this agent"
"""A co-agent's reason when the editor's answer has no entry for it (it drives itself on)."""


@dataclass(kw_only=True)
class EncounterEvent:
    """One encounter, as reported in ``info["adversary_events"]``: the trigger, the edit, the drive."""

    request_id: str
    """The edit request's id, ``{actor_id}/{episode_id}/enc-{k}``."""
    risky_id: int
    """The risky car's ``vehicle_id``."""
    planned_mode: RelativeMode | None
    """Where the risky agent was put at reset (None: a car chosen by the closest-car rule)."""
    relative_mode: RelativeMode
    """Where the risky car stood relative to the ego at the trigger."""
    maneuver: Maneuver
    """What the edit asked of it (the paper's maneuver table for ``relative_mode``)."""
    time_s: float
    """Simulated time of the trigger."""
    trigger_distance_m: float
    """Centre distance to the ego at the trigger."""
    backend: str
    """The editor backend that answered (``none``: no answer came)."""
    status: EditStatus
    """``edited``, or ``fallback`` to T_base (the editor's own fallbacks and no answer alike)."""
    reason: str | None
    """Why it fell back (``late``, ``no_editor``, ``editor unavailable: ...``, the editor's reason);
    None when edited."""
    latency_ms: float
    """Wall time from the query to the answer or to giving up (0 without an edit source)."""
    min_distance_m: float
    """Closest approach between the centres while the risky car drove its script [m]."""
    min_gap_m: float
    """Closest approach between the footprints while the risky car drove its script [m]."""
    ego_crashed_into_risky: bool = False
    """Whether the ego collided with the risky car during the encounter."""
    requested: bool = False
    """Whether ``maneuver`` is learned threat selection's draw (the episode spec's ``threats``)."""
    near_miss: bool | None = None
    """Footprint gap under 1 m or TTC under 1.5 s over the encounter (measured where the episode
    reports its outcome, ``EpisodeSpec.report_outcome``; None elsewhere)."""
    avoidable: bool | None = None
    """The ego braking hard from the trigger along its path would have kept clear (``make
    analyze``'s measure; measured as ``near_miss``)."""
    min_ttc_s: float | None = None
    """Smallest time-to-collision over the encounter [s] (None: never on a collision course, or not
    measured)."""
    agents: int = 1
    """Risky agents in the encounter (1 + the further agents of a joint one)."""
    joint_maneuver: str = ""
    """Every agent's maneuver joined by ``+``, R1's first (``maneuver`` alone for one agent)."""
    co_agents: list[CoAgentEvent] = field(default_factory=list)
    """The further agents of a joint encounter (R2, R3, ...), each as the encounter saw it."""
    ego_crashed_into_any: bool = False
    """Whether the ego collided with any of the encounter's risky agents."""
    adversaries_touched: bool = False
    """Whether two of the encounter's risky agents were in footprint contact while they replayed."""
    min_adversary_gap_m: float | None = None
    """Closest approach between two of its risky agents' footprints [m] (None: one agent)."""
    jointly_avoidable: bool | None = None
    """The ego braking hard from the trigger would have kept clear of every agent (measured as
    ``avoidable``)."""


def positions_to_states(trajectory: Trajectory) -> list[tuple[float, float, float, float]]:
    """(x, y, heading, speed) per frame; headings and speeds from positions where not given."""
    x, y = np.asarray(trajectory.x), np.asarray(trajectory.y)
    if trajectory.heading is not None and trajectory.speed is not None:
        heading, speed = np.asarray(trajectory.heading), np.asarray(trajectory.speed)
    else:
        dx, dy = np.gradient(x), np.gradient(y)
        heading = np.arctan2(dy, dx)
        speed = np.hypot(dx, dy) * trajectory.fps
    return list(zip(x.tolist(), y.tolist(), heading.tolist(), speed.tolist(), strict=True))


def _rounded(event: dict) -> dict:
    """An event's distances to the millimetre (None where never measured)."""
    out = dict(event)
    for key in ("min_distance_m", "min_gap_m", "min_adversary_gap_m"):
        if key in out and out[key] is not None:
            out[key] = round(out[key], 3) if math.isfinite(out[key]) else None
    return out


def events_report(events: list[EncounterEvent]) -> list[dict]:
    """The events as ``info["adversary_events"]`` lists them: plain dicts, distances rounded."""
    return [_rounded(asdict(e)) | {"co_agents": [_rounded(asdict(c)) for c in e.co_agents]} for e in events]
