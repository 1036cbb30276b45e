"""From the world to an ``EditRequest``: states, past trajectories, ``T_base``, lanes and the picture.

The picture is the VLM's view (:func:`actors.bev.vlm_view_png`, paper colours) with the ego's
future route (green), the risky agent's past trajectory (orange) and, in mode ``edit`` only,
``T_base`` (cyan); in a joint encounter each further risky agent (R2, R3, ...) is marked in its
own colour (:data:`actors.bev.COLOR_CO_RISKY`) with its past and ``T_base`` drawn alike. Mode
``generate`` (the w/o-VLE ablation) must not show the VLM ``T_base``: the request still carries it
(the editor falls back to it), but the picture does not draw it and the prompt does not quote it.
"""

from __future__ import annotations

import base64
from collections.abc import Sequence

import numpy as np

from actors.adversary.risky import RiskyChoice
from actors.adversary.tbase import candidate_paths, lane_path, route_lanes, t_base
from actors.bev import Box, vlm_view_png
from actors.worldview import WorldView
from proto.edit import (
    BevImage,
    CoAgent,
    EditMode,
    EditRequest,
    PostprocessStages,
    Trajectory,
    VehicleSpec,
    VehicleState,
)

VLM_SCALE = 0.25
"""[m/px] Resolution of the VLM's picture."""
VLM_HALF_EXTENT = 40.0
"""[m] The picture shows this far from the ego in each direction (an 80 m square)."""
COLOR_PAST = (0, 140, 255)  # orange (BGR)
COLOR_T_BASE = (255, 255, 0)  # cyan (BGR)
NEARBY_RADIUS = 40.0
"""[m] Cars this close to the ego are listed in the request."""


def _state(v) -> VehicleState:
    lane = tuple(v.lane_index) if v.lane_index is not None else None
    return VehicleState(
        x=float(v.position[0]),
        y=float(v.position[1]),
        heading=float(v.heading),
        speed=max(0.0, float(v.speed)),
        length=float(v.LENGTH),
        width=float(v.WIDTH),
        lane=lane,
    )


def _past(rows: np.ndarray, fps: float) -> Trajectory:
    return Trajectory(
        fps=fps,
        x=rows[:, 0].tolist(),
        y=rows[:, 1].tolist(),
        heading=rows[:, 2].tolist(),
        speed=np.maximum(rows[:, 3], 0.0).tolist(),
    )


def agent_spec(vehicle) -> VehicleSpec:
    """The risky car's limits: highway-env's vehicle model (steering, IDM's acceleration)."""
    return VehicleSpec(
        max_steering_rad=float(getattr(vehicle, "MAX_STEERING_ANGLE", np.pi / 3)),
        max_acceleration=float(getattr(vehicle, "ACC_MAX", 6.0)),
        max_deceleration=8.0,
        max_speed=15.0,
        wheelbase=float(vehicle.LENGTH),
    )


def _agent_scene(env: WorldView, agent, horizon: int, fps: float) -> tuple[np.ndarray, np.ndarray, float]:
    """A risky agent's past (T, 4), its ``T_base`` (N, 2) and the reach of its lanes [m]."""
    network = env.road.network
    agent_past = env.past(agent)
    reach = max(agent.speed, 3.0) * horizon / fps + 20.0
    lanes = route_lanes(network, agent.lane_index, getattr(agent, "route", None))
    map_path = lane_path(network, lanes, agent.position, reach)
    base = t_base(
        float(agent.position[0]),
        float(agent.position[1]),
        float(agent.heading),
        float(agent.speed),
        agent_past[:, 2],
        map_path,
        horizon,
        fps,
    )
    return agent_past, base, reach


def _lanes(env: WorldView, agent, reach: float) -> list[list[list[float]]]:
    return [
        p.round(3).tolist()
        for p in candidate_paths(env.road.network, agent.lane_index, agent.position, reach)
    ]


def _box(v) -> Box:
    return Box(v.position[0], v.position[1], v.heading, v.LENGTH, v.WIDTH)


