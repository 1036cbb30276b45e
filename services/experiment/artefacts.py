"""A run's committed artefacts: collected from its training folder, evaluated, digested (edits, cost)."""

from __future__ import annotations

import itertools
import json
import math
import os
import platform
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from learner.config import cpu_model
from proto.source import source_commit
from services.evaluate import evaluate, read_results, write_results
from services.experiment.plan import ARTEFACTS, KEPT_IF_WRITTEN, PlannedRun
from services.metrics_table import (
    EpisodeResult,
)

CHARS_PER_TOKEN = 4.0
"""Text tokens are estimated as characters / 4, Google's rule of thumb for Gemini models
(ai.google.dev/gemini-api/docs/tokens); number-heavy JSON may take more tokens than that."""


GEMINI_IMAGE_TOKENS = 258
"""Gemini 2.x bills an image with both sides <= 384 px as 258 tokens, a larger one as 258 per
768 x 768 tile (ai.google.dev/gemini-api/docs/tokens)."""


EXAMPLE_PRICES = {"input_per_mtok": 0.30, "output_per_mtok": 2.50}
"""[USD per million tokens] used when no ``VILTA_PRICE_*`` is set: gemini-2.5-flash's published
standard paid tier, as docs/editor.md quotes it (the editor has no built-in price table)."""


NO_VLM_BACKENDS = frozenset({"resample"})
"""Editor backends that never ask a VLM (CAT's resampler): their edits have no VLM cost to estimate.
The offline ``scripted`` backend stands where the paper's VLM answers, so its edits are estimated."""


def hardware() -> str:
    import torch

    gpu = f"CUDA {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "no GPU"
    return (
        f"{os.cpu_count()} cores ({cpu_model()}, {platform.machine()}), {gpu}, "
        f"torch {torch.__version__}, python {platform.python_version()}, {platform.system()}"
    )


def edit_log_digest(log: Path) -> dict[str, Any]:
    """Counts and tokens of a run's edit log (``edits.jsonl``; each line holds the request sent).

    Recorded tokens are what a VLM backend reported (0 for the offline ones). Estimated tokens are
    what the paper's Gemini would have been sent and answered for the same requests: the prompt the
    editor builds for each recorded request (``editor_service.prompt.build_prompt``) at
    ``CHARS_PER_TOKEN``, the BEV image at ``GEMINI_IMAGE_TOKENS`` per 768-px tile, and the recorded
    answer's JSON (the same shape a VLM writes) as the completion. Thinking tokens are none: the
    Gemini backend asks for a thinking budget of 0. Repair prompts after a bad answer are not counted.
    """
    from editor_service.prompt import build_prompt
    from proto.edit import EditRequest

    digest: dict[str, Any] = {
        "edits": 0,
        "by_status": {},
        "by_backend": {},
        "recorded_prompt_tokens": 0,
        "recorded_completion_tokens": 0,
        "recorded_total_tokens": 0,
        "recorded_cost_usd": 0.0,
        "estimated_prompt_tokens": 0,
        "estimated_completion_tokens": 0,
    }
    if not log.is_file():
        return digest
    with log.open() as f:
        for line in f:
            if not line.strip():
                continue
            row = json.loads(line)
            response = row.get("response") or {}
            digest["edits"] += 1
            for key, value in (
                ("by_status", response.get("status")),
                ("by_backend", response.get("backend")),
            ):
                digest[key][str(value)] = digest[key].get(str(value), 0) + 1
            usage = response.get("usage") or {}
            for key in ("prompt_tokens", "completion_tokens", "total_tokens"):
                digest[f"recorded_{key}"] += int(usage.get(key, 0))
            digest["recorded_cost_usd"] += float(usage.get("cost_usd", 0.0))
            request = EditRequest.model_validate(row["request"])
            tiles = math.ceil(request.bev.width_px / 768) * math.ceil(request.bev.height_px / 768)
            image = GEMINI_IMAGE_TOKENS * (
                1 if max(request.bev.width_px, request.bev.height_px) <= 384 else tiles
            )
            digest["estimated_prompt_tokens"] += image + round(len(build_prompt(request)) / CHARS_PER_TOKEN)
            if row.get("answer") is not None:
                digest["estimated_completion_tokens"] += round(
                    len(json.dumps(row["answer"])) / CHARS_PER_TOKEN
                )
    return digest


