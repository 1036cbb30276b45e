"""``make export RUN=runs/<id> FORMAT=sd``: every edited encounter of an edit log as a ScenarioNet
Scenario Description (SD), the format MetaDrive's ``ScenarioEnv``, CAT and ScenarioNet's tools read
(``FORMAT=xosc``: OpenSCENARIO 1.2 files, :func:`to_xosc`; docs/export.md).

    python -m services.export --run runs/<id>                  # -> runs/<id>/export/sd/
    python -m services.export --log edits.jsonl --out scenarios/ --map town-a

One scenario per line of the log whose status is ``edited`` (fallbacks are the rule-based future, not
the adversary's), a pickled dict that passes MetaDrive's ``ScenarioDescription.sanity_check``, with
ScenarioNet's ``dataset_summary.pkl`` and ``dataset_mapping.pkl`` beside them. ``T`` frames at the
request's ``fps``: the recorded past, the trigger frame (``metadata.current_time_index``), then the
horizon's future. World frame: x east, y north, metres; headings from +x counter-clockwise.

- ``tracks.ego`` (``metadata.sdc_id``): its recorded past, then its route driven at its trigger
  speed (the policy under test drives it: a plan, said so in the track's ``metadata.future``).
- ``tracks.risky`` (``metadata.adversary_id``): its recorded past, then the editor's ``T_final``.
- ``tracks.car-<k>``: every other car near the ego, valid from the trigger frame on (the log keeps
  their state at the trigger only), its future along its lane at its speed (``metadata.future``).
- ``map_features``: every lane of the town (``LANE_SURFACE_STREET``: centre ``polyline``, ``polygon``
  from its width, ``entry_lanes`` / ``exit_lanes``, speed limit).
- ``metadata``: the maneuver, relative mode, backend, status, risk level, the VLM's analysis, the
  source run and request, and ``T_base`` (the rule-based future the edit replaced).

The map is the run's town: the one whose lanes the logged cars are on (``--map`` names it).
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import sys
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from actors.town.layout import MAPS, TownLayout
from actors.town.world import layout_of
from proto.edit import EditRequest, EditResponse, Trajectory, VehicleState

DATASET = "vilta"
"""ScenarioNet's dataset name, in the file names ``sd_vilta_<version>_<scenario>.pkl``."""
VERSION = "v1"
"""This export's version, in the file names and in each scenario's ``version``."""
HEIGHT_M = 1.5
"""[m] a car's height (the town is flat and 2-D; SD tracks carry one)."""
LANE_STEP_M = 1.0
"""[m] spacing of a lane's polyline points."""
NEARBY_FUTURE = "its lane at its speed (not recorded)"
"""What a nearby car's future is: the log keeps its state at the trigger frame only."""
ON_LANE_M = 2.5
"""[m] how far from a lane's centre a car may be to count as on it (map inference)."""


# -- reading ----------------------------------------------------------------------------------------
def edited_encounters(log: Path) -> Iterator[tuple[EditRequest, EditResponse]]:
    """The ``(request, response)`` of every ``edited`` line of an edit log, in order."""
    with log.open(encoding="utf-8") as lines:
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
                response = EditResponse.model_validate(record["response"])
                if response.status != "edited":
                    continue
                yield EditRequest.model_validate(record["request"]), response
            except (ValueError, KeyError, TypeError) as err:
                raise ValueError(f"{log}:{number}: not an edit log line: {err}") from None


def infer_map(requests: list[EditRequest]) -> str:
    """The town whose lanes every logged car with a known lane is on, or ``ValueError`` saying why."""
    states = [s for r in requests for s in (r.ego, r.risky, *r.nearby) if s.lane is not None]
    if not states:
        raise ValueError("no logged car names its lane: say which town with --map")
    fits = [name for name in MAPS if all(_on_lane(layout_of(name), s) for s in states)]
    if len(fits) != 1:
        found = ", ".join(fits) or "none"
        raise ValueError(f"the logged cars fit {found} of the towns {', '.join(MAPS)}: say which with --map")
    return fits[0]


@lru_cache(maxsize=len(MAPS))
def _lanes(town: str) -> dict[tuple[str, str, int], Any]:
    """A town's lanes by their highway-env lane index."""
    return {(spec.start, spec.end, spec.index): spec for spec in layout_of(town).lanes}


