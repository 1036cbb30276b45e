"""torchrl modules around ``proto.policy.PolicyNet``, the twin critic, and the SAC loss.

Critic design (why :class:`TwinSACLoss`). torchrl's ``SACLoss(num_qvalue_nets=2)`` turns one Q
module into a *stack* of two parameter sets and ``vmap``s the module over them: every parameter,
an encoder's included, is duplicated, so two Q heads can never share a CNN that way (and it
re-samples the copies' init uniformly between each tensor's min and max). For ``bev`` the critic
passes dominate a CNN learner (docs/learning.md), so we share one encoder between both heads, as
SB3's ``ContinuousCritic`` does:

- :class:`TwinQNet` is *one* module: ``(obs, action) -> (..., 2)``, both Q values; for ``bev`` one
  :class:`~proto.policy.BevEncoder` feeds both MLP heads (the encoder learns from both Q losses;
  the actor keeps its own encoder, SB3's ``share_features_extractor=False``), for ``vector`` the
  "encoder" is the identity and the heads are the usual two independent MLPs.
- :class:`TwinSACLoss` is ``SACLoss`` with ``num_qvalue_nets=1`` (one parameter set; we put back
  PyTorch's init, which torchrl re-samples for stacked copies) whose Q evaluator (the
  ``_vmap_qnetworkN0`` hook every SACLoss v2 term goes through) runs the twin module once and moves
  its two outputs onto the leading "Q net" dimension that SACLoss reduces with ``min(0)`` and sums in
  the Q loss. The target critic is SACLoss's own detached copy (``delay_qvalue=True``), moved by
  ``SoftUpdate``. Everything else (actor loss, auto entropy, TD(0) target) is torchrl's.
"""

from __future__ import annotations

import itertools
import math
import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.objectives import SACLoss

from proto.policy import BevEncoder, PolicyNet, PolicySpec, fp32_layer, make_encoder

OBS_VECTOR = ("observation", "vector")
OBS_BEV = ("observation", "bev")


def obs_keys(spec: PolicySpec) -> list[tuple[str, str]]:
    return [OBS_VECTOR, OBS_BEV] if spec.obs_type == "bev" else [OBS_VECTOR]


def make_actor(spec: PolicySpec, net: PolicyNet | None = None) -> ProbabilisticActor:
    """``PolicyNet`` as a torchrl ``ProbabilisticActor`` over a ``TanhNormal`` on ``[-1, 1]``."""
    net = net or PolicyNet(spec)
    module = TensorDictModule(net, in_keys=obs_keys(spec), out_keys=["loc", "scale"])
    action_spec = Bounded(-torch.ones(spec.action_dim), torch.ones(spec.action_dim), (spec.action_dim,))
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        # tanh_loc off: the location is the raw pre-tanh mean, exactly what PolicyRunner applies tanh to.
        distribution_kwargs={"low": -1.0, "high": 1.0, "tanh_loc": False},
        return_log_prob=False,
    )


class TwinLinear(nn.Module):
    """Two independent linear layers evaluated as one batched matmul: ``(2, N, in) -> (2, N, out)``.

    Each head's weight and bias start as ``nn.Linear``'s would (uniform in +-1/sqrt(in)), so the
    pair is exactly two ``nn.Linear`` layers; only the evaluation is fused (one ``baddbmm`` instead of
    two ``addmm``, which keeps AMX's tiles fuller under bf16)."""

    def __init__(self, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(2, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(2, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class TwinQNet(nn.Module):
    """Both Q values of SAC from one module: ``(vector[, bev], action) -> (..., 2)``.

    The two heads are independent MLPs (their own parameters, their own init), stored as
    :class:`TwinLinear` layers so each layer of both heads is one batched matmul."""

    def __init__(self, spec: PolicySpec) -> None:
        super().__init__()
        self.encoder: BevEncoder | None
        self.encoder, in_dim = make_encoder(spec)  # one encoder shared by both heads
        sizes = [in_dim + spec.action_dim, *spec.hidden, 1]
        self.heads = nn.ModuleList(TwinLinear(a, b) for a, b in itertools.pairwise(sizes))

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        *obs, action = inputs
        x = obs[0] if self.encoder is None else self.encoder(obs[0], obs[1])
        # torchrl expands the observation's batch dims for sampled actions: broadcast them.
        if x.shape[:-1] != action.shape[:-1]:
            x = x.expand(*action.shape[:-1], x.shape[-1])
        xa = torch.cat([x, action], dim=-1)
        batch = xa.shape[:-1]
        h = xa.reshape(1, -1, xa.shape[-1]).expand(2, -1, -1)
        *body, out = self.heads
        for layer in body:
            h = torch.relu(layer(h))
        h = fp32_layer(out, h)
        return h.squeeze(-1).movedim(0, -1).reshape(*batch, 2)  # (..., 2): q1, q2


def make_critic(spec: PolicySpec) -> TensorDictModule:
    return TensorDictModule(
        TwinQNet(spec), in_keys=[*obs_keys(spec), "action"], out_keys=["state_action_value"]
    )


class TwinSACLoss(SACLoss):
    """``SACLoss`` over a :class:`TwinQNet` critic (see the module docstring for why and how)."""

    def __init__(self, actor: ProbabilisticActor, critic: TensorDictModule, **kwargs: object) -> None:
        init = {k: v.detach().clone() for k, v in TensorDict.from_module(critic).flatten_keys().items()}
        super().__init__(actor, critic, num_qvalue_nets=1, **kwargs)  # type: ignore[arg-type]
        # SACLoss re-samples stacked copies uniformly in [min, max] of each tensor; with one copy
        # there is nothing to decorrelate, so put PyTorch's init back (target net included).
        with torch.no_grad(), warnings.catch_warnings():
            # reading the target params before SoftUpdate is attached warns; it is attached next
            warnings.filterwarnings("ignore", message="No target network updater")
            for params in (self.qvalue_network_params, self.target_qvalue_network_params):
                flat = params.flatten_keys()
                for key, value in init.items():
                    flat[key].copy_(value.unsqueeze(0))

    def _make_vmap(self) -> None:
        self._vmap_qnetworkN0 = self._twin_q

    def _twin_q(self, tensordict: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
        key = self.tensor_keys.state_action_value
        # params is the stack of one parameter set: swap its only member into the module.
        with params[0].to_module(self.qvalue_network):
            out = self.qvalue_network(tensordict.copy())
        q = out.get(key)  # (*batch, 2)
        # -> (2, *batch, 1): what SACLoss expects from its num_qvalue_nets stacked critics.
        return TensorDict({key: q.movedim(-1, 0).unsqueeze(-1)}, batch_size=[2, *tensordict.batch_size])


def make_loss(spec: PolicySpec, gamma: float, alpha_init: float = 1.0) -> tuple[TwinSACLoss, PolicyNet]:
    """The SAC loss (no value network, l2, auto entropy) and the policy net it trains in place."""
    net = PolicyNet(spec)
    actor = make_actor(spec, net)
    loss = TwinSACLoss(
        actor,
        make_critic(spec),
        loss_function="l2",
        target_entropy="auto",
        alpha_init=alpha_init,
        action_spec=actor.spec,
        delay_qvalue=True,
    )
    loss.make_value_estimator(gamma=gamma)
    return loss, net
