"""The one registry of editor backends: every backend registers itself here, and everything that
lists backends reads it (the settings' check, :func:`make_backend`, :func:`build_backend`, the
README's table).

The project's own backends (:data:`BUILTIN`) are imported the first time the registry is read, not
when this module is: importing the settings (or this module) loads no backend, httpx or scipy, and a
backend registered later (a plug-in module of its own) is accepted the same way::

    @register_backend(settings=("VILTA_MY_URL",))
    class MyBackend: ...

    EditorSettings(VILTA_EDITOR_BACKEND="mine")      # checked against the registry when validated
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, runtime_checkable

from editor_service.answer import VlmAnswer
from proto.edit import EditRequest, TokenUsage

if TYPE_CHECKING:
    import httpx

    from editor_service.settings import EditorSettings


@runtime_checkable
class EditorBackend(Protocol):
    """Edits (or, if ``can_generate``, generates) the risky agent's future for one request."""

    name: str
    """Reported in ``EditResponse.backend``."""
    can_generate: bool
    """Whether it serves mode ``generate`` (the w/o-VLE ablation)."""

    async def edit(self, request: EditRequest) -> VlmAnswer: ...


class BackendError(Exception):
    """A backend that cannot serve a request says so with this (the message becomes the fallback reason).

    ``usage`` holds the tokens of a call that was billed though it gave no answer (a truncated,
    blocked or refused reply), so that they reach the cost accounting.
    """

    def __init__(self, message: str, *, usage: TokenUsage | None = None) -> None:
        super().__init__(message)
        self.usage = usage


@dataclass(frozen=True)
class BackendSpec:
    """One registered backend."""

    name: str
    """``VILTA_EDITOR_BACKEND`` value and ``EditResponse.backend`` (the class's ``name``)."""
    cls: type
    summary: str
    """The first line of the class docstring, in Markdown (the README table's description)."""
    can_generate: bool
    settings: tuple[str, ...]
    """The environment variables it reads besides ``VILTA_EDITOR_BACKEND``."""

    def build(self, settings: EditorSettings, client: httpx.AsyncClient) -> EditorBackend:
        """The backend as the service configures it: ``cls.from_settings`` when defined, else ``cls()``."""
        from_settings = getattr(self.cls, "from_settings", None)
        return from_settings(settings, client) if from_settings is not None else self.cls()


_REGISTRY: dict[str, BackendSpec] = {}
B = TypeVar("B", bound=type)


def register_backend(*, settings: tuple[str, ...] = ()) -> Callable[[B], B]:
    """Class decorator: adds the backend to the registry under its ``name`` (see the module docstring)."""

    def add(cls: B) -> B:
        name = getattr(cls, "name", None)
        if not isinstance(name, str) or not name:
            raise TypeError(f"{cls.__qualname__} needs a class attribute 'name' to be registered")
        if name in _REGISTRY:
            raise ValueError(f"backend {name!r} is registered twice ({_REGISTRY[name].cls.__qualname__})")
        summary = (inspect.getdoc(cls) or "").strip().splitlines()
        if not summary or not hasattr(cls, "can_generate"):
            raise TypeError(f"{cls.__qualname__} needs a docstring and a class attribute 'can_generate'")
        first = summary[0].replace("``", "`")  # reST literals -> Markdown
        _REGISTRY[name] = BackendSpec(name, cls, first, bool(cls.can_generate), tuple(settings))
        return cls

    return add


BUILTIN = ("gemini", "openai_compat", "replay", "resample", "scripted")
"""The project's backend modules under ``editor_service.backends``, imported on the registry's first read."""


def load_builtin_backends() -> None:
    """Import :data:`BUILTIN` (each registers itself); once, on the first read of the registry."""
    for module in BUILTIN:
        importlib.import_module(f"editor_service.backends.{module}")


def backend_names() -> tuple[str, ...]:
    """The registered backends' names, sorted: what ``VILTA_EDITOR_BACKEND`` may be."""
    load_builtin_backends()
    return tuple(sorted(_REGISTRY))


def backend_spec(name: str) -> BackendSpec:
    """The registered backend ``name``; ``ValueError`` names the allowed ones."""
    load_builtin_backends()
    spec = _REGISTRY.get(name)
    if spec is None:
        allowed = ", ".join(repr(n) for n in backend_names())
        raise ValueError(f"unknown editor backend {name!r}; allowed: {allowed}")
    return spec


def make_backend(name: str, **options: Any) -> EditorBackend:
    """The backend called ``name`` built with ``options``; ``ValueError`` names what is allowed."""
    cls = backend_spec(name).cls
    signature = inspect.signature(cls)
    try:
        signature.bind(**options)
    except TypeError as err:
        allowed = ", ".join(signature.parameters) or "none"
        raise ValueError(
            f"backend {name!r} does not take options {sorted(options)}: {err} (its options: {allowed})"
        ) from None
    return cls(**options)


def build_backend(settings: EditorSettings, client: httpx.AsyncClient) -> EditorBackend:
    """The backend ``settings.backend`` configured from the settings (a missing key or log, or a
    setting the model does not take, is a ``ValueError`` naming it: a clear start-up error)."""
    return backend_spec(settings.backend).build(settings, client)


def backend_table() -> str:
    """The README's backend table, from the registry (Markdown, one row per backend, by name)."""
    rows = [
        "| backend | what it is | mode `generate` | settings |",
        "|---|---|---|---|",
    ]
    for spec in (_REGISTRY[name] for name in backend_names()):
        reads = ", ".join(f"`{variable}`" for variable in spec.settings) or "—"
        rows.append(f"| `{spec.name}` | {spec.summary} | {'yes' if spec.can_generate else 'no'} | {reads} |")
    return "\n".join(rows)
