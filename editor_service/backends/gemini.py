"""``gemini``: Google's Gemini API over REST (``POST /v1beta/models/{model}:generateContent``).

The BEV PNG goes first as ``inline_data``, then the prompt text. The answer is constrained with
``responseMimeType: application/json`` and a ``responseSchema`` derived from
:func:`answer_json_schema` (the OpenAPI subset Gemini accepts: upper-case types, no
``additionalProperties``/``title``/``$schema``, ``propertyOrdering`` to keep analysis before
waypoints; nested objects and arrays converted alike, so a joint encounter's ``co_agents`` array
of ``{agent_id: enum, waypoints}`` objects goes as it is). The key travels only in the
``x-goog-api-key`` header.

**Thinking**, per model family (Google's thinking guide), never both fields at once:

- Gemini 2.5 takes ``thinkingBudget`` [tokens], -1 meaning dynamic. ``gemini-2.5-flash``: 0 (off,
  our default) or 1..24576; ``gemini-2.5-flash-lite``: 0 (off, our default) or 512..24576;
  ``gemini-2.5-pro`` cannot turn thinking off: 128..32768, our default its minimum, 128.
- Gemini 3 takes ``thinkingLevel``, one of the API's levels ``minimal``, ``low``, ``medium``,
  ``high`` (which of them a model serves is the model's: Gemini 3 Pro takes low and high); our
  default ``low``. A thinking budget for Gemini 3 (or a level for 2.5) is refused at start-up.
- Other models (2.0, Gemma) get no ``thinkingConfig`` unless a budget is given.

**Temperature**: 0.2 by default, except Gemini 3, where Google advises keeping the default (1.0:
lower values can make the model loop), so it is left out; ``"omit"`` leaves it out anywhere.

**Replies that are no answer** are a :class:`BackendError` naming the reason, carrying the billed
usage: ``finishReason`` other than ``STOP`` (``MAX_TOKENS``: cut off at the output limit, thinking
tokens included; ``SAFETY``, ``RECITATION``, ``BLOCKLIST``, ``PROHIBITED_CONTENT``, ``SPII``,
``OTHER``, ...) and a prompt blocked before generation (``promptFeedback.blockReason``, no candidates).
Usage: ``candidatesTokenCount + thoughtsTokenCount`` are the completion tokens (thinking is billed as
output).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Unpack

import httpx

from editor_service.answer import answer_json_schema
from editor_service.backends._http import HttpOptions, HttpVlmBackend, Temperature, make_usage
from editor_service.backends.registry import BackendError, register_backend
from proto.edit import EditRequest, TokenUsage

if TYPE_CHECKING:
    from editor_service.settings import EditorSettings

_DROP_KEYS = frozenset({"additionalProperties", "$schema", "title", "examples", "default", "$defs"})
THINKING_LEVELS = ("minimal", "low", "medium", "high")
"""The API's ``ThinkingLevel`` values (Gemini 3), as sent."""
DEFAULT_THINKING_LEVEL = "low"
"""Served by every Gemini 3 model; an edit needs little deliberation, and latency counts."""
_FINISHED = frozenset({None, "STOP", "FINISH_REASON_UNSPECIFIED"})


@dataclass(frozen=True)
class ThinkingBudgets:
    """The ``thinkingBudget`` values a Gemini 2.5 family takes: -1 (dynamic), 0 if it can turn thinking
    off, or ``low..high``."""

    prefix: str
    low: int
    high: int
    can_turn_off: bool
    default: int

    def allowed(self) -> str:
        return f"-1 (dynamic){', 0 (off)' if self.can_turn_off else ''} or {self.low}..{self.high}"

    def accepts(self, budget: int) -> bool:
        return budget == -1 or (budget == 0 and self.can_turn_off) or self.low <= budget <= self.high


_BUDGETS = (  # the most specific prefix first
    ThinkingBudgets("gemini-2.5-flash-lite", 512, 24576, can_turn_off=True, default=0),
    ThinkingBudgets("gemini-2.5-flash", 1, 24576, can_turn_off=True, default=0),
    ThinkingBudgets("gemini-2.5-pro", 128, 32768, can_turn_off=False, default=128),
)


