"""The scheduler: ``python -m services.scheduler`` serves the next episode on ``vilta/schedule``.

With ``RATIO=R``, episode ``k`` (counted globally across all actors) is challenging iff
``k mod (R + 1) == R`` — one challenging episode per R normal ones, the paper's x2/x4/x8/x16;
``RATIO=0`` means none. Episode ``k``'s map, route and traffic seed come from
``default_rng([SEED, k])``, so the sequence of episodes is reproducible from ``SEED`` whichever actor
asks first. A ``ratio`` message on ``vilta/control`` changes R from the next episode on; the
realised share goes to ``vilta/stats/scheduler/0``.

An actor asks with a query whose payload is ``{"actor_id": "..."}`` and gets an ``EpisodeSpec`` JSON.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from typing import Annotated, Any

import numpy as np
from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from actors.episodes import random_episode, route_bounds
from actors.town.layout import MAPS
from proto.bus import Bus, open_bus
from proto.chunks import ControlMessage
from proto.episode import EpisodeSpec
from proto.keys import CONTROL, SCHEDULE, stats_key
from proto.logs import setup_logging
from proto.runconfig import apply_section, load_run_config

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
        base = cls()
        section = load_run_config(base.config).scheduler
        return apply_section(base, section, f"config {base.config!r} scheduler")  # type: ignore[return-value]


class Schedule:
    """The episode sequence: ``next()`` hands out episode k = 0, 1, 2, ... (thread-safe)."""

    def __init__(self, settings: SchedulerSettings, env_config: dict[str, Any] | None = None) -> None:
        """``env_config``: the run's env overrides (default: the named config's ``env:`` section),
        whose route bounds the episodes follow, as the actors' envs do."""
        self.settings = settings
        if env_config is None:
            env_config = load_run_config(settings.config).env
        self.min_route_m, self.max_route_m = route_bounds(env_config)
        self.ratio = settings.ratio
        self.issued = 0
        self.challenging = 0
        self.by_actor: dict[str, int] = {}
        self._lock = threading.Lock()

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
        return spec

    def set_ratio(self, ratio: int) -> None:
        with self._lock:
            self.ratio = ratio

    def stats(self) -> dict:
        with self._lock:
            return {
                "issued": self.issued,
                "challenging": self.challenging,
                "challenging_share": self.challenging / self.issued if self.issued else 0.0,
                "target_share": 1 / (self.ratio + 1) if self.ratio else 0.0,
                "ratio": self.ratio,
                "by_actor": dict(self.by_actor),
            }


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
        "scheduler: ratio %s (1 challenging per %s normal), seed %s, maps %s",
        settings.ratio,
        settings.ratio,
        settings.seed,
        ",".join(settings.maps),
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
