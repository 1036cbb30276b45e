"""The scheduler: ``python -m services.scheduler`` serves the next episode on ``vilta/schedule``.

With ``RATIO=R``, episode ``k`` (counted globally across all actors) is challenging iff
``k mod (R + 1) == R`` — one challenging episode per R normal ones, the paper's x2/x4/x8/x16;
``RATIO=0`` means none. Episode ``k``'s map, route and traffic seed come from
``default_rng([SEED, k])``, so the sequence of episodes is reproducible from ``SEED`` whichever actor
asks first. A ``ratio`` message on ``vilta/control`` changes R from the next episode on; the
realised share goes to ``vilta/stats/scheduler/0``.

An actor asks with a query whose payload is ``{"actor_id": "..."}`` and gets an ``EpisodeSpec`` JSON.

Beyond the paper, two adaptive parts, each off by default (``configs/vilta-auto*.yaml``):

- learned threat selection (``LEARNED_THREATS``): one :class:`services.threat_bandit.ThreatBandit`
  for the whole run draws each challenging episode's threat (``EpisodeSpec.threats``); the actors
  report every ended episode on ``vilta/outcomes/{actor_id}`` (``EpisodeSpec.report_outcome``) and
  its encounters update the bandit;
- the adaptive ratio (``ADAPTIVE_RATIO``): a :class:`services.adaptive_ratio.RatioController` reads
  the same reports and, where it changes R, the scheduler puts a ``ratio`` message on
  ``vilta/control``, which it follows as it follows anyone's.

Their state (the bandit's counts, the controller's windows and R) is written to
``SCHEDULER_STATE`` after every report and read back from there when the run is resumed
(``RESUME``), so the run goes on with the bandit and the ratio it had.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from actors.episodes import random_episode, route_bounds
from actors.town.layout import MAPS
from proto.bus import Bus, open_bus
from proto.chunks import ControlMessage
from proto.episode import EpisodeSpec
from proto.files import write_atomic
from proto.keys import CONTROL, OUTCOMES_ALL, SCHEDULE, stats_key
from proto.logs import setup_logging
from proto.runconfig import load_run_config, load_with_config
from proto.threats import EpisodeOutcome, ThreatDraw
from services.adaptive_ratio import RatioController
from services.threat_bandit import MIN_FLOOR, ThreatBandit

log = logging.getLogger("services.scheduler")  # also under python -m (__main__)


class SchedulerSettings(BaseSettings):
    """From the environment; a named ``CONFIG``'s ``scheduler`` section fills what is not set."""

    model_config = SettingsConfigDict(extra="ignore", populate_by_name=True, env_ignore_empty=True)

    ratio: int = Field(8, ge=0, validation_alias="RATIO")
    """R normal episodes per challenging one; 0 = no challenging episodes."""
    seed: int = Field(0, validation_alias="SEED")
    """Seeds every episode: episode k is drawn from ``default_rng([seed, k])``."""
    maps: Annotated[list[str], NoDecode] = Field(default_factory=lambda: ["town-a"], validation_alias="MAPS")
    """Training maps, comma-separated, used in turn (the paper trains on one town)."""
    config: str = Field("", validation_alias="CONFIG")
    """A named run configuration (``configs/<name>.yaml``)."""
    start_speed_max_kmh: float = Field(25.0, ge=0.0, le=100.0, validation_alias="START_SPEED_MAX_KMH")
    """Training episodes start the ego at a speed drawn uniformly in ``[0, this]`` km/h (exploring
    starts; 25 = the top of R_style's speed band); evaluation episodes start at rest. From rest only,
    SAC found standing still and never learnt to steer at speed (docs/learning.md); 0 = from rest."""
    learned_threats: bool = Field(False, validation_alias="LEARNED_THREATS")
    """Learned threat selection: a bandit over the maneuver table's threats draws each challenging
    episode's risky agent and maneuver, rewarded by the ego's avoidable failures
    (``services/threat_bandit.py``); off: the table's fixed placement weights."""
    threat_floor: float = Field(MIN_FLOOR, ge=MIN_FLOOR, le=1 / 7, validation_alias="THREAT_FLOOR")
    """The least probability every threat keeps (at least 5%)."""
    threat_temperature: float = Field(0.1, gt=0.0, validation_alias="THREAT_TEMPERATURE")
    """Softmax temperature over the threats' estimated failure rates (lower: greedier)."""
    threat_discount: float = Field(0.99, gt=0.0, le=1.0, validation_alias="THREAT_DISCOUNT")
    """Every encounter multiplies the bandit's counts by this (0.99: about the last 100 count)."""
    adaptive_ratio: bool = Field(False, validation_alias="ADAPTIVE_RATIO")
    """The adaptive ratio: R follows the ego's recent outcomes (``services/adaptive_ratio.py``),
    starting from ``ratio``; off: R stays ``ratio``."""
    ratio_min: int = Field(1, ge=1, validation_alias="RATIO_MIN")
    """The adaptive ratio's lower bound (x1: as many challenging episodes as normal ones)."""
    ratio_max: int = Field(16, ge=1, validation_alias="RATIO_MAX")
    """The adaptive ratio's upper bound (x16)."""
    ratio_rc_margin: float = Field(0.10, ge=0.0, le=1.0, validation_alias="RATIO_RC_MARGIN")
    """Normal-traffic route completion holds while within this of its running best."""
    ratio_crash_target: float = Field(0.20, ge=0.0, le=1.0, validation_alias="RATIO_CRASH_TARGET")
    """The share of challenging episodes rises only while their crash rate is above this."""
    ratio_window: int = Field(30, ge=1, validation_alias="RATIO_WINDOW")
    """Episodes of each kind the controller reads (the last ones)."""
    ratio_min_challenging: int = Field(10, ge=1, validation_alias="RATIO_MIN_CHALLENGING")
    """Challenging episodes the controller needs before its first decision."""
    ratio_decide_every: int = Field(15, ge=1, validation_alias="RATIO_DECIDE_EVERY")
    """Reported episodes between two decisions."""
    state_file: str = Field("", validation_alias="SCHEDULER_STATE")
    """Where the adaptive parts' state is written (the run folder's ``scheduler.json``); empty: kept
    in memory only."""
    resume: str = Field("", validation_alias="RESUME")
    """Set when the run is resumed: the state is read back from ``state_file``."""

    @field_validator("maps", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            return [m.strip() for m in value.split(",") if m.strip()]
        return value

    @field_validator("maps")
    @classmethod
    def _known(cls, value: list[str]) -> list[str]:
        unknown = [m for m in value if m not in MAPS]
        if unknown or not value:
            raise ValueError(f"unknown map(s) {unknown or value}; known: {', '.join(MAPS)}")
        return value

    @classmethod
    def load(cls) -> SchedulerSettings:
        """Environment first, then the named config's ``scheduler`` section, then the defaults."""
        return load_with_config(cls, "scheduler")


class Schedule:
    """The episode sequence: ``next()`` hands out episode k = 0, 1, 2, ... (thread-safe)."""

    def __init__(self, settings: SchedulerSettings, env_config: dict[str, Any] | None = None) -> None:
        """``env_config``: the run's env overrides (default: the named config's ``env:`` section),
        whose route bounds the episodes follow, as the actors' envs do."""
        self.settings = settings
        if env_config is None:
            env_config = load_run_config(settings.config).env
        self.min_route_m, self.max_route_m = route_bounds(env_config)
        self.bandit = (
            ThreatBandit(
                floor=settings.threat_floor,
                temperature=settings.threat_temperature,
                discount=settings.threat_discount,
            )
            if settings.learned_threats
            else None
        )
        self.controller = (
            RatioController(
                settings.ratio,
                ratio_min=settings.ratio_min,
                ratio_max=settings.ratio_max,
                rc_margin=settings.ratio_rc_margin,
                crash_target=settings.ratio_crash_target,
                window=settings.ratio_window,
                min_challenging=settings.ratio_min_challenging,
                decide_every=settings.ratio_decide_every,
            )
            if settings.adaptive_ratio
            else None
        )
        self.ratio = self.controller.ratio if self.controller is not None else settings.ratio
        self.issued = 0
        self.challenging = 0
        self.reported = 0
        self.reported_by: dict[str, int] = {}
        self.by_actor: dict[str, int] = {}
        self._lock = threading.Lock()
        self.state_path = Path(settings.state_file) if settings.state_file else None
        if settings.resume and self.adaptive and self.state_path is not None and self.state_path.is_file():
            self.load_state_dict(json.loads(self.state_path.read_text()))
            log.info("scheduler: adaptive state restored from %s (ratio %s)", self.state_path, self.ratio)

    THREAT_STREAM = 7
    """Episode k's threat draw comes from ``default_rng([seed, k, THREAT_STREAM])``, a stream apart
    from the episode's own (whose draws stay as without learned threat selection)."""

    @property
    def adaptive(self) -> bool:
        """Whether learned threat selection or the adaptive ratio is on (the actors then report)."""
        return self.bandit is not None or self.controller is not None

    def kind_of(self, k: int) -> str:
        r = self.ratio
        return "challenging" if r > 0 and k % (r + 1) == r else "normal"

    def episode(self, k: int) -> EpisodeSpec:
        """Episode k, a pure function of (seed, k, ratio)."""
        s = self.settings
        rng = np.random.default_rng([s.seed, k])
        return random_episode(
            s.maps[k % len(s.maps)],
            rng,
            self.kind_of(k),  # type: ignore[arg-type]
            episode_id=f"s{s.seed}-e{k}",
            min_route_m=self.min_route_m,
            max_route_m=self.max_route_m,
            start_speed_max_kmh=s.start_speed_max_kmh,
        )

    def next(self, actor_id: str = "?") -> EpisodeSpec:
        with self._lock:
            k = self.issued
            self.issued += 1
            self.by_actor[actor_id] = self.by_actor.get(actor_id, 0) + 1
            spec = self.episode(k)
            self.challenging += spec.kind == "challenging"
            if self.adaptive:
                spec = spec.model_copy(update={"report_outcome": True, "threats": self._draw(k, spec)})
        return spec

    def _draw(self, k: int, spec: EpisodeSpec) -> tuple[ThreatDraw, ...] | None:
        """The bandit's draw for challenging episode k (None: no bandit, or a normal episode)."""
        if self.bandit is None or spec.kind != "challenging":
            return None
        return self.bandit.draw_threats(np.random.default_rng([self.settings.seed, k, self.THREAT_STREAM]))

    def record(self, outcome: EpisodeOutcome) -> int | None:
        """An actor's report of an ended episode: its encounters to the bandit, the episode to the
        controller; the state saved. Returns the controller's new R where it changes it (the
        service puts it on ``vilta/control``)."""
        with self._lock:
            self.reported += 1
            self.reported_by[outcome.actor_id] = self.reported_by.get(outcome.actor_id, 0) + 1
            if self.bandit is not None:
                for encounter in outcome.encounters:
                    self.bandit.update(encounter.key, encounter.failure)
            new_ratio = None
            if self.controller is not None:
                new_ratio = self.controller.observe(outcome.kind, outcome.route_completion, outcome.collided)
            self._save()
        return new_ratio

    def set_ratio(self, ratio: int) -> None:
        with self._lock:
            self.ratio = ratio
            if self.controller is not None:
                self.controller.set_ratio(ratio)
                self.ratio = self.controller.ratio
            self._save()

    def state_dict(self) -> dict[str, Any]:
        """The adaptive parts' state (what ``SCHEDULER_STATE`` holds)."""
        return {
            "ratio": self.ratio,
            "reported": self.reported,
            "bandit": self.bandit.state_dict() if self.bandit is not None else None,
            "controller": self.controller.state_dict() if self.controller is not None else None,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output; a part that is off now is left alone."""
        if self.bandit is not None and state.get("bandit") is not None:
            self.bandit.load_state_dict(state["bandit"])
        if self.controller is not None and state.get("controller") is not None:
            self.controller.load_state_dict(state["controller"])
            self.ratio = self.controller.ratio
        self.reported = int(state.get("reported", 0))

    def _save(self) -> None:
        """Write the state atomically (called with the lock held)."""
        if self.state_path is None or not self.adaptive:
            return
        write_atomic(self.state_path, json.dumps(self.state_dict()))

    def stats(self) -> dict:
        with self._lock:
            return {
                "issued": self.issued,
                "challenging": self.challenging,
                "challenging_share": self.challenging / self.issued if self.issued else 0.0,
                "target_share": 1 / (self.ratio + 1) if self.ratio else 0.0,
                "ratio": self.ratio,
                "by_actor": dict(self.by_actor),
            } | ({"adaptive": self._adaptive_stats()} if self.adaptive else {})

    def _adaptive_stats(self) -> dict[str, Any]:
        return (
            {"reported_episodes": self.reported, "reported_by_actor": dict(self.reported_by)}
            | (self.bandit.stats() if self.bandit is not None else {})
            | (self.controller.stats() if self.controller is not None else {})
        )


class SchedulerService:
    """The schedule on a bus: serves ``vilta/schedule``, follows ``vilta/control``, reports stats::

    service = SchedulerService(bus, Schedule(settings)).start()
    ...
    service.close()
    """

    def __init__(self, bus: Bus, schedule: Schedule) -> None:
        self.bus, self.schedule = bus, schedule
        self.stopped = threading.Event()
        self._handles: list = []

    def _serve(self, key: str, payload: bytes) -> bytes:
        try:
            asked = json.loads(payload or b"{}")
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f'schedule query payload must be JSON like {{"actor_id": "0"}}: {err}') from err
        actor_id = str(asked.get("actor_id", "?")) if isinstance(asked, dict) else "?"
        spec = self.schedule.next(actor_id)
        self.publish_stats()  # after every episode, so the learner's summary has the final share
        return spec.model_dump_json().encode()

    def _on_outcome(self, key: str, payload: bytes) -> None:
        try:
            outcome = EpisodeOutcome.model_validate_json(payload)
        except ValueError as err:  # a bad report is the sender's mistake: say so, keep serving
            log.warning("scheduler: ignored an outcome report on %s: %s", key, err)
            return
        new_ratio = self.schedule.record(outcome)
        self.publish_stats()
        if new_ratio is not None:
            log.info("scheduler: adaptive ratio -> %s (%s)", new_ratio, self.schedule.controller.last_reading)
            message = ControlMessage(command="ratio", ratio=new_ratio, reason="adaptive ratio")
            self.bus.put(CONTROL, message.model_dump_json().encode())

    def _on_control(self, key: str, payload: bytes) -> None:
        message = ControlMessage.parse(payload)
        if message is None:
            return
        if message.command == "ratio" and message.ratio is not None:
            self.schedule.set_ratio(message.ratio)
        elif message.command == "stop":
            self.stopped.set()

    def start(self) -> SchedulerService:
        self._handles = [
            self.bus.serve(SCHEDULE, self._serve),
            self.bus.subscribe(CONTROL, self._on_control),
            self.bus.declare_alive("scheduler", "0"),
        ]
        if self.schedule.adaptive:
            self._handles.append(self.bus.subscribe(OUTCOMES_ALL, self._on_outcome))
        return self

    def publish_stats(self) -> None:
        self.bus.put(
            stats_key("scheduler", "0"), json.dumps(self.schedule.stats()).encode(), best_effort=True
        )

    def close(self) -> None:
        for handle in self._handles:
            handle.close()
        self._handles = []


def main() -> int:
    setup_logging()
    settings = SchedulerSettings.load()
    bus = open_bus()  # waits for the router; a signal meanwhile ends the process at once
    service = SchedulerService(bus, Schedule(settings)).start()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: service.stopped.set())
    log.info(
        "scheduler: ratio %s (1 challenging per %s normal), seed %s, maps %s, learned threats %s, "
        "adaptive ratio %s",
        service.schedule.ratio,
        service.schedule.ratio,
        settings.seed,
        ",".join(settings.maps),
        "on" if settings.learned_threats else "off",
        f"on (x{settings.ratio_min}-x{settings.ratio_max})" if settings.adaptive_ratio else "off",
    )
    try:
        while not service.stopped.wait(2.0):
            service.publish_stats()
    finally:
        service.publish_stats()
        stats = service.schedule.stats()
        log.info(
            "scheduler: %s episodes, %s challenging (%.1f%%, target %.1f%%)",
            stats["issued"],
            stats["challenging"],
            100 * stats["challenging_share"],
            100 * stats["target_share"],
        )
        service.close()
        bus.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
