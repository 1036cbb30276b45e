"""Encounters in a challenging episode: trigger, ask the edit source, and let the risky car drive.

The env calls :meth:`Adversary.before_step` at the start of every step. In a challenging episode,
when no encounter is running and the cooldown has passed, the closest car inside the hazard circle
becomes the risky agent: the scene goes to the edit source and the env *pauses at that frame*
(simulation time frozen) until the answer comes or the wall-clock deadline passes; then the
encounter falls back to ``T_base`` with reason ``late``. The risky car replays ``T_final``'s states
frame by frame (it does not re-run any controller) and then drives itself again.

``info["adversary_events"]`` lists, per encounter, the maneuver, backend, status, reason, latency,
the closest the risky car came to the ego and whether the ego crashed into it.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import asdict, dataclass, replace

import numpy as np

from actors.adversary.risky import RiskyChoice, choose_risky
from actors.adversary.scene import build_request
from actors.adversary.tbase import lane_path, route_lanes
from proto.edit import EditResponse, EditSource, PostprocessStages, Trajectory

ADVERSARY_DEFAULTS = {
    "hazard_radius_m": 25.0,  # a car inside this circle around the ego can become the risky agent
    "edit_horizon": 60,  # N frames of the edited future at the simulation rate: 4 s at 15 Hz (the
    # paper's sample has 40; at town speeds a crossing or a cut-in triggered 25 m away needs ~4 s)
    "edit_mode": "edit",  # "edit" (VILTA) or "generate" (the w/o-VLE ablation)
    "edit_deadline_s": 30.0,  # wall-clock wait for an answer before falling back (reason "late")
    "encounter_cooldown_s": 6.0,  # simulated time between the end of one encounter and the next
    "max_encounters": 4,  # per episode
    "postprocess_bspline": True,  # post-processing stages the editor runs (w/o PP: all False)
    "postprocess_fusion": True,
    "postprocess_lqr": True,
}


@dataclass
class EncounterEvent:
    """One encounter, as reported in ``info["adversary_events"]``."""

    request_id: str
    maneuver: str
    relative_mode: str
    backend: str
    status: str
    reason: str | None
    latency_ms: float
    min_distance_m: float
    ego_crashed_into_risky: bool
    risky_id: int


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


class Adversary:
    """The encounter state machine of one env (see the module docstring)."""

    def __init__(self, env, source: EditSource | None, actor_id: str = "local") -> None:
        self.env = env
        self.source = source
        self.actor_id = actor_id
        self.events: list[EncounterEvent] = []
        self.active: EncounterEvent | None = None
        self.risky = None
        self.cooldown_until = 0.0
        self.rng = np.random.default_rng(env.episode.traffic_seed)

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
        if now < self.cooldown_until or len(self.events) >= self.config["max_encounters"]:
            return
        choice = self.choose()
        if choice is None:
            return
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
        final = response.t_final if response is not None else request.t_base
        states = positions_to_states(final)[1:]  # frame 0 is now
        agent.drive_script(states)
        self.risky = agent
        env.risky_vehicle = agent
        self.active = EncounterEvent(
            request_id=request_id,
            maneuver=choice.maneuver,
            relative_mode=choice.relative_mode,
            backend=response.backend if response is not None else "none",
            status=response.status if response is not None else "fallback",
            reason=(response.reason if response is not None else self._no_answer_reason),
            latency_ms=latency_ms,
            min_distance_m=float(np.linalg.norm(agent.position - env.vehicle.position)),
            ego_crashed_into_risky=False,
            risky_id=agent.vehicle_id,
        )
        self.events.append(self.active)

    _no_answer_reason: str | None = None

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

    def _path_fits(self, agent, mode: str) -> bool:
        """Does the agent's lane path ahead meet (crossing) or run along (others) the ego's route?"""
        if mode in ("same_ahead", "same_behind"):
            return True
        env = self.env
        horizon_s = self.config["edit_horizon"] / env.config["simulation_frequency"]
        length = max(agent.speed, 3.0) * horizon_s + 10.0
        lanes = route_lanes(env.road.network, agent.lane_index, getattr(agent, "route", None))
        path = lane_path(env.road.network, lanes, agent.position, length)
        route = env.route.points_ahead(60)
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
        if env.vehicle.crashed and env.vehicle.crashed_with == agent.vehicle_id:
            self.active.ego_crashed_into_risky = True
        if agent.scripted is None or agent.crashed:
            self.active = None
            self.risky = None
            env.risky_vehicle = None
            now = env.steps / env.config["simulation_frequency"]
            self.cooldown_until = now + self.config["encounter_cooldown_s"]

    def report(self) -> list[dict]:
        return [
            asdict(e)
            | {"min_distance_m": round(e.min_distance_m, 3) if math.isfinite(e.min_distance_m) else None}
            for e in self.events
        ]
