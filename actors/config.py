"""The actor's one typed config, from the environment (compose and ``make train`` set it).

``ActorSettings()`` reads the environment (``ENVS_PER_ACTOR=4 OBS=bev python -m actors``); the named
run configuration (``CONFIG``) supplies the env's overrides, which :class:`actors.runner.Actor` loads.
"""

from __future__ import annotations

import os
import socket

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def default_actor_id() -> str:
    """``<host>-<replica>`` (``VILTA_REPLICA``), else ``<host>-<pid>``."""
    replica = os.environ.get("VILTA_REPLICA")
    return f"{socket.gethostname()}-{replica if replica is not None else os.getpid()}"


class ActorSettings(BaseSettings):
    """From the environment (compose and ``make train`` set them)."""

    model_config = SettingsConfigDict(extra="ignore", populate_by_name=True, env_ignore_empty=True)

    actor_id: str = Field(default_factory=default_actor_id, validation_alias="VILTA_ACTOR_ID")
    """Names this actor in keys and edit ids; default ``<host>-<replica>``."""
    envs_per_actor: int = Field(2, ge=1, le=64, validation_alias="ENVS_PER_ACTOR")
    """M envs stepped side by side; one waiting for an edit does not stop the others."""
    obs: str = Field("vector", pattern="^(vector|bev)$", validation_alias="OBS")
    """Observation type; must match the learner's."""
    config: str = Field("", validation_alias="CONFIG")
    """A named run configuration: its ``env`` section overrides the env's defaults."""
    seed: int = Field(0, validation_alias="SEED")
    """Seeds the exploration noise (with the actor id)."""
    nice: int = Field(10, ge=0, le=19, validation_alias="ACTOR_NICE")
    """Scheduling niceness of the actor process: at UTD 1 the learner is the run's bottleneck and the
    actors wait for it anyway, so on a shared host they yield the CPU to it (0 = no change)."""
    torch_threads: int = Field(1, ge=1, validation_alias="TORCH_THREADS")
    """Torch threads for the policy forward; one per actor leaves the cores to the simulation."""
    chunk_steps: int = Field(64, ge=1, validation_alias="CHUNK_STEPS")
    """T: steps per transition chunk (a chunk also ends with its episode)."""
    max_buffered_chunks: int = Field(2000, ge=1, validation_alias="MAX_BUFFERED_CHUNKS")
    """Chunks held while no learner is alive; beyond that the oldest are dropped and counted."""
    edit_deadline_s: float = Field(30.0, gt=0, validation_alias="EDIT_DEADLINE_S")
    """Wall-clock wait for an edit before the encounter falls back to T_base (reason ``late``)."""
    schedule_timeout_s: float = Field(10.0, gt=0, validation_alias="SCHEDULE_TIMEOUT_S")
    """How long each query on ``vilta/schedule`` for the next episode waits for a scheduler."""
    stats_every_s: float = Field(2.0, gt=0, validation_alias="STATS_EVERY_S")
    """Seconds between the actor's stats on ``vilta/stats/actor/{actor_id}``."""
