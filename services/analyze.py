"""Trajectory analysis (paper Sec. Empirical Analysis): Original vs Edited vs Generated.

    python -m services.analyze --n 100        # make analyze N=100

For N encounters of challenging episodes (scripted backend by default), compares
``T_base`` (Original), ``T_final`` in edit mode (Edited) and ``T_final`` in generate mode (Generated)
on the same scenes: the minimum distance to the ego's *realised* trajectory (the ego driven by the
route follower while the edited car drives), max |acceleration| and max |steering| (derived from
positions the same way for every kind), endpoint dispersion, and a 2-D PCA embedding of (length,
average speed, max curvature, endpoint). Writes ``summary.json`` and ``figure.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import gymnasium
import numpy as np
from tqdm import tqdm

import actors  # noqa: F401
from actors.driver import RouteFollower
from actors.town.layout import MAPS
from editor_service.backends import make_backend
from editor_service.pipeline import run_edit
from editor_service.postprocess import derive_kinematics
from proto.edit import EditRequest, EditResponse
from services.serial import LocalEditSource

KINDS = ("original", "edited", "generated")


class _BothModes(LocalEditSource):
    """Answers in edit mode and also records the generate-mode answer for the same scene."""

    def __init__(self, backend) -> None:
        super().__init__(backend)
        self.scenes: dict[str, dict[str, np.ndarray]] = {}

    async def _run(self, request: EditRequest) -> EditResponse:
        edited = await run_edit(request, self.backend)
        generated = await run_edit(request.model_copy(update={"mode": "generate"}), self.backend)
        xy = lambda t: np.stack([t.x, t.y], axis=1)  # noqa: E731
        self.scenes[request.request_id] = {
            "original": xy(request.t_base),
            "edited": xy(edited.response.t_final),
            "generated": xy(generated.response.t_final),
            "heading": np.array([request.risky.heading]),
            "status": np.array([edited.response.status == "edited", generated.response.status == "edited"]),
        }
        return edited.response


def features(xy: np.ndarray, fps: float, heading: float) -> dict[str, float]:
    k = derive_kinematics(xy, fps)
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    length = float(steps.sum())
    d_heading = np.abs(np.diff(np.unwrap(k["heading"])))
    curvature = float(np.max(d_heading / np.maximum(steps, 1e-3))) if len(steps) else 0.0
    c, s = np.cos(heading), np.sin(heading)
    rel = xy[-1] - xy[0]
    return {
        "length_m": length,
        "avg_speed_ms": length / ((len(xy) - 1) / fps),
        "max_curvature": curvature,
        "end_forward_m": float(c * rel[0] + s * rel[1]),
        "end_left_m": float(-s * rel[0] + c * rel[1]),
        "max_abs_acc": float(np.max(np.abs(k["acceleration"]))),
        "max_abs_steer": float(np.max(np.abs(k["steering"]))),
    }


def collect(
    n: int,
    map_name: str,
    seed: int,
    backend_name: str,
    horizon: int = 60,
    radius: float = 25.0,
    fusion: bool = True,
) -> list[dict]:
    env = gymnasium.make(
        "vilta/Town-v0",
        config={
            "map": map_name,
            "max_encounters": 1,
            "edit_horizon": horizon,
            "hazard_radius_m": radius,
            "postprocess_fusion": fusion,
        },
    )
    world = env.unwrapped
    fps = world.config["simulation_frequency"]
    horizon = world.config["edit_horizon"]
    rng = np.random.default_rng(seed)
    rows: list[dict] = []
    source = _BothModes(make_backend(backend_name))
    world.edit_source = source
    progress = tqdm(total=n, desc="encounters", unit="enc")
    episode = 0
    while len(rows) < n and episode < 20 * n:
        episode += 1
        env.reset(seed=seed + episode, options={"episode": world.random_episode(rng, "challenging")})
        # A driver that does not brake for others: the comparison is about the trajectories.
        driver = RouteFollower(world, keep_distance=False)
        ego_path: list[np.ndarray] | None = None
        for _ in range(600):
            before = len(world.adversary.events)
            _, _, terminated, truncated, info = env.step(driver.action())
            if ego_path is None and len(world.adversary.events) > before:
                # The step that triggered: frame 0 is the trigger frame, then this step's frames.
                frames = world.config["simulation_frequency"] // world.config["policy_frequency"]
                ego_path = [np.array(row[:2]) for row in list(world.history[0])[-(frames + 1) :]]
            elif ego_path is not None:
                ego_path.extend(np.array(row[:2]) for row in list(world.history[0])[-frames:])
            if ego_path is not None and (len(ego_path) >= horizon or terminated or truncated):
                break
            if terminated or truncated:
                break
        if ego_path is None or len(ego_path) < horizon:
            continue
        event = info["adversary_events"][0]
        scene = source.scenes[event["request_id"]]
        ego = np.array(ego_path[:horizon])
        row = {
            "maneuver": event["maneuver"],
            "status": event["status"],
            "ego_travel_m": float(np.linalg.norm(ego[-1] - ego[0])),
        }
        for kind in KINDS:
            xy = scene[kind]
            f = features(xy, fps, float(scene["heading"][0]))
            f["min_distance_m"] = float(np.min(np.linalg.norm(xy - ego, axis=1)))
            row[kind] = f
        rows.append(row)
        progress.update(1)
    progress.close()
    source.close()
    env.close()
    return rows


def summarise(rows: list[dict]) -> dict:
    summary: dict = {"encounters": len(rows), "maneuvers": {}}
    for row in rows:
        summary["maneuvers"][row["maneuver"]] = summary["maneuvers"].get(row["maneuver"], 0) + 1
    for kind in KINDS:
        values = {key: np.array([r[kind][key] for r in rows]) for key in rows[0][kind]}
        ends = np.stack([values["end_forward_m"], values["end_left_m"]], axis=1)
        summary[kind] = {
            "min_distance_m.median": float(np.median(values["min_distance_m"])),
            "min_distance_m.mean": float(np.mean(values["min_distance_m"])),
            "max_abs_acc.median": float(np.median(values["max_abs_acc"])),
            "max_abs_steer.median": float(np.median(values["max_abs_steer"])),
            "endpoint_dispersion_m": float(np.mean(np.linalg.norm(ends - ends.mean(axis=0), axis=1))),
        }
    o, e = summary["original"]["min_distance_m.median"], summary["edited"]["min_distance_m.median"]
    summary["edited_vs_original"] = {
        "median_min_distance_drop_m": o - e,
        "median_min_distance_ratio": e / o if o > 0 else None,
    }
    return summary


def embedding(rows: list[dict]) -> tuple[np.ndarray, list[str]]:
    keys = ("length_m", "avg_speed_ms", "max_curvature", "end_forward_m", "end_left_m")
    points, labels = [], []
    for row in rows:
        for kind in KINDS:
            points.append([row[kind][k] for k in keys])
            labels.append(kind)
    x = np.array(points)
    x = (x - x.mean(axis=0)) / np.maximum(x.std(axis=0), 1e-9)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    return x @ vt[:2].T, labels


def figure(rows: list[dict], summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    colours = {"original": "tab:cyan", "edited": "tab:red", "generated": "tab:green"}
    for ax, key, title in (
        (axes[0, 0], "min_distance_m", "min distance to the ego [m]"),
        (axes[0, 1], "max_abs_acc", "max |acceleration| [m/s²]"),
        (axes[1, 0], "max_abs_steer", "max |steering| [rad]"),
    ):
        ax.boxplot([[r[k][key] for r in rows] for k in KINDS], tick_labels=[k.title() for k in KINDS])
        ax.set_title(title)
    points, labels = embedding(rows)
    for kind in KINDS:
        mask = np.array(labels) == kind
        axes[1, 1].scatter(points[mask, 0], points[mask, 1], s=12, c=colours[kind], label=kind.title())
    axes[1, 1].set_title("2-D embedding (PCA of length, speed, curvature, endpoint)")
    axes[1, 1].legend()
    drop = summary["edited_vs_original"]["median_min_distance_drop_m"]
    fig.suptitle(
        f"{summary['encounters']} encounters; Edited's median min distance is {drop:.1f} m below Original's"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.analyze", description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100, help="encounters")
    parser.add_argument("--map", default="town-a", choices=sorted(MAPS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", default="scripted")
    parser.add_argument("--horizon", type=int, default=60, help="edit horizon N [frames] (the env's default)")
    parser.add_argument("--radius", type=float, default=25.0, help="hazard circle radius [m]")
    parser.add_argument("--no-fusion", action="store_true", help="switch the sigmoid fusion stage off")
    parser.add_argument("--out", default="reports/trajectory_analysis")
    args = parser.parse_args(argv)
    if args.n < 2:
        parser.error("--n must be at least 2")
    rows = collect(
        args.n, args.map, args.seed, args.backend, args.horizon, args.radius, fusion=not args.no_fusion
    )
    if len(rows) < 2:
        print("too few encounters happened; try another --seed", file=sys.stderr)
        return 1
    summary = summarise(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary | {"rows": rows}, indent=1))
    figure(rows, summary, out / "figure.png")
    for kind in KINDS:
        print(f"{kind:>10}: " + ", ".join(f"{k}={v:.2f}" for k, v in summary[kind].items()))
    print(f"wrote {out}/summary.json and figure.png", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
