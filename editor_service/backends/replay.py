"""``replay``: answers from a recorded edit log, so that a run can be repeated without the VLM, at no cost.

The log is the JSONL the service writes with ``VILTA_EDIT_LOG`` (``editor_service.store``); each line
holds the request, the backend's raw answer and the response. The replayed answer goes through the
normal pipeline (validation, B-spline, fusion, LQR), so changing a post-processing setting and
replaying shows its effect on the same VLM answers.

Matching, in order:

1. **By request id**, when the recorded request has the same maneuver, mode and horizon and the same
   scene (scene distance below ``SAME_SCENE_M``): the recorded answer as it was, so the same request
   gives the same ``T_final``. A recorded edit that had no answer (the VLM failed) fails again, with
   the recorded reason.
2. **The nearest recorded scene** with the same maneuver, mode and horizon, by the scene distance
   below; its waypoints are turned by the difference of the two agents' headings (waypoints are
   relative to the agent's position, so only the direction needs changing) and the analysis says
   which recording was used.
3. Nothing recorded for that maneuver, mode and horizon: ``BackendError`` naming what the log holds
   (the pipeline turns it into a ``fallback``).

**Scene distance** (metres). Both scenes are put in their risky agent's frame (origin at its
position, x along its heading), so that the same encounter elsewhere on the map or facing another
way is near. With ``B`` the agent's ``T_base`` in that frame (its path and speed profile), ``E`` the
ego's position in that frame, ``v`` the ego's speed and ``psi`` the ego's heading relative to the
agent's::

    d = rms_i |B_a[i] - B_b[i]| + |E_a - E_b| + (1 s) * |v_a - v_b| + (5 m/rad) * |wrap(psi_a - psi_b)|

Ties go to the record that came first in the log. Start-up reads the log once (a later record of the
same request id replaces an earlier one); lines that cannot be read are skipped and counted, and a
log with no usable record is a start-up error.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import ValidationError

from editor_service.answer import VlmAnswer
from editor_service.backends.registry import BackendError, register_backend
from proto.edit import EditRequest
from proto.geometry import wrap_angle

if TYPE_CHECKING:
    import httpx

    from editor_service.settings import EditorSettings

log = logging.getLogger(__name__)

SAME_SCENE_M = 1.0
"""[m] a recorded request with the same id but a scene farther than this is another scene (ids repeat
across runs: ``actor-0/ep-000001/enc-0``), so it is matched by distance instead."""
SPEED_WEIGHT_S = 1.0
"""[s] metres of scene distance per m/s of ego speed difference."""
HEADING_WEIGHT_M = 5.0
"""[m/rad] metres of scene distance per radian of relative ego heading difference."""

MatchKey = tuple[str, str, int]
"""(maneuver, mode, horizon): only records with the same key can answer a request."""


@dataclass(frozen=True)
class Scene:
    """A request reduced to what the scene distance compares, in the risky agent's frame."""

    t_base: np.ndarray
    """(N, 2) [m] the agent's ``T_base`` relative to its position, x along its heading."""
    ego: np.ndarray
    """(2,) [m] the ego's position in the same frame."""
    ego_speed: float
    ego_heading: float
    """[rad] the ego's heading relative to the agent's."""
    agent_heading: float
    """[rad] the agent's world heading (to turn a recorded answer into another scene)."""


