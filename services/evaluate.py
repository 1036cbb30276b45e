"""``make eval RUN=runs/<id>[,runs/<id2>...] MAPS=town-a,town-b,town-c EPISODES=10``: the paper's table.

Every model meets the same episodes: per map and index, one (start, destination, traffic seed) drawn
from ``default_rng([EVAL_SEED, crc32(map), index])``, driven once in normal and once in challenging
traffic (the kind is the only difference). The policy is deterministic (tanh of the mean); the
challenging episodes use the configured editor backend in this process (``VILTA_EDITOR_BACKEND``,
scripted by default; ``replay`` repeats a recorded log), and the env waits for each edit as in
training, so a deterministic backend gives the same numbers twice. Episodes run in parallel
processes. Output: the table printed and written as ``results.md``, ``results.csv`` (one row per
episode) and ``results.json``; ``VIDEO=1`` records the first episode of each cell as mp4.

``RUN=follower`` evaluates the env's scripted route follower on the same episodes instead of a
trained policy (row ``route-follower``): the yardstick a trained policy should beat.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
import zlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from actors.env import episode_metrics
from actors.episodes import random_episode
from actors.town.layout import MAPS
from proto.episode import EpisodeSpec
from proto.files import write_atomic
from proto.logs import setup_logging
from proto.observation import OBSERVATION_DEFAULTS
from proto.policy import PolicySpec, decode_weights
from proto.runconfig import load_run_config
from proto.source import source_commit
from services.metrics_table import DEFINITIONS, TOTAL_DEFINITION, EpisodeResult, markdown, table

EVAL_SEED = 20260101
"""Fixes the evaluation routes; never used in training (the scheduler draws from ``[SEED, k]``)."""
TRAFFIC = ("normal", "challenging")
EVAL_ENV: dict[str, Any] = {"offroute_max_m": 0.0}
"""Env settings of every evaluation episode. VLM-RL ends a *training* episode 3 m off the lane centre
("off-track", its ``not env.eval``) but lets an evaluation episode go on until it crashes, leaves the
road, arrives or times out; so do we (``offroute_max_m`` 0 = never)."""


FOLLOWER = "follower"
"""The ``RUN`` name of the scripted route follower (:class:`actors.driver.RouteFollower`, braking for
its leader at 22 km/h): no weights, the same episodes, traffic and adversary as every model."""
FOLLOWER_MODEL = "route-follower"
"""Its row label in the tables."""


@dataclass(frozen=True)
class Model:
    """A trained run, ready to evaluate (or the scripted route follower: ``spec`` None)."""

    name: str
    """The model's row label: the run's named configuration, else its folder name."""
    run: str
    """The run folder (one training seed)."""
    weights: bytes
    spec: PolicySpec | None
    """The policy's; None = the scripted route follower drives (:data:`FOLLOWER`)."""
    env: dict[str, Any] = field(default_factory=dict)
    """The run's env overrides that shape the observation (the rest of the env is the same for all)."""


def load_model(run_dir: str | Path) -> Model:
    """The final policy of a run, or the route follower for ``follower``; a clear error when the run
    has no policy or its files disagree."""
    if str(run_dir) == FOLLOWER:
        return Model(name=FOLLOWER_MODEL, run=FOLLOWER, weights=b"", spec=None)
    run = Path(run_dir)
    if not run.is_dir():
        raise ValueError(
            f"run {run} does not exist (RUN= takes folders under runs/, comma-separated, or "
            f"{FOLLOWER} for the scripted route follower)"
        )
    weights_path = run / "policy.bin"
    if not weights_path.is_file():
        raise ValueError(
            f"run {run} has no checkpoint ({weights_path} is missing): train it first, "
            f"or resume it with `make train RESUME={run}` so that it finishes"
        )
    weights = weights_path.read_bytes()
    header, _ = decode_weights(weights)
    config_path = run / "config.json"
    config = json.loads(config_path.read_text()) if config_path.is_file() else {}
    obs = config.get("obs", header.spec.obs_type)
    if obs != header.spec.obs_type:
        raise ValueError(
            f"run {run}: config.json says obs {obs!r} but the checkpoint's policy takes "
            f"{header.spec.obs_type!r}"
        )
    # The learner's config.json names the configuration in its settings (CONFIG=<name>) and in
    # run_config; a top-level "config" (older or hand-made runs) is read too. Without one, the run's
    # folder name labels the row (and seeds of one config would not be pooled).
    settings = config.get("settings") or {}
    run_config = config.get("run_config") or {}
    config_name = config.get("config") or settings.get("config") or ""
    if not config_name and run_config.get("name") not in (None, "", "default"):
        config_name = run_config["name"]
    name = Path(config_name).stem if config_name else (config.get("name") or run.name)
    trained_env = dict(config.get("env") or load_run_config(config_name).env)
    # Only what shapes the observation follows the run: every model meets the same traffic, reward
    # and adversary (a w/o-PP model is evaluated against post-processed edits like the others).
    env = {k: v for k, v in trained_env.items() if k in OBSERVATION_DEFAULTS}
    return Model(name=str(name), run=str(run), weights=weights, spec=header.spec, env=env)