def _on_lane(layout: TownLayout, state: VehicleState) -> bool:
    spec = _lanes(layout.name).get(tuple(state.lane))  # type: ignore[arg-type]
    if spec is None:
        return False
    s, lateral = spec.lane.local_coordinates(np.array([state.x, state.y]))
    return abs(lateral) <= ON_LANE_M and -ON_LANE_M <= s <= spec.lane.length + ON_LANE_M


# -- tracks ----------------------------------------------------------------------------------------
def _headings(xy: np.ndarray, last: float) -> np.ndarray:
    """Headings of a path from its steps; where it stands still, the next known heading (``last`` at
    the end)."""
    heading = np.full(len(xy), last, dtype=float)
    for i in range(len(xy) - 2, -1, -1):
        step = xy[i + 1] - xy[i]
        heading[i] = math.atan2(step[1], step[0]) if np.hypot(*step) > 1e-3 else heading[i + 1]
    return heading


def _past(trajectory: Trajectory, now: VehicleState) -> dict[str, np.ndarray]:
    """A recorded past (last frame = now): positions, headings, speeds."""
    xy = trajectory.xy()
    heading = np.asarray(trajectory.heading, float) if trajectory.heading else _headings(xy, now.heading)
    if trajectory.speed:
        speed = np.asarray(trajectory.speed, float)
    else:
        speed = np.append(np.hypot(*np.diff(xy, axis=0).T) * trajectory.fps, now.speed)
    return {"xy": xy, "heading": heading, "speed": speed}


def _future(trajectory: Trajectory, now: VehicleState) -> dict[str, np.ndarray]:
    """A future's frames 1.. (frame 0 is now, already the past's last frame)."""
    whole = _past(trajectory, now)
    return {key: value[1:] for key, value in whole.items()}


def _along(path: np.ndarray, speed: float, frames: int, fps: float) -> dict[str, np.ndarray]:
    """``frames`` frames after now along ``path`` (its first point is now) at ``speed``; it stops at the
    path's end."""
    steps = np.hypot(*np.diff(path, axis=0).T)
    keep = np.concatenate([[True], steps > 1e-6])
    path, arc = path[keep], np.concatenate([[0.0], np.cumsum(steps[steps > 1e-6])])
    s = np.minimum(speed * np.arange(1, frames + 1) / fps, arc[-1])
    xy = np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], axis=1)
    segment = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, max(len(path) - 2, 0))
    if len(path) > 1:
        step = path[segment + 1] - path[segment]
        heading = np.arctan2(step[:, 1], step[:, 0])
    else:
        heading = np.zeros(frames)
    moving = np.append(np.diff(s) > 0, s[-1] < arc[-1]) if frames else np.zeros(0, bool)
    return {"xy": xy, "heading": heading, "speed": np.where(moving, speed, 0.0)}


def _lane_path(layout: TownLayout, car: VehicleState) -> np.ndarray:
    """Where a car goes if it keeps its lane (then straight on past its end), from where it is."""
    heading = np.array([math.cos(car.heading), math.sin(car.heading)])
    here = np.array([car.x, car.y])
    spec = _lanes(layout.name).get(tuple(car.lane)) if car.lane is not None else None  # type: ignore[arg-type]
    s0, lateral = spec.lane.local_coordinates(here) if spec is not None else (0.0, 0.0)
    if spec is None or s0 >= spec.lane.length:  # no lane known, or already past its end: straight on
        return np.stack([here, here + heading * 500.0])
    lane = spec.lane
    s = np.arange(max(s0, 0.0), lane.length, LANE_STEP_M)
    points = [here] + [lane.position(float(v), float(lateral)) for v in s[1:]]
    end = lane.position(lane.length, float(lateral))
    out = np.array([math.cos(lane.heading_at(lane.length)), math.sin(lane.heading_at(lane.length))])
    return np.array([*points, end, end + out * 500.0])


def _track(
    object_id: str,
    frames: dict[str, np.ndarray],
    car: VehicleState,
    total: int,
    first: int,
    future: str,
) -> dict[str, Any]:
    """An SD track of ``total`` frames, valid from frame ``first`` on (zeros before, as SD asks)."""
    n = len(frames["xy"])
    assert first + n == total, (object_id, first, n, total)
    position = np.zeros((total, 3), np.float32)
    heading = np.zeros(total, np.float32)
    velocity = np.zeros((total, 2), np.float32)
    valid = np.zeros(total, bool)
    position[first:, :2] = frames["xy"]
    heading[first:] = frames["heading"]
    velocity[first:] = frames["speed"][:, None] * np.stack(
        [np.cos(frames["heading"]), np.sin(frames["heading"])], axis=1
    )
    valid[first:] = True
    size = {"length": car.length, "width": car.width, "height": HEIGHT_M}
    state = {"position": position, "heading": heading, "velocity": velocity, "valid": valid}
    state |= {k: np.where(valid, v, 0.0).astype(np.float32) for k, v in size.items()}
    return {
        "type": "VEHICLE",
        "state": state,
        "metadata": {"type": "VEHICLE", "object_id": object_id, "track_length": total, "future": future},
    }


