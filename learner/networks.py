"""The learner's networks and its SAC loss: plain tensors at run time, torchrl's ``SACLoss`` as the
reference they are checked against.

Critic design. torchrl's ``SACLoss(num_qvalue_nets=2)`` turns one Q module into a *stack* of two
parameter sets and ``vmap``s the module over them: every parameter, an encoder's included, is
duplicated, so two Q heads can never share a CNN that way. For ``bev`` the critic passes dominate a
CNN learner (docs/learning.md), so we share one encoder between both heads, as SB3's
``ContinuousCritic`` does: :class:`TwinQNet` is *one* module, ``(obs, action) -> (..., 2)``, both Q
values; for ``bev`` one :class:`~proto.policy.BevEncoder` feeds both MLP heads (the encoder learns
from both Q losses; the actor keeps its own, SB3's ``share_features_extractor=False``), for
``vector`` the "encoder" is the identity and the heads are the usual two independent MLPs.

Why the loss is plain tensors (:class:`TwinSAC`). torchrl's ``SACLoss`` spends most of a vector
update in tensordict and functional-parameter bookkeeping (swapping parameter sets into modules,
copying and selecting tensordicts, building distributions), not in arithmetic: measured in
docs/learning.md, "One gradient step". :class:`TwinSAC` computes the same three losses over the same
networks in one function, using torchrl's own pieces where they are plain functions (its TD(0)
estimator, its l2 distance, its numerically safe tanh). :class:`TwinSACLoss` (``SACLoss`` over the
twin critic) stays here as the definition of that math: ``tests/learner/test_networks.py`` checks
that both give the same losses and gradients on the same batch and weights.
"""

from __future__ import annotations

import copy
import itertools
import math
import warnings

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.modules.distributions.utils import safetanh_noeps
from torchrl.objectives import SACLoss
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value.functional import td0_return_estimate

from proto.policy import BevEncoder, PolicyNet, PolicySpec, make_encoder, relu_

OBS_VECTOR = ("observation", "vector")
OBS_BEV = ("observation", "bev")
LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
STAT_KEYS = ("loss_qvalue", "loss_actor", "loss_alpha", "alpha", "entropy")
"""What one update reports (``TwinSAC.forward``'s keys, ``SACLoss``'s names), in this order."""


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
    :class:`TwinLinear` layers so each layer of both heads is one batched matmul. ``features`` and
    ``q`` are the two halves of ``forward``, so a caller can encode an observation once for several
    actions."""

    def __init__(self, spec: PolicySpec) -> None:
        super().__init__()
        self.encoder: BevEncoder | None
        self.encoder, in_dim = make_encoder(spec)  # one encoder shared by both heads
        sizes = [in_dim + spec.action_dim, *spec.hidden, 1]
        self.heads = nn.ModuleList(TwinLinear(a, b) for a, b in itertools.pairwise(sizes))

    def features(self, *obs: torch.Tensor) -> torch.Tensor:
        """The observation as both heads see it (the raw vector, or the CNN's features and it)."""
        return obs[0] if self.encoder is None else self.encoder(obs[0], obs[1])

    def hidden_params(self) -> list[tuple[nn.Parameter, nn.Parameter]]:
        """The heads' hidden layers as ``(weight, bias)`` pairs, in order (the output layer not)."""
        *body, _ = self.heads
        return [(layer.weight, layer.bias) for layer in body]

    def output_params(self) -> tuple[nn.Parameter, nn.Parameter]:
        """The output layer's ``(weight, bias)`` (fp32 always: ``proto.policy.fp32_layer``'s rule)."""
        return self.heads[-1].weight, self.heads[-1].bias

    def head_params(self, dtype: torch.dtype | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The heads' ``(weight, bias)`` per layer, the hidden layers' cast to ``dtype`` (None: as
        stored), the output layer's always fp32 (``proto.policy.fp32_layer``'s rule). Cast once per
        update, they serve several :meth:`q` calls (and, detached, a critic without gradients)."""
        *body, out = self.heads
        cast = [(layer.weight.to(dtype), layer.bias.to(dtype)) if dtype else (layer.weight, layer.bias)
                for layer in body]  # fmt: skip
        return [*cast, (out.weight, out.bias)]

    def q(
        self,
        x: torch.Tensor,
        action: torch.Tensor,
        params: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> torch.Tensor:
        """Both heads on ``features`` and an action: ``(..., 2)``; ``params`` (from
        :meth:`head_params`) in place of the heads' own parameters."""
        # torchrl expands the observation's batch dims for sampled actions: broadcast them.
        if x.shape[:-1] != action.shape[:-1]:
            x = x.expand(*action.shape[:-1], x.shape[-1])
        xa = torch.cat([x, action], dim=-1)
        batch = xa.shape[:-1]
        h = xa.reshape(1, -1, xa.shape[-1]).expand(2, -1, -1)
        *body, (weight, bias) = params or [(layer.weight, layer.bias) for layer in self.heads]
        for w, b in body:
            h = relu_(torch.baddbmm(b, h, w))  # in place: baddbmm's backward does not need it
        with torch.autocast(h.device.type, enabled=False):  # the output layer in fp32 (fp32_layer)
            h = torch.baddbmm(bias, h.float(), weight)
        return h.squeeze(-1).movedim(0, -1).reshape(*batch, 2)  # (..., 2): q1, q2

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        *obs, action = inputs
        return self.q(self.features(*obs), action)


def make_critic(spec: PolicySpec, net: TwinQNet | None = None) -> TensorDictModule:
    return TensorDictModule(
        net or TwinQNet(spec), in_keys=[*obs_keys(spec), "action"], out_keys=["state_action_value"]
    )


def standard_normal(like: torch.Tensor) -> torch.Tensor:
    """Noise for :func:`tanh_normal_rsample`, drawn as torchrl's ``TanhNormal.rsample`` draws it."""
    return torch.empty(like.shape, dtype=like.dtype, device=like.device).normal_()


def tanh_normal_rsample(
    loc: torch.Tensor, scale: torch.Tensor, eps: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """A reparameterised sample of torchrl's ``TanhNormal(loc, scale, -1, 1, tanh_loc=False)`` and
    its log-probability, as its ``rsample_and_log_prob`` computes them: the Normal's log-density of
    the pre-tanh value minus tanh's log-Jacobian at it, the action through torchrl's safe tanh (kept
    strictly inside (-1, 1)). ``eps``: the standard normal noise (:func:`standard_normal` of ``loc``
    when None, from the same generator as torchrl)."""
    if eps is None:
        eps = standard_normal(loc)
    u = loc + eps * scale
    action = safetanh_noeps(u)
    # The Normal's log-density at u = loc + eps * scale: its quadratic term -(u - loc)^2 / (2 scale^2)
    # is -eps^2 / 2, a constant with no gradient (torchrl's form gives it one of 0 plus rounding).
    const = eps.square().mul_(-0.5).sub_(LOG_SQRT_2PI)
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))  # torch's TanhTransform
    return action, (const - scale.log() - log_det).sum(-1)