def eval_episodes(map_name: str, count: int) -> list[EpisodeSpec]:
    """The fixed normal episodes of a map (the challenging ones are the same with another kind)."""
    if map_name not in MAPS:
        raise ValueError(f"unknown map {map_name!r}; known: {', '.join(MAPS)}")
    salt = zlib.crc32(map_name.encode())
    return [
        random_episode(
            map_name,
            np.random.default_rng([EVAL_SEED, salt, i]),
            "normal",
            episode_id=f"eval-{map_name}-{i}",
        )
        for i in range(count)
    ]


@dataclass(frozen=True)
class EpisodeTask:
    model: Model
    spec: EpisodeSpec
    index: int
    video: Path | None = None
    env: dict[str, Any] = field(default_factory=dict)
    """Env overrides of the evaluation itself, the same for every model (e.g. ``duration``)."""


def _edit_source():
    """The configured editor backend, run in this process (the same pipeline as the service)."""
    from editor_service.app import build_backend
    from editor_service.settings import EditorSettings
    from services.serial import LocalEditSource

    settings = EditorSettings.load()
    if settings.backend in ("scripted", "resample"):
        from editor_service.backends import make_backend

        return LocalEditSource(make_backend(settings.backend))
    import httpx

    return LocalEditSource(build_backend(settings, httpx.AsyncClient(timeout=settings.vlm_timeout_s)))


def run_episode(task: EpisodeTask) -> EpisodeResult:
    """Drive one episode with the model's deterministic policy, or the route follower (in a worker
    process)."""
    import gymnasium
    import torch

    import actors  # noqa: F401 - registers the env
    from actors.driver import RouteFollower
    from proto.policy import PolicyRunner

    torch.set_num_threads(1)
    model, spec = task.model, task.spec
    obs_type = model.spec.obs_type if model.spec is not None else "vector"  # the follower reads the world
    config = {**EVAL_ENV, **task.env, **model.env, "obs": obs_type, "map": spec.map}
    env = gymnasium.make("vilta/Town-v0", config=config, disable_env_checker=True)
    source = _edit_source() if spec.kind == "challenging" else None
    env.unwrapped.edit_source = source
    env.unwrapped.actor_id = "eval"
    if model.spec is None:
        driver = RouteFollower(env.unwrapped)

        def act(obs: Any) -> np.ndarray:
            return driver.action()
    else:
        policy = PolicyRunner(model.spec)
        policy.load(model.weights)

        def act(obs: Any) -> np.ndarray:
            batch = {
                k: v[None] for k, v in (obs.items() if isinstance(obs, dict) else {"vector": obs}.items())
            }
            return policy.act(batch, deterministic=True)[0]

    writer = None
    try:
        obs, info = env.reset(seed=spec.traffic_seed, options={"episode": spec})
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(act(obs))
            done = terminated or truncated
            if task.video is not None:
                writer = _video_frame(writer, task.video, env.unwrapped.render())
    finally:
        if writer is not None:
            writer.release()
        if source is not None:
            source.close()
        env.close()
    statuses = [e["status"] for e in info["adversary_events"]]
    return EpisodeResult(
        model=model.name,
        seed_run=model.run,
        map=spec.map,
        traffic=spec.kind,
        index=task.index,
        **episode_metrics(info),
        edits_edited=statuses.count("edited"),
        edits_fallback=statuses.count("fallback"),
    )


def _video_frame(writer, path: Path, frame_rgb: np.ndarray):
    import cv2

    if writer is None:
        path.parent.mkdir(parents=True, exist_ok=True)
        h, w = frame_rgb.shape[:2]
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 5, (w, h))
    writer.write(cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR))
    return writer


def tasks_for(
    models: list[Model],
    maps: list[str],
    episodes: int,
    video_dir: Path | None,
    env: dict[str, Any] | None = None,
    traffic_kinds: tuple[str, ...] = TRAFFIC,
) -> list[EpisodeTask]:
    tasks = []
    for map_name in maps:
        for i, spec in enumerate(eval_episodes(map_name, episodes)):
            for traffic in traffic_kinds:
                episode = spec.model_copy(
                    update={"kind": traffic, "episode_id": f"{spec.episode_id}-{traffic}"}
                )
                for model in models:
                    video = None
                    if video_dir is not None and i == 0:
                        video = video_dir / f"{model.name}-{Path(model.run).name}-{map_name}-{traffic}.mp4"
                    tasks.append(EpisodeTask(model, episode, i, video, dict(env or {})))
    return tasks


def evaluate(runs: list[str], maps: list[str], episodes: int, **options: Any) -> list[EpisodeResult]:
    """Evaluate every run on the same episodes; every input is checked before any episode runs.
    ``options`` are :func:`evaluate_models`' (workers, video_dir, progress, env, traffic_kinds)."""
    return evaluate_models([load_model(run) for run in runs], maps, episodes, **options)