def _rotation(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def scene_of(
    agent: dict[str, Any], ego: dict[str, Any], t_base_x: list[float], t_base_y: list[float]
) -> Scene:
    """The :class:`Scene` of a request given as plain data (a log line or ``model_dump``)."""
    heading = float(agent["heading"])
    origin = np.array([float(agent["x"]), float(agent["y"])])
    to_agent = _rotation(-heading)
    base = np.stack([np.asarray(t_base_x, float), np.asarray(t_base_y, float)], axis=1) - origin
    ego_xy = np.array([float(ego["x"]), float(ego["y"])]) - origin
    scene = Scene(
        t_base=base @ to_agent.T,
        ego=to_agent @ ego_xy,
        ego_speed=float(ego["speed"]),
        ego_heading=wrap_angle(float(ego["heading"]) - heading),
        agent_heading=heading,
    )
    if not (np.isfinite(scene.t_base).all() and np.isfinite(scene.ego).all()):
        raise ValueError("non-finite scene")
    return scene


def request_scene(request: EditRequest) -> Scene:
    return scene_of(request.risky.model_dump(), request.ego.model_dump(), request.t_base.x, request.t_base.y)


def scene_distance(a: Scene, b: Scene) -> float:
    """The documented scene distance [m] between two scenes of the same horizon."""
    rms = float(np.sqrt(np.mean(np.sum((a.t_base - b.t_base) ** 2, axis=1))))
    return (
        rms
        + float(np.hypot(*(a.ego - b.ego)))
        + SPEED_WEIGHT_S * abs(a.ego_speed - b.ego_speed)
        + HEADING_WEIGHT_M * abs(wrap_angle(a.ego_heading - b.ego_heading))
    )


@dataclass(frozen=True)
class Recording:
    """One usable line of the log."""

    line: int
    request_id: str
    key: MatchKey
    scene: Scene
    answer: VlmAnswer | None
    """``None`` when the recorded backend gave no answer (then ``reason`` says why)."""
    reason: str | None

    @property
    def reusable(self) -> bool:
        """Whether its answer can serve another scene: N finite pairs (a garbage answer replays only
        for its own request, where it reproduces the recorded fallback)."""
        if self.answer is None or len(self.answer.waypoints) != self.key[2]:
            return False
        return all(len(p) == 2 and all(math.isfinite(v) for v in p) for p in self.answer.waypoints)


def _recording(line: int, record: dict[str, Any]) -> Recording:
    request = record["request"]
    answer_data = record.get("answer")
    response = record.get("response") or {}
    t_base = request["t_base"]
    return Recording(
        line=line,
        request_id=str(request["request_id"]),
        key=(str(request["maneuver"]), str(request.get("mode", "edit")), int(request["horizon"])),
        scene=scene_of(request["risky"], request["ego"], t_base["x"], t_base["y"]),
        answer=VlmAnswer.model_validate(answer_data) if answer_data is not None else None,
        reason=response.get("reason"),
    )


def read_log(path: Path) -> tuple[list[Recording], int]:
    """The usable recordings of ``path`` in log order and how many lines were skipped."""
    recordings: list[Recording] = []
    skipped = 0
    with path.open(encoding="utf-8", errors="replace") as lines:
        for number, text in enumerate(lines, start=1):
            if not text.strip():
                continue
            try:
                recordings.append(_recording(number, json.loads(text)))
            except (ValueError, KeyError, TypeError, IndexError, ValidationError) as err:
                skipped += 1
                log.warning("replay log %s line %d skipped: %s: %s", path, number, type(err).__name__, err)
    return recordings, skipped


@register_backend(settings=("VILTA_REPLAY_LOG", "VILTA_EDIT_LOG"))
class ReplayBackend:
    """Answers from a recorded edit log (``VILTA_EDIT_LOG``): same request id, else the nearest scene."""

    name = "replay"
    can_generate = True
    """It replays what was recorded: a ``generate`` request matches only recorded ``generate`` edits."""

    def __init__(self, log_path: Path | str) -> None:
        path = Path(log_path)
        if not path.is_file():
            raise ValueError(
                f"replay log {str(path)!r} does not exist or is not a file; record one first with "
                "VILTA_EDIT_LOG and point VILTA_REPLAY_LOG at it"
            )
        recordings, skipped = read_log(path)
        if not recordings:
            raise ValueError(
                f"replay log {str(path)!r} has no usable edits ({skipped} unreadable lines); "
                "record one with VILTA_EDIT_LOG first"
            )
        self.log_path = path
        self.skipped = skipped
        self.by_id: dict[str, Recording] = {r.request_id: r for r in recordings}
        self.by_key: dict[MatchKey, list[Recording]] = {}
        for recording in recordings:
            if recording.reusable:
                self.by_key.setdefault(recording.key, []).append(recording)
        log.info(
            "replay: %d edits from %s (%d reusable, %d lines skipped)",
            len(recordings),
            path,
            sum(map(len, self.by_key.values())),
            skipped,
        )

    @classmethod
    def from_settings(cls, settings: EditorSettings, client: httpx.AsyncClient) -> ReplayBackend:
        log_path = settings.replay_log or settings.edit_log
        if log_path is None:
            raise ValueError(
                "VILTA_EDITOR_BACKEND=replay needs VILTA_REPLAY_LOG (or VILTA_EDIT_LOG): "
                "the recorded edit log to answer from"
            )
        return cls(log_path)

    def __len__(self) -> int:
        return len(self.by_id)

    def _recorded_keys(self) -> str:
        keys = sorted(self.by_key)
        return ", ".join(f"{m}/{mode}/N={n}" for m, mode, n in keys) or "none with a usable answer"

    def nearest(self, request: EditRequest) -> tuple[Recording, float]:
        """The nearest reusable recording of the request's maneuver, mode and horizon, and its distance."""
        key: MatchKey = (request.maneuver, request.mode, request.horizon)
        candidates = self.by_key.get(key)
        if not candidates:
            raise BackendError(
                f"replay: no recorded edit of maneuver {key[0]!r} in mode {key[1]!r} with horizon {key[2]} "
                f"in {self.log_path.name} (it holds: {self._recorded_keys()})"
            )
        scene = request_scene(request)
        distances = [scene_distance(scene, c.scene) for c in candidates]
        best = int(np.argmin(distances))  # the first of equals: log order
        return candidates[best], distances[best]

    async def edit(self, request: EditRequest) -> VlmAnswer:
        recorded = self.by_id.get(request.request_id)
        if recorded is not None and recorded.key == (request.maneuver, request.mode, request.horizon):
            distance = scene_distance(request_scene(request), recorded.scene)
            if distance <= SAME_SCENE_M:
                if recorded.answer is None:
                    raise BackendError(
                        f"replay: the recorded edit {request.request_id!r} had no answer "
                        f"({recorded.reason or 'no reason recorded'})"
                    )
                return recorded.answer
            log.info(
                "replay: request id %r was recorded for another scene (%.1f m away); matching by scene",
                request.request_id,
                distance,
            )
        found, distance = self.nearest(request)
        assert found.answer is not None  # reusable
        turn = _rotation(request.risky.heading - found.scene.agent_heading)
        waypoints = np.round(np.asarray(found.answer.waypoints, float) @ turn.T, 3) + 0.0  # no "-0.0"
        return found.answer.model_copy(
            update={
                "waypoints": waypoints.tolist(),
                "analysis": f"[replay of {found.request_id!r}, scene distance {distance:.2f} m] "
                f"{found.answer.analysis}",
            }
        )