Pairs = list[tuple[torch.Tensor, torch.Tensor]]
"""``(weight, bias)`` per layer."""


class LowPrecisionCopies:
    """Low-precision (bf16) copies of fp32 weights, for the forward passes of a bf16 update.

    Autocast casts a weight at every use: each hidden layer of the actor, the critic and the target
    critic once per update, each a cast op in the forward and a cast node in the backward. Here one
    ``_foreach_copy_`` brings all copies to their weights after the step (:meth:`refresh`), and one
    more moves the copies' gradients onto the fp32 weights (:meth:`grads_to_masters`), where the
    optimizer finds them. The values are autocast's: the same bf16 weights, the same bf16 gradients
    cast to fp32. ``frozen``: weights without gradients (the target critic). Built after the weights
    reach their device; not part of any state dict."""

    def __init__(self, trained: Pairs, frozen: Pairs, dtype: torch.dtype) -> None:
        self.masters = [t for pair in trained for t in pair]
        self.copies = [m.detach().to(dtype).requires_grad_() for m in self.masters]
        self.frozen_masters = [t for pair in frozen for t in pair]
        self.frozen_copies = [m.detach().to(dtype) for m in self.frozen_masters]
        self.grads = [torch.empty_like(m) for m in self.masters]
        """The fp32 gradients, one buffer per weight, reused by every update."""
        self.trained_pairs = list(zip(self.copies[::2], self.copies[1::2], strict=True))
        """The copies as ``(weight, bias)`` pairs, in the order given; :attr:`frozen_pairs` likewise."""
        self.frozen_pairs = list(zip(self.frozen_copies[::2], self.frozen_copies[1::2], strict=True))

    @torch.no_grad()
    def refresh(self) -> None:
        torch._foreach_copy_(self.copies + self.frozen_copies, self.masters + self.frozen_masters)

    def grads_to_masters(self) -> None:
        """Each copy's gradient (from ``backward``) as its weight's fp32 ``grad``; the copy's cleared."""
        have = [i for i, c in enumerate(self.copies) if c.grad is not None]
        torch._foreach_copy_([self.grads[i] for i in have], [self.copies[i].grad for i in have])
        for i in have:
            self.masters[i].grad = self.grads[i]
            self.copies[i].grad = None


