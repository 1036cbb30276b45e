"""The offline backends against their intent, on a synthetic straight road.

The road runs along +x with two lanes per direction (right-hand traffic, 4 m lanes): eastbound
lanes at y = -2 (inner, lane 0) and y = -6 (kerb, lane 1), westbound at y = +2 and y = +6. The ego
heads east at 6 m/s from x = 0; its LEFT is +y. Every check recomputes the ego's future here
(constant speed along its straight lane), independently of the backends' own helpers.
"""

from __future__ import annotations

import asyncio
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import get_args

import numpy as np
import pytest

from actors.adversary.risky import MANEUVERS as RISKY_MANEUVERS
from editor_service.answer import VlmAnswer, validate_answer
from editor_service.backends import BackendError, EditorBackend, backend_names, make_backend
from editor_service.backends.resample import ResampleBackend
from editor_service.backends.scripted import ScriptedBackend
from editor_service.pipeline import run_edit
from editor_service.postprocess import MOTION_LIMITS
from proto.edit import _EXAMPLE_BEV, EditRequest, Maneuver, RelativeMode, Trajectory
from proto.threat_measure import Footprints, footprint_gap, threat

FPS = 15.0
EGO_SPEED = 6.0
MANEUVERS: list[tuple[RelativeMode, Maneuver]] = [
    (mode, maneuver) for mode, options in RISKY_MANEUVERS.items() for maneuver in options
]
"""Every (relative mode, maneuver) the adversary asks for (:data:`actors.adversary.risky.MANEUVERS`)."""
DEFAULT_MANEUVER: dict[str, Maneuver] = {mode: options[0] for mode, options in RISKY_MANEUVERS.items()}
"""The maneuver a scene asks for unless told: the adversary's first for the agent's relative mode."""


def _line(x0: float, x1: float, y: float, step: float = 10.0) -> list[list[float]]:
    n = max(2, round(abs(x1 - x0) / step) + 1)
    return [[float(x), y] for x in np.linspace(x0, x1, n)]


def _constant_velocity(x: float, y: float, heading: float, speed: float, frames: int) -> Trajectory:
    t = np.arange(frames) / FPS
    return Trajectory(
        fps=FPS,
        x=(x + speed * math.cos(heading) * t).tolist(),
        y=(y + speed * math.sin(heading) * t).tolist(),
        heading=[heading] * frames,
        speed=[speed] * frames,
    )


def _turning(x: float, y: float, heading: float, speed: float, yaw_rate: float, frames: int) -> Trajectory:
    """A CTRV future: constant speed and turn rate (positions integrated per frame)."""
    h = heading + yaw_rate * np.arange(frames) / FPS
    xs = x + np.concatenate([[0.0], np.cumsum(speed * np.cos(h[:-1]) / FPS)])
    ys = y + np.concatenate([[0.0], np.cumsum(speed * np.sin(h[:-1]) / FPS)])
    return Trajectory(fps=FPS, x=xs.tolist(), y=ys.tolist())


def ego_lane_y(relative_mode: RelativeMode) -> float:
    """The ego drives the kerb lane when the agent must be on its left in the same direction."""
    return -6.0 if relative_mode == "adjacent_left" else -2.0


