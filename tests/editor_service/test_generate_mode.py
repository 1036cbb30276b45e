"""Generate mode (the w/o-VLE ablation) never shows the VLM ``T_base``, nor fuses with it afterwards.

A real town scene (highway-env) gives the requests in both modes from the same frame; a real Gemini
backend sends them over HTTP to a local server speaking Gemini's wire format, which records what the
VLM would have received. Every check has its edit-mode counterpart, which must find ``T_base``.
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import re
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from actors.adversary.scene import COLOR_T_BASE, build_request
from editor_service.backends.gemini import GeminiBackend
from editor_service.pipeline import EditOutcome, run_edit
from editor_service.prompt import build_prompt
from proto.edit import EditRequest, Trajectory
from tests.actors.test_adversary import _env_with_risky_car
from tests.editor_service.fake_vlm import FakeVlmServer, gemini_ok

HORIZON = 40


@pytest.fixture(scope="module")
def requests() -> dict[str, EditRequest]:
    """The same encounter, asked in both modes."""
    world, choice = _env_with_risky_car()
    return {
        mode: build_request(world, choice, request_id=f"r-{mode}", horizon=HORIZON, mode=mode)[0]
        for mode in ("edit", "generate")
    }


def cyan_pixels(png_base64: str) -> int:
    """Pixels within a small distance of T_base's colour (its line is anti-aliased)."""
    image = cv2.imdecode(np.frombuffer(base64.b64decode(png_base64), np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, "not a PNG"
    distance = np.abs(image.astype(int) - np.array(COLOR_T_BASE)).max(axis=-1)
    return int((distance <= 40).sum())


def t_base_pairs(request: EditRequest) -> list[str]:
    """T_base's points after frame 0, relative to the agent, as the prompt writes pairs."""
    rel = np.c_[request.t_base.x, request.t_base.y] - [request.risky.x, request.risky.y]
    return [json.dumps([round(float(x), 3) + 0.0, round(float(y), 3) + 0.0]) for x, y in rel[1:]]


def quoted_pairs(text: str) -> set[str]:
    return {json.dumps([float(a), float(b)]) for a, b in re.findall(r"\[(-?[\d.]+), (-?[\d.]+)\]", text)}


def leaked_t_base(request: EditRequest, text: str) -> set[str]:
    """T_base's points quoted in ``text``, but for those that are also points of a lane centre line
    the prompt lists in both modes (a lane sampled every few metres can share one point with T_base
    by chance, e.g. [0.0, 5.0] on a straight lane)."""
    lanes = "\n".join(line for line in text.splitlines() if line.startswith("- [["))
    return (set(t_base_pairs(request)) & quoted_pairs(text)) - quoted_pairs(lanes)


def answer_for(request: EditRequest) -> str:
    """A plausible answer: straight on along the agent's heading at its speed."""
    step = max(request.risky.speed, 3.0) / request.fps
    c, s = math.cos(request.risky.heading), math.sin(request.risky.heading)
    waypoints = [[round(k * step * c, 3), round(k * step * s, 3)] for k in range(request.horizon)]
    return json.dumps(
        {
            "risk_level": "High",
            "risk_category": request.maneuver,
            "is_intersection": request.is_intersection,
            "analysis": "straight on",
            "waypoints": waypoints,
        }
    )


def edit_over_http(request: EditRequest) -> tuple[EditOutcome, dict[str, Any]]:
    """Run the pipeline with the Gemini backend against the fake server; the outcome and the body it got."""

    async def main(server: FakeVlmServer) -> EditOutcome:
        async with httpx.AsyncClient() as client:
            backend = GeminiBackend(client, base_url=server.url, api_key="k", backoff_s=0.01)
            return await run_edit(request, backend)

    with FakeVlmServer([gemini_ok(answer_for(request))]) as server:
        outcome = asyncio.run(main(server))
    assert len(server.calls) == 1
    return outcome, server.calls[0].body


def parts_of(body: dict[str, Any]) -> tuple[str, str]:
    """(prompt text, image base64) of a Gemini generateContent body."""
    parts = body["contents"][0]["parts"]
    text = "\n".join(p["text"] for p in parts if "text" in p)
    images = [p["inline_data"]["data"] for p in parts if "inline_data" in p]
    assert len(images) == 1
    return text, images[0]


def test_the_picture_draws_t_base_in_edit_mode_only(requests):
    assert cyan_pixels(requests["edit"].bev.png_base64) > 20
    assert cyan_pixels(requests["generate"].bev.png_base64) == 0


def test_the_prompt_quotes_t_base_in_edit_mode_only(requests):
    edit_text, generate_text = build_prompt(requests["edit"]), build_prompt(requests["generate"])
    pairs = set(t_base_pairs(requests["generate"]))
    assert len(pairs & quoted_pairs(edit_text)) >= 10  # the edit prompt lists T_base (subsampled)
    assert not leaked_t_base(requests["generate"], generate_text)
    assert len(leaked_t_base(requests["edit"], edit_text)) >= 10  # the check would see a leak
    assert "t_base" in edit_text.lower() and "base trajectory" in edit_text.lower()
    assert "t_base" not in generate_text.lower() and "base trajectory" not in generate_text.lower()


@pytest.mark.parametrize("mode", ["edit", "generate"])
def test_what_the_vlm_receives_carries_t_base_in_edit_mode_only(requests, mode):
    request = requests[mode]
    outcome, body = edit_over_http(request)
    assert outcome.response.status == "edited", outcome.response.reason
    text, image = parts_of(body)
    raw = json.dumps(body).lower()
    found = leaked_t_base(request, text)
    if mode == "edit":
        assert found and cyan_pixels(image) > 20 and "t_base" in raw
    else:
        assert not found, f"T_base points in the generate prompt: {sorted(found)[:3]}"
        assert cyan_pixels(image) == 0
        assert "t_base" not in raw and "base trajectory" not in raw


def test_generate_mode_is_not_fused_with_t_base(requests):
    """Generate: T_curve = T_B (no fusion), and T_final does not move when T_base does."""
    request = requests["generate"]
    moved = request.model_copy(
        update={
            "t_base": Trajectory(
                fps=request.fps,
                x=[x + 4.0 for x in request.t_base.x],
                y=[y - 3.0 for y in request.t_base.y],
            )
        }
    )
    first, _ = edit_over_http(request)
    second, _ = edit_over_http(moved)
    assert first.stages is not None and second.stages is not None
    assert np.array_equal(first.stages.t_curve, first.stages.t_b)
    assert first.response.t_final == second.response.t_final

    edit = requests["edit"]  # the control: in edit mode, T_base steers T_final through the fusion
    edit_moved = edit.model_copy(update={"t_base": moved.t_base})
    edited, _ = edit_over_http(edit)
    edited_moved, _ = edit_over_http(edit_moved)
    assert not np.allclose(edited.stages.t_curve, edited.stages.t_b)
    assert edited.response.t_final != edited_moved.response.t_final
