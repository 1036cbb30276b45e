"""Joint encounters in the prompt: the single-agent prompt unchanged, every co-agent named.

The co-agent answer, its validation and the pipeline are tests/editor_service/test_joint_edit.py.
"""

from __future__ import annotations

import hashlib

from editor_service.prompt import build_prompt
from proto.edit import EditRequest, VehicleState
from tests.editor_service.test_backends import make_request
from tests.editor_service.test_joint_edit import co_agent, joint_request

# --- the prompt ------------------------------------------------------------------------------------

SINGLE_AGENT_PROMPT_SHA256 = {
    "edit": "cb60f6af6826d71e277f71e43bd3b73cd1ec78afb50347b692d91a25c74bf472",
    "generate_crossing": "6011250c6e333c589ae2804eb7ad837567a29f94005c515a5542ddf9241d8fa2",
    "requested_nearby": "5c9d589944e1dbf88883f993fb6e08a4c380ad7602435c8a2f4b9b5d88a0c45f",
}
"""SHA-256 of ``build_prompt`` for three single-agent requests, printed from the prompt code before
joint encounters existed (``git show 83c1cc2:editor_service/prompt.py``)."""


def single_agent_requests() -> dict[str, EditRequest]:
    return {
        "edit": make_request("same_ahead", "sudden_brake"),
        "generate_crossing": make_request("crossing", mode="generate"),
        "requested_nearby": make_request("adjacent_left").model_copy(
            update={"maneuver_requested": True, "nearby": [VehicleState(x=30, y=-6, heading=0, speed=5)]}
        ),
    }


def test_the_single_agent_prompt_is_unchanged() -> None:
    digests = {
        name: hashlib.sha256(build_prompt(request).encode()).hexdigest()
        for name, request in single_agent_requests().items()
    }
    assert digests == SINGLE_AGENT_PROMPT_SHA256


def test_the_joint_prompt_names_every_agent_its_state_base_and_maneuver() -> None:
    r3 = co_agent(
        "R3",
        x=-12.0,
        y=-2.0,
        speed=8.0,
        maneuver="aggressive_overtake",
        relative_mode="same_behind",
        horizon=6,
    )
    request = joint_request(co_agent("R2", horizon=6), r3, horizon=6)
    standing = VehicleState(x=60.0, y=-6.0, heading=0.0, speed=0.0)
    request = request.model_copy(update={"nearby": [standing, r3.state]})  # R3 listed as nearby too
    prompt = build_prompt(request)
    assert "EDIT the given base trajectories of the 3 risky agents (R1, R2, R3) together" in prompt
    assert "the risky agents R1 YELLOW, R2 ORANGE, R3 RED" in prompt
    assert "## Risky agent R1 (YELLOW in the picture)" in prompt
    assert "## Risky agent R2 (ORANGE in the picture)" in prompt
    assert "## Risky agent R3 (RED in the picture)" in prompt
    # R3's state relative to R1 (R1 is at (20, -2)) and its own frame
    assert "Relative to R1: position [-32.000, 0.000] m, heading 0.000 rad" in prompt
    assert "speed 8.000 m/s" in prompt and "world (-12.000, -2.000) m" in prompt
    assert "Joint maneuver: sudden_brake+cut_in_right+aggressive_overtake." in prompt
    assert "- R2: cut_in_right: from the ego's right, cut abruptly" in prompt
    assert "- R3: aggressive_overtake: approach fast from behind" in prompt
    # each T_base relative to its own agent: R3 at 8 m/s is 0.533 m per frame
    assert "## Base trajectory T_base of R3 (to edit)" in prompt
    assert "relative to ITS current position: [[0.0, 0.0], [0.533, 0.0], [1.067, 0.0]," in prompt
    assert "## Base trajectory T_base of R2 (to edit)" in prompt
    # nearby: the standing car, not R3
    nearby = prompt.split("Other vehicles near the ego (avoid them):\n")[1].split("\n\n")[0]
    assert nearby.splitlines() == ["- position [40.000, -4.000] m, heading 0.000 rad (0.0 deg from +x, "
                                   "counter-clockwise), speed 0.000 m/s, size 5 x 2 m"]  # fmt: skip
    contract = prompt.split("## Output\n")[1]
    assert '"co_agents": exactly 2 object(s), one per further risky agent (R2, R3)' in contract
    assert '{"agent_id": "R2", "waypoints": [[0.000, 0.000], ... (6 pairs)]}' in contract
    assert "exactly 6 pairs relative to THAT agent's own current position" in contract


def test_the_joint_prompt_in_generate_mode_shows_no_base() -> None:
    request = joint_request(horizon=6).model_copy(update={"mode": "generate"})
    prompt = build_prompt(request)
    assert "WRITE future trajectories for the 2 risky agents (R1, R2) together" in prompt
    assert "T_base of" not in prompt and "[0.4, 0.0], [0.8, 0.0]" not in prompt
