"""The edit contract: what an actor sends the editor (``EditRequest``) and gets back (``EditResponse``).

Frames and units: world frame x east, y north (metres, y up), headings in radians from +x
counter-clockwise, speeds in m/s. Trajectories are sampled at ``fps`` frames per second. A future
trajectory of horizon N has N frames; frame 0 is the current state (the request's ``time_s``) and
frame k is k / fps seconds later. Past trajectories end at the current state (last frame = now).
VLM waypoints are N (x, y) pairs relative to the risky agent's current position, so the first one
is (0, 0).

Joint encounters (``co_agents``, schema 1.2): the request's own ``risky`` car is agent ``R1``; each
co-agent (``R2``, ``R3``, ...) carries the same per-agent fields (state, past, spec, lanes, ``T_base``,
maneuver). With no co-agents a request is exactly a 1.1 single-agent request.

Versioning: every message carries ``schema_version``; a peer receiving another major version
rejects it with an error that names both versions (:func:`check_schema_version`).
"""

from __future__ import annotations

import math
from concurrent.futures import Future
from typing import Annotated, Literal, Protocol, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from proto.episode import LaneId
from proto.maneuvers import Maneuver, RelativeMode

SCHEMA_VERSION = "1.2"
"""Major.minor: a different major version is incompatible."""

EditMode = Literal["edit", "generate"]
"""``edit``: the VLM edits ``T_base`` (VILTA); ``generate``: it writes a trajectory without seeing
``T_base`` (the paper's w/o-VLE ablation)."""

EditStatus = Literal["edited", "fallback"]
RiskLevel = Literal["High", "Medium", "Low"]

