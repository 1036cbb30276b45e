"""Look at edits: run challenging episodes and write, per edit, the request, the response and an
overlay picture in the paper's figure "Trajectory visualization and empirical analysis" style.

    python -m services.inspect --map town-a --seed 3 --out edits/

Overlay colours: ``T_base`` cyan, ``T_edit`` red, ``T_B`` green, ``T_curve`` yellow, ``T_final`` pink,
on the VLM's view of the scene (ego white, risky car yellow, others blue). The ego is driven by the
scripted route follower; the editor runs in this process (serial wiring).

With ``--k 2`` (``make inspect K=2``) the episodes have joint encounters: each further risky agent
(R2 orange, R3 red; :data:`actors.bev.COLOR_CO_RISKY`) is drawn with its original path (``T_base``,
cyan) and its edited one (``T_final``, in the agent's own colour, :data:`proto.palette.AGENT_COLOURS`;
its ``T_base`` where the answer has no entry for it),
and the caption names the joint maneuver and each agent's status.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

import cv2
import gymnasium
import numpy as np
from tqdm import tqdm

import actors  # noqa: F401  (registers the env)
from actors.bev import Box, TownRaster, vlm_view
from actors.driver import RouteFollower
from actors.town.layout import MAPS
from actors.town.world import layout_of
from editor_service.backends import make_backend
from editor_service.overlay import COLOURS
from editor_service.pipeline import EditOutcome
from proto.edit import MAX_CO_AGENTS, EditRequest, Trajectory
from proto.logs import setup_logging
from proto.palette import AGENT_COLOURS
from services.serial import LocalEditSource


def _xy(trajectory: Trajectory | None) -> np.ndarray | None:
    if trajectory is None:
        return None
    return trajectory.xy()


def overlay(raster: TownRaster, request: EditRequest, outcome: EditOutcome) -> np.ndarray:
    """The scene of ``request`` with every stage of the edit drawn on it (BGR)."""
    ego = Box(request.ego.x, request.ego.y, request.ego.heading, request.ego.length, request.ego.width)
    risky = Box(
        request.risky.x, request.risky.y, request.risky.heading, request.risky.length, request.risky.width
    )
    others = [Box(v.x, v.y, v.heading, v.length, v.width) for v in request.nearby]
    paths = [(_xy(request.t_base), COLOURS["t_base"])]
    if outcome.t_edit is not None:
        paths.append((outcome.t_edit, COLOURS["t_edit"]))
    if outcome.stages is not None:
        paths.append((outcome.stages.t_b, COLOURS["t_b"]))
        paths.append((outcome.stages.t_curve, COLOURS["t_curve"]))
    paths.append((_xy(outcome.response.t_final), COLOURS["t_final"]))
    entries = {e.agent_id: e for e in outcome.response.co_agents}
    co_risky, statuses = [], [outcome.response.status]
    for co in request.co_agents:
        entry = entries.get(co.agent_id)
        co_risky.append(
            (co.agent_id, Box(co.state.x, co.state.y, co.state.heading, co.state.length, co.state.width))
        )
        paths.append((_xy(co.t_base), COLOURS["t_base"]))
        edited = _xy(entry.t_final if entry is not None else co.t_base)
        paths.append((edited, AGENT_COLOURS[co.agent_id].bgr))  # the colour its car is filled with
        statuses.append(entry.status if entry is not None else "no answer")
    image = vlm_view(
        raster, ego, others, risky, np.array(request.ego_route), paths, half_extent_m=40.0, co_risky=co_risky
    )
    caption = f"{request.joint_maneuver} | {'+'.join(statuses)} | {outcome.response.backend}"
    cv2.putText(image, caption, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def main(argv: list[str] | None = None) -> int:
    setup_logging()  # the editor backends' diagnostics
    parser = argparse.ArgumentParser(prog="python -m services.inspect", description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="town-a", choices=sorted(MAPS))
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--out", default="edits")
    parser.add_argument("--episodes", type=int, default=3, help="challenging episodes to run")
    parser.add_argument("--backend", default="scripted", help="scripted | resample")
    parser.add_argument("--mode", default="edit", choices=["edit", "generate"])
    parser.add_argument("--steps", type=int, default=400, help="policy steps per episode at most")
    parser.add_argument(
        "--k", type=int, default=1, help="risky agents per encounter (joint encounters for k > 1)"
    )
    args = parser.parse_args(argv)
    try:
        backend = make_backend(args.backend)
    except ValueError as err:
        parser.error(str(err))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    raster = TownRaster(layout_of(args.map), scale=0.25)
    written: list[dict] = []
    lock = threading.Lock()

    def record(request: EditRequest, outcome: EditOutcome) -> None:
        with lock:
            stem = out / f"{len(written):03d}-{request.joint_maneuver}"
            stem.with_suffix(".request.json").write_text(request.model_dump_json(indent=1))
            stem.with_suffix(".response.json").write_text(outcome.response.model_dump_json(indent=1))
            cv2.imwrite(str(stem.with_suffix(".png")), overlay(raster, request, outcome))
            written.append(
                {
                    "file": stem.name,
                    "maneuver": request.joint_maneuver,
                    "status": outcome.response.status,
                    "co_agents": [
                        {"agent_id": e.agent_id, "status": e.status, "reason": e.reason}
                        for e in outcome.response.co_agents
                    ],
                    "reason": outcome.response.reason,
                }
            )

    if not 1 <= args.k <= 1 + MAX_CO_AGENTS:
        parser.error(f"--k must be an integer from 1 to {1 + MAX_CO_AGENTS}")
    config = {"map": args.map, "edit_mode": args.mode, "max_risky_agents": args.k}
    env = gymnasium.make("vilta/Town-v0", config=config)
    world = env.unwrapped
    rng = np.random.default_rng(args.seed)
    with LocalEditSource(backend, on_outcome=record) as source:
        world.edit_source = source
        for episode in tqdm(range(args.episodes), desc="episodes", unit="ep"):
            env.reset(seed=args.seed + episode, options={"episode": world.random_episode(rng, "challenging")})
            driver = RouteFollower(world)
            for _ in range(args.steps):
                _, _, terminated, truncated, _ = env.step(driver.action())
                if terminated or truncated:
                    break
    env.close()
    (out / "index.json").write_text(json.dumps(written, indent=1))
    for row in written:
        print(f"{row['file']}: {row['status']}" + (f" ({row['reason']})" if row["reason"] else ""))
    print(f"wrote {len(written)} edits to {out}/", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
