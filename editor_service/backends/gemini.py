"""``gemini``: Google's Gemini API over REST (``POST /v1beta/models/{model}:generateContent``).

The BEV PNG goes first as ``inline_data``, then the prompt text. The answer is constrained with
``responseMimeType: application/json`` and a ``responseSchema`` derived from
:func:`answer_json_schema` (the OpenAPI subset Gemini accepts: upper-case types, no
``additionalProperties``/``title``/``$schema``, ``propertyOrdering`` to keep analysis before
waypoints). Thinking: 2.5 models take ``thinkingBudget`` (0 = off, the default here), Gemini 3 models
take ``thinkingLevel``; never both. The key travels only in the ``x-goog-api-key`` header.
"""

from __future__ import annotations

from typing import Any

import httpx

from editor_service.answer import answer_json_schema
from editor_service.backends import BackendError
from editor_service.backends._http import HttpVlmBackend, make_usage
from proto.edit import EditRequest, TokenUsage

_DROP_KEYS = frozenset({"additionalProperties", "$schema", "title", "examples", "default", "$defs"})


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


class GeminiBackend(HttpVlmBackend):
    """A Gemini model via ``generateContent``."""

    name = "gemini"
    can_generate = True

    def __init__(
        self,
        client: httpx.AsyncClient,
        *,
        api_key: str,
        base_url: str = "https://generativelanguage.googleapis.com",
        model: str = "gemini-2.5-flash",
        timeout_s: float = 60.0,
        retries: int = 3,
        concurrency: int = 8,
        temperature: float = 0.2,
        thinking_budget: int | None = 0,
        thinking_level: str | None = None,
        prices: dict[str, float] | None = None,
        backoff_s: float = 1.0,
    ) -> None:
        if not api_key:
            raise ValueError("the gemini backend needs an API key (api_key)")
        super().__init__(
            api_key=api_key,
            timeout_s=timeout_s,
            retries=retries,
            concurrency=concurrency,
            backoff_s=backoff_s,
            prices=prices,
        )
        self.client = client
        self.base_url = base_url.rstrip("/")
        self.model = model.removeprefix("models/")
        self.temperature = float(temperature)
        self.thinking_budget = thinking_budget
        self.thinking_level = thinking_level

    @property
    def url(self) -> str:
        return f"{self.base_url}/v1beta/models/{self.model}:generateContent"

    def thinking_config(self) -> dict[str, Any] | None:
        """``{"thinkingLevel": ...}`` for Gemini 3, ``{"thinkingBudget": ...}`` otherwise, or ``None``."""
        if is_gemini_3(self.model):
            return {"thinkingLevel": self.thinking_level} if self.thinking_level is not None else None
        return {"thinkingBudget": int(self.thinking_budget)} if self.thinking_budget is not None else None

    def request_body(self, request: EditRequest, prompt: str) -> dict[str, Any]:
        """The exact JSON body sent for ``request`` with ``prompt``."""
        config: dict[str, Any] = {
            "temperature": self.temperature,
            "responseMimeType": "application/json",
            "responseSchema": gemini_schema(answer_json_schema(request.horizon)),
        }
        thinking = self.thinking_config()
        if thinking is not None:
            config["thinkingConfig"] = thinking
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
            raise BackendError(f"{what}: no candidates; prompt blocked: {reason}{detail}")
        candidate = candidates[0] if isinstance(candidates[0], dict) else {}
        parts = (candidate.get("content") or {}).get("parts") or []
        text = "".join(str(p.get("text", "")) for p in parts if isinstance(p, dict) and not p.get("thought"))
        finish = candidate.get("finishReason")
        if not text.strip():
            raise BackendError(f"{what}: the candidate has no text (finishReason {finish or 'unknown'})")
        if finish not in (None, "STOP", "MAX_TOKENS", "FINISH_REASON_UNSPECIFIED"):
            raise BackendError(f"{what}: answer stopped with finishReason {finish}")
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


__all__ = ["GeminiBackend", "gemini_schema", "is_gemini_3"]
