"""Bird's-eye views drawn with opencv from the road geometry.

- :class:`TownRaster`: the static layers of a map (drivable area, lane markings), drawn once.
- :meth:`TownRaster.observation`: the learner's ego-centric semantic raster, ``(C, H, W)`` uint8
  (0 or 255), the ego at the bottom centre heading up; one ``warpAffine`` crop of the static
  and route layers, then the cars as filled polygons.
- :func:`vlm_view_png`: the picture the VLM sees (paper colours), as PNG bytes.
- :func:`map_picture`: the whole map with cars and the route, for people.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from highway_env.road.lane import StraightLane

from actors.town.layout import HALF_BOX, LANE_WIDTH, TownLayout
from proto.observation import BEV_CHANNELS
from proto.palette import AGENT_COLOURS

"""Channels of the observation raster, in order."""

# Paper colours (BGR for opencv): ego white, risky yellow, others blue, drivable grey, marks magenta.
COLOR_BACKGROUND = (0, 0, 0)
COLOR_DRIVABLE = (128, 128, 128)
COLOR_MARKING = (255, 0, 255)
COLOR_EGO = (255, 255, 255)
COLOR_RISKY = AGENT_COLOURS["R1"].bgr
COLOR_OTHER = (255, 0, 0)
COLOR_ROUTE = (80, 200, 80)
COLOR_CO_RISKY = {agent_id: c.bgr for agent_id, c in AGENT_COLOURS.items() if agent_id != "R1"}
"""A joint encounter's further risky agents (BGR), in :data:`proto.palette.AGENT_COLOURS`: R2 orange,
R3 red, R4 purple; R1, the request's own risky car, is :data:`COLOR_RISKY` (yellow) as in a
single-agent encounter."""


@dataclass
class Box:
    """A vehicle footprint: centre, heading [rad], length and width [m]."""

    x: float
    y: float
    heading: float
    length: float = 5.0
    width: float = 2.0

    def corners(self) -> np.ndarray:
        c, s = np.cos(self.heading), np.sin(self.heading)
        hl, hw = self.length / 2, self.width / 2
        local = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
        return local @ np.array([[c, s], [-s, c]]) + np.array([self.x, self.y])


def _lane_polyline(lane, lateral: float = 0.0, step: float = 1.0) -> np.ndarray:
    if isinstance(lane, StraightLane):
        s = np.array([0.0, lane.length])
    else:
        s = np.linspace(0.0, lane.length, max(2, int(lane.length / step) + 1))
    return np.array([lane.position(float(x), lateral) for x in s])


class TownRaster:
    """Static layers of a map at ``scale`` metres per pixel, north up (row 0 is the top)."""

    def __init__(self, layout: TownLayout, scale: float = 0.5, margin: float = 30.0) -> None:
        self.layout = layout
        self.scale = scale
        x0, y0, x1, y1 = layout.bounds
        self.x0, self.y1 = x0 - margin, y1 + margin
        self.width = int(np.ceil((x1 - x0 + 2 * margin) / scale))
        self.height = int(np.ceil((y1 - y0 + 2 * margin) / scale))
        self.drivable = np.zeros((self.height, self.width), np.uint8)
        self.markings = np.zeros((self.height, self.width), np.uint8)
        self._colour: np.ndarray | None = None
        self._draw_static()

    # world <-> raster pixel
    def to_px(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64)
        u = (points[..., 0] - self.x0) / self.scale
        v = (self.y1 - points[..., 1]) / self.scale
        return np.stack([u, v], axis=-1)

    def _poly(self, image: np.ndarray, points: np.ndarray, thickness_m: float, value=255) -> None:
        px = np.round(self.to_px(points) * 4).astype(np.int32)  # 2 fractional bits
        thickness = max(1, round(thickness_m / self.scale))
        cv2.polylines(image, [px], False, value, thickness, cv2.LINE_8, shift=2)

    def _draw_static(self) -> None:
        for spec in self.layout.lanes:
            self._poly(self.drivable, _lane_polyline(spec.lane), LANE_WIDTH + 0.2)
        for centre in self.layout.centres.values():
            corners = self.to_px(centre + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * HALF_BOX)
            cv2.fillConvexPoly(self.drivable, np.round(corners).astype(np.int32), 255)
        for spec in self.layout.road_lanes():
            lane = spec.lane
            half = LANE_WIDTH / 2
            if spec.index == 0:  # centre line (drawn by both directions: one solid line)
                self._poly(self.markings, _lane_polyline(lane, half), 0.3)
                # Lane divider, dashed: 3 m of paint every 6 m.
                for s in np.arange(1.0, lane.length - 1.0, 6.0):
                    seg = np.array(
                        [lane.position(float(s), -half), lane.position(float(min(s + 3, lane.length)), -half)]
                    )
                    self._poly(self.markings, seg, 0.3)
            else:  # kerb
                self._poly(self.markings, _lane_polyline(lane, -half), 0.3)

    def route_layer(self, route_points: np.ndarray) -> np.ndarray:
        layer = np.zeros_like(self.drivable)
        self._poly(layer, route_points, LANE_WIDTH * 0.8)
        return layer

    def is_drivable(self, x: float, y: float) -> bool:
        u = int((x - self.x0) / self.scale)
        v = int((self.y1 - y) / self.scale)
        if 0 <= v < self.height and 0 <= u < self.width:
            return bool(self.drivable[v, u])
        return False

    # ego-centric observation -----------------------------------------------------------------
    def ego_transform(
        self, x: float, y: float, heading: float, size: tuple[int, int], ego_row: int, scale: float
    ) -> np.ndarray:
        """2x3 affine: world (x, y) -> observation pixel (col, row), ego heading up."""
        c, s = np.cos(heading), np.sin(heading)
        h, w = size
        del h
        # forward f = (c, s), left l = (-s, c); col = w/2 - left/scale, row = ego_row - fwd/scale
        a = np.array(
            [
                [s / scale, -c / scale, 0.0],
                [-c / scale, -s / scale, 0.0],
            ]
        )
        a[0, 2] = w / 2 - (s * x - c * y) / scale
        a[1, 2] = ego_row - (-c * x - s * y) / scale
        return a

    def observation(
        self,
        ego: Box,
        others: Sequence[Box],
        route_static: np.ndarray,
        size: tuple[int, int],
        ego_row: int,
        scale: float,
    ) -> np.ndarray:
        """The policy's semantic raster ``(len(BEV_CHANNELS), H, W)`` uint8.

        ``route_static`` is the 3-channel (drivable, markings, route) world image of the episode.
        ``others`` are every car but the ego, the risky one among them: the policy is not told which
        car is the adversary (the paper's policy sees VLM-RL's observation; the risky colour belongs
        to the VLM's picture only).
        """
        h, w = size
        world_to_obs = self.ego_transform(ego.x, ego.y, ego.heading, size, ego_row, scale)
        px_to_world = np.array([[self.scale, 0.0, self.x0], [0.0, -self.scale, self.y1], [0.0, 0.0, 1.0]])
        m = world_to_obs @ px_to_world
        crop = cv2.warpAffine(route_static, m, (w, h), flags=cv2.INTER_NEAREST)
        out = np.zeros((len(BEV_CHANNELS), h, w), np.uint8)
        out[0] = crop[:, :, 0]
        out[1] = crop[:, :, 1]
        out[2] = crop[:, :, 2]
        if others:
            polys = [box.corners() for box in others]
            world = np.stack(polys)  # (n, 4, 2)
            obs_px = world @ world_to_obs[:, :2].T + world_to_obs[:, 2]
            cv2.fillPoly(out[3], list(np.round(obs_px * 4).astype(np.int32)), 255, cv2.LINE_8, 2)
        return out

    def episode_layers(self, route_points: np.ndarray) -> np.ndarray:
        """The (H, W, 3) world image of (drivable, markings, route) for one episode."""
        return np.ascontiguousarray(
            np.stack([self.drivable, self.markings, self.route_layer(route_points)], axis=-1)
        )

    # pictures for people and for the VLM --------------------------------------------------------
    def colour_base(self) -> np.ndarray:
        """The static map in the paper's colours (cached; copy before drawing on it)."""
        if self._colour is None:
            image = np.zeros((self.height, self.width, 3), np.uint8)
            image[self.drivable > 0] = COLOR_DRIVABLE
            image[self.markings > 0] = COLOR_MARKING
            image.flags.writeable = False
            self._colour = image
        return self._colour


def _draw_boxes(
    image: np.ndarray, raster: TownRaster, boxes: Iterable[Box], colour, offset=(0.0, 0.0)
) -> None:
    for box in boxes:
        px = np.round((raster.to_px(box.corners()) - offset) * 4).astype(np.int32)
        cv2.fillConvexPoly(image, px, colour, cv2.LINE_AA, 2)


def _draw_path(image, raster: TownRaster, points, colour, thickness=2, offset=(0.0, 0.0)) -> None:
    if points is None or len(points) < 2:
        return
    px = np.round((raster.to_px(points) - offset) * 4).astype(np.int32)
    cv2.polylines(image, [px], False, colour, thickness, cv2.LINE_AA, shift=2)


def _draw_scene(image, raster, ego, others, risky, route, paths, offset=(0.0, 0.0), co_risky=()) -> None:
    _draw_path(image, raster, route, COLOR_ROUTE, max(2, round(2.0 / raster.scale)), offset)
    for points, colour in paths:
        _draw_path(image, raster, points, colour, 2, offset)
    _draw_boxes(image, raster, others, COLOR_OTHER, offset)
    if risky is not None:
        _draw_boxes(image, raster, [risky], COLOR_RISKY, offset)
    for agent_id, box in co_risky:
        _draw_boxes(image, raster, [box], COLOR_CO_RISKY[agent_id], offset)
    if ego is not None:
        _draw_boxes(image, raster, [ego], COLOR_EGO, offset)


Paths = Sequence[tuple[np.ndarray, tuple[int, int, int]]]


def map_picture(
    raster: TownRaster,
    ego: Box | None,
    others: Sequence[Box],
    risky: Box | None = None,
    route: np.ndarray | None = None,
    paths: Paths = (),
    co_risky: Sequence[tuple[str, Box]] = (),
) -> np.ndarray:
    """The whole map, north up, as a BGR image (``co_risky``: a joint encounter's further risky
    agents by id, in :data:`COLOR_CO_RISKY`)."""
    image = raster.colour_base().copy()
    _draw_scene(image, raster, ego, others, risky, route, paths, co_risky=co_risky)
    return image


def vlm_view(
    raster: TownRaster,
    ego: Box,
    others: Sequence[Box],
    risky: Box | None = None,
    route: np.ndarray | None = None,
    paths: Paths = (),
    half_extent_m: float = 40.0,
    co_risky: Sequence[tuple[str, Box]] = (),
) -> np.ndarray:
    """A north-up square crop centred on the ego (x right, y up), ``2 * half_extent_m`` across;
    ``co_risky``: a joint encounter's further risky agents by id (``R2``, ...), each in its colour of
    :data:`COLOR_CO_RISKY`.

    Only the crop is drawn (the static map is cropped, then the scene drawn on it).
    """
    r = half_extent_m / raster.scale
    side = round(2 * r)
    u, v = raster.to_px(np.array([ego.x, ego.y]))
    u0, v0 = round(u - r), round(v - r)
    base = raster.colour_base()
    image = np.zeros((side, side, 3), np.uint8)
    src_u0, src_v0 = max(0, u0), max(0, v0)
    src_u1, src_v1 = min(base.shape[1], u0 + side), min(base.shape[0], v0 + side)
    if src_u1 > src_u0 and src_v1 > src_v0:
        image[src_v0 - v0 : src_v1 - v0, src_u0 - u0 : src_u1 - u0] = base[src_v0:src_v1, src_u0:src_u1]
    _draw_scene(
        image, raster, ego, others, risky, route, paths, offset=np.array([u0, v0], float), co_risky=co_risky
    )
    return image


def vlm_view_png(raster: TownRaster, ego: Box, *args, **kwargs) -> bytes:
    """:func:`vlm_view` encoded as PNG bytes (scale: ``raster.scale`` m/px); same arguments."""
    ok, data = cv2.imencode(".png", vlm_view(raster, ego, *args, **kwargs))
    if not ok:  # pragma: no cover - opencv encodes any uint8 image
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


__all__ = [
    "BEV_CHANNELS",
    "COLOR_CO_RISKY",
    "Box",
    "TownRaster",
    "map_picture",
    "vlm_view",
    "vlm_view_png",
]