def evaluate_models(
    models: list[Model],
    maps: list[str],
    episodes: int,
    *,
    workers: int = 2,
    video_dir: Path | None = None,
    progress: bool = True,
    env: dict[str, Any] | None = None,
    traffic_kinds: tuple[str, ...] = TRAFFIC,
) -> list[EpisodeResult]:
    """Evaluate loaded models (runs, or a run's intermediate checkpoints) on the same episodes."""
    if episodes < 1:
        raise ValueError(f"EPISODES must be >= 1, not {episodes}")
    unknown = [m for m in maps if m not in MAPS]
    if unknown or not maps:
        raise ValueError(f"unknown map(s) {unknown or maps}; known: {', '.join(MAPS)}")
    bad = [t for t in traffic_kinds if t not in TRAFFIC]
    if bad or not traffic_kinds:
        raise ValueError(f"unknown traffic kind(s) {bad or list(traffic_kinds)}; known: {', '.join(TRAFFIC)}")
    tasks = tasks_for(models, maps, episodes, video_dir, env, traffic_kinds)
    from tqdm import tqdm

    if workers <= 1:
        results = [run_episode(t) for t in tqdm(tasks, desc="eval", unit="ep", disable=not progress)]
    else:
        with ProcessPoolExecutor(workers) as pool:
            results = list(
                tqdm(
                    pool.map(run_episode, tasks),
                    total=len(tasks),
                    desc="eval",
                    unit="ep",
                    disable=not progress,
                )
            )
    return results


def write_results(results: list[EpisodeResult], out: Path, meta: dict[str, Any]) -> str:
    """results.md, results.csv, results.json in ``out``; returns the markdown."""
    out.mkdir(parents=True, exist_ok=True)
    rows = table(results)
    text = markdown(rows)
    (out / "results.md").write_text(f"# Evaluation\n\n{meta.get('summary', '')}\n\n{text}")
    with (out / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(asdict(results[0])))
        writer.writeheader()
        writer.writerows(asdict(r) for r in results)
    write_atomic(  # whole or absent: a restarted runner reads it to decide what is evaluated
        out / "results.json",
        json.dumps(
            {
                "meta": meta,
                "definitions": DEFINITIONS | {"Total": TOTAL_DEFINITION},
                "table": [asdict(r) for r in rows],
                "episodes": [asdict(r) for r in results],
            },
            indent=2,
        )
        + "\n",
    )
    return text


def eval_settings(maps: list[str], episodes: int, duration_s: float | None) -> dict[str, Any]:
    """What an evaluation depends on besides the policy (``results.json``'s ``meta.eval``): two
    evaluations of one policy with equal settings give the same episodes."""
    from editor_service.settings import EditorSettings

    return {
        "maps": list(maps),
        "episodes": episodes,
        "duration_s": duration_s,
        "eval_seed": EVAL_SEED,
        "env": EVAL_ENV,
        "editor_backend": EditorSettings.load().backend,
    }


def read_results(path: Path) -> tuple[list[EpisodeResult], dict[str, Any]]:
    """The episodes and meta of a ``results.json`` that :func:`write_results` wrote."""
    data = json.loads(Path(path).read_text())
    return [EpisodeResult(**row) for row in data["episodes"]], data.get("meta") or {}


def main(argv: list[str] | None = None) -> int:
    setup_logging()  # diagnostics (env, editor backends) as one-line log records, as the services log
    parser = argparse.ArgumentParser(prog="python -m services.evaluate", description=__doc__.split("\n")[0])
    parser.add_argument(
        "--run",
        required=True,
        help=f"run folders, comma-separated (several = training seeds); {FOLLOWER}: the route follower",
    )
    parser.add_argument("--maps", default="town-a,town-b,town-c")
    parser.add_argument("--episodes", type=int, default=10, help="per map and traffic kind")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--video", action="store_true", help="record the first episode of each cell (mp4)")
    parser.add_argument("--out", default=None, help="default: <first run>/eval (runs/follower/eval)")
    parser.add_argument("--duration", type=float, default=None, help="episode time limit [s] (env: 120)")
    args = parser.parse_args(argv)
    runs = [r for r in args.run.split(",") if r]
    maps = [m for m in args.maps.split(",") if m]
    first = Path("runs") / FOLLOWER if runs[0] == FOLLOWER else Path(runs[0])
    out = Path(args.out or first / "eval")
    start = time.monotonic()
    try:
        results = evaluate(
            runs,
            maps,
            args.episodes,
            workers=args.workers,
            video_dir=out / "videos" if args.video else None,
            env={"duration": args.duration} if args.duration else None,
        )
    except ValueError as err:
        print(f"make eval: {err}", file=sys.stderr)
        return 2
    wall = time.monotonic() - start
    meta = {
        "runs": runs,
        "commit": source_commit(),
        "eval": eval_settings(maps, args.episodes, args.duration),
        "wall_s": round(wall, 1),
        "summary": f"{len(results)} episodes in {wall:.0f} s, deterministic policy, fixed routes (EVAL_SEED)",
    }
    print(write_results(results, out, meta))
    print(f"written: {out}/results.md, results.csv, results.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