def make_request(
    relative_mode: RelativeMode,
    maneuver: Maneuver | None = None,
    *,
    horizon: int = 40,
    seed: int = 0,
    mode: str = "edit",
    dx: float | None = None,
    agent_speed: float = 6.0,
    t_base: Trajectory | None = None,
    request_id: str = "actor-0/ep-000001/enc-0",
) -> EditRequest:
    """A scene on the straight road with the risky agent placed per ``relative_mode``.

    ``dx`` is the agent's x (the ego is at x = 0); ``T_base`` is constant velocity along its heading.
    """
    y_ego = ego_lane_y(relative_mode)
    if relative_mode in ("same_ahead", "same_behind", "adjacent_left", "adjacent_right"):
        x = dx if dx is not None else {"same_ahead": 20.0, "same_behind": -15.0}.get(relative_mode, 5.0)
        y = {"adjacent_left": -2.0, "adjacent_right": -6.0}.get(relative_mode, y_ego)
        heading = 0.0
        lanes = [_line(x, x + 300.0, -2.0), _line(x, x + 300.0, -6.0)]
    elif relative_mode == "opposite":
        x, y, heading = (dx if dx is not None else 40.0), 2.0, math.pi
        lanes = [_line(x, x - 300.0, 2.0), _line(x, x - 300.0, 6.0)]
    else:  # crossing: heading north, crossing the ego's route 25 m ahead
        x, y, heading = (dx if dx is not None else 25.0), -17.0, math.pi / 2
        lanes = [[[x, -17.0], [x, 0.0], [x, 100.0]]]
    return EditRequest(
        request_id=request_id,
        actor_id="actor-0",
        episode_id="ep-000001",
        time_s=12.0,
        fps=FPS,
        horizon=horizon,
        mode=mode,
        maneuver=maneuver or DEFAULT_MANEUVER[relative_mode],
        relative_mode=relative_mode,
        is_intersection=relative_mode == "crossing",
        seed=seed,
        bev=_EXAMPLE_BEV,
        ego={"x": 0.0, "y": y_ego, "heading": 0.0, "speed": EGO_SPEED},
        ego_past={"fps": FPS, "x": [-0.8, -0.4, 0.0], "y": [y_ego] * 3},
        ego_route=_line(0.0, 300.0, y_ego),
        risky={"x": x, "y": y, "heading": heading, "speed": agent_speed},
        risky_past={
            "fps": FPS,
            "x": [
                x - 2 * agent_speed * math.cos(heading) / FPS,
                x - agent_speed * math.cos(heading) / FPS,
                x,
            ],
            "y": [
                y - 2 * agent_speed * math.sin(heading) / FPS,
                y - agent_speed * math.sin(heading) / FPS,
                y,
            ],
        },
        candidate_lanes=lanes,
        t_base=t_base or _constant_velocity(x, y, heading, agent_speed, horizon),
    )


def run(backend: EditorBackend, request: EditRequest) -> VlmAnswer:
    return asyncio.run(backend.edit(request))


def world(answer: VlmAnswer, request: EditRequest) -> np.ndarray:
    """(N, 2) world positions, through the same validation the pipeline uses."""
    return validate_answer(answer, request)


def ego_future(request: EditRequest) -> np.ndarray:
    t = np.arange(request.horizon) / request.fps
    return np.stack([request.ego.x + EGO_SPEED * t, np.full_like(t, request.ego.y)], axis=1)


def speeds(xy: np.ndarray, fps: float = FPS) -> np.ndarray:
    return np.hypot(*np.diff(xy, axis=0).T) * fps


def headings(xy: np.ndarray) -> np.ndarray:
    step = np.diff(xy, axis=0)
    return np.arctan2(step[:, 1], step[:, 0])


def nonsense_t_base(horizon: int) -> Trajectory:
    rng = np.random.default_rng(99)
    return Trajectory(
        fps=FPS, x=rng.uniform(-500, 500, horizon).tolist(), y=rng.uniform(-500, 500, horizon).tolist()
    )


SEEDS = range(8)
scripted = ScriptedBackend()


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _arrival_time(values: np.ndarray, level: float) -> float:
    """First time (s) at which increasing ``values`` (one per frame) reach ``level``, interpolated."""
    k = int(np.flatnonzero(values >= level)[0])
    assert k > 0, "already there at frame 0"
    return (k - 1 + (level - values[k - 1]) / (values[k] - values[k - 1])) / FPS


def test_the_scenes_ask_for_every_maneuver_from_every_relative_mode() -> None:
    """The checks below run per entry of the adversary's table: it must leave none out."""
    assert sorted({maneuver for _, maneuver in MANEUVERS}) == sorted(get_args(Maneuver))
    assert sorted(DEFAULT_MANEUVER) == sorted(get_args(RelativeMode))


# ---------------------------------------------------------------------------------------------
# The scripted maneuvers, against their intent


