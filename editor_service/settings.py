"""Settings of the editor service, all from the environment (names fixed; see README)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import AliasChoices, Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

BackendName = Literal["scripted", "resample", "gemini", "openai", "replay"]


class EditorSettings(BaseSettings):
    """Read once at start-up. Secrets are ``SecretStr``: they never print, log or serialise."""

    model_config = SettingsConfigDict(extra="ignore", populate_by_name=True)

    backend: BackendName = Field("scripted", validation_alias="VILTA_EDITOR_BACKEND")
    """Which editor answers: ``scripted`` (offline, rule-based), ``resample`` (CAT-style), ``gemini``,
    ``openai`` (any OpenAI-compatible server) or ``replay`` (answers from a recorded edit log)."""
    vlm_model: str = Field("gemini-2.5-flash", validation_alias="VILTA_VLM_MODEL")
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
    """A JSONL file: every edit (request, raw answer, response, timings)."""
    keep_edits: int = Field(1000, ge=1, validation_alias=AliasChoices("VILTA_KEEP_EDITS", "keep_edits"))
    """How many recent edits ``GET /edits/{id}`` can show."""
