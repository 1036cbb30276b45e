"""A run's intermediate policies (``checkpoints/policy-<updates>.bin``), evaluated on fixed routes.

>>> points = evaluate_checkpoints(run, art, "town-a", 20, every=50_000, workers=2,
...                               traffic=("normal", "challenging"))
>>> points[0]["RC"], points[0]["challenging"]["CR"]    # normal figures on top, challenging below

``<art>/checkpoints.json`` keeps every evaluated point with the settings it was made with, so a call
made again as the run grows evaluates only the new checkpoints. ``make learning`` (one run's check)
and ``make experiment`` (every run of a campaign, before its training folder can be lost) use it.
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from proto.files import write_atomic
from services.evaluate import eval_settings, evaluate_models, load_model
from services.metrics_table import EpisodeResult, cell_metrics

CURVE_METRICS = ("RC", "CR", "AS")
"""A checkpoint's figures per traffic kind (with ``arrived``, the share of routes completed)."""


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """A run's ``metrics.jsonl``: one dict per row the learner wrote."""
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


CHECKPOINT = re.compile(r"policy-(\d+)\.bin$")


def checkpoint_files(run: Path, every: int) -> list[tuple[int, Path]]:
    """``(updates, file)`` of the first checkpoint at or past each multiple of ``every`` updates."""
    found = sorted(
        (int(m.group(1)), p)
        for p in (run / "checkpoints").glob("policy-*.bin")
        if (m := CHECKPOINT.search(p.name))
    )
    chosen: list[tuple[int, Path]] = []
    target = every
    for updates, path in found:
        if updates >= target:
            chosen.append((updates, path))
            target = (updates // every + 1) * every
    return chosen


def env_steps_at(metrics: list[dict[str, Any]], updates: int) -> int:
    """The env steps the learner had ingested when it reached ``updates`` (first metrics row past it)."""
    for row in metrics:
        if row.get("updates", 0) >= updates:
            return int(row["env_steps"])
    return int(metrics[-1]["env_steps"]) if metrics else 0


def evaluate_checkpoints(
    run: Path,
    art: Path,
    map_name: str,
    episodes: int,
    every: int,
    workers: int,
    traffic: tuple[str, ...] = ("normal",),
) -> list[dict[str, Any]]:
    """Each chosen checkpoint's figures, reusing ``checkpoints.json`` where it applies.

    The normal-traffic figures sit at the top of a point (``RC``, ``CR``, ``AS``, ``arrived``); with
    challenging traffic in ``traffic`` too, its figures sit under ``point["challenging"]``."""
    if "normal" not in traffic or not set(traffic) <= {"normal", "challenging"}:
        raise ValueError(f"checkpoint traffic {traffic}: 'normal', optionally with 'challenging'")
    settings = eval_settings([map_name], episodes, None) | {"traffic": list(traffic)}
    cache_path = art / "checkpoints.json"
    cache = json.loads(cache_path.read_text()) if cache_path.is_file() else {}
    points = {p["updates"]: p for p in cache.get("points", [])} if cache.get("eval") == settings else {}
    metrics = read_metrics(art / "metrics.jsonl")
    base = load_model(art)
    todo = [(u, p) for u, p in checkpoint_files(run, every) if u not in points]
    for updates, path in todo:
        start = time.monotonic()
        model = replace(base, name=f"{base.name}@{updates}", weights=path.read_bytes())
        results = evaluate_models([model], [map_name], episodes, workers=workers, traffic_kinds=traffic)
        by_kind = {k: point_figures([r for r in results if r.traffic == k]) for k in traffic}
        points[updates] = {
            "updates": updates,
            "env_steps": env_steps_at(metrics, updates),
            **by_kind["normal"],
            **({"challenging": by_kind["challenging"]} if "challenging" in by_kind else {}),
            "wall_s": round(time.monotonic() - start, 1),
        }
        figures = by_kind["normal"]
        print(
            f"learning: checkpoint {updates} updates ({points[updates]['env_steps']} env steps): "
            f"RC {figures['RC']:.2f} CR {figures['CR']:.2f}",
            flush=True,
        )
        write_atomic(
            cache_path,
            json.dumps(
                {"eval": settings, "points": sorted(points.values(), key=lambda p: p["updates"])}, indent=2
            )
            + "\n",
        )
    return sorted(points.values(), key=lambda p: p["updates"])


def point_figures(results: list[EpisodeResult]) -> dict[str, Any]:
    """One traffic kind's figures of a policy: RC, CR, AS, the share of routes completed, the ends."""
    figures = cell_metrics(results)
    ends = _count(r.end_reason for r in results)
    return {
        **{m: figures[m] for m in CURVE_METRICS},
        "arrived": ends.get("arrived", 0) / len(results),
        "end_reasons": ends,
    }


def _count(values) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[str(v)] = out.get(str(v), 0) + 1
    return dict(sorted(out.items()))


def _figures(point: dict[str, Any], traffic: str) -> dict[str, Any]:
    """A point's figures of one traffic kind (normal ones on top, challenging ones under its key)."""
    return point if traffic == "normal" else point.get(traffic, {})


def checkpoint_curves(points: dict[str, list[list[dict[str, Any]]]], out: Path) -> Path:
    """RC and CR of each configuration's checkpoints against env steps, normal and challenging
    traffic: per configuration the mean over its runs at each checkpoint index (runs checkpoint at
    nearly the same env steps), one line per traffic kind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for colour, (config, runs) in enumerate(points.items()):
        depth = min(len(r) for r in runs)
        if depth == 0:
            continue
        steps = [float(np.mean([r[i]["env_steps"] for r in runs])) for i in range(depth)]
        for ax, metric in zip(axes, ("RC", "CR"), strict=True):
            for traffic, style in (("normal", "o-"), ("challenging", "s--")):
                series = [
                    [(r[i] if traffic == "normal" else r[i].get(traffic, {})) for r in runs]
                    for i in range(depth)
                ]
                if any(metric not in p for row in series for p in row):
                    continue
                ax.plot(
                    steps,
                    [float(np.mean([p[metric] for p in row])) for row in series],
                    style,
                    color=f"C{colour}",
                    label=f"{config}, {traffic} ({len(runs)} run(s))",
                )
    for ax, label in zip(axes, ("route completion (RC)", "crash rate (CR)"), strict=True):
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("checkpoints evaluated on fixed routes (deterministic policy)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