@pytest.mark.parametrize("mode", ["edit", "generate"])
@pytest.mark.parametrize("seed", SEEDS)
def test_sudden_brake_stops_hard_in_its_lane(seed: int, mode: str) -> None:
    request = make_request("same_ahead", seed=seed, mode=mode)
    xy = world(run(scripted, request), request)
    v = speeds(xy)
    assert v[-3:].max() < 0.5
    assert np.abs(xy[:, 1] - -2.0).max() <= 0.5
    assert v[0] == pytest.approx(6.0, abs=0.1)  # it holds its speed for a 0.2-0.8 s delay first
    assert np.diff(xy[:, 0]).min() >= -1e-3  # never reverses
    stopped_at = np.flatnonzero(v < 0.05)[0] / FPS
    assert stopped_at <= 0.8 + 6.0 / 5.0 + 0.1  # at least 5 m/s^2 after at most 0.8 s


@pytest.mark.parametrize("relative_mode", ["adjacent_left", "adjacent_right"])
@pytest.mark.parametrize("dx", [-5.0, 0.0, 5.0, 15.0])
@pytest.mark.parametrize("seed", range(4))
def test_cut_in_lands_on_the_ego_lane_ahead_of_the_ego(
    relative_mode: RelativeMode, dx: float, seed: int
) -> None:
    request = make_request(relative_mode, dx=dx, seed=seed)
    xy = world(run(scripted, request), request)
    ego = ego_future(request)
    y_lane = ego_lane_y(relative_mode)
    side = 1.0 if relative_mode == "adjacent_left" else -1.0  # cut_in_left: the agent starts on the LEFT (+y)
    assert side * (xy[0, 1] - y_lane) == pytest.approx(4.0)
    assert abs(xy[-1, 1] - y_lane) < 1.0
    assert xy[-1, 0] > ego[-1, 0]
    assert (side * (xy[:, 1] - y_lane)).min() > -0.3  # it moves into the ego's lane, not through it
    landed = int(np.flatnonzero(np.abs(xy[:, 1] - y_lane) < 0.002)[0])
    assert 3.5 <= xy[landed, 0] - ego[landed, 0] <= 10.5  # a seeded 4-10 m ahead of the ego when it lands
    assert landed / FPS >= 1.0  # the lateral move takes at least a second


@pytest.mark.parametrize("seed", SEEDS)
def test_overtake_passes_on_the_left_and_cuts_back_in_front(seed: int) -> None:
    # 15 m behind at the ego's speed, a 2-4 m/s^2 overtake takes 6-8 s: a 10 s horizon
    request = make_request("same_behind", horizon=150, seed=seed)
    xy = world(run(scripted, request), request)
    ego = ego_future(request)
    assert abs(xy[-1, 1] - -2.0) < 1.0
    assert xy[-1, 0] > ego[-1, 0] + 5.0
    alongside = np.abs(xy[:, 0] - ego[:, 0]) < 5.0
    assert alongside.any()
    assert (xy[alongside, 1] > 1.0).all()  # one lane to the LEFT (+y) while passing
    assert speeds(xy).max() > EGO_SPEED + 3.0


@pytest.mark.parametrize("seed", SEEDS)
def test_overtake_in_a_short_horizon_pulls_out_and_closes_in(seed: int) -> None:
    # In 2.6 s (N = 40) it cannot pass from 15 m behind; it must still pull out left and speed up.
    request = make_request("same_behind", seed=seed)
    answer = run(scripted, request)
    xy = world(answer, request)
    ego = ego_future(request)
    assert xy[-1, 1] == pytest.approx(2.0, abs=0.2)
    assert speeds(xy)[-1] > EGO_SPEED + 2.0
    assert xy[-1, 0] - ego[-1, 0] > xy[0, 0] - ego[0, 0] + 5.0
    assert "no cut-back yet" in answer.analysis


