"""Where a process finds the Zenoh network: the ``ZENOH_*`` settings, the Zenoh config built from them,
and a session opened from the environment.

A typical process::

    with open_session() as session:                   # ZENOH_MODE / ZENOH_CONNECT / ZENOH_LISTEN
        token = session.liveliness().declare_token(alive_key("actor", "3"))
        ...

Always leave the ``with`` (or call ``session.close()``): a process that never closes can hang at exit.
Most processes do not hold a session directly but a ``proto.bus.ZenohBus`` on one (``open_bus``).
"""

from __future__ import annotations

import json
import logging
import time
from typing import Annotated, Literal

import zenoh
from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

log = logging.getLogger(__name__)

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
OPEN_ATTEMPT_MS = 1000
"""How long one attempt of a client's open waits for a router."""


class ZenohSettings(BaseSettings):
    """Where a process finds the Zenoh network. Names fixed; compose and the launcher set them."""

    model_config = SettingsConfigDict(extra="ignore", populate_by_name=True, env_ignore_empty=True)

    mode: Literal["client", "peer", "router"] = Field("client", validation_alias="ZENOH_MODE")
    """``client`` for every service (they all meet at the router); ``router`` for services.router."""
    connect: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: [DEFAULT_ROUTER], validation_alias="ZENOH_CONNECT"
    )
    """Comma-separated endpoints, e.g. ``tcp/router:7447`` (actors on other machines: the router's)."""
    listen: Annotated[list[str], NoDecode] = Field(default_factory=list, validation_alias="ZENOH_LISTEN")
    """Comma-separated endpoints to listen on (the router: ``tcp/0.0.0.0:7447``)."""
    retry_init_ms: int = Field(200, ge=10, validation_alias="ZENOH_RETRY_INIT_MS")
    """First reconnect delay; the default Zenoh backoff takes ~4 s to come back after a router restart."""
    retry_max_ms: int = Field(500, ge=10, validation_alias="ZENOH_RETRY_MAX_MS")
    user: str | None = Field(None, validation_alias="ZENOH_USER")
    """Production profile: user/password authentication against the router (docs/deploy.md)."""
    password: SecretStr | None = Field(None, validation_alias="ZENOH_PASSWORD")

    @field_validator("connect", "listen", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            if "/" not in endpoint:
                raise ValueError(f"Zenoh endpoint {endpoint!r} needs a protocol, e.g. tcp/127.0.0.1:7447")
        return value


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """A Zenoh config: explicit endpoints, multicast scouting off, fast reconnect."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(settings.mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    endpoints = settings.connect
    if settings.mode == "router" and endpoints == [DEFAULT_ROUTER]:
        endpoints = []  # a router connects to nothing unless told (it would dial itself)
    config.insert_json5("connect/endpoints", json.dumps(endpoints))
    retry = {
        "period_init_ms": settings.retry_init_ms,
        "period_max_ms": settings.retry_max_ms,
        "period_increase_factor": 1.5,
    }
    config.insert_json5("connect/retry", json.dumps(retry))
    # A client's open waits for a router at most OPEN_ATTEMPT_MS; open_session retries in Python, so a
    # signal can end a process that waits for its router (a wait inside zenoh.open cannot be interrupted).
    config.insert_json5(
        "connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": OPEN_ATTEMPT_MS})
    )
    config.insert_json5(
        "connect/exit_on_failure", json.dumps({"router": False, "peer": False, "client": True})
    )
    if settings.listen:
        config.insert_json5("listen/endpoints", json.dumps(settings.listen))
    if settings.user and settings.password:
        auth = {"user": settings.user, "password": settings.password.get_secret_value()}
        config.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return config


def open_session(
    settings: ZenohSettings | None = None, *, wait_s: float | None = None, **overrides: object
) -> zenoh.Session:
    """Open a session from the environment (``ZENOH_*``), with keyword overrides for tests.

    ``open_session(mode="router", listen=["tcp/127.0.0.1:7447"])`` is a router, so local runs and
    CI need no ``zenohd``. A client waits for its router (``wait_s`` at most; None = as long as it
    takes), logging once what it waits for; after that, reconnection is Zenoh's own.
    """
    settings = settings or ZenohSettings()
    if overrides:
        settings = settings.model_copy(update=overrides)
    config = zenoh_config(settings)
    deadline = None if wait_s is None else time.monotonic() + wait_s
    warned = False
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError as error:
            if settings.mode != "client" or "Unable to connect" not in str(error):
                raise
            if deadline is not None and time.monotonic() >= deadline:
                raise TimeoutError(
                    f"no Zenoh router at {', '.join(settings.connect)} after {wait_s} s"
                ) from error
            if not warned:
                # A warning, so that it shows also in a process that set up no logging.
                log.warning("zenoh: waiting for a router at %s", ", ".join(settings.connect))
                warned = True
            time.sleep(0.2)


def query_options(timeout_s: float) -> dict[str, object]:
    """Options for ``session.get`` on a complete queryable: one best-matching replier, no consolidation."""
    return {
        "target": zenoh.QueryTarget.BEST_MATCHING,
        "consolidation": zenoh.ConsolidationMode.NONE,
        "timeout": timeout_s,
    }
