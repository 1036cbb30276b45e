"""Editor backends: whatever turns an ``EditRequest`` into a ``VlmAnswer`` (a VLM, or a stand-in).

The loop, as the pipeline runs it::

    backend = make_backend("scripted")
    answer = await backend.edit(request)        # VlmAnswer, or raises BackendError
    t_edit = validate_answer(answer, request)   # (N, 2) world waypoints, or raises AnswerError

Every backend registers itself in one registry (:mod:`.registry`), and everything that lists
backends reads it: :func:`backend_names`, the settings' check of ``VILTA_EDITOR_BACKEND``,
:func:`make_backend` (from code), :func:`build_backend` (from the service's settings) and the backend
table in the README (:func:`backend_table`; ``tests/editor_service/test_backend_registry.py`` fails
when they differ).

**Adding a backend** takes a module here with a class and one decorator::

    @register_backend(settings=("VILTA_MY_URL",))     # the variables it reads, for the README
    class MyBackend:
        \"\"\"One line for the README's backend table.\"\"\"

        name = "mine"            # VILTA_EDITOR_BACKEND=mine, EditResponse.backend
        can_generate = True      # serves mode "generate" (the w/o-VLE ablation)

        @classmethod             # optional: without it the service builds MyBackend()
        def from_settings(cls, settings: EditorSettings, client: httpx.AsyncClient) -> MyBackend: ...

        async def edit(self, request: EditRequest) -> VlmAnswer: ...

then its module name in ``registry.BUILTIN`` (or an import of it anywhere before the registry is
read), and the README table the test prints.
"""

from editor_service.backends.registry import (
    BackendError,
    BackendSpec,
    EditorBackend,
    backend_names,
    backend_spec,
    backend_table,
    build_backend,
    make_backend,
    register_backend,
)

__all__ = [
    "BackendError",
    "BackendSpec",
    "EditorBackend",
    "backend_names",
    "backend_spec",
    "backend_table",
    "build_backend",
    "make_backend",
    "register_backend",
]