@pytest.mark.parametrize("seed", SEEDS)
def test_overtake_from_a_slow_start_threatens_yet_spares_an_ego_that_brakes(seed: int) -> None:
    # The town's overtake: 10 m behind at 2 m/s an ego doing 3 m/s, a 4 s horizon. It cannot pass in
    # 4 s; what it drives (T_final, after the fusion) must still come to a close call with the ego
    # (the analysis's conflict) and keep clear of where an ego braking at 7 m/s^2 now would stop.
    request = make_request("same_behind", horizon=60, seed=seed, dx=-10.0, agent_speed=2.0)
    request = request.model_copy(update={"ego": request.ego.model_copy(update={"speed": 3.0})})
    response = asyncio.run(run_edit(request, scripted)).response
    assert response.status == "edited"
    final = response.t_final
    xy, heading = np.stack([final.x, final.y], axis=1), np.asarray(final.heading)
    t = np.arange(request.horizon) / FPS
    ego = np.stack([3.0 * t, np.full_like(t, -2.0)], axis=1)
    measure = threat(ego, np.zeros(len(t)), xy, heading, FPS)
    assert measure.conflict, measure
    stop = np.array([[9.0 / (2 * 7.0), -2.0]] * len(t))
    assert footprint_gap(Footprints.of(stop, 0.0), Footprints.of(xy, heading)).min() > 0.0
    assert xy[:, 1].max() > 0.0  # it pulled out to the left (+y) on its way


@pytest.mark.parametrize("mode", ["edit", "generate"])
@pytest.mark.parametrize("seed", SEEDS)
def test_lane_encroachment_meets_the_ego(seed: int, mode: str) -> None:
    request = make_request("opposite", seed=seed, mode=mode)
    xy = world(run(scripted, request), request)
    ego = ego_future(request)
    assert np.hypot(*(xy - ego).T).min() < 3.0  # at the same time
    assert xy[:, 1].min() < 0.0  # crossed the centre line
    assert np.diff(xy[:, 0]).max() < 0.0  # kept going forward (west)


@pytest.mark.parametrize("mode", ["edit", "generate"])
@pytest.mark.parametrize("seed", SEEDS)
def test_u_turn_ends_heading_the_ego_way_no_tighter_than_the_motion_limits(seed: int, mode: str) -> None:
    # A 180-degree turn of 7.7-9.3 m radius at 3-4 m/s takes up to 10 s: a 16 s horizon, agent 60 m ahead.
    request = make_request("opposite", "u_turn", horizon=240, dx=60.0, seed=seed, mode=mode)
    xy = world(run(scripted, request), request)
    heading = headings(xy)
    assert abs(_wrap(heading[-1] - request.ego.heading)) < math.radians(30)
    turned = np.unwrap(heading)
    assert turned[-1] - turned[0] == pytest.approx(math.pi, abs=0.3)  # a LEFT (counter-clockwise) turn
    # The tightest turn the LQR's limits allow (7.7 m): a plan tighter than that would be shaved
    # into another motion. Reversing inside it takes two radii of road (more than the 4 m lanes give).
    r_min = MOTION_LIMITS.min_turn_radius(request.risky_spec)
    k = 8  # over ~2 m of travel: the waypoints carry a 1 mm rounding
    travel = np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
    bend = np.abs(turned[k:] - turned[:-k]) / np.maximum(travel[k:-1] - travel[: -k - 1], 1e-9)
    assert bend[travel[k:-1] - travel[: -k - 1] > 1.0].max() <= 1.05 / r_min
    assert request.risky.y - xy[:, 1].min() >= 2.0 * r_min - 0.3
    v = speeds(xy)
    sideways = np.abs(np.cos(heading)) < 0.5
    assert v[sideways].min() >= 2.9 and v[sideways].max() <= 4.1  # slow through the turn
    assert v[sideways].max() ** 2 / r_min <= MOTION_LIMITS.max_lateral_acceleration


@pytest.mark.parametrize("seed", range(4))
def test_u_turn_in_a_short_horizon_is_turning_across_the_road(seed: int) -> None:
    request = make_request("opposite", "u_turn", seed=seed)
    xy = world(run(scripted, request), request)
    turned = np.unwrap(headings(xy))
    # 2.7 s: slowing down, then some 5 m of a 7.7 m (or wider) arc, the tightest the limits allow
    assert turned[-1] - turned[0] > math.radians(40)
    assert np.abs(xy[:, 1]).max() <= 7.0


