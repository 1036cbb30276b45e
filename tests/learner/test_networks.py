"""The plain-tensor SAC loss (``TwinSAC``) and the vector update's hand-written gradients
(``learner.manual_grad``) against torchrl's ``SACLoss`` on the same batch and weights."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDictBase

from learner.core import Learner
from learner.manual_grad import VectorSACGradients
from learner.networks import STAT_KEYS, TwinSAC, torchrl_reference
from proto.chunks import TransitionChunk
from tests.learner.conftest import small_settings, spec_for

KEYS = STAT_KEYS


def _trained(obs: str, chunks: list[TransitionChunk], precision: str = "fp32") -> Learner:
    """A learner one phase in: weights off their init, target critic != critic, alpha != 1."""
    settings = small_settings(
        obs=obs, learning_starts=0, batch_size=16, train_every=8, gradient_steps=8, precision=precision
    )
    learner = Learner(settings, spec_for(settings), device=torch.device("cpu"))
    for chunk in chunks:
        learner.ingest(chunk)
    learner.train_phase()
    return learner


def _batch(learner: Learner) -> TensorDictBase:
    """A batch where terminated and truncated differ: a TD target on `done` would not pass."""
    batch = learner.replay.sample(16)
    n = batch.batch_size[0]
    nxt = batch["next"]
    nxt["terminated"] = (torch.arange(n) % 4 == 0).unsqueeze(-1)
    nxt["truncated"] = (torch.arange(n) % 4 == 1).unsqueeze(-1)
    nxt["done"] = nxt["terminated"] | nxt["truncated"]
    return batch


def _losses_and_grads(loss: torch.nn.Module, batch: TensorDictBase, seed: int) -> tuple[dict, dict]:
    for p in loss.parameters():
        p.grad = None
    torch.manual_seed(seed)  # the same noise for both: torchrl samples a' first, then a~
    out = loss(batch.clone())
    (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
    if isinstance(loss, TwinSAC):
        loss.grads_to_weights()  # from its bf16 copies, if it runs on them
    values = {k: out[k].detach().clone() for k in KEYS}
    grads = {n: p.grad.clone() for n, p in loss.named_parameters() if p.grad is not None}
    return values, grads


def _manual_losses_and_grads(sac: TwinSAC, batch: TensorDictBase, seed: int) -> tuple[dict, dict]:
    """:func:`_losses_and_grads` of the hand-written gradients over ``sac``'s weights."""
    for p in sac.parameters():
        p.grad = None
    torch.manual_seed(seed)
    stats = VectorSACGradients(sac).grads(batch.clone())
    values = dict(zip(KEYS, stats.unbind(), strict=True))
    grads = {n: p.grad.clone() for n, p in sac.named_parameters() if p.grad is not None}
    return values, grads


def _bf16_and_autocast(obs: str, chunks: list[TransitionChunk]) -> tuple[Learner, TwinSAC, TensorDictBase]:
    """A bf16 learner one phase in, a copy of its loss under plain autocast (no bf16 copies of the
    weights: autocast casts each at its use), and a batch (:func:`_batch`)."""
    learner = _trained(obs, chunks, precision="bf16")
    autocast = copy.deepcopy(learner.loss)
    autocast.shadows = None
    return learner, autocast, _batch(learner)


def _as_twin_sac_names(name: str) -> str:
    """torchrl's parameter names -> TwinSAC's (the actor's are shared, the critic's stacked)."""
    return name.replace("actor_network_params.module.0.module.", "actor.").replace(
        "qvalue_network_params.module.", "critic."
    )


