"""Turn a model's text into a :class:`VlmAnswer`, forgiving the usual sloppiness.

Accepted: a bare JSON object; one inside a ```json fence; prose before or after the object (the first
outermost balanced ``{...}`` that parses is used); a wrapper such as the paper's sample
``{"response": {...}}``; bare ``NaN``/``nan``/``Infinity`` tokens. What is NOT forgiven here is left
to :func:`editor_service.answer.validate_answer` (waypoint counts, non-finite numbers, geometry).

>>> parse_answer('Sure! ```json\\n{"response": {"risk_level": "High", ...}}\\n```')
VlmAnswer(risk_level='High', ...)
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from typing import Any

from pydantic import ValidationError

from editor_service.answer import ANSWER_FIELDS, AnswerError, VlmAnswer

_FENCE = re.compile(r"```(?:json|JSON)?\s*\n?(.*?)```", re.DOTALL)
_BARE_NUMBER_WORDS = {
    "nan": "NaN",
    "NaN": "NaN",
    "inf": "Infinity",
    "Infinity": "Infinity",
    "infinity": "Infinity",
}
_WRAPPERS = ("response", "answer", "result", "output", "data")


def _objects(text: str) -> Iterator[str]:
    """Every outermost balanced ``{...}`` substring, left to right (braces inside strings ignored).

    Bare non-finite words outside strings are rewritten to the tokens ``json`` accepts.
    """
    depth = 0
    start = -1
    in_string = False
    escaped = False
    out: list[str] = []
    i = 0
    while i < len(text):
        ch = text[i]
        if depth > 0 and not in_string and (ch.isalpha()):
            j = i
            while j < len(text) and text[j].isalpha():
                j += 1
            word = text[i:j]
            out.append(_BARE_NUMBER_WORDS.get(word, word))
            i = j
            continue
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"' and depth > 0:
            in_string = True
        elif ch == "{":
            if depth == 0:
                start = i
                out = []
            depth += 1
        elif ch == "}" and depth > 0:
            depth -= 1
            if depth == 0:
                out.append(ch)
                yield "".join(out)
                start = -1
                i += 1
                continue
        if start >= 0:
            out.append(ch)
        i += 1


def _first_object(text: str) -> dict[str, Any]:
    candidates = [m.group(1) for m in _FENCE.finditer(text)] + [text]
    for candidate in candidates:
        for snippet in _objects(candidate):
            try:
                value = json.loads(snippet)
            except json.JSONDecodeError:
                continue
            if isinstance(value, dict):
                return value
    preview = text.strip()[:120]
    raise AnswerError(f"the answer contains no JSON object (starts with {preview!r})")


def _unwrap(obj: dict[str, Any]) -> dict[str, Any]:
    """``{"response": {...}}`` and the like -> the inner object (only when the outer lacks waypoints)."""
    for _ in range(3):
        if "waypoints" in obj:
            return obj
        inner = next((obj[k] for k in _WRAPPERS if isinstance(obj.get(k), dict)), None)
        if inner is None and len(obj) == 1:
            only = next(iter(obj.values()))
            inner = only if isinstance(only, dict) else None
        if inner is None:
            return obj
        obj = inner
    return obj


def parse_answer(text: str) -> VlmAnswer:
    """The answer in ``text``, or :class:`AnswerError` saying why there is none."""
    if not text or not text.strip():
        raise AnswerError("the answer is empty")
    obj = _unwrap(_first_object(text))
    missing = [name for name in ANSWER_FIELDS if name not in obj]
    if missing:
        raise AnswerError(f"the answer's JSON object lacks the fields {missing} (has {sorted(obj)[:10]})")
    try:
        return VlmAnswer.model_validate(obj)
    except ValidationError as err:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in err.errors()[:5])
        raise AnswerError(f"the answer's fields are malformed: {problems}") from None


__all__ = ["parse_answer"]
