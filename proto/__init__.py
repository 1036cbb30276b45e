"""Contracts between the rooms: pydantic models, codecs and the transport helper.

Nothing here imports another room of ours.
"""

from proto.episode import EpisodeKind, EpisodeSpec, LaneId

__all__ = ["EpisodeKind", "EpisodeSpec", "LaneId"]