# -- the map ---------------------------------------------------------------------------------------
def lane_id(start: str, end: str, index: int) -> str:
    """A lane's map-feature id: ``<start>><end>><index>`` (its highway-env lane index)."""
    return f"{start}>{end}>{index}"


def map_features(layout: TownLayout) -> dict[str, dict[str, Any]]:
    """Every lane of the town: centre polyline, polygon from its width, its entries and exits."""
    features: dict[str, dict[str, Any]] = {}
    starting: dict[str, list[str]] = {}
    ending: dict[str, list[str]] = {}
    for spec in layout.lanes:
        starting.setdefault(spec.start, []).append(lane_id(spec.start, spec.end, spec.index))
        ending.setdefault(spec.end, []).append(lane_id(spec.start, spec.end, spec.index))
    for spec in layout.lanes:
        lane = spec.lane
        s = np.append(np.arange(0.0, lane.length, LANE_STEP_M), lane.length)
        centre = np.array([lane.position(float(v), 0.0) for v in s])
        half = np.array([lane.width_at(float(v)) / 2 for v in s])
        left = np.array([lane.position(float(v), -w) for v, w in zip(s, half, strict=True)])
        right = np.array([lane.position(float(v), w) for v, w in zip(s, half, strict=True)])
        features[lane_id(spec.start, spec.end, spec.index)] = {
            "type": "LANE_SURFACE_STREET",
            "polyline": centre.astype(np.float32),
            "polygon": np.concatenate([left, right[::-1]]).astype(np.float32),
            "entry_lanes": list(ending.get(spec.start, [])),
            "exit_lanes": list(starting.get(spec.end, [])),
            "speed_limit_kmh": float(lane.speed_limit) * 3.6,
            "width": half.astype(np.float32) * 2,
        }
    return features


# -- one scenario ----------------------------------------------------------------------------------
def scenario_name(request: EditRequest) -> str:
    """A file-safe name from the request id (``actor-0/ep-000001/enc-0`` -> ``actor-0_ep-000001_enc-0``)."""
    return "".join(c if c.isalnum() or c in "-." else "_" for c in request.request_id)


def to_scenario(
    request: EditRequest, response: EditResponse, *, town: str, features: dict[str, Any], source: str
) -> dict[str, Any]:
    """One edited encounter as an SD scenario (a plain dict, as ``sanity_check(check_self_type=True)``
    wants)."""
    layout = layout_of(town)
    ego_past = _past(request.ego_past, request.ego)
    risky_past = _past(request.risky_past, request.risky)
    past_frames = len(ego_past["xy"])
    if len(risky_past["xy"]) != past_frames:
        raise ValueError(
            f"{request.request_id}: the ego's past has {past_frames} frames, the risky car's "
            f"{len(risky_past['xy'])}: the export needs one timeline"
        )
    now = past_frames - 1
    horizon = len(response.t_final)
    total = now + horizon
    ego_route = np.array([[request.ego.x, request.ego.y], *request.ego_route], float)
    ego_future = _along(ego_route, request.ego.speed, horizon - 1, request.fps)
    risky_future = _future(response.t_final, request.risky)
    joined = {k: np.concatenate([ego_past[k], ego_future[k]]) for k in ego_past}
    tracks = {
        "ego": _track("ego", joined, request.ego, total, 0, "the route at the trigger speed (a plan)"),
        "risky": _track(
            "risky",
            {k: np.concatenate([risky_past[k], risky_future[k]]) for k in risky_past},
            request.risky,
            total,
            0,
            "T_final, the editor's adversarial future",
        ),
    }
    for k, car in enumerate(request.nearby):
        path = _lane_path(layout, car)
        frames = _along(path, car.speed, horizon - 1, request.fps)
        trigger = {"xy": [[car.x, car.y]], "heading": [car.heading], "speed": [car.speed]}
        frames = {key: np.concatenate([trigger[key], frames[key]]) for key in trigger}
        tracks[f"car-{k}"] = _track(f"car-{k}", frames, car, total, now, NEARBY_FUTURE)
    name = scenario_name(request)
    metadata: dict[str, Any] = {
        "ts": (np.arange(total) / request.fps).astype(np.float32),
        "metadrive_processed": False,
        "coordinate": "vilta-world: x east, y north [m], headings from +x counter-clockwise",
        "dataset": DATASET,
        "scenario_id": name,
        "id": name,
        "sdc_id": "ego",
        "adversary_id": "risky",
        "objects_of_interest": ["ego", "risky"],
        "current_time_index": now,
        "map": town,
        "source": source,
        "request_id": request.request_id,
        "episode_id": request.episode_id,
        "time_s": request.time_s,
        "maneuver": request.maneuver,
        "relative_mode": request.relative_mode,
        "is_intersection": request.is_intersection,
        "mode": request.mode,
        "backend": response.backend,
        "status": response.status,
        "risk_level": response.risk_level,
        "risk_category": response.risk_category,
        "analysis": response.analysis,
        "t_base": request.t_base.xy().astype(np.float32),
    }
    return {
        "id": name,
        "version": f"{DATASET}-{VERSION}",
        "length": total,
        "tracks": tracks,
        "dynamic_map_states": {},
        "map_features": features,
        "metadata": metadata,
    }


