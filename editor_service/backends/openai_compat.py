"""``openai``: any OpenAI-compatible chat server (vLLM, Ollama, LM Studio, OpenAI) via ``/chat/completions``.

The BEV PNG goes as a ``data:`` URL ``image_url`` content part, then the prompt text; the answer is
constrained with ``response_format`` ``json_schema`` (strict) from :func:`answer_json_schema`. The
temperature is always sent (Ollama's OpenAI endpoint otherwise defaults to 1.0). The key, when set,
travels only in the ``Authorization: Bearer`` header.
"""

from __future__ import annotations

from typing import Any

import httpx

from editor_service.answer import answer_json_schema
from editor_service.backends import BackendError
from editor_service.backends._http import HttpVlmBackend, make_usage
from proto.edit import EditRequest, TokenUsage


class OpenAIBackend(HttpVlmBackend):
    """A vision chat model behind an OpenAI-compatible ``/v1/chat/completions``."""

    name = "openai"
    can_generate = True

    def __init__(
        self,
        client: httpx.AsyncClient,
        *,
        model: str,
        base_url: str = "http://localhost:8000/v1",
        api_key: str | None = None,
        timeout_s: float = 60.0,
        retries: int = 3,
        concurrency: int = 8,
        temperature: float = 0.2,
        prices: dict[str, float] | None = None,
        backoff_s: float = 1.0,
    ) -> None:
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
        self.model = model
        self.temperature = float(temperature)

    @property
    def url(self) -> str:
        return f"{self.base_url}/chat/completions"

    def request_body(self, request: EditRequest, prompt: str) -> dict[str, Any]:
        """The exact JSON body sent for ``request`` with ``prompt``."""
        image_url = f"data:image/png;base64,{request.bev.png_base64}"
        return {
            "model": self.model,
            "temperature": self.temperature,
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
                    "schema": answer_json_schema(request.horizon),
                    "strict": True,
                },
            },
        }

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
            raise BackendError(f"{what}: the reply has no choices")
        message = choices[0].get("message") or {}
        content = message.get("content")
        if isinstance(content, list):  # some servers return content parts
            content = "".join(str(p.get("text", "")) for p in content if isinstance(p, dict))
        if not content or not str(content).strip():
            refusal = message.get("refusal")
            finish = choices[0].get("finish_reason")
            why = f"refusal: {refusal}" if refusal else f"finish_reason {finish or 'unknown'}"
            raise BackendError(f"{what}: the reply has no content ({why})")
        return str(content), usage

    def _usage(self, meta: Any) -> TokenUsage | None:
        if not isinstance(meta, dict):
            return None
        prompt = int(meta.get("prompt_tokens", 0) or 0)
        completion = int(meta.get("completion_tokens", 0) or 0)
        total = meta.get("total_tokens")
        return make_usage(prompt, completion, int(total) if total is not None else None, self.prices)


__all__ = ["OpenAIBackend"]