def prices() -> tuple[dict[str, float], str]:
    """The configured VLM prices, else ``EXAMPLE_PRICES``; and where they came from."""
    from editor_service.settings import EditorSettings

    configured = EditorSettings().prices
    if configured:
        return configured, "VILTA_PRICE_INPUT_PER_MTOK / VILTA_PRICE_OUTPUT_PER_MTOK"
    return dict(EXAMPLE_PRICES), "gemini-2.5-flash standard paid tier (docs/editor.md), no VILTA_PRICE_* set"


def estimated_cost_usd(digest: dict[str, Any], price: dict[str, float]) -> float:
    return (
        digest["estimated_prompt_tokens"] * price["input_per_mtok"]
        + digest["estimated_completion_tokens"] * price["output_per_mtok"]
    ) / 1e6


def collect(work: Path, art: Path, run: PlannedRun, train_maps: str) -> None:
    """Copy a finished training's small files into its artefact folder, with its usage and origin."""
    art.mkdir(parents=True, exist_ok=True)
    for name in ARTEFACTS:
        shutil.copy2(work / name, art / name)
    for name in KEPT_IF_WRITTEN:
        if (work / name).is_file():
            shutil.copy2(work / name, art / name)
    (art / "usage.json").write_text(json.dumps(edit_log_digest(work / "edits.jsonl"), indent=2) + "\n")
    config = json.loads((work / "config.json").read_text())
    run_config = config.get("run_config") or {}
    from editor_service.settings import EditorSettings

    provenance = {
        "config": run.config,
        "seed": run.seed,
        "hardware": hardware(),
        "device": json.loads((work / "summary.json").read_text()).get("device"),
        "editor_backend": "none (ratio 0)"
        if (json.loads((work / "summary.json").read_text()).get("schedule") or {}).get("ratio") == 0
        else os.environ.get("VILTA_EDITOR_BACKEND")
        or (run_config.get("editor") or {}).get("backend")
        or EditorSettings().backend,
        "train_maps": train_maps,
        # The commit the learner recorded when it started (the one that trained), else today's.
        "commit": config.get("commit") or source_commit(),
        "collected": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    (art / "provenance.json").write_text(json.dumps(provenance, indent=2) + "\n")


def evaluated(art: Path, settings: dict[str, Any]) -> bool:
    results = art / "eval" / "results.json"
    return results.is_file() and read_results(results)[1].get("eval") == settings


def evaluate_run(art: Path, settings: dict[str, Any], workers: int) -> None:
    """``make eval RUN=<art>`` with the experiment's settings, written to ``<art>/eval/``."""
    start = time.monotonic()
    env = {"duration": settings["duration_s"]} if settings["duration_s"] else None
    results = evaluate([str(art)], settings["maps"], settings["episodes"], workers=workers, env=env)
    wall = time.monotonic() - start
    meta = {
        "eval": settings,
        "wall_s": round(wall, 1),
        "hardware": hardware(),
        "summary": f"{len(results)} episodes in {wall:.0f} s, deterministic policy, fixed routes",
    }
    write_results(results, art / "eval", meta)


def load_artefacts(art: Path, run: PlannedRun) -> list[EpisodeResult]:
    """A run's evaluated episodes, labelled by its run name (not the path it was evaluated under)."""
    episodes, _ = read_results(art / "eval" / "results.json")
    return [replace(e, seed_run=run.name) for e in episodes]


RESTART_GAP_S = 300.0
"""A pause between two metrics rows longer than this is a stop and a resume, not training (rows come
every few seconds)."""


def training_wall(summary: dict[str, Any], metrics: list[dict[str, Any]]) -> tuple[float, int]:
    """The wall time a run trained for, and in how many segments. A segment ends where the env steps
    go back (a resume restarts from the checkpoint) or where the metrics rows pause for more than
    :data:`RESTART_GAP_S` (a stopped process tree). A run in one segment reports its summary's
    ``wall_s``, start-up included; a run in several reports the sum of the spans between consecutive
    metrics rows within each segment, so what it spent stopped, and before each segment's first row,
    is not counted. Either way a pause is never training time, resumed or not. Rows without a
    ``time`` (none to measure a pause by) leave the summary's ``wall_s``."""
    summary_wall = float(summary.get("wall_s", summary.get("wall_time_s", 0.0)))  # the older summaries' key
    if any("time" not in row for row in metrics):
        return summary_wall, 1
    total, segments = 0.0, 1
    for before, after in itertools.pairwise(metrics):
        span = after["time"] - before["time"]
        if after["env_steps"] < before["env_steps"] or span > RESTART_GAP_S:
            segments += 1
        else:
            total += span
    return (summary_wall, 1) if segments == 1 else (total, segments)