def scenarios(log: Path, *, source: str, town: str | None = None) -> Iterator[dict[str, Any]]:
    """Every edited encounter of ``log`` as an SD scenario (:func:`to_scenario`), in order."""
    encounters = list(edited_encounters(log))
    if not encounters:
        raise ValueError(f"{log}: no edited encounter to export (fallbacks are not exported)")
    town = town or infer_map([request for request, _ in encounters])
    if town not in MAPS:
        raise ValueError(f"unknown town {town!r}: one of {', '.join(MAPS)}")
    features = map_features(layout_of(town))
    for request, response in encounters:
        yield to_scenario(request, response, town=town, features=features, source=source)


def export_xosc(log: Path, out: Path, *, source: str, town: str | None = None) -> list[Path]:
    """Every edited encounter of ``log`` as ``out/<name>.xosc`` (OpenSCENARIO 1.2, :func:`to_xosc`)."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for scenario in scenarios(log, source=source, town=town):
        path = out / f"{scenario['id']}.xosc"
        to_xosc(scenario).write_xml(str(path))
        written.append(path)
    return written


def export_sd(log: Path, out: Path, *, source: str, town: str | None = None) -> list[Path]:
    """Every edited encounter of ``log`` as ``out/sd_vilta_v1_<name>.pkl``, with ScenarioNet's
    ``dataset_summary.pkl`` and ``dataset_mapping.pkl``; the scenario files written."""
    summary: dict[str, dict[str, Any]] = {}
    written = []
    for scenario in scenarios(log, source=source, town=town):
        out.mkdir(parents=True, exist_ok=True)
        file_name = f"sd_{DATASET}_{VERSION}_{scenario['id']}.pkl"
        with (out / file_name).open("wb") as file:
            pickle.dump(scenario, file, protocol=4)
        summary[file_name] = dict(scenario["metadata"])
        written.append(out / file_name)
    mapping = dict.fromkeys(summary, "")  # every scenario file is in the summary's own folder
    for name, content in (("dataset_summary.pkl", summary), ("dataset_mapping.pkl", mapping)):
        with (out / name).open("wb") as file:
            pickle.dump(content, file, protocol=4)
    return written


def to_xosc(scenario: dict[str, Any]) -> Any:
    """An SD scenario (:func:`to_scenario`) as an OpenSCENARIO 1.2 ``xosc.Scenario``
    (``scenariogeneration``, the ``xosc`` extra): every car placed at the trigger frame
    (``TeleportAction`` to a ``WorldPosition``, its speed), and every car but the ego (the system
    under test) following its track from there (``FollowTrajectoryAction``, a timed ``Polyline``).
    Positions are the world frame's; no OpenDRIVE road network comes with it (``RoadNetwork`` is
    empty): the town's lanes are in the SD export."""
    from scenariogeneration import xosc

    meta = scenario["metadata"]
    now = meta["current_time_index"]
    times = [float(t - meta["ts"][now]) for t in meta["ts"][now:]]
    entities, init = xosc.Entities(), xosc.Init()
    act = xosc.Act("encounter", _at_time(xosc, 0.0))
    step = xosc.TransitionDynamics(xosc.DynamicsShapes.step, xosc.DynamicsDimension.time, 0)
    for object_id, track in scenario["tracks"].items():
        state = track["state"]
        length, width, height = (float(state[key][now]) for key in ("length", "width", "height"))
        box = xosc.BoundingBox(width, length, height, 0.0, 0.0, height / 2)
        front = xosc.Axle(0.6, 0.6, width * 0.8, length * 0.3, 0.3)
        rear = xosc.Axle(0.0, 0.6, width * 0.8, -length * 0.3, 0.3)
        entities.add_scenario_object(
            object_id, xosc.Vehicle(object_id, xosc.VehicleCategory.car, box, front, rear, 30.0, 6.0, 8.0)
        )
        init.add_init_action(object_id, xosc.TeleportAction(_world(xosc, state, now)))
        speed = float(np.hypot(*state["velocity"][now]))
        init.add_init_action(object_id, xosc.AbsoluteSpeedAction(speed, step))
        if object_id == meta["sdc_id"]:
            continue
        trajectory = xosc.Trajectory(f"{object_id}-track", False)
        positions = [_world(xosc, state, k) for k in range(now, scenario["length"])]
        trajectory.add_shape(xosc.Polyline(times, positions))
        follow = xosc.FollowTrajectoryAction(
            trajectory, xosc.FollowingMode.position, xosc.ReferenceContext.relative, 1, 0
        )
        event = xosc.Event(f"{object_id}-drives", xosc.Priority.override)
        event.add_action(f"{object_id}-follows", follow)
        event.add_trigger(_at_time(xosc, 0.0))
        maneuver = xosc.Maneuver(f"{object_id}-maneuver")
        maneuver.add_event(event)
        group = xosc.ManeuverGroup(f"{object_id}-group")
        group.add_actor(object_id)
        group.add_maneuver(maneuver)
        act.add_maneuver_group(group)
    story = xosc.Story(scenario["id"])
    story.add_act(act)
    board = xosc.StoryBoard(init, _at_time(xosc, times[-1], "stop"))
    board.add_story(story)
    header = xosc.Properties()
    for key in ("maneuver", "relative_mode", "backend", "source", "request_id", "map", "risk_level"):
        header.add_property(key, str(meta[key]))
    return xosc.Scenario(
        scenario["id"],
        "VILTA",
        xosc.ParameterDeclarations(),
        entities,
        board,
        xosc.RoadNetwork(),
        xosc.Catalog(),
        osc_minor_version=2,
        header_properties=header,
    )


