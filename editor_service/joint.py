"""The joint check of a joint encounter: the adversaries' ``T_final`` must not touch each other, nor
other traffic.

Contact is a footprint gap (:func:`proto.threat_measure.footprint_gap`, body to body, each car its
own ``length x width``) of at most :data:`CONTACT_MARGIN_M` in any frame of the horizon. Other
traffic is ``request.nearby`` extrapolated at constant speed along its heading over the horizon:
that is all the editor knows of it (the town's cars react, this does not, so it is an estimate of
where they will be, not a prediction). Nearby cars that are themselves risky agents (the actor may
list them too) are skipped: they are judged by their ``T_final``.

The fix (:func:`resolve`): while an edited co-agent (R2, R3, ...) is in contact, the highest-numbered
such co-agent falls back (``T_base`` through the LQR, as any fallback) and the plan is checked again.
R1, the request's own car, keeps its single-agent edit unless an edited R1 is still in contact with
another adversary once every offending co-agent has fallen back; then R1 falls back too. So no
edited ``T_final`` touches another adversary's. What is still in contact after that (fallbacks whose
``T_base`` touch, an agent already touching at frame 0, R1's edit against traffic: R1's edit is
judged against traffic as a single-agent edit is, i.e. not changed for it) is named in the joint
reason: which agents, the frame and time, the gap.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from proto.edit import PRIMARY_AGENT_ID, EditRequest, Trajectory, VehicleState
from proto.threat_measure import Footprints, footprint_gap, headings_along

log = logging.getLogger(__name__)

CONTACT_MARGIN_M = 0.2
"""[m] Footprints closer than this count as in contact (a little slack over touching, for the
integration and rounding between the editor's ``T_final`` and the simulator's motion)."""

SAME_CAR_M = 0.5
"""[m] A nearby car whose centre is this close to a risky agent's current position is that agent."""


@dataclass(frozen=True)
class Contact:
    """Two cars too close: ``first`` is an agent id, ``second`` an agent id or ``traffic <i>`` (the
    index in ``request.nearby``); the first frame of contact and the smallest gap over the horizon."""

    first: str
    second: str
    frame: int
    time_s: float
    min_gap_m: float

    def describe(self) -> str:
        return (
            f"{self.first} and {self.second} in contact from frame {self.frame} (t = +{self.time_s:.2f} s), "
            f"gap {self.min_gap_m:.2f} m <= {CONTACT_MARGIN_M:g} m"
        )

    @property
    def with_traffic(self) -> bool:
        return self.second.startswith("traffic")


def _agent_states(request: EditRequest) -> dict[str, VehicleState]:
    return {PRIMARY_AGENT_ID: request.risky} | {co.agent_id: co.state for co in request.co_agents}


def is_risky_agent(car: VehicleState, request: EditRequest) -> bool:
    """Whether a nearby car is one of the request's risky agents (within :data:`SAME_CAR_M` of one)."""
    return any(np.hypot(car.x - a.x, car.y - a.y) < SAME_CAR_M for a in _agent_states(request).values())


def _footprints(t_final: Trajectory, state: VehicleState) -> Footprints:
    xy = t_final.xy()
    heading = (
        np.asarray(t_final.heading, float)
        if t_final.heading is not None
        else headings_along(xy, state.heading, t_final.fps)
    )
    return Footprints.of(xy, heading, state.length, state.width)


def traffic_footprints(request: EditRequest) -> dict[str, Footprints]:
    """``request.nearby`` at constant speed along its heading over the horizon, keyed ``traffic <i>``;
    the nearby cars that are the request's risky agents left out."""
    t = np.arange(request.horizon) / request.fps
    out: dict[str, Footprints] = {}
    for i, car in enumerate(request.nearby):
        if is_risky_agent(car, request):
            continue
        xy = np.stack(
            [car.x + car.speed * np.cos(car.heading) * t, car.y + car.speed * np.sin(car.heading) * t], axis=1
        )
        out[f"traffic {i}"] = Footprints.of(xy, car.heading, car.length, car.width)
    return out


def _contact(first: str, second: str, a: Footprints, b: Footprints, fps: float) -> Contact | None:
    gap = footprint_gap(a, b)
    touching = gap <= CONTACT_MARGIN_M
    if not touching.any():
        return None
    frame = int(np.argmax(touching))
    return Contact(first, second, frame, frame / fps, float(gap.min()))


def contacts(request: EditRequest, finals: Mapping[str, Trajectory]) -> list[Contact]:
    """Every pair in contact: agent with agent (in id order), then agent with traffic."""
    states = _agent_states(request)
    boxes = {agent_id: _footprints(finals[agent_id], states[agent_id]) for agent_id in request.agent_ids}
    ids = request.agent_ids
    found: list[Contact] = []
    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            hit = _contact(a, b, boxes[a], boxes[b], request.fps)
            if hit:
                found.append(hit)
    for name, car in traffic_footprints(request).items():
        for a in ids:
            hit = _contact(a, name, boxes[a], car, request.fps)
            if hit:
                found.append(hit)
    return found


@dataclass
class JointResolution:
    """What the joint check decided: the final plan, who fell back for it and why, what remains."""

    finals: dict[str, Trajectory]
    fallen_back: dict[str, str]
    """agent id -> the fallback reason (``joint check: ...``)."""
    joint_reason: str | None
    """None when the plan had no contact at all."""


def resolve(
    request: EditRequest,
    finals: Mapping[str, Trajectory],
    edited: set[str],
    fallback_final: Callable[[str], Trajectory],
) -> JointResolution:
    """Check the joint plan (``finals``: every agent's ``T_final``; ``edited``: the ids whose
    ``T_final`` is an edit) and fix it by falling agents back (see the module docstring);
    ``fallback_final(agent_id)`` gives an agent's fallback ``T_final``."""
    plan = dict(finals)
    edited = set(edited)
    fallen_back: dict[str, str] = {}
    causes: dict[str, Contact] = {}
    order = {agent_id: k for k, agent_id in enumerate(request.agent_ids)}
    found = contacts(request, plan)
    first_found = list(found)

    def fall_back(agent_id: str, why: Contact) -> None:
        plan[agent_id] = fallback_final(agent_id)
        edited.discard(agent_id)
        causes[agent_id] = why
        fallen_back[agent_id] = f"joint check: {why.describe()}; it drives its T_base instead"

    while True:
        offenders = [
            (agent_id, c)
            for c in found
            for agent_id in (c.first, c.second)
            if agent_id in edited and agent_id != PRIMARY_AGENT_ID
        ]
        if not offenders:
            break
        agent_id, why = max(offenders, key=lambda o: order[o[0]])
        fall_back(agent_id, why)
        found = contacts(request, plan)
    r1_touches = [c for c in found if not c.with_traffic and PRIMARY_AGENT_ID in (c.first, c.second)]
    if PRIMARY_AGENT_ID in edited and r1_touches:
        fall_back(PRIMARY_AGENT_ID, r1_touches[0])
        found = contacts(request, plan)
    if not first_found:
        return JointResolution(plan, fallen_back, None)
    parts = [f"{agent_id} fell back for {why.describe()}" for agent_id, why in causes.items()]
    if found:
        parts.append("still in contact: " + "; ".join(c.describe() for c in found))
    else:
        parts.append("no contact remains")
    joint_reason = "joint check: " + "; ".join(parts)
    log.warning("%s: %s", request.request_id, joint_reason)
    return JointResolution(plan, fallen_back, joint_reason)
