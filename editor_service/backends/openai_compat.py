"""``openai``: any OpenAI-compatible chat server (vLLM, Ollama, LM Studio, OpenAI) via ``/chat/completions``.

The BEV PNG goes as a ``data:`` URL ``image_url`` content part, then the prompt text; the answer is
constrained with ``response_format`` ``json_schema`` (strict) from :func:`answer_json_schema` (with
a ``co_agents`` array for a joint encounter). The key, when set, travels only in the
``Authorization: Bearer`` header.

**Temperature**: 0.2 by default (Ollama's OpenAI endpoint otherwise uses 1.0). OpenAI's reasoning
models (the o-series, the gpt-5 family but ``gpt-5-chat``) reject any value but 1, so it is left out
for them by default, and another value is refused at start-up, unless ``reasoning_effort`` is
``none`` (gpt-5.1 and later then take sampling settings). ``"omit"`` leaves it out anywhere.
**Reasoning effort** (``reasoning_effort``) is sent only when set: one of ``none``, ``minimal``,
``low``, ``medium``, ``high``, ``xhigh`` (which of them a model takes is the model's).

**Replies that are no answer** are a :class:`BackendError` naming the reason, carrying the billed
usage: ``finish_reason`` ``length`` (cut off at the token limit; reasoning tokens count against it),
``content_filter``, ``tool_calls`` / ``function_call``, and a ``message.refusal``. Any other finish
reason with content is an answer (compatible servers name a natural stop differently, e.g. TGI's
``eos_token``). ``usage.completion_tokens`` already includes
``completion_tokens_details.reasoning_tokens``.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Any, Unpack

import httpx

from editor_service.answer import answer_json_schema
from editor_service.backends._http import HttpOptions, HttpVlmBackend, Temperature, make_usage
from editor_service.backends.registry import BackendError, register_backend
from proto.edit import EditRequest, TokenUsage

if TYPE_CHECKING:
    from editor_service.settings import EditorSettings

REASONING_EFFORTS = ("none", "minimal", "low", "medium", "high", "xhigh")
"""The API's ``reasoning_effort`` values."""
_REASONING_MODEL = re.compile(r"^(o\d|gpt-5(?!.*-chat))")
"""OpenAI's reasoning models by name (``o1``, ``o3-mini``, ``o4-mini``, ``gpt-5``, ``gpt-5.1``, not
``gpt-5-chat-latest``); a ``provider/`` prefix is ignored."""
_NOT_AN_ANSWER = {
    "length": "the answer was cut off at the token limit (reasoning tokens count against it)",
    "content_filter": "the answer was withheld by the content filter",
    "tool_calls": "the model called a tool instead of answering",
    "function_call": "the model called a function instead of answering",
}


def is_reasoning_model(model: str) -> bool:
    """Whether ``model`` is one of OpenAI's reasoning models (temperature 1 only)."""
    return bool(_REASONING_MODEL.match(model.rsplit("/", 1)[-1].lower()))