def _world(xosc: Any, state: dict[str, np.ndarray], k: int) -> Any:
    x, y = (float(v) for v in state["position"][k, :2])
    return xosc.WorldPosition(x, y, 0.0, float(state["heading"][k]))


def _at_time(xosc: Any, seconds: float, name: str = "start") -> Any:
    """A trigger at ``seconds`` of simulation time; ``name`` ``stop`` for the storyboard's end."""
    condition = xosc.SimulationTimeCondition(seconds, xosc.Rule.greaterOrEqual)
    return xosc.ValueTrigger(f"{name}-at-{seconds:g}s", 0, xosc.ConditionEdge.none, condition, name)


FORMATS = ("sd", "xosc")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.export", description=__doc__.split("\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", type=Path, help="a run folder: its edits.jsonl")
    source.add_argument("--log", type=Path, help="a recorded edit log (edits.jsonl)")
    parser.add_argument("--format", default="sd", help=f"one of {', '.join(FORMATS)}")
    parser.add_argument("--out", type=Path, help="default: <run>/export/<format>, or beside the log")
    parser.add_argument("--map", help=f"the town ({', '.join(MAPS)}); default: the one the cars are on")
    args = parser.parse_args(argv)
    if args.format not in FORMATS:
        print(f"export: FORMAT={args.format!r}: allowed formats are {', '.join(FORMATS)}", file=sys.stderr)
        return 2
    log = args.run / "edits.jsonl" if args.run else args.log
    out = args.out or (args.run or log.parent) / "export" / args.format
    name = args.run.name if args.run else str(log)
    try:
        if args.format == "xosc":
            written = export_xosc(log, out, source=name, town=args.map)
        else:
            written = export_sd(log, out, source=name, town=args.map)
    except ImportError as err:
        print(
            f"export: FORMAT=xosc needs scenariogeneration (pip install -e '.[xosc]'): {err}", file=sys.stderr
        )
        return 2
    except (ValueError, OSError) as err:
        print(f"export: {err}", file=sys.stderr)
        return 2
    what = "OpenSCENARIO 1.2 files" if args.format == "xosc" else "ScenarioNet SD scenarios"
    print(f"export: {len(written)} edited encounters of {log} as {what} in {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
