"""The overlay picture of an edit, in the style of the paper's figure "Trajectory visualization and
empirical analysis", drawn on the request's own BEV image.

``T_base`` cyan, ``T_edit`` red, ``T_B`` green, ``T_curve`` yellow, ``T_final`` pink.
"""

from __future__ import annotations

import base64
import zlib

import cv2
import numpy as np

from editor_service.pipeline import EditOutcome
from proto.edit import BevImage, EditRequest

COLOURS = {  # BGR
    "t_base": (255, 255, 0),
    "t_edit": (0, 0, 255),
    "t_b": (0, 255, 0),
    "t_curve": (0, 255, 255),
    "t_final": (180, 105, 255),
}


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


def overlay_png(request: EditRequest, outcome: EditOutcome) -> bytes:
    image = decode_png(request.bev).copy()
    paths = [("t_base", request.t_base.xy())]
    if outcome.t_edit is not None:
        paths.append(("t_edit", outcome.t_edit))
    if outcome.stages is not None:
        paths += [("t_b", outcome.stages.t_b), ("t_curve", outcome.stages.t_curve)]
    final = outcome.response.t_final
    paths.append(("t_final", final.xy()))
    for name, xy in paths:
        cv2.polylines(
            image,
            [_to_px(request.bev, image, np.asarray(xy, float))],
            False,
            COLOURS[name],
            2,
            cv2.LINE_AA,
            shift=2,
        )
    ok, data = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()