@pytest.mark.parametrize("mode", ["edit", "generate"])
@pytest.mark.parametrize("seed", SEEDS)
def test_crossing_reaches_the_conflict_point_with_the_ego(seed: int, mode: str) -> None:
    request = make_request("crossing", horizon=90, seed=seed, mode=mode)
    xy = world(run(scripted, request), request)
    assert np.abs(xy[:, 0] - 25.0).max() < 2e-3  # it keeps its path (x = 25, northbound)
    t_agent = _arrival_time(xy[:, 1], -2.0)
    t_ego = 25.0 / EGO_SPEED
    assert abs(t_agent - t_ego) <= 1.0


def test_crossing_without_a_crossing_aims_at_the_ego_mid_horizon() -> None:
    request = make_request("crossing")
    request = request.model_copy(
        update={
            "risky": request.risky.model_copy(update={"x": 5.0, "y": -10.0, "heading": 0.0}),
            "candidate_lanes": [[[5.0, -10.0], [300.0, -10.0]]],
            "t_base": _constant_velocity(5.0, -10.0, 0.0, 6.0, request.horizon),
        }
    )  # a path parallel to the ego's route: they never meet
    xy = world(run(scripted, request), request)
    mid = (request.horizon - 1) / FPS / 2
    x_mid = np.interp(mid, np.arange(request.horizon) / FPS, xy[:, 0])
    assert x_mid == pytest.approx(request.ego.x + EGO_SPEED * mid, abs=0.5)
    assert np.abs(xy[:, 1] - -10.0).max() < 2e-3


def _executed(request: EditRequest) -> Trajectory:
    """The ``T_final`` the editor's pipeline (B-spline, fusion, LQR) makes of the scripted answer."""
    response = asyncio.run(run_edit(request, scripted)).response
    assert response.status == "edited", response.reason
    return response.t_final


@pytest.mark.parametrize("seed", SEEDS)
def test_sudden_brake_as_driven_stops_in_its_lane_without_backing_up(seed: int) -> None:
    """Timed on what the post-processing makes of it: an early stop, blended with a T_base that
    drives on, becomes a stop that backs up (the LQR then turns the car round to get back)."""
    request = make_request("same_ahead", horizon=60, dx=12.0, seed=seed)  # a follower 7 m behind
    final = _executed(request)
    xy = np.stack([final.x, final.y], axis=1)
    v = np.asarray(final.speed)
    slowing = int(np.argmax(v < v[0] - 0.5))
    assert slowing > 0 and v[-1] < 0.5 * v[0], "it never braked"
    assert (v - np.minimum.accumulate(v)).max() <= 0.5  # once slowed it does not drive off again
    assert np.abs(np.asarray(final.steering)).max() < 0.05  # nor any turning round
    assert np.abs(xy[:, 1] - -2.0).max() < 0.3
    gap = np.hypot(*(xy - ego_future(request)).T).min()
    assert gap < 5.0  # the constant-speed ego runs into it (centres within a car length)


@pytest.mark.parametrize(("maneuver", "reach"), [("lane_encroachment", 3.0), ("u_turn", 5.5)])
@pytest.mark.parametrize("seed", range(4))
def test_oncoming_maneuvers_as_driven_reach_the_ego(maneuver: Maneuver, reach: float, seed: int) -> None:
    """Judged on the T_final the car drives (after the fusion has handed the first half of the
    horizon back to T_base): an oncoming car 25 m ahead, slow as the placement makes it."""
    request = make_request("opposite", maneuver, horizon=60, dx=25.0, agent_speed=3.5, seed=seed)
    final = _executed(request)
    xy = np.stack([final.x, final.y], axis=1)
    ego = ego_future(request)
    close = np.hypot(*(xy - ego).T)
    assert close.min() < reach  # centres: a footprint overlap or a close call
    assert close[: int(1.5 * FPS)].min() > close.min()  # late in the horizon, not at once


# ---------------------------------------------------------------------------------------------
# What every scripted answer must be


