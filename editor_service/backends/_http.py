"""What the HTTP VLM backends share: the retrying POST, error reading, redaction and the edit loop.

Retry policy: 429, 500, 503, 504, timeouts and connection errors are retried up to ``retries`` times
with exponential backoff and full jitter, or after the server's own delay when it gives one
(``Retry-After`` / ``retry-after-ms`` headers, or a ``google.rpc.RetryInfo`` ``retryDelay`` such as
``"3s"`` in the error body). Every other status fails at once with a :class:`BackendError` that names
the status and the server's message. No message or log ever contains the API key.

The edit loop (:meth:`HttpVlmBackend.edit`): prompt -> model -> :func:`parse_answer` ->
:func:`answer_problems` (:func:`validate_answer` per agent); on a bad answer ONE repair call follows
with :func:`repair_prompt` appended.
A reply that is no answer at all (cut off at the token limit, blocked, refused) is a
:class:`BackendError` naming the reason, with no repair call (it would be cut off or blocked again);
its tokens are billed, so they are recorded like those of an answer (:meth:`HttpVlmBackend.usage_for`).

A joint encounter (``request.co_agents``) asks for the joint schema and repairs per agent: the repair
call names every agent whose trajectory is unusable, and the answer returned takes each agent's
usable trajectory from the repair, else from the first answer (:func:`merge_answers`); an agent
usable in neither is left for the pipeline to fall back alone. Only an exchange in which no agent has
a usable trajectory is a :class:`BackendError`.
"""

from __future__ import annotations

import asyncio
import email.utils
import logging
import random
import time
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal, Self, TypedDict

import httpx

from editor_service.answer import AnswerError, VlmAnswer, answer_problems, merge_answers
from editor_service.backends.registry import BackendError
from editor_service.parse import parse_answer
from editor_service.prompt import build_prompt, repair_prompt
from proto.edit import EditRequest, TokenUsage

if TYPE_CHECKING:
    from editor_service.settings import EditorSettings

log = logging.getLogger(__name__)

RETRYABLE_STATUS = frozenset({429, 500, 503, 504})
MAX_DELAY_S = 60.0
"""[s] no single wait is longer than this, whatever the server asks."""


def redact(text: str, secret: str | None) -> str:
    """``text`` with ``secret`` replaced by ``***`` (no-op without a secret)."""
    return text.replace(secret, "***") if secret else text


def _parse_duration(value: Any) -> float | None:
    """``"3s"``, ``"1.5s"``, ``3`` or ``{"seconds": 3, "nanos": ...}`` -> seconds."""
    try:
        if isinstance(value, int | float):
            return float(value)
        if isinstance(value, str):
            return float(value.strip().removesuffix("s"))
        if isinstance(value, dict):
            return float(value.get("seconds", 0)) + float(value.get("nanos", 0)) / 1e9
    except ValueError:
        return None
    return None


def server_retry_delay(response: httpx.Response, body: Any) -> float | None:
    """The delay the server asks for, in seconds, or ``None``."""
    ms = response.headers.get("retry-after-ms")
    if ms:
        try:
            return float(ms) / 1e3
        except ValueError:
            pass
    after = response.headers.get("retry-after")
    if after:
        try:
            return max(0.0, float(after))
        except ValueError:
            try:
                when = email.utils.parsedate_to_datetime(after)
                return max(0.0, when.timestamp() - time.time())
            except (TypeError, ValueError):
                pass
    error = body.get("error") if isinstance(body, dict) else None
    details = error.get("details") if isinstance(error, dict) else None
    if isinstance(details, list):
        for detail in details:
            if isinstance(detail, dict) and "retryDelay" in detail:
                delay = _parse_duration(detail["retryDelay"])
                if delay is not None:
                    return max(0.0, delay)
    return None


def error_message(body: Any, fallback: str) -> str:
    """``error.message`` (with ``error.status`` / ``error.type``) from a Gemini or OpenAI error body, or
    ``message`` (with ``type``) from a flat ``{"object": "error", ...}`` one (vLLM before 0.10)."""
    error = body.get("error") if isinstance(body, dict) else None
    if isinstance(error, str):
        return error
    if error is None and isinstance(body, dict) and body.get("object") == "error":
        error = body  # vLLM before 0.10 sends the error's fields flat
    if isinstance(error, dict):
        kind = error.get("status") or error.get("type") or error.get("code")
        message = str(error.get("message", "")).strip() or fallback
        return f"{kind}: {message}" if kind else message
    return fallback


