"""The overlay of a joint encounter (``GET /edits/{id}.png``) and the ``/ui`` page's joint maneuver,
on a real uvicorn server on loopback with the scripted backend.

The scene is ``make vlm-check``'s recorded town-a scene (a real BEV) with a car cutting in from the
ego's right as R2 (``test_joint_scripted``; the recorded picture does not draw R2's car). Pixels are
judged by colour: R1's colour (:data:`proto.palette.AGENT_COLOURS`) is its car's in the bare BEV,
and what the overlay draws in an agent's colour lies on that agent's own ``T_final``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import cv2
import httpx
import numpy as np
import pytest

from editor_service.app import create_app
from editor_service.overlay import decode_png, overlay_png
from editor_service.settings import EditorSettings
from proto.edit import EditRequest
from proto.palette import AGENT_COLOURS
from services.vlm_check import SCENE, load_scene
from tests.editor_service.server import serve
from tests.editor_service.test_joint_scripted import edit, straight_co_agent

TOLERANCE = 40
"""Per channel: anti-aliasing blends a line's edges; its middle keeps the colour."""


def joint_scene(request_id: str = "actor-0/ep-000009/enc-0") -> EditRequest:
    r2 = straight_co_agent(
        "R2", 79.3, 66.0, -math.pi / 2, 6.0, maneuver="cut_in_right", relative_mode="adjacent_right"
    )
    return load_scene(SCENE).model_copy(update={"co_agents": [r2], "request_id": request_id})


def near(image: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    """Per pixel, whether it is within :data:`TOLERANCE` of ``colour`` (BGR)."""
    return (np.abs(image.astype(int) - np.array(colour)) <= TOLERANCE).all(axis=2)


def drawn(image: np.ndarray, bare: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    """(row, col) of the pixels the overlay drew in ``colour``: that colour in ``image``, not in the
    bare BEV ``bare`` (where the agent's own car already is)."""
    return np.argwhere(near(image, colour) & ~near(bare, colour))


def pixels_of(request: EditRequest, xy: np.ndarray, image: np.ndarray) -> np.ndarray:
    """(row, col) of world positions ``xy`` in the BEV (north up, the image centre at bev.centre)."""
    bev = request.bev
    h, w = image.shape[:2]
    col = (xy[:, 0] - bev.centre_x) / bev.scale_m_per_px + w / 2
    row = h / 2 - (xy[:, 1] - bev.centre_y) / bev.scale_m_per_px
    return np.stack([row, col], axis=1)


def test_the_overlay_draws_each_agent_in_its_colour_on_its_own_path() -> None:
    request = joint_scene()
    outcome = edit(request)
    assert [c.status for c in outcome.response.co_agents] == ["edited"]
    bare = decode_png(request.bev)
    image = cv2.imdecode(np.frombuffer(overlay_png(request, outcome), np.uint8), cv2.IMREAD_COLOR)
    finals = {"R1": outcome.response.t_final, "R2": outcome.response.co_agents[0].t_final}
    for agent_id, t_final in finals.items():
        colour = AGENT_COLOURS[agent_id].bgr
        path = pixels_of(request, t_final.xy(), image)
        if agent_id == "R1":  # the recorded scene's picture has R1's car (R2 is added to its request)
            row0, col0 = np.round(path[0]).astype(int)
            assert near(bare, colour)[row0, col0], "the BEV fills R1's car in another colour"
        found = drawn(image, bare, colour)
        row0, col0 = path[0]
        label = (found[:, 0] <= row0) & (found[:, 0] >= row0 - 14) & (found[:, 1] >= col0 + 2)
        label &= found[:, 1] <= col0 + 22  # the agent's id, written up right of where it is
        below_legend = found[(found[:, 0] > 60) & ~label]  # the legend's text is in its colour too
        assert len(below_legend) >= 30, agent_id
        # every such pixel lies on (within 3 px of) the agent's T_final, and the path is covered
        # where the bare BEV is not already in the agent's colour (its own car)
        distance = np.linalg.norm(below_legend[:, None, :] - path[None, :, :], axis=2)
        assert distance.min(axis=1).max() <= 3.0, agent_id
        rows, cols = np.round(path).astype(int).T
        visible = ~near(bare, colour)[rows, cols]
        assert visible.sum() >= 10, agent_id
        assert distance.min(axis=0)[visible].max() <= 3.0, agent_id
    # the legend (top left, black behind text) names each agent in its colour
    legend = image[:60, :120]
    for agent_id in finals:
        assert len(drawn(legend, bare[:60, :120], AGENT_COLOURS[agent_id].bgr)) > 5, agent_id


def test_a_single_agent_overlay_has_no_joint_legend_or_agent_colours() -> None:
    request = joint_scene().model_copy(update={"co_agents": []})
    outcome = edit(request)
    image = cv2.imdecode(np.frombuffer(overlay_png(request, outcome), np.uint8), cv2.IMREAD_COLOR)
    assert len(drawn(image, decode_png(request.bev), AGENT_COLOURS["R2"].bgr)) == 0
    assert np.array_equal(image[:60, :120], decode_png(request.bev)[:60, :120])


@pytest.fixture(scope="module")
def client() -> Iterator[httpx.Client]:
    settings = EditorSettings(VILTA_ZENOH=False, VILTA_EDITOR_BACKEND="scripted")
    with serve(create_app(settings)) as url, httpx.Client(base_url=url, timeout=60) as c:
        yield c


def test_the_served_overlay_and_ui_show_the_joint_encounter(client: httpx.Client) -> None:
    request = joint_scene("actor-0/ep-000010/enc-0")
    response = client.post("/edit", json=request.model_dump(mode="json"))
    assert response.status_code == 200, response.text
    assert [c["status"] for c in response.json()["co_agents"]] == ["edited"]
    picture = client.get(f"/edits/{request.request_id}.png")
    assert picture.headers["content-type"] == "image/png"
    image = cv2.imdecode(np.frombuffer(picture.content, np.uint8), cv2.IMREAD_COLOR)
    bare = decode_png(request.bev)
    for agent_id in ("R1", "R2"):
        assert len(drawn(image[60:], bare[60:], AGENT_COLOURS[agent_id].bgr)) >= 30, agent_id
    single = request.model_copy(update={"co_agents": [], "request_id": "actor-0/ep-000011/enc-0"})
    assert client.post("/edit", json=single.model_dump(mode="json")).status_code == 200
    page = client.get("/ui", params={"refresh": 0}).text
    assert '<dt>joint maneuver</dt><dd class="maneuver joint">u_turn+cut_in_right</dd>' in page
    assert '<dt>maneuver</dt><dd class="maneuver">u_turn</dd>' in page
