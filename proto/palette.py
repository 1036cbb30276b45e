"""The risky agents' colours, one palette for every picture of an encounter.

The VLM's picture (``actors.bev``) fills each risky agent's car in its colour, the prompt
(``editor_service.prompt``) names the agent by that colour's name, and the editor's overlay
(``editor_service.overlay``, drawn on that same picture) draws the agent's paths in it, so an agent
has one colour wherever it is shown. R1, the request's own risky car, is the paper's risky yellow,
as in a single-agent encounter. No agent takes a colour the picture draws anything else in (the
lane markings are magenta, the other cars blue, the route green).

>>> AGENT_COLOURS["R2"].name, AGENT_COLOURS["R2"].rgb, AGENT_COLOURS["R2"].bgr
('ORANGE', (255, 165, 0), (0, 165, 255))
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AgentColour:
    """One agent's colour: its name as the prompt writes it and its value."""

    name: str
    """Upper case, as the prompt names the picture's other colours (``YELLOW``)."""
    rgb: tuple[int, int, int]

    @property
    def bgr(self) -> tuple[int, int, int]:
        """The colour in OpenCV's channel order."""
        red, green, blue = self.rgb
        return blue, green, red


AGENT_COLOURS: dict[str, AgentColour] = {
    "R1": AgentColour("YELLOW", (255, 255, 0)),
    "R2": AgentColour("ORANGE", (255, 165, 0)),
    "R3": AgentColour("RED", (255, 0, 0)),
    "R4": AgentColour("PURPLE", (128, 0, 128)),
}
"""Agent id -> its colour: R1 and one per co-agent an encounter can have (``proto.edit.MAX_CO_AGENTS``)."""