def gemini_schema(schema: dict[str, Any]) -> dict[str, Any]:
    """A JSON schema rewritten into Gemini's ``Schema`` subset (recursively)."""
    out: dict[str, Any] = {}
    for key, value in schema.items():
        if key in _DROP_KEYS:
            continue
        if key == "type" and isinstance(value, str):
            out[key] = value.upper()
        elif key == "properties" and isinstance(value, dict):
            out[key] = {name: gemini_schema(sub) for name, sub in value.items()}
            out["propertyOrdering"] = list(value)
        elif key == "items" and isinstance(value, dict):
            out[key] = gemini_schema(value)
        else:
            out[key] = value
    return out


def is_gemini_3(model: str) -> bool:
    """Whether ``model`` is a Gemini 3 model (``thinkingLevel``) rather than 2.x (``thinkingBudget``)."""
    return model.removeprefix("models/").startswith("gemini-3")


def thinking_budgets(model: str) -> ThinkingBudgets | None:
    """The budgets of ``model``'s Gemini 2.5 family, or ``None`` (not a 2.5 model we know)."""
    model = model.removeprefix("models/")
    return next((b for b in _BUDGETS if model.startswith(b.prefix)), None)


def thinking_config(model: str, budget: int | None, level: str | None) -> dict[str, Any] | None:
    """The ``thinkingConfig`` sent to ``model`` (``None``: none), from the settings' ``budget`` and
    ``level`` (``None``: the family default); ``ValueError`` names what the model takes."""
    if is_gemini_3(model):
        if budget is not None:
            raise ValueError(
                f"{model} is a Gemini 3 model: it takes a thinking level (thinking_level, "
                f"VILTA_VLM_THINKING_LEVEL: one of {', '.join(THINKING_LEVELS)}), not a thinking budget"
            )
        chosen = DEFAULT_THINKING_LEVEL if level is None else level.strip().lower()
        if chosen not in THINKING_LEVELS:
            raise ValueError(
                f"thinking level {level!r} is not one of the Gemini API's levels: "
                f"{', '.join(THINKING_LEVELS)}"
            )
        return {"thinkingLevel": chosen}
    if level is not None:
        raise ValueError(
            f"{model} takes a thinking budget (thinking_budget, VILTA_VLM_THINKING_BUDGET), not a "
            "thinking level (Gemini 3 only)"
        )
    family = thinking_budgets(model)
    if family is None:
        if budget is not None and budget < -1:
            raise ValueError(f"thinking budget must be -1 (dynamic), 0 (off) or a token count, got {budget}")
        return {"thinkingBudget": int(budget)} if budget is not None else None
    chosen_budget = family.default if budget is None else int(budget)
    if not family.accepts(chosen_budget):
        off = "" if family.can_turn_off or chosen_budget != 0 else f"{model} cannot turn thinking off; "
        raise ValueError(
            f"{off}thinking budget {chosen_budget} is not allowed for {model}: allowed {family.allowed()}"
        )
    return {"thinkingBudget": chosen_budget}