@pytest.mark.parametrize(("obs", "by_hand"), [("vector", False), ("bev", False), ("vector", True)])
def test_plain_losses_and_gradients_are_torchrls_sac_loss(
    obs: str, by_hand: bool, vector_chunks: list[TransitionChunk], bev_chunks: list[TransitionChunk]
) -> None:
    """``TwinSAC`` (autograd), and for ``by_hand`` the vector update's hand-written gradients (fp32
    here), give ``SACLoss``'s five outputs and its gradient on every parameter, to fp32 rounding."""
    losses_and_grads = _manual_losses_and_grads if by_hand else _losses_and_grads
    learner = _trained(obs, vector_chunks if obs == "vector" else bev_chunks)
    sac: TwinSAC = learner.loss
    assert not torch.equal(sac.critic.heads[0].weight, sac.critic_target.heads[0].weight)
    assert sac.log_alpha.item() != 0.0
    reference = torchrl_reference(sac)
    batch = _batch(learner)
    ref_values, ref_grads = _losses_and_grads(reference, batch, seed=11)
    values, grads = losses_and_grads(sac, batch, seed=11)
    for key in KEYS:
        torch.testing.assert_close(values[key], ref_values[key], rtol=1e-5, atol=1e-6, msg=key)
    ref_grads = {_as_twin_sac_names(n): g.squeeze(0) if "critic" in _as_twin_sac_names(n) else g
                 for n, g in ref_grads.items()}  # fmt: skip
    assert set(grads) == set(ref_grads) == {n for n, p in sac.named_parameters() if p.requires_grad}
    for name, grad in grads.items():
        torch.testing.assert_close(grad, ref_grads[name], rtol=1e-4, atol=1e-6, msg=name)
    # The comparison is sensitive: bootstrapping on `done` instead of `terminated` is caught ...
    wrong = batch.clone()
    wrong["next", "terminated"] = wrong["next", "done"]
    wrong_values, _ = losses_and_grads(sac, wrong, seed=11)
    assert not torch.allclose(wrong_values["loss_qvalue"], ref_values["loss_qvalue"], rtol=1e-5)
    if obs == "vector":  # ... and so is the actor loss reaching the critic: its gradient through
        # an attached critic is far above the tolerance of the critic's
        vector = batch["observation", "vector"]
        attached = -sac.critic(vector, torch.tanh(sac.actor(vector)[0])).min(-1).values.mean()
        (leak,) = torch.autograd.grad(attached, [sac.critic.heads[0].weight])
        assert leak.norm() > 1e-2 * ref_grads["critic.heads.0.weight"].norm()


@pytest.mark.parametrize("obs", ["vector", "bev"])
def test_bf16_copies_give_autocasts_losses_and_gradients(
    obs: str, vector_chunks: list[TransitionChunk], bev_chunks: list[TransitionChunk]
) -> None:
    """A bf16 learner runs its hidden layers on bf16 copies of the weights, refreshed after every
    step (``LowPrecisionCopies``), and its ReLUs on int16 bits (``proto.policy.relu_``). One phase
    in, it gives exactly what autocast casting the fp32 weights at each use gives (the actor's ReLUs
    there torch's own): the same losses and the same gradients on the fp32 weights."""
    learner, autocast, batch = _bf16_and_autocast(obs, vector_chunks if obs == "vector" else bev_chunks)
    sac: TwinSAC = learner.loss
    assert sac.shadows is not None
    assert all(c.dtype == torch.bfloat16 for c in sac.shadows.copies + sac.shadows.frozen_copies)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ref_values, ref_grads = _losses_and_grads(autocast, batch, seed=11)
        values, grads = _losses_and_grads(sac, batch, seed=11)
    for key in KEYS:
        torch.testing.assert_close(values[key], ref_values[key], rtol=0, atol=0, msg=key)
    assert set(grads) == set(ref_grads) == {n for n, p in sac.named_parameters() if p.requires_grad}
    for name, grad in grads.items():
        assert grad.dtype == torch.float32, name
        torch.testing.assert_close(grad, ref_grads[name], rtol=0, atol=0, msg=name)
    # and autocast's bf16 is not fp32: the comparison would see the copies go stale
    fp32_values, _ = _losses_and_grads(autocast, batch, seed=11)
    assert not torch.equal(fp32_values["loss_qvalue"], ref_values["loss_qvalue"])


def test_the_actor_loss_leaves_the_critic_alone(vector_chunks: list[TransitionChunk]) -> None:
    """The critic's gradient is the Q loss's only; the actor loss's reaches the actor."""
    learner = _trained("vector", vector_chunks)
    sac, batch = learner.loss, _batch(learner)
    for p in sac.parameters():
        p.grad = None
    torch.manual_seed(0)
    out = sac(batch)
    (q_only,) = torch.autograd.grad(out["loss_qvalue"], [sac.critic.heads[0].weight], retain_graph=True)
    out["loss_actor"].backward(retain_graph=True)
    assert sac.critic.heads[0].weight.grad is None  # the actor loss reached no critic parameter
    assert all(p.grad is not None for p in sac.actor.parameters())
    out["loss_qvalue"].backward()
    torch.testing.assert_close(sac.critic.heads[0].weight.grad, q_only)


