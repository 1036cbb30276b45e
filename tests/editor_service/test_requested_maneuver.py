"""Learned threat selection's requested maneuver reaches the editor: the VLM backends' prompt names
it (over their real wire, against the fake servers), and the scripted backend performs it."""

from __future__ import annotations

import pytest

from editor_service.backends import make_backend
from editor_service.prompt import REQUESTED_MANEUVER_HEADING, build_prompt
from tests.editor_service.test_backends import make_request
from tests.editor_service.test_vlm_backends import FLAVOURS, Flavour, N, answer_text, prompt_of, serve


@FLAVOURS
@pytest.mark.parametrize("requested", [True, False])
def test_the_prompt_sent_to_the_vlm_names_the_requested_maneuver(flavour: Flavour, requested: bool) -> None:
    request = make_request("same_ahead", horizon=N).model_copy(update={"maneuver_requested": requested})
    answer, server, _ = serve(flavour, [flavour.ok(answer_text())], req=request)
    assert not isinstance(answer, Exception), answer
    prompt = prompt_of(flavour, server.calls[0].body)
    assert prompt == build_prompt(request)
    assert ("Requested maneuver: sudden_brake." in prompt) is requested
    assert (REQUESTED_MANEUVER_HEADING in prompt) is requested
    assert "this project's addition to the paper's prompt" in REQUESTED_MANEUVER_HEADING
    assert "Maneuver: sudden_brake:" in prompt  # the paper's line stays as it was


@pytest.mark.parametrize(("mode", "maneuver"), [("opposite", "u_turn"), ("opposite", "lane_encroachment")])
def test_the_scripted_backend_performs_the_requested_maneuver_and_says_so(mode: str, maneuver: str) -> None:
    request = make_request(mode, maneuver).model_copy(update={"maneuver_requested": True})
    answer = make_backend("scripted").plan(request)
    assert answer.risk_category == request.maneuver
    assert f"for {request.maneuver} (requested by learned threat selection)" in answer.analysis