@register_backend(
    settings=(
        "GEMINI_API_KEY",
        "VILTA_GEMINI_URL",
        "VILTA_VLM_MODEL",
        "VILTA_VLM_THINKING_BUDGET",
        "VILTA_VLM_THINKING_LEVEL",
        "VILTA_VLM_TEMPERATURE",
    )
)
class GeminiBackend(HttpVlmBackend):
    """Google's Gemini API (``generateContent``), with thinking set per model family."""

    name = "gemini"

    def __init__(
        self,
        client: httpx.AsyncClient,
        *,
        api_key: str,
        base_url: str = "https://generativelanguage.googleapis.com",
        model: str = "gemini-2.5-flash",
        temperature: Temperature = "auto",
        thinking_budget: int | None = None,
        thinking_level: str | None = None,
        **options: Unpack[HttpOptions],
    ) -> None:
        if not api_key:
            raise ValueError("the gemini backend needs an API key (api_key)")
        model = model.removeprefix("models/")
        super().__init__(client, api_key=api_key, base_url=base_url, model=model, **options)
        self.temperature = self.resolve_temperature(temperature, takes_any=not is_gemini_3(self.model))
        """Sent as ``generationConfig.temperature``; ``None``: left out (the model's default)."""
        self.thinking = thinking_config(self.model, thinking_budget, thinking_level)
        """Sent as ``generationConfig.thinkingConfig``; ``None``: left out."""

    @staticmethod
    def own_settings(settings: EditorSettings) -> dict[str, Any]:
        if settings.gemini_api_key is None:
            raise ValueError("VILTA_EDITOR_BACKEND=gemini needs GEMINI_API_KEY")
        return {
            "api_key": settings.gemini_api_key.get_secret_value(),
            "base_url": settings.gemini_url,
            "thinking_budget": settings.vlm_thinking_budget,
            "thinking_level": settings.vlm_thinking_level,
        }

    def request_body(self, request: EditRequest, prompt: str) -> dict[str, Any]:
        """The exact JSON body sent for ``request`` with ``prompt``."""
        config: dict[str, Any] = {
            "responseMimeType": "application/json",
            "responseSchema": gemini_schema(answer_json_schema(request.horizon, request.agent_ids[1:])),
        }
        if self.temperature is not None:
            config["temperature"] = self.temperature
        if self.thinking is not None:
            config["thinkingConfig"] = self.thinking
        return {
            "contents": [
                {
                    "role": "user",
                    "parts": [
                        {"inline_data": {"mime_type": "image/png", "data": request.bev.png_base64}},
                        {"text": prompt},
                    ],
                }
            ],
            "generationConfig": config,
        }

    @property
    def url(self) -> str:
        return f"{self.base_url}/v1beta/models/{self.model}:generateContent"

    def headers(self) -> dict[str, str]:
        return {"x-goog-api-key": self._api_key or "", "content-type": "application/json"}

    async def _complete(self, request: EditRequest, prompt: str) -> tuple[str, TokenUsage | None]:
        what = f"gemini {self.model}"
        reply = await self._post(self.request_body(request, prompt), what)
        usage = self._usage(reply.get("usageMetadata"))
        candidates = reply.get("candidates") or []
        if not candidates:
            feedback = reply.get("promptFeedback") or {}
            reason = feedback.get("blockReason") or "no reason given"
            detail = f" ({feedback['blockReasonMessage']})" if feedback.get("blockReasonMessage") else ""
            raise BackendError(
                f"{what}: no candidates; prompt blocked: blockReason {reason}{detail}", usage=usage
            )
        candidate = candidates[0] if isinstance(candidates[0], dict) else {}
        finish = candidate.get("finishReason")
        if finish not in _FINISHED:
            why = (
                "the answer was cut off at the output token limit (thinking tokens count against it)"
                if finish == "MAX_TOKENS"
                else "no answer"
            )
            message = f": {candidate['finishMessage']}" if candidate.get("finishMessage") else ""
            raise BackendError(f"{what}: {why}: finishReason {finish}{message}", usage=usage)
        parts = (candidate.get("content") or {}).get("parts") or []
        text = "".join(str(p.get("text", "")) for p in parts if isinstance(p, dict) and not p.get("thought"))
        if not text.strip():
            raise BackendError(
                f"{what}: the candidate has no text (finishReason {finish or 'unknown'})", usage=usage
            )
        return text, usage

    def _usage(self, meta: Any) -> TokenUsage | None:
        if not isinstance(meta, dict):
            return None
        prompt = int(meta.get("promptTokenCount", 0) or 0)
        # thinking tokens are billed as output
        completion = int(meta.get("candidatesTokenCount", 0) or 0) + int(
            meta.get("thoughtsTokenCount", 0) or 0
        )
        total = meta.get("totalTokenCount")
        return make_usage(prompt, completion, int(total) if total is not None else None, self.prices)


__all__ = ["THINKING_LEVELS", "GeminiBackend", "gemini_schema", "is_gemini_3", "thinking_config"]