def _autocast_dtype(device: torch.device) -> torch.dtype | None:
    """The dtype autocast runs matmuls in on ``device`` now; None outside autocast."""
    return torch.get_autocast_dtype(device.type) if torch.is_autocast_enabled(device.type) else None


class TwinSAC(nn.Module):
    """SAC's networks and its three losses over a :class:`TwinQNet` critic, in plain tensors.

    The math is torchrl's ``SACLoss`` as :func:`torchrl_reference` configures it (no value network,
    l2 critic loss, automatic entropy with target ``-action_dim``, TD(0) target on ``terminated``,
    so a time-limit truncation bootstraps, the target critic a Polyak copy of the critic):

    - target ``y = r + gamma * (1 - terminated) * min_k (Q'_k(s', a') - alpha * log pi(a'|s'))``,
      ``a' ~ pi(.|s')`` with the current actor, no gradient;
    - ``loss_qvalue = mean(sum_k (Q_k(s, a) - y)^2)``;
    - ``loss_actor = mean(alpha * log pi(a~|s) - min_k Q_k(s, a~))``, ``a~ ~ pi(.|s)``
      reparameterised, the critic's parameters detached;
    - ``loss_alpha = mean(-log_alpha * (log pi(a~|s) + target_entropy))``, the log-prob detached.

    Each part's gradient reaches only its own parameters, so one ``backward`` of the sum is exact.
    """

    def __init__(self, spec: PolicySpec, gamma: float, alpha_init: float = 1.0) -> None:
        super().__init__()
        self.spec, self.gamma = spec, gamma
        self.keys = obs_keys(spec)
        self.actor = PolicyNet(spec)
        self.critic = TwinQNet(spec)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha_init)))
        self.target_entropy = -float(spec.action_dim)
        self.shadows: LowPrecisionCopies | None = None
        """bf16 copies of the hidden layers (:meth:`low_precision`); None: the modules' own weights."""
        self.register_load_state_dict_post_hook(lambda module, _keys: module.refresh_copies())

    def low_precision(self, dtype: torch.dtype) -> None:
        """Run the hidden layers of the actor, the critic and the target critic on ``dtype`` copies
        of their weights (:class:`LowPrecisionCopies`), the rest as autocast decides; the weights,
        their gradients and the output layers stay fp32."""
        self.shadows = LowPrecisionCopies(
            [*self.actor.hidden_params(), *self.critic.hidden_params()],
            self.critic_target.hidden_params(),
            dtype,
        )

    def refresh_copies(self) -> None:
        """Bring the low-precision copies to the fp32 weights (after a step, a target update or a
        load); nothing without :meth:`low_precision`."""
        if self.shadows is not None:
            self.shadows.refresh()

    def grads_to_weights(self) -> None:
        """After ``backward``: the copies' gradients onto the fp32 weights (nothing in fp32)."""
        if self.shadows is not None:
            self.shadows.grads_to_masters()

    def _hidden(self) -> tuple[Pairs | None, Pairs | None, Pairs | None]:
        """The hidden layers' ``(weight, bias)`` for the actor, the critic and the target critic:
        the low-precision copies, or None (each module's own)."""
        if self.shadows is None:
            return None, None, None
        n_actor = len(self.actor.hidden_params())
        trained = self.shadows.trained_pairs
        return trained[:n_actor], trained[n_actor:], self.shadows.frozen_pairs

    def forward(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """The losses on a replay batch (``FrameReplay.sample``'s layout), and ``alpha`` and the
        policy's ``entropy`` estimate; the same keys as ``SACLoss``'s output."""
        obs = [batch.get(k) for k in self.keys]
        next_obs = [batch.get(("next", *k)) for k in self.keys]
        action = batch.get("action")
        reward, terminated = batch.get(("next", "reward")), batch.get(("next", "terminated"))
        alpha = self.log_alpha.detach().exp()
        # The noise in torchrl's order (a' first, then a~), so the actor's grad pass can run first.
        eps_next, eps = standard_normal(action), standard_normal(action)
        actor_hidden, critic_hidden, target_hidden = self._hidden()
        action_pi, log_prob = tanh_normal_rsample(*self.actor(*obs, hidden=actor_hidden), eps)
        with torch.no_grad():
            next_action, next_log_prob = tanh_normal_rsample(
                *self.actor(*next_obs, hidden=actor_hidden), eps_next
            )
            target_heads = (
                None if target_hidden is None else [*target_hidden, self.critic_target.output_params()]
            )
            q_next = self.critic_target.q(self.critic_target.features(*next_obs), next_action, target_heads)
            next_value = (q_next - alpha * next_log_prob.unsqueeze(-1)).min(-1).values.unsqueeze(-1)
            target = td0_return_estimate(self.gamma, next_value, reward, terminated)  # (B, 1)
        features = self.critic.features(*obs)
        if critic_hidden is None:
            heads = self.critic.head_params(_autocast_dtype(action.device))  # cast once for both uses
        else:
            heads = [*critic_hidden, self.critic.output_params()]
        q = self.critic.q(features, action, heads)
        loss_qvalue = distance_loss(q, target.expand_as(q), loss_function="l2").sum(-1).mean()
        # The actor loss sees the critic detached (its gradient flows through the action only), so
        # it reuses the Q loss's features (no second CNN pass for bev) and cast weights, detached.
        detached = [(w.detach(), b.detach()) for w, b in heads]
        q_pi = self.critic.q(features.detach(), action_pi, detached).min(-1).values
        loss_actor = (alpha * log_prob - q_pi).mean()
        log_prob = log_prob.detach()
        loss_alpha = (-self.log_alpha * (log_prob + self.target_entropy)).mean()
        return {
            "loss_qvalue": loss_qvalue,
            "loss_actor": loss_actor,
            "loss_alpha": loss_alpha,
            "alpha": alpha,
            "entropy": -log_prob.mean(),
        }

    def parameters_of(self, part: str) -> list[nn.Parameter]:
        """The trainable parameters of one loss part: ``actor``, ``critic`` or ``alpha``."""
        modules = {"actor": self.actor, "critic": self.critic}
        return [self.log_alpha] if part == "alpha" else list(modules[part].parameters())

    @torch.no_grad()
    def soft_update(self, tau: float) -> None:
        """Polyak target update ``target <- (1 - tau) * target + tau * critic``, one fused call."""
        torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), tau)


