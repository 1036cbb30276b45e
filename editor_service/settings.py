"""Settings of the editor service, all from the environment (names fixed; docs/editor.md lists them)."""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AliasChoices, Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from editor_service.backends.registry import backend_spec
from proto.runconfig import load_with_config
from proto.runs import is_run_id, run_edit_log


class EditorSettings(BaseSettings):
    """Read once at start-up. Secrets are ``SecretStr``: they never print, log or serialise."""

    model_config = SettingsConfigDict(extra="ignore", populate_by_name=True, env_ignore_empty=True)

    backend: str = Field("scripted", validation_alias="VILTA_EDITOR_BACKEND")
    """Which editor answers: a registered backend (``editor_service.backends``; the README's table),
    ``scripted`` (offline, rule-based) by default; checked against the registry when validated."""
    vlm_model: str = Field("gemini-2.5-flash", validation_alias="VILTA_VLM_MODEL")
    """The model id for ``gemini`` / ``openai``; its family sets the thinking and temperature defaults."""
    vlm_temperature: Annotated[float, Field(ge=0.0, le=2.0)] | Literal["auto", "omit"] = Field(
        "auto", validation_alias="VILTA_VLM_TEMPERATURE"
    )
    """A number to send; ``omit``: leave it to the server; ``auto``: the family's default (0.2; left
    out for Gemini 3, as Google advises, and for OpenAI reasoning models, which take only 1)."""
    vlm_thinking_budget: int | None = Field(None, ge=-1, validation_alias="VILTA_VLM_THINKING_BUDGET")
    """[tokens] Gemini 2.5's ``thinkingBudget``: -1 dynamic, 0 off (flash, flash-lite), else a cap
    within the model's range; unset: 0, or 128 for ``gemini-2.5-pro`` (which cannot turn it off)."""
    vlm_thinking_level: str | None = Field(None, validation_alias="VILTA_VLM_THINKING_LEVEL")
    """Gemini 3's ``thinkingLevel``: ``minimal``, ``low``, ``medium`` or ``high``; unset: ``low``."""
    vlm_reasoning_effort: str | None = Field(None, validation_alias="VILTA_VLM_REASONING_EFFORT")
    """The ``openai`` backend's ``reasoning_effort`` (``none``, ``minimal``, ``low``, ``medium``,
    ``high``, ``xhigh``); unset: not sent (the model's default)."""
    gemini_api_key: SecretStr | None = Field(None, validation_alias="GEMINI_API_KEY")
    gemini_url: str = Field("https://generativelanguage.googleapis.com", validation_alias="VILTA_GEMINI_URL")
    """Scheme and host only."""
    openai_url: str = Field("http://localhost:8000/v1", validation_alias="VILTA_OPENAI_URL")
    """The base URL including ``/v1``, as OpenAI clients take it."""
    openai_api_key: SecretStr | None = Field(None, validation_alias="OPENAI_API_KEY")
    vlm_timeout_s: float = Field(60.0, gt=0, validation_alias="VILTA_VLM_TIMEOUT_S")
    vlm_concurrency: int = Field(16, ge=1, validation_alias="VILTA_VLM_CONCURRENCY")
    vlm_retries: int = Field(3, ge=0, validation_alias="VILTA_VLM_RETRIES")
    api_token: SecretStr | None = Field(None, validation_alias="VILTA_API_TOKEN")
    """When set, ``/edit`` and ``/edits/*`` need ``Authorization: Bearer <token>``."""
    max_body_bytes: int = Field(4 * 1024 * 1024, ge=1024, validation_alias="VILTA_MAX_BODY_BYTES")
    edit_log: Path | None = Field(None, validation_alias="VILTA_EDIT_LOG")
    """A JSONL file: every edit (request, raw answer, response, timings). Unset: the run's own log
    (:meth:`fixed_edit_log`, :attr:`follows_run`)."""
    run_id: str = Field("", validation_alias="RUN_ID")
    """The run this editor serves: its edit log is ``<RUNS_DIR>/<RUN_ID>/edits.jsonl`` unless
    ``VILTA_EDIT_LOG`` names one. Empty, with Zenoh on: the log follows the learner's run
    (``proto.runs``), and the edits made before a learner is seen are held until then."""
    runs_dir: Path = Field(Path("runs"), validation_alias="RUNS_DIR")
    """Where runs live (the learner's ``RUNS_DIR``)."""
    keep_edits: int = Field(1000, ge=1, validation_alias=AliasChoices("VILTA_KEEP_EDITS", "keep_edits"))
    """How many recent edits ``GET /edits/{id}`` can show."""
    replay_log: Path | None = Field(None, validation_alias="VILTA_REPLAY_LOG")
    """The recorded edit log the ``replay`` backend answers from; ``VILTA_EDIT_LOG`` when unset."""
    price_input_per_mtok: float = Field(0.0, ge=0.0, validation_alias="VILTA_PRICE_INPUT_PER_MTOK")
    """[USD per million prompt tokens] for the cost estimate of a VLM edit; 0 = not estimated. Prices
    change and differ per model and tier, so there is no built-in table (docs/editor.md has an example)."""
    price_output_per_mtok: float = Field(0.0, ge=0.0, validation_alias="VILTA_PRICE_OUTPUT_PER_MTOK")
    """[USD per million completion tokens] (thinking tokens included, as the providers bill them)."""
    zenoh: bool = Field(True, validation_alias="VILTA_ZENOH")
    """Serve the ``vilta/edit/**`` queryable (``VILTA_ZENOH=0``: REST only). The session's endpoints
    come from ``ZENOH_MODE`` / ``ZENOH_CONNECT`` / ``ZENOH_LISTEN`` (``proto.zenoh_session``)."""
    editor_id: str = Field(
        default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}",
        pattern=r"^[A-Za-z0-9_.\-]+$",
        validation_alias="VILTA_EDITOR_ID",
    )
    """This editor's name in its liveliness token ``vilta/alive/editor/{id}`` (default host-pid)."""
    zenoh_drain_s: float = Field(10.0, ge=0.0, validation_alias="VILTA_ZENOH_DRAIN_S")
    """[s] at shutdown, how long queries already being edited may take to get their replies."""
    exit_on_stop: bool = Field(False, validation_alias="VILTA_EXIT_ON_STOP")
    """Shut down (exit 0) on a ``stop`` on ``vilta/control``, which the learner sends when its run has
    finished: the compose files set it, so that ``docker compose up`` ends with the run."""

    config: str = Field("", validation_alias="CONFIG")
    """A named run configuration (``configs/<name>.yaml``): its ``editor:`` section fills what the
    environment leaves unset (``make train CONFIG=cat`` runs the resample backend)."""

    @field_validator("backend")
    @classmethod
    def _registered(cls, value: str) -> str:
        backend_spec(value)  # ValueError naming the registered backends
        return value

    @field_validator("run_id")
    @classmethod
    def _one_folder(cls, value: str) -> str:
        if value and not is_run_id(value):
            raise ValueError(f"RUN_ID {value!r} must be one folder name: letters, digits, '_', '.', '-'")
        return value

    @classmethod
    def load(cls) -> EditorSettings:
        """The environment over the named configuration's ``editor:`` section over the defaults."""
        return load_with_config(cls, "editor")

    @property
    def fixed_edit_log(self) -> Path | None:
        """``VILTA_EDIT_LOG``, else the ``RUN_ID``'s log, else ``None`` (follow the learner, or none)."""
        if self.edit_log is not None:
            return self.edit_log
        return run_edit_log(self.runs_dir, self.run_id) if self.run_id else None

    @property
    def follows_run(self) -> bool:
        """Whether the edit log waits for the learner's run id (no log named, no ``RUN_ID``, Zenoh on)."""
        return self.fixed_edit_log is None and self.zenoh

    @property
    def prices(self) -> dict[str, float] | None:
        """The prices as the VLM backends take them, or ``None`` when none is configured."""
        if not (self.price_input_per_mtok or self.price_output_per_mtok):
            return None
        return {"input_per_mtok": self.price_input_per_mtok, "output_per_mtok": self.price_output_per_mtok}