Point = Annotated[list[float], Field(min_length=2, max_length=2)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _config(*examples: dict) -> ConfigDict:
    """Strict models (no unknown fields, no NaN/inf) with schema examples that are valid instances."""
    return ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": list(examples)})


# A 1x1 black PNG: enough for the schema examples to be valid instances.
_PNG_1PX = "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAAAAAA6fptVAAAACklEQVR4nGNgAAAAAgABSK+kcQAAAABJRU5ErkJggg=="
_EXAMPLE_BEV = {
    "png_base64": _PNG_1PX,
    "scale_m_per_px": 0.5,
    "width_px": 1,
    "height_px": 1,
    "centre_x": 10.0,
    "centre_y": -2.0,
}
_EXAMPLE_T_BASE = {
    "fps": 15.0,
    "x": [30.4, 30.8, 31.2, 31.6],
    "y": [-2.0, -2.0, -2.0, -2.0],
    "heading": [0.0, 0.0, 0.0, 0.0],
    "speed": [6.0, 6.0, 6.0, 6.0],
}
_EXAMPLE_REQUEST = {
    "schema_version": "1.0",
    "request_id": "actor-0/ep-000001/enc-0",
    "actor_id": "actor-0",
    "episode_id": "ep-000001",
    "time_s": 12.4,
    "fps": 15.0,
    "horizon": 4,
    "mode": "edit",
    "maneuver": "sudden_brake",
    "relative_mode": "same_ahead",
    "is_intersection": False,
    "seed": 7,
    "bev": _EXAMPLE_BEV,
    "ego": {"x": 10.0, "y": -2.0, "heading": 0.0, "speed": 6.0},
    "ego_past": {"fps": 15.0, "x": [9.2, 9.6, 10.0], "y": [-2.0, -2.0, -2.0]},
    "ego_route": [[10.0, -2.0], [40.0, -2.0]],
    "risky": {"x": 30.0, "y": -2.0, "heading": 0.0, "speed": 6.0},
    "risky_past": {"fps": 15.0, "x": [29.2, 29.6, 30.0], "y": [-2.0, -2.0, -2.0]},
    "candidate_lanes": [[[30.0, -2.0], [60.0, -2.0]]],
    "t_base": _EXAMPLE_T_BASE,
}
_EXAMPLE_RESPONSE = {
    "schema_version": "1.0",
    "request_id": "actor-0/ep-000001/enc-0",
    "status": "edited",
    "risk_level": "High",
    "risk_category": "sudden_brake",
    "is_intersection": False,
    "analysis": "The lead car brakes hard in the ego's lane.",
    "t_edit": {"fps": 15.0, "x": [30.4, 30.7, 30.9, 31.0], "y": [-2.0, -2.0, -2.0, -2.0]},
    "t_final": {
        "fps": 15.0,
        "x": [30.4, 30.7, 30.9, 31.0],
        "y": [-2.0, -2.0, -2.0, -2.0],
        "heading": [0.0, 0.0, 0.0, 0.0],
        "speed": [5.5, 4.8, 4.0, 3.2],
        "steering": [0.0, 0.0, 0.0, 0.0],
        "acceleration": [-8.0, -8.0, -8.0, -8.0],
    },
    "backend": "scripted",
    "timings_ms": {"backend": 0.4, "postprocess": 1.1, "total": 1.6},
}


def check_schema_version(version: str) -> None:
    """Raise ``ValueError`` naming both versions if ``version`` is not compatible with ours."""
    if version.split(".")[0] != SCHEMA_VERSION.split(".")[0]:
        raise ValueError(
            f"schema_version {version!r} is not compatible with this peer's {SCHEMA_VERSION!r} "
            "(the major versions differ); upgrade the older side"
        )


class VehicleState(_Model):
    """One vehicle now."""

    model_config = _config(
        {
            "x": 12.0,
            "y": -2.0,
            "heading": 0.0,
            "speed": 6.5,
            "length": 5.0,
            "width": 2.0,
            "lane": ["x0y0.E.out", "x1y0.W.in", 0],
        }
    )

    x: float = Field(description="[m]")
    y: float = Field(description="[m]")
    heading: float = Field(description="[rad], from +x counter-clockwise")
    speed: float = Field(ge=0.0, description="[m/s]")
    length: float = Field(5.0, gt=0.0, description="[m]")
    width: float = Field(2.0, gt=0.0, description="[m]")
    lane: LaneId | None = Field(None, description="Road-network lane it is on, if known")


class VehicleSpec(_Model):
    """Kinematic limits of a vehicle (highway-env's kinematic bicycle)."""

    model_config = _config(
        {
            "max_steering_rad": 1.0472,
            "max_acceleration": 6.0,
            "max_deceleration": 8.0,
            "max_speed": 15.0,
            "wheelbase": 5.0,
        }
    )

    max_steering_rad: float = Field(math.pi / 3, gt=0.0, le=math.pi / 2, description="[rad]")
    max_acceleration: float = Field(6.0, gt=0.0, description="[m/s^2]")
    max_deceleration: float = Field(8.0, gt=0.0, description="[m/s^2], a positive number")
    max_speed: float = Field(15.0, gt=0.0, description="[m/s]")
    wheelbase: float = Field(5.0, gt=0.0, description="[m] (highway-env: the vehicle length)")


class Trajectory(_Model):
    """Frames at ``fps``: positions and, when known, heading, speed, steering and acceleration."""

    model_config = _config(
        {
            "fps": 15.0,
            "x": [0.0, 0.4, 0.8],
            "y": [0.0, 0.0, 0.0],
            "heading": [0.0, 0.0, 0.0],
            "speed": [6.0, 6.0, 6.0],
        }
    )

    fps: float = Field(gt=0.0, description="Frames per second")
    x: list[float] = Field(description="[m] world frame")
    y: list[float] = Field(description="[m] world frame")
    heading: list[float] | None = Field(None, description="[rad]")
    speed: list[float] | None = Field(None, description="[m/s]")
    steering: list[float] | None = Field(None, description="[rad] front-wheel angle")
    acceleration: list[float] | None = Field(None, description="[m/s^2]")

    @model_validator(mode="after")
    def _same_lengths(self) -> Trajectory:
        n = len(self.x)
        for name in ("y", "heading", "speed", "steering", "acceleration"):
            values = getattr(self, name)
            if values is not None and len(values) != n:
                raise ValueError(f"trajectory field {name!r} has {len(values)} frames, x has {n}")
        return self

    def __len__(self) -> int:
        return len(self.x)

    def xy(self) -> np.ndarray:
        """The positions as an (N, 2) float array [m], world frame."""
        return np.stack([np.asarray(self.x, float), np.asarray(self.y, float)], axis=1)


class PostprocessStages(_Model):
    """Which post-processing stages the editor runs (all off = the w/o-PP ablation)."""

    model_config = _config({"bspline": True, "fusion": True, "lqr": True, "fusion_m": 6.0})

    bspline: bool = Field(True, description="B-spline smoothing of T_edit -> T_B")
    fusion: bool = Field(True, description="Sigmoid fusion of T_B with T_base -> T_curve")
    lqr: bool = Field(True, description="LQR tracking on the kinematic bicycle -> T_final")
    fusion_m: float = Field(6.0, gt=0.0, description="Weighting factor M of the sigmoid fusion")


class BevImage(_Model):
    """The picture the VLM sees."""

    model_config = _config(_EXAMPLE_BEV)

    png_base64: str = Field(description="PNG, base64 (standard alphabet, padded)")
    scale_m_per_px: float = Field(gt=0.0)
    width_px: int = Field(gt=0)
    height_px: int = Field(gt=0)
    centre_x: float = Field(description="[m] world x of the image centre (the ego)")
    centre_y: float = Field(description="[m] world y of the image centre (the ego)")
    frame: str = Field(
        "north-up: column grows with world x, row grows with -y; the image centre is the ego",
        description="How image pixels map to the world",
    )


PRIMARY_AGENT_ID = "R1"
"""The id of a request's own risky car (``EditRequest.risky``) in a joint encounter."""

MAX_CO_AGENTS = 3
"""A joint encounter has at most 1 + this many risky agents."""


class CoAgent(_Model):
    """A further risky agent of a joint encounter: the per-agent fields of :class:`EditRequest`."""

    agent_id: str = Field(pattern=r"^R[2-9]$", description="'R2', 'R3', ... (the request's own car is R1)")
    maneuver: Maneuver
    relative_mode: RelativeMode
    state: VehicleState
    past: Trajectory
    spec: VehicleSpec = Field(default_factory=VehicleSpec)
    candidate_lanes: list[list[Point]] = Field(description="Centre lines it could follow [m]")
    t_base: Trajectory = Field(description="Its rule-based future (always sent)")


class EditRequest(_Model):
    """A scene for the editor: edit (or generate) the risky agent's next ``horizon`` frames."""

    model_config = _config(_EXAMPLE_REQUEST)

    schema_version: str = SCHEMA_VERSION
    request_id: str = Field(min_length=1, max_length=128)
    actor_id: str = Field(min_length=1, max_length=64)
    episode_id: str = Field(min_length=1, max_length=128)
    time_s: float = Field(ge=0.0, description="Simulation time of the scene")
    fps: float = Field(gt=0.0)
    horizon: int = Field(ge=4, le=400, description="N future frames")
    mode: EditMode = "edit"
    maneuver: Maneuver
    maneuver_requested: bool = Field(
        False,
        description="`maneuver` is learned threat selection's draw (the scheduler's bandit), not read "
        "off the table: the prompt names it as the requested maneuver",
    )
    relative_mode: RelativeMode
    is_intersection: bool
    seed: int = Field(0, ge=0, description="For deterministic backends")
    bev: BevImage
    ego: VehicleState
    ego_past: Trajectory
    ego_route: list[Point] = Field(description="The ego's future route centre line [m]")
    risky: VehicleState
    risky_past: Trajectory
    risky_spec: VehicleSpec = Field(default_factory=VehicleSpec)
    candidate_lanes: list[list[Point]] = Field(
        description="Centre lines the risky agent could follow from where it is [m]"
    )
    nearby: list[VehicleState] = Field(default_factory=list, description="Other cars near the ego")
    t_base: Trajectory = Field(description="The rule-based future (always sent)")
    postprocess: PostprocessStages = Field(default_factory=PostprocessStages)
    co_agents: list[CoAgent] = Field(
        default_factory=list,
        max_length=MAX_CO_AGENTS,
        description="The other risky agents of a joint encounter (R2, R3, ...); empty: one risky agent",
    )

    @field_validator("schema_version")
    @classmethod
    def _compatible(cls, value: str) -> str:
        check_schema_version(value)
        return value

    @model_validator(mode="after")
    def _horizon_matches(self) -> EditRequest:
        if len(self.t_base) != self.horizon:
            raise ValueError(f"t_base has {len(self.t_base)} frames but horizon is {self.horizon}")
        ids = [PRIMARY_AGENT_ID]
        for co in self.co_agents:
            if len(co.t_base) != self.horizon:
                raise ValueError(
                    f"co-agent {co.agent_id}: t_base has {len(co.t_base)} frames, horizon is {self.horizon}"
                )
            if co.agent_id in ids:
                raise ValueError(
                    f"agent id {co.agent_id!r} appears twice; ids must be distinct (R2, R3, ...)"
                )
            ids.append(co.agent_id)
        return self

    @property
    def agent_ids(self) -> list[str]:
        """``['R1']`` for one risky agent; ``['R1', 'R2', ...]`` for a joint encounter."""
        return [PRIMARY_AGENT_ID] + [co.agent_id for co in self.co_agents]

    @property
    def joint_maneuver(self) -> str:
        """The maneuvers of all risky agents joined by ``+``, e.g. ``sudden_brake+cut_in_left``."""
        return "+".join([self.maneuver] + [co.maneuver for co in self.co_agents])

    def agent_view(self, agent_id: str) -> EditRequest:
        """The single-agent request for one risky agent of this one: that agent as ``risky`` (its
        state, past, spec, lanes, ``T_base``, maneuver), the other risky agents listed in ``nearby``,
        no co-agents. ``agent_view('R1')`` of a single-agent request equals the request."""
        if agent_id == PRIMARY_AGENT_ID:
            if not self.co_agents:
                return self
            others = [co.state for co in self.co_agents]
            return self.model_copy(update={"co_agents": [], "nearby": [*self.nearby, *others]})
        for co in self.co_agents:
            if co.agent_id == agent_id:
                break
        else:
            raise ValueError(f"no agent {agent_id!r} in this request; it has {self.agent_ids}")
        others = [self.risky] + [c.state for c in self.co_agents if c.agent_id != agent_id]
        return self.model_copy(
            update={
                "co_agents": [],
                "nearby": [*self.nearby, *others],
                "risky": co.state,
                "risky_past": co.past,
                "risky_spec": co.spec,
                "candidate_lanes": co.candidate_lanes,
                "t_base": co.t_base,
                "maneuver": co.maneuver,
                "relative_mode": co.relative_mode,
            }
        )


class TokenUsage(_Model):
    model_config = _config(
        {"prompt_tokens": 1800, "completion_tokens": 420, "total_tokens": 2220, "cost_usd": 0.0016}
    )

    prompt_tokens: int = Field(0, ge=0)
    completion_tokens: int = Field(0, ge=0)
    total_tokens: int = Field(0, ge=0)
    cost_usd: float = Field(0.0, ge=0.0, description="Estimated, from the configured prices")


class CoAgentEdit(_Model):
    """The editor's answer for one co-agent of a joint encounter (``T_final`` always there)."""

    agent_id: str = Field(pattern=r"^R[2-9]$")
    status: EditStatus
    reason: str | None = Field(None, description="Why this agent fell back (None when edited)")
    maneuver: str | None = Field(None, description="The maneuver it was asked for")
    t_edit: Trajectory | None = None
    t_final: Trajectory


class EditResponse(_Model):
    """The editor's answer. ``T_final`` is always there (from ``T_base`` on a fallback)."""

    model_config = _config(_EXAMPLE_RESPONSE)

    schema_version: str = SCHEMA_VERSION
    request_id: str
    status: EditStatus
    reason: str | None = Field(None, description="Why a fallback happened (None when edited)")
    risk_level: RiskLevel | None = None
    risk_category: str | None = None
    is_intersection: bool | None = None
    analysis: str | None = None
    t_edit: Trajectory | None = Field(None, description="The backend's raw trajectory (world frame)")
    t_final: Trajectory
    backend: str
    timings_ms: dict[str, float] = Field(default_factory=dict)
    usage: TokenUsage | None = None
    co_agents: list[CoAgentEdit] = Field(
        default_factory=list,
        description="One entry per co-agent of the request, in its order; the top-level fields are R1's",
    )
    joint_reason: str | None = Field(
        None, description="What the joint check changed and why (e.g. two adversaries in contact)"
    )

    @field_validator("schema_version")
    @classmethod
    def _compatible(cls, value: str) -> str:
        check_schema_version(value)
        return value

    def co_edit(self, agent_id: str) -> CoAgentEdit:
        """The edit of co-agent ``agent_id`` (``R2``, ``R3``, ...); ``KeyError`` naming the id and the
        ids present where this response has no entry for it."""
        for entry in self.co_agents:
            if entry.agent_id == agent_id:
                return entry
        present = [entry.agent_id for entry in self.co_agents]
        raise KeyError(f"the response has no co-agent {agent_id!r}; its co-agents are {present}")


@runtime_checkable
class EditSource(Protocol):
    """Where an env gets its edits: in-process, or over Zenoh.

    >>> future = source.submit(request)   # returns at once
    >>> ...                               # the env keeps its frame frozen meanwhile
    >>> response = future.result(timeout=deadline_s)
    """

    def submit(self, request: EditRequest) -> Future[EditResponse]: ...