@register_backend(
    settings=(
        "VILTA_OPENAI_URL",
        "OPENAI_API_KEY",
        "VILTA_VLM_MODEL",
        "VILTA_VLM_REASONING_EFFORT",
        "VILTA_VLM_TEMPERATURE",
    )
)
class OpenAIBackend(HttpVlmBackend):
    """A vision chat model behind an OpenAI-compatible ``/v1/chat/completions`` (vLLM, Ollama, OpenAI)."""

    name = "openai"

    def __init__(
        self,
        client: httpx.AsyncClient,
        *,
        api_key: str | None = None,
        base_url: str = "http://localhost:8000/v1",
        model: str,
        temperature: Temperature = "auto",
        reasoning_effort: str | None = None,
        **options: Unpack[HttpOptions],
    ) -> None:
        super().__init__(client, api_key=api_key, base_url=base_url, model=model, **options)
        if reasoning_effort is not None and reasoning_effort not in REASONING_EFFORTS:
            raise ValueError(
                f"reasoning effort {reasoning_effort!r} is not one of the API's values: "
                f"{', '.join(REASONING_EFFORTS)}"
            )
        self.reasoning_effort = reasoning_effort
        """Sent as ``reasoning_effort`` when set."""
        reasoning = is_reasoning_model(model) and reasoning_effort != "none"
        self.temperature = self.resolve_temperature(temperature, takes_any=not reasoning)
        """Sent as ``temperature``; ``None``: left out (the server's default)."""
        if reasoning and self.temperature not in (None, 1.0):
            raise ValueError(
                f"{model} is an OpenAI reasoning model: it takes only temperature 1, got "
                f"{self.temperature:g} (leave VILTA_VLM_TEMPERATURE unset, or set it to 1 or 'omit')"
            )

    @staticmethod
    def own_settings(settings: EditorSettings) -> dict[str, Any]:
        key = settings.openai_api_key.get_secret_value() if settings.openai_api_key else None
        return {
            "api_key": key,
            "base_url": settings.openai_url,
            "reasoning_effort": settings.vlm_reasoning_effort,
        }

    def request_body(self, request: EditRequest, prompt: str) -> dict[str, Any]:
        """The exact JSON body sent for ``request`` with ``prompt``."""
        image_url = f"data:image/png;base64,{request.bev.png_base64}"
        body: dict[str, Any] = {
            "model": self.model,
            "messages": [
                {
                    "role": "user",
                    "content": [
                        {"type": "image_url", "image_url": {"url": image_url}},
                        {"type": "text", "text": prompt},
                    ],
                }
            ],
            "response_format": {
                "type": "json_schema",
                "json_schema": {
                    "name": "vilta_edit",
                    "schema": answer_json_schema(request.horizon, request.agent_ids[1:]),
                    "strict": True,
                },
            },
        }
        if self.temperature is not None:
            body["temperature"] = self.temperature
        if self.reasoning_effort is not None:
            body["reasoning_effort"] = self.reasoning_effort
        return body

    @property
    def url(self) -> str:
        return f"{self.base_url}/chat/completions"

    def headers(self) -> dict[str, str]:
        headers = {"content-type": "application/json"}
        if self._api_key:
            headers["authorization"] = f"Bearer {self._api_key}"
        return headers

    async def _complete(self, request: EditRequest, prompt: str) -> tuple[str, TokenUsage | None]:
        what = f"openai {self.model}"
        reply = await self._post(self.request_body(request, prompt), what)
        usage = self._usage(reply.get("usage"))
        choices = reply.get("choices") or []
        if not choices or not isinstance(choices[0], dict):
            raise BackendError(f"{what}: the reply has no choices", usage=usage)
        finish = choices[0].get("finish_reason")
        message = choices[0].get("message") or {}
        if message.get("refusal"):
            raise BackendError(
                f"{what}: the model refused: {message['refusal']} (finish_reason {finish})", usage=usage
            )
        if finish in _NOT_AN_ANSWER:
            raise BackendError(f"{what}: {_NOT_AN_ANSWER[finish]}: finish_reason {finish}", usage=usage)
        content = message.get("content")
        if isinstance(content, list):  # some servers return content parts
            content = "".join(str(p.get("text", "")) for p in content if isinstance(p, dict))
        if not content or not str(content).strip():
            raise BackendError(
                f"{what}: the reply has no content (finish_reason {finish or 'unknown'})", usage=usage
            )
        return str(content), usage

    def _usage(self, meta: Any) -> TokenUsage | None:
        if not isinstance(meta, dict):
            return None
        prompt = int(meta.get("prompt_tokens", 0) or 0)
        completion = int(meta.get("completion_tokens", 0) or 0)
        total = meta.get("total_tokens")
        return make_usage(prompt, completion, int(total) if total is not None else None, self.prices)


__all__ = ["REASONING_EFFORTS", "OpenAIBackend", "is_reasoning_model"]