async def post_json(
    client: httpx.AsyncClient,
    url: str,
    *,
    headers: dict[str, str],
    body: dict[str, Any],
    timeout_s: float,
    retries: int,
    backoff_s: float,
    secret: str | None,
    what: str,
    on_retry: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """POST ``body`` and return the JSON reply, retrying transient failures (see the module docstring)."""
    last = "no attempt made"
    for attempt in range(retries + 1):
        delay: float | None = None
        try:
            response = await client.post(url, json=body, headers=headers, timeout=timeout_s)
        except httpx.TimeoutException:
            last = f"{what}: no answer within {timeout_s:g} s"
        except httpx.TransportError as err:
            last = redact(f"{what}: connection failed: {type(err).__name__}: {err}", secret)
        else:
            try:
                reply: Any = response.json()
            except ValueError:
                reply = None
            if response.status_code == 200:
                if not isinstance(reply, dict):
                    preview = redact(response.text[:200], secret)
                    raise BackendError(f"{what}: HTTP 200 with a body that is not a JSON object: {preview!r}")
                return reply
            message = redact(error_message(reply, response.text[:300] or response.reason_phrase), secret)
            last = f"{what}: HTTP {response.status_code}: {message}"
            if response.status_code not in RETRYABLE_STATUS:
                raise BackendError(last)
            delay = server_retry_delay(response, reply)
        if attempt == retries:
            break
        if delay is None:
            delay = random.uniform(0.0, backoff_s * 2**attempt)  # full jitter
        else:
            delay += random.uniform(0.0, 0.1 * backoff_s)
        delay = min(delay, MAX_DELAY_S)
        log.warning("%s; retry %d/%d in %.2f s", last, attempt + 1, retries, delay)
        if on_retry is not None:
            on_retry()
        await asyncio.sleep(delay)
    raise BackendError(f"{last} (gave up after {retries + 1} attempts)")


def make_usage(
    prompt: int, completion: int, total: int | None, prices: dict[str, float] | None
) -> TokenUsage:
    """Token counts with the cost estimated from ``prices`` (USD per million input/output tokens)."""
    prices = prices or {}
    cost = (
        prompt * float(prices.get("input_per_mtok", 0.0))
        + completion * float(prices.get("output_per_mtok", 0.0))
    ) / 1e6
    return TokenUsage(
        prompt_tokens=max(0, prompt),
        completion_tokens=max(0, completion),
        total_tokens=max(0, total if total is not None else prompt + completion),
        cost_usd=max(0.0, cost),
    )


Temperature = float | Literal["auto", "omit"]
"""A number to send, ``"omit"`` to leave it to the server, or ``"auto"``: the model family's default
(see :meth:`HttpVlmBackend.resolve_temperature`)."""
DEFAULT_TEMPERATURE = 0.2
"""Sent where a model takes any temperature: low, for consistent geometry between requests."""


def add_usage(a: TokenUsage | None, b: TokenUsage | None) -> TokenUsage | None:
    if a is None or b is None:
        return a or b
    return TokenUsage(
        prompt_tokens=a.prompt_tokens + b.prompt_tokens,
        completion_tokens=a.completion_tokens + b.completion_tokens,
        total_tokens=a.total_tokens + b.total_tokens,
        cost_usd=a.cost_usd + b.cost_usd,
    )


class HttpOptions(TypedDict, total=False):
    """The options every HTTP VLM backend takes besides its own (a backend's ``**options``)."""

    timeout_s: float
    """[s] per upstream call."""
    retries: int
    """Retries of a transient failure (see the module docstring)."""
    concurrency: int
    """Upstream calls in flight at most."""
    backoff_s: float
    """[s] the base of the exponential backoff."""
    prices: dict[str, float] | None
    """USD per million tokens, ``input_per_mtok`` / ``output_per_mtok``, for ``usage.cost_usd``."""


class HttpVlmBackend(ABC):
    """A VLM behind an HTTP API: concurrency limit, repair loop and usage bookkeeping.

    After each :meth:`edit`, ``usage`` (= ``last_usage``) holds the tokens of that edit (both calls
    when a repair happened); :meth:`usage_for` gives them by request id, which is safe when edits
    run concurrently.
    """

    name: str = "http"
    can_generate: bool = True
    """Every HTTP VLM also writes a trajectory without ``T_base`` (mode ``generate``)."""
    _USAGE_KEEP = 1024
    client: httpx.AsyncClient
    url: str
    """Set by each backend: where :meth:`_post` sends its calls."""

    def __init__(
        self,
        client: httpx.AsyncClient,
        *,
        api_key: str | None,
        base_url: str,
        model: str,
        timeout_s: float = 60.0,
        retries: int = 3,
        concurrency: int = 8,
        backoff_s: float = 1.0,
        prices: dict[str, float] | None = None,
    ) -> None:
        if concurrency < 1:
            raise ValueError(f"concurrency must be at least 1, got {concurrency}")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.client = client
        self.base_url = base_url.rstrip("/")
        self.model = model
        self._api_key = api_key or None
        self._retries_since_read = 0
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.backoff_s = float(backoff_s)
        self.prices = dict(prices) if prices else None
        self._semaphore = asyncio.Semaphore(concurrency)
        self.usage: TokenUsage | None = None
        self.last_usage: TokenUsage | None = None
        self._usage_by_request: OrderedDict[str, TokenUsage] = OrderedDict()

    @classmethod
    def from_settings(cls, settings: EditorSettings, client: httpx.AsyncClient) -> Self:
        """The backend as the service configures it: the options every HTTP VLM backend takes from
        the settings, and its own (:meth:`own_settings`)."""
        return cls(
            client,
            timeout_s=settings.vlm_timeout_s,
            retries=settings.vlm_retries,
            concurrency=settings.vlm_concurrency,
            prices=settings.prices,
            model=settings.vlm_model,
            temperature=settings.vlm_temperature,
            **cls.own_settings(settings),
        )

    @staticmethod
    @abstractmethod
    def own_settings(settings: EditorSettings) -> dict[str, Any]:
        """This backend's own constructor arguments from the settings (its key and URL among them),
        or ``ValueError`` when one it needs is missing."""

    @staticmethod
    def resolve_temperature(value: Temperature, *, takes_any: bool) -> float | None:
        """The temperature to send (``None``: leave it out) for ``value``; ``"auto"`` is
        :data:`DEFAULT_TEMPERATURE` where the model ``takes_any`` value, else left out."""
        if value == "auto":
            return DEFAULT_TEMPERATURE if takes_any else None
        if value == "omit":
            return None
        if isinstance(value, str):
            raise ValueError(f"temperature must be a number, 'auto' or 'omit', got {value!r}")
        if not 0.0 <= float(value) <= 2.0:
            raise ValueError(f"temperature must be within [0, 2], got {value}")
        return float(value)

    def __repr__(self) -> str:  # never show the key
        return f"{type(self).__name__}(model={getattr(self, 'model', '?')!r})"

    @abstractmethod
    def headers(self) -> dict[str, str]:
        """The HTTP headers of an upstream call (its credentials included)."""

    @abstractmethod
    async def _complete(self, request: EditRequest, prompt: str) -> tuple[str, TokenUsage | None]:
        """One upstream call: the answer text and its usage, or :class:`BackendError` (carrying the
        usage when the reply was billed, e.g. cut off at the token limit or blocked)."""

    async def _call(self, request: EditRequest, prompt: str) -> tuple[str, TokenUsage | None]:
        async with self._semaphore:
            try:
                return await self._complete(request, prompt)
            except BackendError as err:
                raise BackendError(redact(str(err), self._api_key), usage=err.usage) from None

    def _record(self, request: EditRequest, usage: TokenUsage | None) -> None:
        self.usage = self.last_usage = usage
        if usage is not None:
            self._usage_by_request[request.request_id] = usage
            while len(self._usage_by_request) > self._USAGE_KEEP:
                self._usage_by_request.popitem(last=False)

    async def _post(self, body: dict[str, Any], what: str) -> dict[str, Any]:
        """:func:`post_json` to this backend's ``url`` with its headers, limits and secret."""
        return await post_json(
            self.client,
            self.url,
            headers=self.headers(),
            body=body,
            timeout_s=self.timeout_s,
            retries=self.retries,
            backoff_s=self.backoff_s,
            secret=self._api_key,
            what=what,
            on_retry=self.count_retry,
        )

    def count_retry(self) -> None:
        self._retries_since_read += 1

    def take_retries(self) -> int:
        """Upstream retries since the last call (for the service's retry counter)."""
        count, self._retries_since_read = self._retries_since_read, 0
        return count

    def usage_for(self, request_id: str) -> TokenUsage | None:
        """The usage of the latest edit of ``request_id`` (removed once read)."""
        return self._usage_by_request.pop(request_id, None)

    async def edit(self, request: EditRequest) -> VlmAnswer:
        """Prompt -> model -> parse and validate; one repair call on a bad answer (the module docstring)."""
        prompt = build_prompt(request)
        try:
            text, usage = await self._call(request, prompt)
        except BackendError as err:
            self._record(request, err.usage)
            raise
        first, first_error = _judged(text, request)
        if first is not None and not first_error:
            self._record(request, usage)
            return first
        log.info("answer for %s rejected (%s); asking for a repair", request.request_id, first_error)
        try:
            text2, usage2 = await self._call(request, prompt + "\n\n" + repair_prompt(text, first_error))
        except BackendError as err:
            self._record(request, add_usage(usage, err.usage))
            kept = merge_answers(first, None, request)  # a joint answer's usable agents survive
            if kept is None:
                raise
            return kept
        self._record(request, add_usage(usage, usage2))
        second, second_error = _judged(text2, request)
        merged = merge_answers(first, second, request)
        if merged is None:
            raise BackendError(
                f"invalid answer after one repair attempt: {second_error} (first answer: {first_error})"
            )
        return merged


def _judged(text: str, request: EditRequest) -> tuple[VlmAnswer | None, str]:
    """The answer in ``text`` (``None``: none could be read) and what is wrong with it ('' if nothing)."""
    try:
        answer = parse_answer(text)
    except AnswerError as err:
        return None, str(err)
    return answer, "; ".join(answer_problems(answer, request).values())
