"""The overlay picture of an edit, in the style of the paper's figure "Trajectory visualization and
empirical analysis", drawn on the request's own BEV image.

``T_base`` cyan, ``T_edit`` red, ``T_B`` green, ``T_curve`` yellow, ``T_final`` pink.

A joint encounter (a request with co-agents) is drawn per agent instead: each agent in the colour the
picture fills its car with (:data:`proto.palette.AGENT_COLOURS`: R1 yellow, R2 orange, R3 red, R4
purple), its ``T_base`` thin and pale, its
``T_final`` thick, its id written at its current position, and a legend in the top-left corner that
names the joint maneuver and each agent's maneuver and status.
"""

from __future__ import annotations

import base64
import zlib

import cv2
import numpy as np

from editor_service.pipeline import EditOutcome
from proto.edit import BevImage, EditRequest
from proto.palette import AGENT_COLOURS

COLOURS = {  # BGR
    "t_base": (255, 255, 0),
    "t_edit": (0, 0, 255),
    "t_b": (0, 255, 0),
    "t_curve": (0, 255, 255),
    "t_final": (180, 105, 255),
}

_WHITE = (255, 255, 255)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_FONT_SCALE = 0.35
_LINE_PX = 12

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def check_png(bev: BevImage) -> bytes:
    """The PNG bytes of ``bev``, checked cheaply (base64, signature, a valid IHDR chunk with its CRC);
    ``ValueError`` naming the problem otherwise. Decoding every pixel would cost more than an edit."""
    try:
        data = base64.b64decode(bev.png_base64, validate=True)
    except ValueError as err:
        raise ValueError(f"bev.png_base64 is not valid base64: {err}") from None
    if not data.startswith(PNG_SIGNATURE):
        raise ValueError("bev.png_base64 does not hold a PNG image (wrong signature)")
    header = data[8:33]
    if len(header) < 25 or header[4:8] != b"IHDR" or int.from_bytes(header[0:4], "big") != 13:
        raise ValueError("bev.png_base64 holds a truncated PNG (no IHDR chunk)")
    if zlib.crc32(header[4:21]) != int.from_bytes(header[21:25], "big"):
        raise ValueError("bev.png_base64 holds a corrupt PNG (IHDR checksum mismatch)")
    width, height = int.from_bytes(header[8:12], "big"), int.from_bytes(header[12:16], "big")
    if width == 0 or height == 0:
        raise ValueError("bev.png_base64 holds an empty PNG (zero width or height)")
    return data


def decode_png(bev: BevImage) -> np.ndarray:
    """The BEV as a BGR image; ``ValueError`` naming the problem if it is not base64 PNG."""
    data = check_png(bev)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("bev.png_base64 holds a PNG that cannot be decoded")
    return image


def _to_px(bev: BevImage, image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    col = (xy[:, 0] - bev.centre_x) / bev.scale_m_per_px + w / 2
    row = h / 2 - (xy[:, 1] - bev.centre_y) / bev.scale_m_per_px
    return np.round(np.stack([col, row], axis=1) * 4).astype(np.int32)


def _polyline(
    image: np.ndarray, bev: BevImage, xy: np.ndarray, colour: tuple[int, int, int], width: int
) -> None:
    pts = _to_px(bev, image, np.asarray(xy, float))
    cv2.polylines(image, [pts], False, colour, width, cv2.LINE_AA, shift=2)


def _pale(colour: tuple[int, int, int]) -> tuple[int, int, int]:
    """The colour halfway to white: an agent's ``T_base`` beside its ``T_final``."""
    b, g, r = colour
    return b + (255 - b) // 2, g + (255 - g) // 2, r + (255 - r) // 2


def _text(image: np.ndarray, text: str, origin: tuple[int, int], colour: tuple[int, int, int]) -> None:
    cv2.putText(image, text, origin, _FONT, _FONT_SCALE, colour, 1, cv2.LINE_AA)


def _joint_overlay(image: np.ndarray, request: EditRequest, outcome: EditOutcome) -> None:
    """Every agent's ``T_base`` (thin, pale) and ``T_final`` (thick) in its colour, its id at its
    position, and the legend (see the module docstring)."""
    response = outcome.response
    edits = {co.agent_id: co for co in response.co_agents}
    rows: list[tuple[str, tuple[int, int, int]]] = []
    for k, agent_id in enumerate(request.agent_ids):
        colour = AGENT_COLOURS[agent_id].bgr if agent_id in AGENT_COLOURS else _WHITE
        if k == 0:
            state, t_base, t_final, status = request.risky, request.t_base, response.t_final, response.status
            maneuver = request.maneuver
        else:
            co = request.co_agents[k - 1]
            state, t_base, maneuver = co.state, co.t_base, co.maneuver
            edit = edits.get(agent_id)
            t_final, status = (edit.t_final, edit.status) if edit is not None else (None, "no answer")
        _polyline(image, request.bev, t_base.xy(), _pale(colour), 1)
        if t_final is not None:
            _polyline(image, request.bev, t_final.xy(), colour, 2)
        col, row = (_to_px(request.bev, image, np.array([[state.x, state.y]]))[0] // 4).tolist()
        _text(image, agent_id, (col + 4, row - 4), colour)
        rows.append((f"{agent_id} {maneuver} ({status})", colour))
    lines = [(f"joint: {request.joint_maneuver}", _WHITE), *rows]
    lines.append(("thin pale: T_base, thick: T_final", _WHITE))
    width = max(cv2.getTextSize(text, _FONT, _FONT_SCALE, 1)[0][0] for text, _ in lines) + 8
    cv2.rectangle(image, (0, 0), (width, _LINE_PX * len(lines) + 4), (0, 0, 0), cv2.FILLED)
    for i, (text, colour) in enumerate(lines):
        _text(image, text, (4, _LINE_PX * (i + 1)), colour)


def overlay_png(request: EditRequest, outcome: EditOutcome) -> bytes:
    """The overlay of one edit as PNG bytes: the stages of a single agent's edit, or every agent's
    ``T_base`` and ``T_final`` with a legend for a joint encounter (see the module docstring)."""
    image = decode_png(request.bev).copy()
    if request.co_agents:
        _joint_overlay(image, request, outcome)
    else:
        paths = [("t_base", request.t_base.xy())]
        if outcome.t_edit is not None:
            paths.append(("t_edit", outcome.t_edit))
        if outcome.stages is not None:
            paths += [("t_b", outcome.stages.t_b), ("t_curve", outcome.stages.t_curve)]
        paths.append(("t_final", outcome.response.t_final.xy()))
        for name, xy in paths:
            _polyline(image, request.bev, xy, COLOURS[name], 2)
    ok, data = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()
