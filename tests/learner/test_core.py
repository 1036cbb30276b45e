"""The learner core: SAC updates, UTD held, loss accounting, checkpoints, weights broadcast."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode
from torchrl.envs.utils import ExplorationType, set_exploration_type

from learner.config import LearnerSettings
from learner.core import PARTS, Learner
from learner.networks import make_actor
from proto.chunks import TransitionChunk
from proto.policy import PolicyRunner, PolicySpec
from tests.learner.conftest import small_settings, spec_for


def _learner(**overrides: object) -> Learner:
    settings = small_settings(**overrides)
    return Learner(settings, spec_for(settings), device=torch.device("cpu"))


def _flat(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.named_parameters()}


@pytest.mark.parametrize("precision", ["fp32", "bf16"])  # autograd; hand-written gradients
def test_sac_update_moves_params_and_targets_by_tau(
    vector_chunks: list[TransitionChunk], precision: str
) -> None:
    learner = _learner(learning_starts=0, precision=precision)
    for chunk in vector_chunks:
        learner.ingest(chunk)
    actor0 = _flat(learner.loss.actor)
    critic0 = _flat(learner.loss.critic)
    target0 = _flat(learner.loss.critic_target)
    assert all(torch.equal(critic0[k], target0[k]) for k in critic0)  # target starts as a copy
    learner.update()
    actor1 = _flat(learner.loss.actor)
    critic1 = _flat(learner.loss.critic)
    target1 = _flat(learner.loss.critic_target)
    # every parameter has its gradient and its step (Adam moves each by about lr)
    assert all(not torch.equal(actor0[k], actor1[k]) for k in actor0)
    assert all(not torch.equal(critic0[k], critic1[k]) for k in critic0)
    assert learner.loss.log_alpha.item() != 0.0
    tau = learner.settings.tau
    assert learner.policy is learner.loss.actor  # the broadcast net is the trained one
    for k in target0:  # Polyak: target <- (1 - tau) * target + tau * online
        assert torch.allclose(target1[k], (1 - tau) * target0[k] + tau * critic1[k], atol=1e-6)


def test_critic_loss_falls_on_a_fixed_batch(vector_chunks: list[TransitionChunk]) -> None:
    learner = _learner(learning_starts=0, lr=1e-3)
    for chunk in vector_chunks:
        learner.ingest(chunk)
    batch = learner.replay.sample(64)
    batch["next", "done"][:] = True  # target = reward: a plain regression
    batch["next", "terminated"][:] = True
    first = float(learner.loss(batch)["loss_qvalue"].detach())
    opt = learner.optimizer  # the Q loss's gradient reaches the critic's group only
    for _ in range(60):
        opt.zero_grad()
        learner.loss(batch)["loss_qvalue"].backward()
        opt.step()
    assert float(learner.loss(batch)["loss_qvalue"].detach()) < 0.2 * first


def test_bev_shares_one_encoder_between_both_q_heads(bev_chunks: list[TransitionChunk]) -> None:
    learner = _learner(obs="bev", learning_starts=0, batch_size=8)
    params = dict(learner.loss.critic.named_parameters())
    assert sum("encoder.cnn.0.weight" in n for n in params) == 1
    heads = [n for n in params if n.startswith("heads.")]
    assert heads and all(params[n].shape[0] == 2 for n in heads)
    for chunk in bev_chunks:
        learner.ingest(chunk)
    stats = learner.update()
    assert np.isfinite(stats["loss_qvalue"]) and np.isfinite(stats["loss_actor"])


def test_utd_held_no_training_before_enough_data(vector_chunks: list[TransitionChunk]) -> None:
    learner = _learner(learning_starts=64, train_every=16, gradient_steps=16)
    for chunk in vector_chunks:
        before = learner.counters.env_steps
        learner.ingest(chunk)
        while learner.ready_to_train():
            learner.train_phase()
        assert learner.counters.updates <= max(0, learner.counters.env_steps - 64)
        if learner.counters.env_steps < 64:
            assert learner.counters.updates == 0 and not learner.header().learning
        assert learner.counters.updates >= max(0, learner.counters.env_steps - 64) - 15, before
    assert learner.counters.updates > 0 and learner.counters.version == learner.counters.updates // 16


def test_lost_chunks_across_a_gap_and_a_new_incarnation(vector_chunks: list[TransitionChunk]) -> None:
    learner = _learner()
    a = [dataclasses.replace(c, incarnation="a") for c in vector_chunks[:5]]
    b = [dataclasses.replace(c, incarnation="b", seq=i) for i, c in enumerate(vector_chunks[5:9])]
    for chunk in [a[0], a[1], a[3], a[4]]:  # seq 2 lost
        learner.ingest(chunk)
    for chunk in [b[1], b[2]]:  # the new incarnation's seq 0 lost, 3 not yet announced
        learner.ingest(chunk)
    learner.ingest(b[1])  # a duplicate is not data twice
    assert learner.accounting.lost_chunks == 2
    assert learner.accounting.summary()["duplicates"] == 1
    learner.accounting.announce("0", {"a": 5, "b": 4})  # the actor's drained message: b sent 4
    assert learner.accounting.lost_chunks == 3 and learner.accounting.missing() == 3
    learner.ingest(b[3])
    assert learner.accounting.lost_chunks == 2


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_checkpoint_restore_gives_the_identical_next_update(
    vector_chunks: list[TransitionChunk], tmp_path: Path, precision: str
) -> None:
    a = _learner(learning_starts=0, precision=precision)
    assert a.dtype == (torch.bfloat16 if precision == "bf16" else torch.float32)
    for chunk in vector_chunks:
        a.ingest(chunk)
    a.train_phase()
    path = a.checkpoint(tmp_path / "ckpt.pt")
    saved_rng = torch.get_rng_state()
    assert not list(tmp_path.glob(".*tmp*"))  # atomic: no temp file left
    torch.manual_seed(123)  # disturb the RNG: restore must bring it back
    b = _learner(learning_starts=0, seed=7, precision=precision)
    b.restore(path)
    assert torch.equal(torch.get_rng_state(), saved_rng)
    assert b.counters == a.counters  # the dataclass whole
    assert b.accounting.summary() == a.accounting.summary()
    # One process holds one torch RNG: give a's update the restored state too, then b its own.
    restored = torch.get_rng_state()
    stats_a = a.update()
    torch.set_rng_state(restored)
    stats_b = b.update()
    assert stats_a == stats_b
    pa, pb = _flat(a.loss.actor), _flat(b.loss.actor)
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert a.lr("actor") == b.lr("actor") < a.settings.lr


def test_broadcast_weights_give_the_learners_deterministic_actions(
    vector_chunks: list[TransitionChunk],
) -> None:
    learner = _learner(learning_starts=0)
    for chunk in vector_chunks:
        learner.ingest(chunk)
    learner.train_phase()
    runner = PolicyRunner(learner.spec)
    header = runner.load(learner.weights())
    assert header.version == learner.counters.version == runner.version and header.learning
    batch = learner.replay.sample(32)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        expected = make_actor(learner.spec, learner.policy)(batch.select("observation"))["action"].numpy()
    got = runner.act({"vector": batch["observation", "vector"].numpy()}, deterministic=True)
    np.testing.assert_allclose(got, expected, atol=1e-6)
    metrics = learner.metrics()
    for key in ("loss_qvalue", "loss_actor", "alpha", "entropy", "sps", "updates_per_s", "lost_chunks"):
        assert key in metrics


def test_twin_heads_are_two_independent_mlps() -> None:
    """TwinQNet's batched layers compute exactly two separate MLPs, each with its own init."""
    from learner.networks import TwinQNet

    spec = PolicySpec(obs_type="vector", vector_dim=5, hidden=(7, 3))
    net = TwinQNet(spec)
    obs, action = torch.randn(4, 5), torch.randn(4, 2)
    q = net(obs, action)
    assert q.shape == (4, 2)
    xa = torch.cat([obs, action], -1)
    for k in range(2):
        h = xa
        for i, layer in enumerate(net.heads):
            h = h @ layer.weight[k] + layer.bias[k]
            h = torch.relu(h) if i < len(net.heads) - 1 else h
        torch.testing.assert_close(q[:, k], h[:, 0])
    first = net.heads[0]
    assert not torch.equal(first.weight[0], first.weight[1])
    # leading batch dims of any rank (torchrl expands them for sampled actions)
    assert net(obs.expand(3, 4, 5), action.expand(3, 4, 2)).shape == (3, 4, 2)