@pytest.mark.parametrize("horizon", [4, 40, 150])
@pytest.mark.parametrize("mode", ["edit", "generate"])
@pytest.mark.parametrize(("relative_mode", "maneuver"), MANEUVERS)
def test_every_answer_is_a_valid_honest_answer(
    relative_mode: RelativeMode, maneuver: Maneuver, mode: str, horizon: int
) -> None:
    request = make_request(relative_mode, maneuver, horizon=horizon, mode=mode)
    answer = run(scripted, request)
    validate_answer(answer, request)  # raises if it is not usable
    assert len(answer.waypoints) == horizon
    assert answer.waypoints[0] == [0.0, 0.0]
    assert all(v == round(v, 3) for pair in answer.waypoints for v in pair)
    assert answer.risk_category == maneuver
    assert answer.is_intersection is request.is_intersection
    assert "rule-based" in answer.analysis.lower() and "not a VLM" in answer.analysis
    assert ("T_base" in answer.analysis) and (("without T_base" in answer.analysis) == (mode == "generate"))
    assert VlmAnswer.model_validate_json(answer.model_dump_json()) == answer


@pytest.mark.parametrize("mode", ["edit", "generate"])
@pytest.mark.parametrize(("relative_mode", "maneuver"), MANEUVERS)
def test_same_seed_same_answer_other_seed_other_answer(
    relative_mode: RelativeMode, maneuver: Maneuver, mode: str
) -> None:
    first = run(scripted, make_request(relative_mode, maneuver, seed=3, mode=mode))
    assert run(ScriptedBackend(), make_request(relative_mode, maneuver, seed=3, mode=mode)) == first
    assert (
        run(scripted, make_request(relative_mode, maneuver, seed=4, mode=mode)).waypoints != first.waypoints
    )
    other_id = make_request(relative_mode, maneuver, seed=3, mode=mode, request_id="actor-1/ep-000002/enc-0")
    assert run(scripted, other_id).waypoints != first.waypoints


