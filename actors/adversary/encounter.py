"""Encounters in a challenging episode: place the risky agent, trigger, ask the edit source, drive.

One car of the traffic is the episode's risky agent (paper: "one of which is designated as a risky
agent"). At reset it is put where it will meet the ego early, whatever the ego does
(:func:`actors.adversary.risky.plan_placement`: ahead or behind in the ego's lane, in the other lane
of its direction, oncoming, or on a side road of the next intersection). The encounter triggers when
it is inside the hazard circle and either stands where its planned mode says with the ego under way
(``trigger_speed_ms``), or ``trigger_patience_s`` have passed (an ego that stands still meets it
too). Its maneuver is read off the geometry at that moment (the paper's maneuver table). With
``max_encounters`` > 1 (off by default), later encounters follow the paper's rule: the closest car
inside the hazard circle whose maneuver fits.

At the trigger the scene goes to the edit source and the env *pauses at that frame* (simulation time
frozen) until the answer comes or the wall-clock deadline passes; then the encounter falls back to
``T_base`` with reason ``late``. The risky car replays ``T_final``'s states frame by frame and then
drives itself again. Without an answer (late, no editor) there is no ``T_final`` and nothing to
replay: the car drives itself on, which is a car's motion by construction (the editor's own
fallbacks, which do answer, drive ``T_base`` through its LQR), and the agent may try again later.

``info["adversary_events"]`` lists, per encounter, the maneuver, the planned and read relative modes,
backend, status, reason, latency, trigger time, the closest the risky car came to the ego (centres
and footprints) and whether the ego crashed into it.

Joint encounters (``max_risky_agents`` = k > 1; 1 is the single-agent adversary above, exactly): at
reset k cars are planted in k distinct places (:func:`actors.adversary.risky.plan_co_placements`;
learned threat selection's draw applies to R1, the first). The encounter triggers when the first of
them triggers; every other one still in the traffic and inside the hazard circle joins it then, its
maneuver read off the table for where it stands (one farther away drives on as traffic). All their
scenes go in one ``EditRequest`` (R1 as ``risky``, the others as ``co_agents`` R2, R3, ...); each
agent replays its own ``T_final`` (``EditResponse.co_agents``; an agent the answer has no entry for
drives itself on, as for a late answer) and then drives itself again. The encounter ends when every
agent has finished its script. Its event adds the agent count, the joint maneuver
(``sudden_brake+cut_in_left``), per further agent its status, reason, maneuver, closest approach and
crash (``co_agents``), whether the ego crashed into any of them, and whether two adversaries touched
(footprints in contact) during the replay. With the closest-car rule (after ``risky_wait_s``, or
``place_risky_agent`` off) the further agents are the next closest cars whose maneuvers fit.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout

import numpy as np

from actors.adversary.events import (
    NO_ENTRY_REASON,
    CoAgentEvent,
    EncounterEvent,
    events_report,
    positions_to_states,
)
from actors.adversary.risky import (
    MANEUVERS,
    MAX_LATERAL,
    Placement,
    RiskyChoice,
    is_at_intersection,
    lateral_offset,
    plan_co_placements,
    plan_placement,
    relative_mode,
)
from actors.adversary.scene import build_request
from actors.adversary.selection import closest_fitting
from actors.town.layout import ROAD_SPEED_LIMIT
from actors.worldview import WorldView
from proto.edit import (
    MAX_CO_AGENTS,
    EditResponse,
    EditSource,
    PostprocessStages,
    RelativeMode,
)
from proto.threat_measure import (
    Footprints,
    avoidable_by_braking,
    footprint_gap,
    jointly_avoidable,
    threat,
)

ADVERSARY_DEFAULTS = {
    "hazard_radius_m": 25.0,  # a car inside this circle around the ego can become the risky agent
    "edit_horizon": 60,  # N frames of the edited future at the simulation rate: 4 s at 15 Hz (the
    # paper's sample has 40; at town speeds a crossing or a cut-in triggered 25 m away needs ~4 s)
    "edit_mode": "edit",  # "edit" (VILTA) or "generate" (the w/o-VLE ablation)
    "edit_deadline_s": 30.0,  # wall-clock wait for an answer before falling back (reason "late")
    "encounter_cooldown_s": 6.0,  # simulated time between the end of one encounter and the next
    "max_risky_agents": 1,  # risky agents per encounter: 1 is the paper's one risky agent; k > 1
    # plants, triggers and edits k together (a joint encounter, see the module docstring)
    "max_encounters": 1,  # per episode: the paper's one risky agent; > 1 adds encounters by the
    # paper's closest-car rule after the first (an option, off by default)
    "place_risky_agent": True,  # put the risky agent near the ego at reset (see the module docstring)
    "trigger_speed_ms": 3.0,  # [m/s] the risky agent triggers in its planned mode once the ego is under way
    "trigger_patience_s": 2.5,  # [s] after this it triggers in whatever mode it is in (a standing ego)
    "risky_wait_s": 20.0,  # [s] a risky agent that has not met the ego by then gives way to the
    # closest-car rule
    "postprocess_bspline": True,  # post-processing stages the editor runs (w/o PP: all False)
    "postprocess_fusion": True,
    "postprocess_lqr": True,
}


PLACEMENT_CLEARANCE = 8.0
"""[m] The risky agent is not put where another car is this close (the traffic stays as spawned)."""


class Adversary:
    """The encounter state machine of one env (see the module docstring)."""

    def __init__(self, env: WorldView, source: EditSource | None, actor_id: str = "local") -> None:
        self.env = env
        self.source = source
        self.actor_id = actor_id
        self.events: list[EncounterEvent] = []
        self.active: EncounterEvent | None = None
        self.risky = None
        self.cooldown_until = 0.0
        self.rng = np.random.default_rng(env.episode.traffic_seed)
        self._validate()
        self.placement: Placement | None = None
        self.designated = None
        """The episode's risky agent until its encounter triggers (or it gives way)."""
        self.retries = 0
        """Encounters without an edit that the risky agent is trying again (at most MAX_RETRIES)."""
        self.co_designated: list[tuple[object, Placement]] = []
        """A joint encounter's further planted agents (car, place) until the encounter triggers."""
        self.co_risky: list[tuple[object, Placement | None]] = []
        """The active joint encounter's further agents (car, place or None), R2 first."""
        if env.episode.kind == "challenging" and self.config["place_risky_agent"]:
            self._place_risky_agent()

    def _validate(self) -> None:
        c = self.config
        if not isinstance(c["max_encounters"], int) or c["max_encounters"] < 1:
            raise ValueError(
                f"config 'max_encounters'={c['max_encounters']!r} is invalid; allowed: an integer >= 1"
            )
        k = c["max_risky_agents"]
        if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= 1 + MAX_CO_AGENTS:
            raise ValueError(
                f"config 'max_risky_agents'={k!r} is invalid; allowed: an integer from 1 to "
                f"{1 + MAX_CO_AGENTS}"
            )
        for key in ("trigger_speed_ms", "trigger_patience_s", "risky_wait_s", "hazard_radius_m"):
            if not c[key] >= 0:
                raise ValueError(f"config {key!r}={c[key]!r} is invalid; allowed: a number >= 0")

    def _place_risky_agent(self) -> None:
        """Move the car nearest the planned place there (a car of the traffic becomes the risky
        agent; the traffic count does not change). No place fits: the closest-car rule only."""
        env = self.env
        network = env.road.network
        cars = [v for v in env.others() if hasattr(v, "drive_script")]
        for _ in range(self.PLACEMENT_TRIES):
            placement = plan_placement(network, env.route, self.rng, env.episode.threats)
            if placement is None or not cars:
                return
            target = network.get_lane(placement.lane).position(placement.s, 0)
            distances = [float(np.linalg.norm(v.position - target)) for v in cars]
            order = np.argsort(distances, kind="stable")
            car = cars[int(order[0])]
            if len(cars) == 1 or distances[int(order[1])] >= PLACEMENT_CLEARANCE:
                break
        else:
            return  # every draw had another car right there: the traffic stays as spawned
        self._move(car, placement)
        self.placement = placement
        self.designated = car
        if self.config["max_risky_agents"] > 1:
            self._place_co_agents(cars)

    def _move(self, car, placement: Placement) -> None:
        """Put ``car`` where ``placement`` says, driving its lanes, its past cleared."""
        lane = self.env.road.network.get_lane(placement.lane)
        target = lane.position(placement.s, 0)
        car.position = np.array(target, dtype=float)
        car.heading = float(lane.heading_at(placement.s))
        car.speed = float(placement.speed)
        car.target_lane_index = placement.lane
        car.route = list(placement.route)
        car.target_speed = float(placement.speed) if placement.cruise else ROAD_SPEED_LIMIT
        car.on_state_update()
        car.lane_index, car.lane = placement.lane, lane
        past = self.env.history.get(car.vehicle_id)
        if past is not None:
            past.clear()
            past.append((float(target[0]), float(target[1]), car.heading, car.speed))

    def _place_co_agents(self, cars: list) -> None:
        """A joint encounter's further agents: for each further place (distinct from R1's and from
        each other), the nearest car not yet planted moves there, unless another car stands within
        :data:`PLACEMENT_CLEARANCE` of it (then that place stays empty)."""
        network = self.env.road.network
        count = self.config["max_risky_agents"] - 1
        taken = [self.designated]
        for placement in plan_co_placements(network, self.env.route, self.rng, self.placement, count):
            free = [v for v in cars if not any(v is t for t in taken)]
            if not free:
                return
            target = network.get_lane(placement.lane).position(placement.s, 0)
            distances = [float(np.linalg.norm(v.position - target)) for v in free]
            car = free[int(np.argmin(distances))]
            if any(v is not car and np.linalg.norm(v.position - target) < PLACEMENT_CLEARANCE for v in cars):
                continue
            self._move(car, placement)
            taken.append(car)
            self.co_designated.append((car, placement))

    @property
    def config(self) -> dict:
        return self.env.config

    def before_step(self) -> None:
        env = self.env
        if env.episode.kind != "challenging":
            return
        if self.active is not None:
            return
        now = env.steps / env.config["simulation_frequency"]
        # an encounter the editor could not edit, retried, does not use up the episode's dose
        if now < self.cooldown_until or len(self.events) - self.retries >= self.config["max_encounters"]:
            return
        if (self.designated is not None or self.co_designated) and now >= self.config["risky_wait_s"]:
            self.designated = None  # it never met the ego: the paper's rule from now on
            self.co_designated = []
        if self.designated is not None or self.co_designated:
            triggered = self._planted_trigger(now)
            if triggered is None:
                return
            choice, planned, co = triggered
        else:
            choice = self.choose()
            if choice is None:
                return
            planned = None
            co = [(c, None) for c in self._choose_more(choice)]
        self.designated = None
        self.co_designated = []
        others = env.others()
        agent = others[choice.vehicle_index]
        request_id = f"{self.actor_id}/{env.episode.episode_id}/enc-{len(self.events)}"
        request, _ = build_request(
            env,
            choice,
            request_id=request_id,
            actor_id=self.actor_id,
            horizon=int(self.config["edit_horizon"]),
            mode=self.config["edit_mode"],
            postprocess=PostprocessStages(
                bspline=self.config["postprocess_bspline"],
                fusion=self.config["postprocess_fusion"],
                lqr=self.config["postprocess_lqr"],
            ),
            seed=int(self.rng.integers(1 << 31)),
            co_choices=[c for c, _ in co],
            others=others,
        )
        response, latency_ms = self._ask(request)
        if response is not None:
            agent.drive_script(positions_to_states(response.t_final)[1:])  # frame 0 is now
        self.risky = agent
        env.risky_vehicle = agent
        self.active = EncounterEvent(
            request_id=request_id,
            risky_id=agent.vehicle_id,
            planned_mode=planned,
            relative_mode=choice.relative_mode,
            maneuver=choice.maneuver,
            time_s=now,
            trigger_distance_m=choice.distance,
            backend=response.backend if response is not None else "none",
            status=response.status if response is not None else "fallback",
            reason=(response.reason if response is not None else self._no_answer_reason),
            latency_ms=latency_ms,
            min_distance_m=float(np.linalg.norm(agent.position - env.vehicle.position)),
            min_gap_m=self._gap(agent),
            requested=choice.requested,
            agents=1 + len(co),
            joint_maneuver=request.joint_maneuver,
        )
        self.co_risky = []
        edits = {e.agent_id: e for e in response.co_agents} if response is not None else {}
        for co_agent, (co_choice, placement) in zip(request.co_agents, co, strict=True):
            car = others[co_choice.vehicle_index]
            entry = edits.get(co_agent.agent_id)
            if entry is not None:
                car.drive_script(positions_to_states(entry.t_final)[1:])
            self.co_risky.append((car, placement))
            self.active.co_agents.append(
                CoAgentEvent(
                    agent_id=co_agent.agent_id,
                    risky_id=car.vehicle_id,
                    planned_mode=placement.planned_mode if placement is not None else None,
                    relative_mode=co_choice.relative_mode,
                    maneuver=co_choice.maneuver,
                    status=entry.status if entry is not None else "fallback",
                    reason=(
                        entry.reason
                        if entry is not None
                        else (NO_ENTRY_REASON if response is not None else self._no_answer_reason)
                    ),
                    min_distance_m=float(np.linalg.norm(car.position - env.vehicle.position)),
                    min_gap_m=self._gap(car),
                )
            )
        if co:
            self.active.min_adversary_gap_m = self._adversary_gap()
        self.events.append(self.active)
        self._track = [self._frame(agent)]
        self._co_track = [self._co_frame()]

    _no_answer_reason: str | None = None

    def _gone(self, agent) -> bool:
        """Has a planted agent left the game (crashed, gone from the traffic, or driving a script)?"""
        return agent.crashed or agent not in self.env.others() or agent.scripted is not None

    def _planted_trigger(
        self, now: float
    ) -> tuple[RiskyChoice, RelativeMode | None, list[tuple[RiskyChoice, Placement]]] | None:
        """The planted agents' encounter, if one of them triggers now: R1's choice (the first still
        in the game, by plan order), its planned mode, and the others' choices with their places."""
        if self.designated is not None and self._gone(self.designated):
            self.designated = None
        self.co_designated = [(a, p) for a, p in self.co_designated if not self._gone(a)]
        group = ([(self.designated, self.placement)] if self.designated is not None else []) + list(
            self.co_designated
        )
        found = (
            (k, c) for k, (a, p) in enumerate(group) if (c := self.choose_designated(now, a, p)) is not None
        )
        k, choice = next(found, (None, None))  # the first agent that triggers (the rest not checked)
        if choice is None:
            return None
        # A planted car outside the hazard circle does not join: too far to take part in the
        # encounter within the edit horizon, it drives on as traffic.
        trigger = group[k][0]
        group = [(a, p) for i, (a, p) in enumerate(group) if i == k or self._within_hazard_circle(a)]
        k = next(i for i, (a, _) in enumerate(group) if a is trigger)
        choices = [
            choice if i == k else self._join_choice(agent, placement)
            for i, (agent, placement) in enumerate(group)
        ]
        co = [(c, p) for c, (_, p) in zip(choices[1:], group[1:], strict=True)]
        self.placement = group[0][1]  # R1's place (a co-agent's where the first planted car is gone)
        return choices[0], group[0][1].planned_mode, co

    def _within_hazard_circle(self, agent) -> bool:
        """Is ``agent`` inside the hazard circle around the ego now?"""
        d = float(np.linalg.norm(agent.position - self.env.vehicle.position))
        return d <= self.config["hazard_radius_m"]

    def _join_choice(self, agent, placement: Placement) -> RiskyChoice:
        """A planted agent joining an encounter another agent triggered: its maneuver is read off
        the table for where it stands now (its place's requested maneuver where it stands as planned)."""
        env, ego = self.env, self.env.vehicle
        at_intersection = is_at_intersection(
            env.raster.layout, float(ego.position[0]), float(ego.position[1])
        )
        mode = relative_mode(ego.position, ego.heading, agent.position, agent.heading, at_intersection)
        d = float(np.linalg.norm(agent.position - ego.position))
        return self._table_choice(agent, placement, mode, at_intersection, d)

    def _table_choice(
        self, agent, placement: Placement, mode: RelativeMode, at_intersection: bool, d: float
    ) -> RiskyChoice:
        """``agent``'s choice where it stands in ``mode``: its place's requested maneuver where it
        stands as planned, else one the table allows for ``mode`` (drawn where there are several)."""
        index = self.env.others().index(agent)
        if placement.maneuver is not None and mode == placement.planned_mode:
            return RiskyChoice(index, mode, placement.maneuver, at_intersection, d, True)
        options = MANEUVERS[mode]
        maneuver = options[int(self.rng.integers(len(options)))] if len(options) > 1 else options[0]
        return RiskyChoice(index, mode, maneuver, at_intersection, d)

    def choose_designated(self, now: float, agent, placement: Placement) -> RiskyChoice | None:
        """A planted agent still in the game, at its ``placement``, if it is time (see the module
        docstring), else None."""
        env = self.env
        ego = env.vehicle
        d = float(np.linalg.norm(agent.position - ego.position))
        if d > self.config["hazard_radius_m"]:
            return None
        at_intersection = is_at_intersection(
            env.raster.layout, float(ego.position[0]), float(ego.position[1])
        )
        mode = relative_mode(ego.position, ego.heading, agent.position, agent.heading, at_intersection)
        under_way = ego.speed >= self.config["trigger_speed_ms"]
        if not (mode == placement.planned_mode and under_way):
            if now < self.config["trigger_patience_s"]:
                return None
            if abs(lateral_offset(ego.position, ego.heading, agent.position)) > MAX_LATERAL[mode]:
                return None  # on another road: its maneuver would not fit yet
            if mode == "opposite" and self._passed(agent):
                return None
        return self._table_choice(agent, placement, mode, at_intersection, d)

    def _passed(self, agent) -> bool:
        """Is an oncoming car already behind the ego?"""
        ego = self.env.vehicle
        forward = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        return float(forward @ (agent.position - ego.position)) < 0.0

    def _gap(self, agent, other=None) -> float:
        """The footprint gap between ``agent`` and ``other`` (by default the ego) now [m]."""
        other = other if other is not None else self.env.vehicle
        a = Footprints.of(other.position[None], other.heading, other.LENGTH, other.WIDTH)
        b = Footprints.of(agent.position[None], agent.heading, agent.LENGTH, agent.WIDTH)
        return float(footprint_gap(a, b)[0])

    def choose(self) -> RiskyChoice | None:
        """The risky agent now (an index into ``env.others()``), or None: the closest car inside the
        hazard circle whose maneuver fits, among the cars that can drive a script."""
        return closest_fitting(
            self.env, self.config["hazard_radius_m"], self.config["edit_horizon"], self.rng, ()
        )

    def _choose_more(self, first: RiskyChoice) -> list[RiskyChoice]:
        """A joint encounter by the closest-car rule: up to ``max_risky_agents`` - 1 further cars,
        each the closest one left whose maneuver fits (none with one risky agent)."""
        chosen = [first.vehicle_index]
        out: list[RiskyChoice] = []
        while len(chosen) < self.config["max_risky_agents"]:
            choice = closest_fitting(
                self.env, self.config["hazard_radius_m"], self.config["edit_horizon"], self.rng, chosen
            )
            if choice is None:
                break
            chosen.append(choice.vehicle_index)
            out.append(choice)
        return out

    MAX_RETRIES = 2
    """Encounters without an edit allowed on top of ``max_encounters``."""
    PLACEMENT_TRIES = 5
    """Draws of a place for the risky agent before giving up (a place may be taken by traffic)."""
    RETRY_COOLDOWN_S = 1.0
    """[s] After an encounter without an edit (the editor failed or was late), the same risky agent
    tries again this much later, within the ``max_encounters`` edits."""

    def _ask(self, request) -> tuple[EditResponse | None, float]:
        """Submit and wait (the frame is frozen meanwhile) until the answer or the deadline."""
        start = time.perf_counter()
        if self.source is None:
            self._no_answer_reason = "no_editor"
            return None, 0.0
        try:
            future: Future[EditResponse] = self.source.submit(request)
            response = future.result(timeout=float(self.config["edit_deadline_s"]))
            self._no_answer_reason = None
            return response, (time.perf_counter() - start) * 1e3
        except FutureTimeout:
            self._no_answer_reason = "late"
        except Exception as err:  # an unreachable editor is an ordinary event
            self._no_answer_reason = f"editor unavailable: {type(err).__name__}: {err}"
        return None, (time.perf_counter() - start) * 1e3

    def after_frame(self) -> None:
        """Track the encounter; end it when the risky car (every risky car of a joint encounter)
        has finished its script."""
        if self.active is None:
            return
        env, agent = self.env, self.risky
        d = float(np.linalg.norm(agent.position - env.vehicle.position))
        self.active.min_distance_m = min(self.active.min_distance_m, d)
        if d < 12.0:  # footprints 12 m apart centre to centre cannot be closer than ~6.6 m
            self.active.min_gap_m = min(self.active.min_gap_m, self._gap(agent))
        if env.vehicle.crashed and env.vehicle.crashed_with == agent.vehicle_id:
            self.active.ego_crashed_into_risky = True
        self._track.append(self._frame(agent))
        if self.co_risky:
            self._track_co_agents()
        self.active.ego_crashed_into_any = self.active.ego_crashed_into_risky or any(
            c.ego_crashed_into for c in self.active.co_agents
        )
        done = agent.scripted is None or agent.crashed
        if done and all(car.scripted is None or car.crashed for car, _ in self.co_risky):
            self._measure()
            now = env.steps / env.config["simulation_frequency"]
            retry = (
                self.retries < self.MAX_RETRIES
                and self.active.status != "edited"
                and self.active.reason != "no_editor"  # nobody to ask next time either
                and self.active.planned_mode is not None
                and not agent.crashed
            )
            if retry:
                self.retries += 1
                self.designated = agent  # the risky agent tries again soon
                # so do the joint encounter's planted agents
                self.co_designated = [(c, p) for c, p in self.co_risky if p is not None and not c.crashed]
                self.cooldown_until = now + self.RETRY_COOLDOWN_S
            else:
                self.cooldown_until = now + self.config["encounter_cooldown_s"]
            self.active = None
            self.risky = None
            self.co_risky = []
            env.risky_vehicle = None

    def _track_co_agents(self) -> None:
        """A joint encounter's further agents this frame: their approach to the ego, the ego's crash,
        and the closest two risky agents came (a contact between adversaries)."""
        ego = self.env.vehicle
        for (car, _), event in zip(self.co_risky, self.active.co_agents, strict=True):
            d = float(np.linalg.norm(car.position - ego.position))
            event.min_distance_m = min(event.min_distance_m, d)
            if d < 12.0:
                event.min_gap_m = min(event.min_gap_m, self._gap(car))
            if ego.crashed and ego.crashed_with == car.vehicle_id:
                event.ego_crashed_into = True
        gap = self._adversary_gap()
        self.active.min_adversary_gap_m = min(self.active.min_adversary_gap_m, gap)
        self.active.adversaries_touched |= gap <= 0.0
        self._co_track.append(self._co_frame())

    def _adversary_gap(self) -> float:
        """The smallest footprint gap between two of the active encounter's risky agents [m]."""
        cars = [self.risky, *(car for car, _ in self.co_risky)]
        best = math.inf
        for i, a in enumerate(cars):
            for b in cars[i + 1 :]:
                best = min(best, self._gap(a, b))
        return best

    _co_track: list[tuple[float, ...]]
    """The active joint encounter's further agents per frame from its trigger: (x, y, heading) each."""

    def _co_frame(self) -> tuple[float, ...]:
        return tuple(value for car, _ in self.co_risky for value in (*car.position, car.heading))

    _track: list[tuple[float, ...]]
    """The active encounter's frames from its trigger: ego (x, y, heading, speed), agent (x, y,
    heading)."""

    def _frame(self, agent) -> tuple[float, ...]:
        ego = self.env.vehicle
        return (*ego.position, ego.heading, ego.speed, *agent.position, agent.heading)

    def _measure(self) -> None:
        """The active encounter's near miss and avoidability, where the episode reports outcomes:
        over ``edit_horizon`` frames from the trigger, both cars standing where they stopped once the
        track ends (as ``make analyze`` pads an ego that crashed), by ``proto.threat_measure``."""
        if not self.env.episode.report_outcome or self.active is None:
            return
        horizon = int(self.config["edit_horizon"])
        rows = np.array(self._track[:horizon], dtype=float)
        rows = np.vstack([rows, np.repeat(rows[-1:], horizon - len(rows), axis=0)])
        fps = self.env.config["simulation_frequency"]
        measure = threat(rows[:, :2], rows[:, 2], rows[:, 4:6], rows[:, 6], fps)
        self.active.near_miss = measure.conflict
        self.active.min_ttc_s = measure.as_dict()["min_ttc_s"]
        self.active.avoidable = avoidable_by_braking(
            rows[:, :2],
            float(rows[0, 2]),
            float(rows[0, 3]),
            self.env.config["max_deceleration"],
            rows[:, 4:6],
            rows[:, 6],
            fps,
        )
        if self.active.co_agents:
            co = np.array(self._co_track[:horizon], dtype=float)
            co = np.vstack([co, np.repeat(co[-1:], horizon - len(co), axis=0)])
            agents = [(rows[:, 4:6], rows[:, 6])] + [
                (co[:, 3 * k : 3 * k + 2], co[:, 3 * k + 2]) for k in range(len(self.active.co_agents))
            ]
            self.active.jointly_avoidable = jointly_avoidable(
                rows[:, :2],
                float(rows[0, 2]),
                float(rows[0, 3]),
                self.env.config["max_deceleration"],
                agents,
                fps,
            )

    def finish(self) -> None:
        """The episode ended: measure an encounter still under way (see :meth:`_measure`)."""
        if self.active is not None and self.active.avoidable is None:
            self._measure()

    def report(self) -> list[dict]:
        return events_report(self.events)
