"""Transition chunks (actor -> learner on ``vilta/transitions/{actor_id}``) and the control message.

A chunk is ``T`` consecutive steps of *one* env inside *one* episode, with ``T + 1`` observations
(``obs[t]`` and ``obs[t + 1]`` frame step ``t``), so every frame travels once. A chunk ends at ``T``
steps or when its episode ends (then ``terminated`` or ``truncated`` is true at its last step).

Wire format: ``uint32`` little-endian header length, the JSON header, then the raw arrays in the
header's order. Observation keys named in ``binary`` hold only 0 and 255 and travel bit-packed
(8x fewer bytes for the BEV raster). Loss accounting (docs/architecture.md, "The flow of one
transition chunk"): ``actor_id``,
``incarnation`` (new at every actor start) and ``seq`` (0, 1, 2, ... per incarnation); a gap in
``seq`` within one incarnation is a lost chunk::

    chunk = TransitionChunk(actor_id="0", incarnation=inc, seq=7, policy_version=3, obs={...}, ...)
    session.put(transitions_key("0"), chunk.encode())       # actor
    chunk = TransitionChunk.decode(sample.payload.to_bytes())  # learner
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

CHUNK_FORMAT = 1


class EpisodeSummary(BaseModel):
    """One finished episode, as its actor saw it (the paper's metrics, defined in
    ``services/metrics_table.py``)."""

    model_config = ConfigDict(extra="forbid")

    episode_id: str
    kind: Literal["normal", "challenging"]
    map: str
    actor_id: str
    episode_return: float
    steps: int
    route_completion: float
    distance_m: float
    collided: bool
    collision_speed_kmh: float
    avg_speed_kmh: float
    end_reason: str | None
    edits: dict[str, int] = Field(default_factory=dict)
    """Encounters by status (``edited``, ``fallback``, ...)."""
    policy_version: int


@dataclass
class TransitionChunk:
    actor_id: str
    incarnation: str
    seq: int
    policy_version: int
    obs: dict[str, np.ndarray]
    """Each ``(T + 1, ...)``; a plain vector observation is under ``"vector"``."""
    action: np.ndarray
    """``(T, A)`` float32: the policy's raw action (before the env's smoothing)."""
    reward: np.ndarray
    """``(T,)`` float32."""
    terminated: np.ndarray
    """``(T,)`` bool."""
    truncated: np.ndarray
    """``(T,)`` bool."""
    episodes: list[EpisodeSummary] = field(default_factory=list)
    """Summaries of the episodes that ended inside this chunk."""
    binary: tuple[str, ...] = ()
    """Observation keys that hold only 0/255 and travel bit-packed."""

    @property
    def steps(self) -> int:
        return int(self.action.shape[0])

    def validate(self) -> None:
        t = self.steps
        if t < 1:
            raise ValueError("a chunk needs at least one step")
        for key, value in self.obs.items():
            if value.shape[0] != t + 1:
                raise ValueError(
                    f"obs[{key!r}] has {value.shape[0]} frames; a chunk of {t} steps needs {t + 1}"
                )
        for name in ("reward", "terminated", "truncated"):
            if getattr(self, name).shape != (t,):
                raise ValueError(f"{name} has shape {getattr(self, name).shape}; expected ({t},)")
        for key in self.binary:
            if key not in self.obs:
                raise ValueError(f"binary key {key!r} is not an observation key ({sorted(self.obs)})")

    def encode(self) -> bytes:
        self.validate()
        arrays: list[tuple[str, np.ndarray]] = []
        specs: list[dict] = []
        for key in sorted(self.obs):
            value = np.ascontiguousarray(self.obs[key])
            packed = key in self.binary
            if packed:
                if value.dtype != np.uint8:
                    raise ValueError(f"binary obs {key!r} must be uint8 0/255, not {value.dtype}")
                wire = np.packbits(value.reshape(value.shape[0], -1) > 127, axis=1)
            else:
                wire = value
            arrays.append((f"obs/{key}", wire))
            specs.append(
                {"name": f"obs/{key}", "dtype": value.dtype.str, "shape": list(value.shape), "packed": packed}
            )
        for name, dtype in (
            ("action", np.float32),
            ("reward", np.float32),
            ("terminated", np.bool_),
            ("truncated", np.bool_),
        ):
            value = np.ascontiguousarray(getattr(self, name), dtype=dtype)
            arrays.append((name, value))
            specs.append(
                {"name": name, "dtype": value.dtype.str, "shape": list(value.shape), "packed": False}
            )
        header = {
            "format": CHUNK_FORMAT,
            "actor_id": self.actor_id,
            "incarnation": self.incarnation,
            "seq": self.seq,
            "policy_version": self.policy_version,
            "episodes": [e.model_dump(mode="json") for e in self.episodes],
            "arrays": [s | {"nbytes": a.nbytes} for s, (_, a) in zip(specs, arrays, strict=True)],
        }
        head = json.dumps(header, separators=(",", ":")).encode()
        return b"".join([struct.pack("<I", len(head)), head, *(a.tobytes() for _, a in arrays)])

    @classmethod
    def decode(cls, payload: bytes | memoryview) -> TransitionChunk:
        """The chunk in ``payload``; ``ValueError`` naming what is wrong for anything malformed."""
        view = memoryview(payload)
        if len(view) < 4:
            raise ValueError("transition chunk shorter than its 4-byte header length")
        (size,) = struct.unpack_from("<I", view, 0)
        if 4 + size > len(view):
            raise ValueError(
                f"transition chunk header of {size} bytes runs past the {len(view)}-byte payload"
            )
        try:
            header = json.loads(bytes(view[4 : 4 + size]))
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f"transition chunk header is not JSON: {err}") from err
        if header.get("format") != CHUNK_FORMAT:
            raise ValueError(
                f"transition chunk format {header.get('format')!r}; this build reads {CHUNK_FORMAT}"
            )
        offset = 4 + size
        values: dict[str, np.ndarray] = {}
        binary: list[str] = []
        for spec in header["arrays"]:
            nbytes = int(spec["nbytes"])
            if offset + nbytes > len(view):
                raise ValueError(f"transition chunk truncated in array {spec['name']!r}")
            raw = view[offset : offset + nbytes]
            offset += nbytes
            shape = tuple(spec["shape"])
            if spec["packed"]:
                flat = int(np.prod(shape[1:]))
                bits = np.frombuffer(raw, dtype=np.uint8).reshape(shape[0], -1)
                value = (np.unpackbits(bits, axis=1, count=flat) * np.uint8(255)).reshape(shape)
                binary.append(spec["name"].removeprefix("obs/"))
            else:
                value = np.frombuffer(raw, dtype=np.dtype(spec["dtype"])).reshape(shape)
            values[spec["name"]] = value
        if offset != len(view):
            raise ValueError(f"transition chunk has {len(view) - offset} trailing bytes")
        chunk = cls(
            actor_id=str(header["actor_id"]),
            incarnation=str(header["incarnation"]),
            seq=int(header["seq"]),
            policy_version=int(header["policy_version"]),
            obs={k.removeprefix("obs/"): v for k, v in values.items() if k.startswith("obs/")},
            action=values["action"],
            reward=values["reward"],
            terminated=values["terminated"],
            truncated=values["truncated"],
            episodes=[EpisodeSummary.model_validate(e) for e in header["episodes"]],
            binary=tuple(binary),
        )
        chunk.validate()
        return chunk


class ControlMessage(BaseModel):
    """On ``vilta/control``. How a finite run ends: the learner, at its step budget, sends ``drain``;
    each actor stops acting, flushes its chunks and answers ``drained`` with the chunks it sent per
    incarnation, and repeats it until the learner answers ``received`` (the same ``actor_id`` and
    ``sent``); the learner waits until it holds them all (or a grace period ends), checkpoints and
    exits. An actor stopped by a signal drains and reports the same way, so a learner that goes on
    knows what it sent. ``stop`` = everyone stops now; ``ratio`` = the scheduler's new challenging
    ratio."""

    model_config = ConfigDict(extra="forbid")

    command: Literal["drain", "drained", "received", "stop", "ratio"]
    ratio: int | None = Field(None, ge=0)
    actor_id: str | None = None
    """Who sends ``drained`` (with ``received``: whose report it answers)."""
    sent: dict[str, int] = Field(default_factory=dict)
    """With ``drained``: chunks sent per incarnation (sequence numbers 0 .. n-1); with ``received``:
    the report's, as it was received."""
    dropped: int = 0
    """With ``drained``: chunks the actor dropped itself (its buffer was full while no learner)."""
    reason: str = ""

    @classmethod
    def parse(cls, payload: bytes) -> ControlMessage | None:
        """The message in ``payload``, or None where it is not a valid one: every listener on
        ``vilta/control`` ignores what it cannot read (not its to judge; the sender logs its own
        mistakes)."""
        try:
            return cls.model_validate_json(payload)
        except ValueError:  # pydantic's ValidationError is a ValueError
            return None