def test_torchrl_still_has_the_hooks_twin_sac_loss_overrides() -> None:
    """TwinSACLoss (the reference the plain-tensor loss is checked against) replaces SACLoss's
    private Q evaluator (``_make_vmap`` sets ``_vmap_qnetworkN0``, which every v2 loss term calls).
    This fails loudly the day torchrl renames or stops using them, instead of comparing against the
    stock vmapped critic."""
    import inspect

    from torchrl.objectives import SACLoss

    from learner.networks import TwinSACLoss, torchrl_reference

    assert "_make_vmap" in vars(SACLoss), "torchrl's SACLoss lost _make_vmap: update TwinSACLoss"
    source = inspect.getsource(SACLoss)
    for term in ("_compute_target_v2", "actor_loss", "qvalue_v2_loss"):
        assert term in source and "_vmap_qnetworkN0" in inspect.getsource(getattr(SACLoss, term)), term
    reference = torchrl_reference(_learner(learning_starts=0, batch_size=8).loss)
    assert isinstance(reference, TwinSACLoss)
    assert reference._vmap_qnetworkN0 == reference._twin_q


class _Matmuls(TorchDispatchMode):
    """Records each forward matmul (``addmm``, ``baddbmm``, and oneDNN's linear, which the fp32 hidden
    layers use on a CPU: ``learner.manual_grad.matmul``) as (output size, operand dtypes)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[tuple[int, set[torch.dtype]]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        out = func(*args, **(kwargs or {}))
        if func.overloadpacket in (
            torch.ops.aten.addmm,
            torch.ops.aten.baddbmm,
            torch.ops.mkldnn._linear_pointwise,
        ):
            self.seen.append((out.shape[-1], {a.dtype for a in args if isinstance(a, torch.Tensor)}))
        return out


def test_precision_switches_the_arithmetic_not_the_weights(vector_chunks: list[TransitionChunk]) -> None:
    """bf16 multiplies in bf16 in the hidden layers (on bf16 copies of the weights) and in fp32 in
    the output layers, and keeps fp32 weights and Adam state; fp32 is fp32 throughout; both train.
    A bad value names the allowed ones."""
    for precision, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        learner = _learner(learning_starts=0, precision=precision)
        for chunk in vector_chunks:
            learner.ingest(chunk)
        with _Matmuls() as matmuls:
            stats = learner.update()
        output_sizes = {1, 2 * learner.spec.action_dim}  # the critic's and the actor's output layers
        hidden = {dt for out, dts in matmuls.seen if out not in output_sizes for dt in dts}
        outputs = {dt for out, dts in matmuls.seen if out in output_sizes for dt in dts}
        assert hidden == {dtype} and outputs == {torch.float32}, (precision, matmuls.seen)
        assert np.isfinite(stats["loss_qvalue"]) and np.isfinite(stats["loss_actor"])
        params = _flat(learner.loss.actor)
        assert all(p.dtype == torch.float32 for p in params.values())
        loc, _ = learner.policy(torch.zeros(1, learner.spec.vector_dim))
        assert loc.dtype == torch.float32
    with pytest.raises(ValueError, match="fp32"):
        _learner(precision="fp16")


def test_a_format_2_checkpoint_resumes_where_it_left_off() -> None:
    """``data/format2.pt`` was written by the format-2 learner (commit 7478203: one Adam and one
    schedule per loss part) after two phases, a lost chunk, a duplicate, two episodes and a lagging
    chunk; ``data/format2.json`` holds its summary, its header and the update that learner gave next
    after restoring it. This build restores the same counters and optimizer state and gives the same
    next update (to float rounding: the log-density's quadratic term is computed as -eps^2 / 2 now)."""
    data = Path(__file__).parent / "data"
    expected = json.loads((data / "format2.json").read_text())
    settings = LearnerSettings(**expected["settings"])
    learner = Learner(settings, spec_for(settings), device=torch.device("cpu"))
    learner.restore(data / "format2.pt")
    assert learner.accounting.summary() == expected["summary"]
    assert learner.header().model_dump(mode="json") == expected["header"]
    steps = {part: {int(state["step"]) for p in learner.loss.parameters_of(part)
                    for state in [learner.optimizer.state[p]]} for part in PARTS}  # fmt: skip
    assert steps == {part: {expected["summary"]["updates"]} for part in PARTS}
    stats = learner.update()
    for key, value in expected["next_update"].items():
        assert stats[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
    assert learner.lr("actor") == pytest.approx(expected["lr_after_next_update"], rel=1e-12)
    assert learner.lr("critic") == learner.lr("alpha") == learner.lr("actor")
