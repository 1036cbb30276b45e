"""``make vlm-check``: one recorded scene through the configured editor backend, before a long training.

    make vlm-check BACKEND=openai                      # the VILTA_* / key settings of docs/vlm.md
    python -m services.vlm_check --scene runs/<id>/edits.jsonl --out check.png

It reads the editor's own settings (``EditorSettings.load``: the environment over the project's
``.env``, as ``make train`` reads them), sends the scene (``services/vlm_check_scene.json``, a
town-a encounter; or the first request of an edit log, or any ``EditRequest`` JSON) through the
same pipeline the editor serves, prints the edit's status, maneuver, latency, tokens and cost, and
writes its overlay picture. The exit status says whether training with this backend makes sense:

    0  edited: the VLM answered and its answer passed validation and post-processing
    1  fallback: the VLM is unreachable, refused, or answered badly (the reason is printed)
    2  the settings or the scene are wrong (a missing key, an unknown backend, an unreadable file)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from pathlib import Path

import httpx
from pydantic import ValidationError

from editor_service.backends import build_backend
from editor_service.backends._http import make_usage
from editor_service.overlay import overlay_png
from editor_service.pipeline import EditOutcome, run_edit
from editor_service.settings import EditorSettings
from proto.edit import EditRequest
from services.up.compose import ComposeError, parse_env_file

ENV_FILE = Path(__file__).resolve().parent.parent / ".env"
"""The project's ``.env``, read as ``make train`` reads it (``--env-file`` names another)."""
SCENE = Path(__file__).resolve().parent / "vlm_check_scene.json"
"""The recorded scene: town-a, an oncoming car at an intersection (``u_turn``), with its BEV image."""


def load_scene(path: Path) -> EditRequest:
    """An ``EditRequest`` from a JSON file, or from the first line of an edit log (``edits.jsonl``)."""
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".jsonl":
        first = next((line for line in text.splitlines() if line.strip()), None)
        if first is None:
            raise ValueError(f"{path}: the edit log is empty")
        data = json.loads(first).get("request")
    else:
        data = json.loads(text)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: no EditRequest in it (a JSON object, or an edit log's 'request')")
    return EditRequest.model_validate(data)


async def check(settings: EditorSettings, request: EditRequest) -> EditOutcome:
    """The scene through the configured backend and the editor's pipeline, as the service serves it."""
    async with httpx.AsyncClient(timeout=settings.vlm_timeout_s) as client:
        backend = build_backend(settings, client)
        return await run_edit(request, backend)


def report(settings: EditorSettings, request: EditRequest, outcome: EditOutcome) -> list[str]:
    """What the check prints: status (and reason), maneuver, latency, tokens and cost."""
    response = outcome.response
    lines = [
        f"backend   {response.backend}"
        + (f" ({settings.vlm_model})" if settings.backend in ("gemini", "openai") else ""),
        f"status    {response.status}" + (f": {response.reason}" if response.reason else ""),
        f"maneuver  {request.maneuver} ({request.relative_mode}; answered {response.risk_category or '-'}, "
        f"risk {response.risk_level or '-'})",
        "latency   " + ", ".join(f"{name} {ms:.0f} ms" for name, ms in response.timings_ms.items()),
    ]
    usage = response.usage
    if usage is None:
        lines.append("tokens    - (none reported: no VLM call, or none that was answered)")
        return lines
    lines.append(
        f"tokens    prompt {usage.prompt_tokens}, completion {usage.completion_tokens}, "
        f"total {usage.total_tokens}"
    )
    if settings.prices:
        lines.append(f"cost      ${usage.cost_usd:.6f} (VILTA_PRICE_* per million tokens)")
    else:
        from services.experiment import EXAMPLE_PRICES  # here: it imports torch, which a check needs not

        estimate = make_usage(usage.prompt_tokens, usage.completion_tokens, None, EXAMPLE_PRICES).cost_usd
        lines.append(
            f"cost      ${estimate:.6f} at gemini-2.5-flash's prices (no VILTA_PRICE_* set; a local "
            "server costs its hardware)"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.vlm_check", description=__doc__.split("\n")[0])
    parser.add_argument("--scene", type=Path, default=SCENE, help="an EditRequest JSON or an edits.jsonl")
    parser.add_argument("--out", type=Path, default=Path("vlm-check.png"), help="the overlay picture")
    parser.add_argument("--backend", help="overrides BACKEND (make train's) and VILTA_EDITOR_BACKEND")
    parser.add_argument("--env-file", type=Path, default=ENV_FILE, help="settings the environment lacks")
    args = parser.parse_args(argv)
    try:
        if args.env_file.is_file():  # as `make train` does: the environment wins over the file
            os.environ.update(
                {k: v for k, v in parse_env_file(args.env_file, os.environ).items() if k not in os.environ}
            )
        # The backend `make train` would use: BACKEND (the compose file hands it to the editor as
        # VILTA_EDITOR_BACKEND), else VILTA_EDITOR_BACKEND, as for an editor started by hand.
        backend = args.backend or os.environ.get("BACKEND", "").strip()
        if backend:
            os.environ["VILTA_EDITOR_BACKEND"] = backend
        settings = EditorSettings.load()
        request = load_scene(args.scene)
        outcome = asyncio.run(check(settings, request))
    except (ValueError, OSError, ValidationError, ComposeError) as err:  # ValidationError is a ValueError too
        print(f"vlm-check: {err}", file=sys.stderr)
        return 2
    for line in report(settings, request, outcome):
        print(line)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(overlay_png(request, outcome))
    print(f"overlay   {args.out} (T_base cyan, T_edit red, T_B green, T_curve yellow, T_final pink)")
    if outcome.response.status != "edited":
        print(f"vlm-check: FAILED: {outcome.response.reason}", file=sys.stderr)
        return 1
    print("vlm-check: OK: the backend answers this scene with a usable edit")
    return 0


if __name__ == "__main__":
    sys.exit(main())
