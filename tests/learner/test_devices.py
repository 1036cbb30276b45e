"""The learner's update is device-agnostic: on torch's ``meta`` device (tensors with shapes and no
data, standing in for a GPU here) every op of an update must find its operands on that device, so a
tensor left on the CPU fails it; pinned-memory transfers are optional."""

from __future__ import annotations

import pytest
import torch

from learner.core import Learner
from proto.chunks import TransitionChunk
from tests.learner.conftest import small_settings, spec_for

META = torch.device("meta")


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("parallel", ["on", "off"])
def test_an_update_on_another_device_keeps_every_tensor_there(
    vector_chunks: list[TransitionChunk], precision: str, parallel: str
) -> None:
    settings = small_settings(learning_starts=0, precision=precision, parallel_update=parallel)
    learner = Learner(settings, spec_for(settings), device=META)
    for chunk in vector_chunks:
        learner.ingest(chunk)  # the replay stays on the host; each batch moves to the device
    stats = learner.updates(3)  # the next batch prefetched, both Q heads, Adam, the target update
    assert {s.device for s in stats} == {META}
    tensors = [*learner.loss.state_dict().values()]
    # Adam's moments (its step count is a host scalar by torch's design where Adam is not fused)
    tensors += [t for state in learner.optimizer.state.values() for k, t in state.items() if k != "step"]
    tensors += [p.grad for p in learner.loss.parameters() if p.grad is not None]
    assert tensors and {t.device for t in tensors if isinstance(t, torch.Tensor)} == {META}
    if learner.manual is not None:  # the hand-written update's workspace too
        assert {t.device for t in learner.manual._workspace.values()} == {META}


def test_a_cpu_tensor_left_in_the_update_fails_on_another_device(
    vector_chunks: list[TransitionChunk], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The check above can fail: a batch left on the host breaks the update on the device."""
    settings = small_settings(learning_starts=0)
    learner = Learner(settings, spec_for(settings), device=META)
    for chunk in vector_chunks:
        learner.ingest(chunk)
    monkeypatch.setattr(learner, "_sample", lambda: learner.replay.sample(settings.batch_size, "cpu"))
    with pytest.raises(RuntimeError, match="device"):
        learner.updates(1)


def test_pinned_transfers_are_optional(bev_chunks: list[TransitionChunk]) -> None:
    """A batch for a device asked through pinned memory comes whole where torch cannot pin (here)."""
    settings = small_settings(obs="bev", learning_starts=0)
    learner = Learner(settings, spec_for(settings), device=torch.device("cpu"))
    for chunk in bev_chunks:
        learner.ingest(chunk)
    pinned = learner.replay.sample(8, META, pin=True)
    plain = learner.replay.sample(8, META, pin=False)
    assert pinned.device == META and set(pinned.keys(True)) == set(plain.keys(True))
    for key in pinned.keys(True, True):
        assert pinned[key].shape == plain[key].shape and pinned[key].device == META