def test_hand_written_bf16_gradients_are_autocasts_to_bf16_rounding(
    vector_chunks: list[TransitionChunk],
) -> None:
    """bf16: the hand-written update on the bf16 copies gives autocast's losses and gradients to
    bf16 rounding (its matmuls are autograd's, some merged over more rows, so bf16 results may round
    the other way): each gradient as close to the fp32 one as autocast's, and not the fp32 one."""
    learner, autocast, batch = _bf16_and_autocast("vector", vector_chunks)
    sac: TwinSAC = learner.loss
    assert isinstance(learner.manual, VectorSACGradients) and learner.manual.dtype == torch.bfloat16
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ref_values, ref_grads = _losses_and_grads(autocast, batch, seed=11)
    values, grads = _manual_losses_and_grads(sac, batch, seed=11)
    fp32_values, fp32_grads = _losses_and_grads(autocast, batch, seed=11)
    for key in KEYS:
        torch.testing.assert_close(values[key], ref_values[key], rtol=1e-5, atol=1e-6, msg=key)
    assert set(grads) == set(ref_grads) == {n for n, p in sac.named_parameters() if p.requires_grad}

    def error(a: torch.Tensor, b: torch.Tensor) -> float:
        return float((a - b).norm() / b.norm())

    for name, grad in grads.items():
        assert grad.dtype == torch.float32, name
        assert error(grad, ref_grads[name]) < 2e-2, name  # measured <= 0.006 (a bug gives ~1)
        # as close to the fp32 gradient as autocast's bf16 is (measured: 0.2-5% away, both)
        assert error(grad, fp32_grads[name]) < 1.5 * error(ref_grads[name], fp32_grads[name]) + 1e-4, name
    assert any(not torch.equal(grads[n], fp32_grads[n]) for n in grads)
    assert not torch.equal(values["loss_qvalue"], fp32_values["loss_qvalue"])


def test_the_learner_takes_hand_written_gradients_for_vector_only(
    vector_chunks: list[TransitionChunk], bev_chunks: list[TransitionChunk]
) -> None:
    """Vector updates skip autograd in both precisions (measured faster); bev (its CNN dominates)
    keeps it."""
    assert _trained("vector", vector_chunks, precision="bf16").manual.dtype == torch.bfloat16
    assert _trained("vector", vector_chunks, precision="fp32").manual.dtype == torch.float32
    assert _trained("bev", bev_chunks, precision="bf16").manual is None
    assert _trained("bev", bev_chunks, precision="fp32").manual is None


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_hand_written_gradients_reuse_their_workspace_without_carrying_anything_over(
    precision: str, vector_chunks: list[TransitionChunk]
) -> None:
    """The activations live in buffers kept from one update to the next: an update on a batch gives
    exactly what a fresh instance gives on it, whatever ran before, and the buffers are reused."""
    learner = _trained("vector", vector_chunks, precision=precision)
    sac: TwinSAC = learner.loss
    first, other = _batch(learner), learner.replay.sample(16)

    def run(manual: VectorSACGradients, batch: TensorDictBase) -> tuple[torch.Tensor, list[torch.Tensor]]:
        torch.manual_seed(5)
        stats = manual.grads(batch.clone())
        return stats.clone(), [p.grad.clone() for p in sac.parameters() if p.grad is not None]

    fresh_stats, fresh_grads = run(VectorSACGradients(sac), first)
    manual = VectorSACGradients(sac)
    run(manual, other)
    kept = {name: buf.data_ptr() for name, buf in manual._workspace.items()}
    assert len(kept) >= 8
    stats, grads = run(manual, first)
    assert torch.equal(stats, fresh_stats)
    assert len(grads) == len(fresh_grads) and all(map(torch.equal, grads, fresh_grads))
    assert {name: buf.data_ptr() for name, buf in manual._workspace.items()} == kept
