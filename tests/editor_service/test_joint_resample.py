"""The resample (CAT-style) baseline on joint encounters: each agent resampled from its own
candidates, its pick kept clear of the agents picked before it, through the real pipeline.

Scenes are those of ``test_joint_scripted`` (the straight road, R1 and R2 each placed by its own
relative mode). A single-agent request's answers are pinned there, for both offline backends.
"""

from __future__ import annotations

import pytest

from editor_service.backends.joint_plan import JOINT_CLEARANCE_M
from editor_service.backends.resample import ResampleBackend
from editor_service.joint import CONTACT_MARGIN_M
from proto.edit import RelativeMode
from proto.threat_measure import footprint_gap
from tests.editor_service.test_joint_scripted import (
    agent_finals,
    edit,
    footprints,
    joint_request,
    smallest_adversary_gap,
)

resample = ResampleBackend()

PAIRS: list[tuple[RelativeMode, RelativeMode]] = [
    ("same_ahead", "adjacent_right"),
    ("same_ahead", "opposite"),
    ("opposite", "same_behind"),
    ("same_behind", "adjacent_right"),
    ("adjacent_right", "opposite"),
    ("opposite", "same_ahead"),
]


@pytest.mark.parametrize("modes", PAIRS, ids="+".join)
def test_each_agent_is_resampled_and_r2s_pick_keeps_clear_of_r1s(
    modes: tuple[RelativeMode, RelativeMode],
) -> None:
    request = joint_request(*modes)
    outcome = edit(request, resample)
    response = outcome.response
    assert response.status == "edited" and [c.status for c in response.co_agents] == ["edited"]
    assert response.joint_reason is None
    assert response.risk_category == request.joint_maneuver
    finals = agent_finals(request, outcome)
    assert smallest_adversary_gap(finals) > CONTACT_MARGIN_M
    # R1 is resampled as it is alone; R2 keeps the pick it makes alone exactly where that pick keeps
    # clear of R1's, and takes another, clear one where it would not
    alone_r1 = edit(request.model_copy(update={"co_agents": []}), resample).response.t_final
    assert alone_r1 == finals["R1"]
    alone_r2 = edit(request.agent_view("R2"), resample).response.t_final
    gap_alone = float(footprint_gap(footprints(finals["R1"]), footprints(alone_r2)).min())
    assert (finals["R2"] == alone_r2) == (gap_alone >= JOINT_CLEARANCE_M), gap_alone


def test_the_pairs_include_picks_kept_and_picks_changed() -> None:
    """The check above is not vacuous: in some scenes R2's lone pick touches R1's, in others not."""
    touching = []
    for modes in PAIRS:
        request = joint_request(*modes)
        r1 = edit(request.model_copy(update={"co_agents": []}), resample).response.t_final
        r2 = edit(request.agent_view("R2"), resample).response.t_final
        touching.append(float(footprint_gap(footprints(r1), footprints(r2)).min()) <= CONTACT_MARGIN_M)
    assert any(touching) and not all(touching)


def test_three_agents_are_resampled_apart() -> None:
    request = joint_request("opposite", "same_behind", "adjacent_right")
    outcome = edit(request, resample)
    assert [c.status for c in outcome.response.co_agents] == ["edited", "edited"]
    assert smallest_adversary_gap(agent_finals(request, outcome)) > CONTACT_MARGIN_M


def test_generate_mode_falls_every_agent_back_with_the_reason() -> None:
    request = joint_request("same_ahead", "adjacent_right", mode="generate")
    response = edit(request, resample).response
    assert response.status == "fallback" and "cannot generate" in response.reason
    assert [c.status for c in response.co_agents] == ["fallback"]
    assert "cannot generate" in response.co_agents[0].reason