def make_loss(spec: PolicySpec, gamma: float, alpha_init: float = 1.0) -> tuple[TwinSAC, PolicyNet]:
    """The SAC loss and the policy net it trains in place."""
    loss = TwinSAC(spec, gamma, alpha_init)
    return loss, loss.actor


class TwinSACLoss(SACLoss):
    """torchrl's ``SACLoss`` over a :class:`TwinQNet` critic: the reference :class:`TwinSAC` is
    checked against.

    ``num_qvalue_nets=1`` (one parameter set; we put back PyTorch's init, which torchrl re-samples
    for stacked copies) and a Q evaluator (the ``_vmap_qnetworkN0`` hook every SACLoss v2 term goes
    through) that runs the twin module once and moves its two outputs onto the leading "Q net"
    dimension that SACLoss reduces with ``min(0)`` and sums in the Q loss."""

    def __init__(self, actor: ProbabilisticActor, critic: TensorDictModule, **kwargs: object) -> None:
        init = {k: v.detach().clone() for k, v in TensorDict.from_module(critic).flatten_keys().items()}
        super().__init__(actor, critic, num_qvalue_nets=1, **kwargs)  # type: ignore[arg-type]
        # SACLoss re-samples stacked copies uniformly in [min, max] of each tensor; with one copy
        # there is nothing to decorrelate, so put PyTorch's init back (target net included).
        with torch.no_grad(), warnings.catch_warnings():
            # reading the target params without a target updater attached warns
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


def torchrl_reference(sac: TwinSAC) -> TwinSACLoss:
    """torchrl's ``SACLoss`` configured as :class:`TwinSAC` computes it, over the same actor (shared
    parameters) and copies of its critic and target critic and entropy coefficient."""
    actor = make_actor(sac.spec, sac.actor)
    loss = TwinSACLoss(
        actor,
        make_critic(sac.spec, copy.deepcopy(sac.critic)),
        loss_function="l2",
        target_entropy="auto",
        action_spec=actor.spec,
        delay_qvalue=True,
    )
    loss.make_value_estimator(gamma=sac.gamma)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="No target network updater")
        target = loss.target_qvalue_network_params.flatten_keys()
        for name, value in sac.critic_target.named_parameters():
            target[f"module.{name}"].copy_(value.unsqueeze(0))
        loss.log_alpha.copy_(sac.log_alpha)
    return loss