def build_request(
    env: WorldView,
    choice: RiskyChoice,
    *,
    request_id: str,
    actor_id: str = "local",
    horizon: int = 40,
    mode: EditMode = "edit",
    postprocess: PostprocessStages | None = None,
    seed: int = 0,
    co_choices: Sequence[RiskyChoice] = (),
    others: Sequence | None = None,
) -> tuple[EditRequest, np.ndarray]:
    """The request for an encounter, and R1's ``T_base`` as an (N, 2) array.

    ``co_choices``: a joint encounter's further risky agents, sent as co-agents ``R2``, ``R3``, ...
    in this order; the picture marks each in its colour (:data:`actors.bev.COLOR_CO_RISKY`) with its
    past and, in mode ``edit``, its ``T_base``, and none of them is listed in ``nearby``.
    ``others``: ``env.others()`` now, where the caller has listed them already (the choices' indices
    point into it); listed here otherwise."""
    fps = float(env.config["simulation_frequency"])
    ego = env.vehicle
    cars = env.others() if others is None else others
    agent = cars[choice.vehicle_index]
    agent_past, base, reach = _agent_scene(env, agent, horizon, fps)
    route_ahead = env.route.points_ahead(80)
    paths = [(agent_past[:, :2], COLOR_PAST)] + ([(base, COLOR_T_BASE)] if mode == "edit" else [])
    co_vehicles = [cars[c.vehicle_index] for c in co_choices]
    risky_cars = [agent, *co_vehicles]
    traffic = [v for v in cars if not any(v is r for r in risky_cars)]
    co_agents: list[CoAgent] = []
    co_boxes: list[tuple[str, Box]] = []
    for k, (co_choice, vehicle) in enumerate(zip(co_choices, co_vehicles, strict=True)):
        agent_id = f"R{k + 2}"
        past, co_base, co_reach = _agent_scene(env, vehicle, horizon, fps)
        paths += [(past[:, :2], COLOR_PAST)] + ([(co_base, COLOR_T_BASE)] if mode == "edit" else [])
        co_boxes.append((agent_id, _box(vehicle)))
        co_agents.append(
            CoAgent(
                agent_id=agent_id,
                maneuver=co_choice.maneuver,
                relative_mode=co_choice.relative_mode,
                state=_state(vehicle),
                past=_past(past, fps),
                spec=agent_spec(vehicle),
                candidate_lanes=_lanes(env, vehicle, co_reach),
                t_base=Trajectory(fps=fps, x=co_base[:, 0].tolist(), y=co_base[:, 1].tolist()),
            )
        )
    raster = env.vlm_raster()
    png = vlm_view_png(
        raster,
        _box(ego),
        [_box(v) for v in traffic],
        _box(agent),
        route_ahead,
        paths=paths,
        half_extent_m=VLM_HALF_EXTENT,
        co_risky=co_boxes,
    )
    side = round(2 * VLM_HALF_EXTENT / raster.scale)
    nearby = [_state(v) for v in traffic if np.linalg.norm(v.position - ego.position) < NEARBY_RADIUS]
    request = EditRequest(
        request_id=request_id,
        actor_id=actor_id,
        episode_id=env.episode.episode_id,
        time_s=float(env.steps / fps),
        fps=fps,
        horizon=horizon,
        mode=mode,
        maneuver=choice.maneuver,
        maneuver_requested=choice.requested,
        relative_mode=choice.relative_mode,
        is_intersection=choice.is_intersection,
        seed=seed,
        bev=BevImage(
            png_base64=base64.b64encode(png).decode("ascii"),
            scale_m_per_px=raster.scale,
            width_px=side,
            height_px=side,
            centre_x=float(ego.position[0]),
            centre_y=float(ego.position[1]),
        ),
        ego=_state(ego),
        ego_past=_past(env.past(ego), fps),
        ego_route=route_ahead.round(3).tolist(),
        risky=_state(agent),
        risky_past=_past(agent_past, fps),
        risky_spec=agent_spec(agent),
        candidate_lanes=_lanes(env, agent, reach),
        nearby=nearby,
        t_base=Trajectory(fps=fps, x=base[:, 0].tolist(), y=base[:, 1].tolist()),
        postprocess=postprocess or PostprocessStages(),
        co_agents=co_agents,
    )
    return request, base