def test_the_seed_stream_does_not_depend_on_python_hash_salt() -> None:
    code = (
        "import asyncio; from tests.editor_service.test_backends import make_request, scripted; "
        "print(asyncio.run(scripted.edit(make_request('adjacent_right', seed=5))).model_dump_json())"
    )
    root = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    outputs = {
        subprocess.run(
            [sys.executable, "-c", code],
            cwd=root,
            env={**env, "PYTHONHASHSEED": salt},
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        for salt in ("1", "2")
    }
    assert len(outputs) == 1
    assert VlmAnswer.model_validate_json(outputs.pop()) == run(
        scripted, make_request("adjacent_right", seed=5)
    )


@pytest.mark.parametrize(("relative_mode", "maneuver"), MANEUVERS)
def test_generate_mode_never_reads_t_base_and_differs_from_edit(
    relative_mode: RelativeMode, maneuver: Maneuver
) -> None:
    generated = run(scripted, make_request(relative_mode, maneuver, mode="generate"))
    junk = make_request(relative_mode, maneuver, mode="generate", t_base=nonsense_t_base(40))
    assert run(scripted, junk) == generated
    assert run(scripted, make_request(relative_mode, maneuver, mode="edit")).waypoints != generated.waypoints


@pytest.mark.parametrize(("relative_mode", "maneuver"), MANEUVERS)
def test_edit_mode_follows_t_base(relative_mode: RelativeMode, maneuver: Maneuver) -> None:
    """The counterpart of the test above: an edit changes with T_base (here a slower, curving one)."""
    request = make_request(relative_mode, maneuver)
    other = _turning(request.risky.x, request.risky.y, request.risky.heading, 5.0, 0.08, request.horizon)
    edited = run(scripted, request)
    assert run(scripted, make_request(relative_mode, maneuver, t_base=other)).waypoints != edited.waypoints
    try:  # nonsense either changes the edit or is refused; it is never ignored
        junk = run(scripted, make_request(relative_mode, maneuver, t_base=nonsense_t_base(40)))
    except BackendError:
        return
    assert junk.waypoints != edited.waypoints


def test_edit_keeps_a_curved_t_base_path() -> None:
    """Editing means T_base's shape survives: a brake on a curving T_base stays on that curve."""
    request = make_request("same_ahead")
    curved = _turning(20.0, -2.0, 0.0, 6.0, 0.3, 40)  # turning left at 0.3 rad/s
    xy = world(run(scripted, make_request("same_ahead", t_base=curved)), request)
    base = np.stack([curved.x, curved.y], axis=1)
    gap = np.hypot(*(xy[:, None, :] - base[None, :, :]).transpose(2, 0, 1)).min(axis=1)
    assert gap.max() < 0.2  # every point lies on T_base's path
    assert xy[-1, 1] > -2.0 + 0.1  # and it is T_base's curve, not the straight lane


# ---------------------------------------------------------------------------------------------
# The resample (CAT-style) baseline

resample = ResampleBackend()


@pytest.mark.parametrize(("relative_mode", "maneuver"), MANEUVERS)
def test_resample_gets_at_least_as_close_as_t_base(relative_mode: RelativeMode, maneuver: Maneuver) -> None:
    request = make_request(relative_mode, maneuver)
    answer = run(resample, request)
    xy = world(answer, request)
    ego = ego_future(request)
    base = np.stack([request.t_base.x, request.t_base.y], axis=1)
    assert len(answer.waypoints) == request.horizon
    assert answer.waypoints[0] == [0.0, 0.0]
    assert np.hypot(*(xy - ego).T).min() <= np.hypot(*(base - ego).T).min() + 2e-3
    assert "not a VLM" in answer.analysis and "CAT" in answer.analysis


def test_resample_finds_a_collision_when_one_is_reachable() -> None:
    request = make_request("adjacent_right", dx=0.0)  # alongside in the next lane: a swerve hits
    xy = world(run(resample, request), request)
    assert np.hypot(*(xy - ego_future(request)).T).min() < 1.5
    assert run(resample, request).risk_level == "High"


def test_resample_is_deterministic_and_ignores_the_seed() -> None:
    assert run(resample, make_request("opposite", seed=1)) == run(
        ResampleBackend(), make_request("opposite", seed=9)
    )


def test_resample_cannot_generate() -> None:
    assert resample.can_generate is False
    with pytest.raises(BackendError, match=r"resample backend cannot generate: .*mode 'edit'"):
        run(resample, make_request("same_ahead", mode="generate"))


def test_resample_offers_many_candidates() -> None:
    """CAT samples many futures; its speed is a bench row (``resample_ms.p50``), not a test."""
    request = make_request("adjacent_left")
    assert len(resample.candidates(request).labels) >= 150


# ---------------------------------------------------------------------------------------------
# The factory


def test_make_backend_builds_backends_by_name() -> None:
    assert backend_names() == ("gemini", "openai", "replay", "resample", "scripted")
    built = {name: make_backend(name) for name in ("resample", "scripted")}  # the offline ones
    assert isinstance(built["scripted"], ScriptedBackend) and built["scripted"].can_generate
    assert isinstance(built["resample"], ResampleBackend) and not built["resample"].can_generate
    for name, backend in built.items():
        assert isinstance(backend, EditorBackend)
        assert backend.name == name
    assert make_backend("resample", sigma_m=3.0).sigma_m == 3.0


def test_make_backend_names_the_allowed_backends() -> None:
    with pytest.raises(
        ValueError,
        match=r"unknown editor backend 'gemma'; allowed: "
        r"'gemini', 'openai', 'replay', 'resample', 'scripted'",
    ):
        make_backend("gemma")
    with pytest.raises(ValueError, match=r"'scripted' does not take options \['temperature'\]"):
        make_backend("scripted", temperature=0.2)
    with pytest.raises(
        ValueError, match=r"'gemini' does not take options \['bogus'\].*its options: client, api_key"
    ):
        make_backend("gemini", bogus=1)  # a ValueError naming what it takes, not the constructor's TypeError


def test_a_maneuver_that_does_not_fit_the_scene_is_a_backend_error() -> None:
    # a cut-in for crossing traffic 15 m off the ego's route: no lane to cut in from
    request = make_request("crossing", "cut_in_left")
    with pytest.raises(
        BackendError, match=r"scripted cut-in does not fit this scene: .* 15\.0 m from the ego's route"
    ):
        run(scripted, request)


def test_a_short_horizon_shows_the_start_of_a_cut_in() -> None:
    request = make_request("adjacent_right", dx=5.0, horizon=10)  # 0.6 s: less than the 1-2 s move
    answer = run(scripted, request)
    xy = world(answer, request)
    assert -6.0 < xy[-1, 1] < -2.0 and xy[-1, 1] > xy[0, 1] + 0.05  # moving over, not there yet
    assert "still moving over" in answer.analysis
