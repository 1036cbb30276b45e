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
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import asdict, dataclass, replace

import numpy as np

from actors.adversary.risky import (
    MANEUVERS,
    MAX_LATERAL,
    Placement,
    RiskyChoice,
    choose_risky,
    is_at_intersection,
    lateral_offset,
    plan_placement,
    relative_mode,
)
from actors.adversary.scene import build_request
from actors.adversary.tbase import lane_path, route_lanes
from actors.town.layout import ROAD_SPEED_LIMIT
from actors.worldview import WorldView
from proto.edit import (
    EditResponse,
    EditSource,
    EditStatus,
    Maneuver,
    PostprocessStages,
    RelativeMode,
    Trajectory,
)
from proto.threat_measure import Footprints, avoidable_by_braking, footprint_gap, threat

ADVERSARY_DEFAULTS = {
    "hazard_radius_m": 25.0,  # a car inside this circle around the ego can become the risky agent
    "edit_horizon": 60,  # N frames of the edited future at the simulation rate: 4 s at 15 Hz (the
    # paper's sample has 40; at town speeds a crossing or a cut-in triggered 25 m away needs ~4 s)
    "edit_mode": "edit",  # "edit" (VILTA) or "generate" (the w/o-VLE ablation)
    "edit_deadline_s": 30.0,  # wall-clock wait for an answer before falling back (reason "late")
    "encounter_cooldown_s": 6.0,  # simulated time between the end of one encounter and the next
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
        if env.episode.kind == "challenging" and self.config["place_risky_agent"]:
            self._place_risky_agent()

    def _validate(self) -> None:
        c = self.config
        if not isinstance(c["max_encounters"], int) or c["max_encounters"] < 1:
            raise ValueError(
                f"config 'max_encounters'={c['max_encounters']!r} is invalid; allowed: an integer >= 1"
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
            lane = network.get_lane(placement.lane)
            target = lane.position(placement.s, 0)
            distances = [float(np.linalg.norm(v.position - target)) for v in cars]
            order = np.argsort(distances, kind="stable")
            car = cars[int(order[0])]
            if len(cars) == 1 or distances[int(order[1])] >= PLACEMENT_CLEARANCE:
                break
        else:
            return  # every draw had another car right there: the traffic stays as spawned
        car.position = np.array(target, dtype=float)
        car.heading = float(lane.heading_at(placement.s))
        car.speed = float(placement.speed)
        car.target_lane_index = placement.lane
        car.route = list(placement.route)
        car.target_speed = float(placement.speed) if placement.cruise else ROAD_SPEED_LIMIT
        car.on_state_update()
        car.lane_index, car.lane = placement.lane, lane
        past = env.history.get(car.vehicle_id)
        if past is not None:
            past.clear()
            past.append((float(target[0]), float(target[1]), car.heading, car.speed))
        self.placement = placement
        self.designated = car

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
        if self.designated is not None and now >= self.config["risky_wait_s"]:
            self.designated = None  # it never met the ego: the paper's rule from now on
        choice = self.choose_designated(now) if self.designated is not None else self.choose()
        if choice is None:
            return
        planned = self.placement.planned_mode if self.designated is not None else None
        self.designated = None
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
        )
        self.events.append(self.active)
        self._track = [self._frame(agent)]

    _no_answer_reason: str | None = None

    def choose_designated(self, now: float) -> RiskyChoice | None:
        """The designated risky agent, if it is time (see the module docstring), else None."""
        env, agent = self.env, self.designated
        others = env.others()
        if agent.crashed or agent not in others or agent.scripted is not None:
            self.designated = None
            return None
        ego = env.vehicle
        d = float(np.linalg.norm(agent.position - ego.position))
        if d > self.config["hazard_radius_m"]:
            return None
        at_intersection = is_at_intersection(
            env.raster.layout, float(ego.position[0]), float(ego.position[1])
        )
        mode = relative_mode(ego.position, ego.heading, agent.position, agent.heading, at_intersection)
        under_way = ego.speed >= self.config["trigger_speed_ms"]
        if not (mode == self.placement.planned_mode and under_way):
            if now < self.config["trigger_patience_s"]:
                return None
            if abs(lateral_offset(ego.position, ego.heading, agent.position)) > MAX_LATERAL[mode]:
                return None  # on another road: its maneuver would not fit yet
            if mode == "opposite" and self._passed(agent):
                return None
        if self.placement.maneuver is not None and mode == self.placement.planned_mode:
            return RiskyChoice(others.index(agent), mode, self.placement.maneuver, at_intersection, d, True)
        options = MANEUVERS[mode]
        maneuver = options[int(self.rng.integers(len(options)))] if len(options) > 1 else options[0]
        return RiskyChoice(others.index(agent), mode, maneuver, at_intersection, d)

    def _passed(self, agent) -> bool:
        """Is an oncoming car already behind the ego?"""
        ego = self.env.vehicle
        forward = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        return float(forward @ (agent.position - ego.position)) < 0.0

    def _gap(self, agent) -> float:
        ego = self.env.vehicle
        a = Footprints.of(ego.position[None], ego.heading, ego.LENGTH, ego.WIDTH)
        b = Footprints.of(agent.position[None], agent.heading, agent.LENGTH, agent.WIDTH)
        return float(footprint_gap(a, b)[0])

    def choose(self) -> RiskyChoice | None:
        """The risky agent now (an index into ``env.others()``), or None: the closest car inside the
        hazard circle whose maneuver fits, among the cars that can drive a script."""
        env = self.env
        others = env.others()
        candidates = [i for i, v in enumerate(others) if hasattr(v, "drive_script") and not v.crashed]
        if not candidates:
            return None
        choice = choose_risky(
            env.raster.layout,
            env.vehicle.position,
            env.vehicle.heading,
            np.array([others[i].position for i in candidates]),
            np.array([others[i].heading for i in candidates]),
            self.config["hazard_radius_m"],
            self.rng,
            ego_speed=float(env.vehicle.speed),
            others_speed=np.array([others[i].speed for i in candidates]),
            fits=lambda k, mode: self._path_fits(others[candidates[k]], mode),
        )
        if choice is None:
            return None
        return replace(choice, vehicle_index=candidates[choice.vehicle_index])

    CROSSING_DISTANCE = 3.0
    """[m] A crossing agent's lane path must come this close to the ego's route ahead."""
    ROUTE_OFFSET = 10.0
    """[m] An oncoming or adjacent agent's lane path must stay this close to the ego's route."""
    MAX_RETRIES = 2
    """Encounters without an edit allowed on top of ``max_encounters``."""
    PLACEMENT_TRIES = 5
    """Draws of a place for the risky agent before giving up (a place may be taken by traffic)."""
    RETRY_COOLDOWN_S = 1.0
    """[s] After an encounter without an edit (the editor failed or was late), the same risky agent
    tries again this much later, within the ``max_encounters`` edits."""
    ROUTE_BEHIND = 30.0
    """[m] The route the fit is measured against starts this far behind the ego."""

    def _path_fits(self, agent, mode: str) -> bool:
        """Does the agent's lane path ahead meet (crossing) or run along (others) the ego's route?"""
        if mode in ("same_ahead", "same_behind"):
            return True
        env = self.env
        horizon_s = self.config["edit_horizon"] / env.config["simulation_frequency"]
        length = max(agent.speed, 3.0) * horizon_s + 10.0
        lanes = route_lanes(env.road.network, agent.lane_index, getattr(agent, "route", None))
        path = lane_path(env.road.network, lanes, agent.position, length)
        # the route from a little behind the ego: an oncoming car's path runs on past it
        lo = int(np.searchsorted(env.route.arc, env.route.progress - self.ROUTE_BEHIND))
        hi = int(np.searchsorted(env.route.arc, env.route.progress + 60.0)) + 1
        route = env.route.points[lo:hi]
        d = np.sqrt(np.min(np.sum((path[:, None, :] - route[None, :, :]) ** 2, axis=-1), axis=1))
        if mode == "crossing":
            return bool(d.min() <= self.CROSSING_DISTANCE)
        return bool(d.max() <= self.ROUTE_OFFSET)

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
        """Track the encounter; end it when the risky car has finished its script."""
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
        if agent.scripted is None or agent.crashed:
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
                self.cooldown_until = now + self.RETRY_COOLDOWN_S
            else:
                self.cooldown_until = now + self.config["encounter_cooldown_s"]
            self.active = None
            self.risky = None
            env.risky_vehicle = None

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

    def finish(self) -> None:
        """The episode ended: measure an encounter still under way (see :meth:`_measure`)."""
        if self.active is not None and self.active.avoidable is None:
            self._measure()

    def report(self) -> list[dict]:
        return [
            asdict(e)
            | {"min_distance_m": round(e.min_distance_m, 3) if math.isfinite(e.min_distance_m) else None}
            | {"min_gap_m": round(e.min_gap_m, 3) if math.isfinite(e.min_gap_m) else None}
            for e in self.events
        ]
