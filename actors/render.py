"""Pictures of the world for people.

    python -m actors.render --map town-a --seed 0 --out town-a.png
    python -m actors.render --map town-a --seed 0 --video out.mp4 --steps 300

The picture shows the map (drivable grey, lane marks magenta), the ego (white), the other cars
(blue) and the ego's route (green). The video drives the ego with the scripted route follower.
"""

from __future__ import annotations

import argparse
import sys

import cv2
import gymnasium
import numpy as np
from tqdm import tqdm

import actors  # noqa: F401  (registers the env)
from actors.driver import RouteFollower
from actors.town.layout import MAPS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m actors.render", description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="town-a", choices=sorted(MAPS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="PNG of the map, the cars and the route")
    parser.add_argument("--video", help="MP4 of an episode driven by the route follower")
    parser.add_argument("--steps", type=int, default=300, help="policy steps in the video")
    parser.add_argument("--vehicles", type=int, default=20)
    args = parser.parse_args(argv)
    if not args.out and not args.video:
        parser.error("give --out FILE.png and/or --video FILE.mp4")
    env = gymnasium.make("vilta/Town-v0", config={"map": args.map, "vehicles_count": args.vehicles})
    env.reset(seed=args.seed)
    world = env.unwrapped
    if args.out:
        frame = world.render()
        if not cv2.imwrite(args.out, frame[:, :, ::-1]):
            print(f"could not write {args.out}", file=sys.stderr)
            return 1
        print(f"wrote {args.out} ({frame.shape[1]}x{frame.shape[0]} px, {world.raster.scale} m/px)")
    if args.video:
        driver = RouteFollower(world)
        frame = world.render()
        fps = world.config["policy_frequency"]
        writer = cv2.VideoWriter(
            args.video, cv2.VideoWriter_fourcc(*"mp4v"), fps, (frame.shape[1], frame.shape[0])
        )
        if not writer.isOpened():
            print(f"could not open {args.video} for writing", file=sys.stderr)
            return 1
        info: dict = {}
        for _ in tqdm(range(args.steps), desc="recording", unit="step"):
            _, _, terminated, truncated, info = env.step(driver.action())
            writer.write(np.ascontiguousarray(world.render()[:, :, ::-1]))
            if terminated or truncated:
                break
        writer.release()
        print(
            f"wrote {args.video}: end={info.get('end_reason')} "
            f"route_completion={info.get('route_completion', 0):.2f}"
        )
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
