"""The vector learner's SAC gradients written by hand: :class:`TwinSAC`'s losses and the gradients
its ``backward`` gives, without autograd.

Why. The vector networks are small MLPs (77 -> 500 -> 300), so a bf16 update spent about half its
CPU time outside any kernel: Python, the dispatcher, the autograd engine building and walking a
graph of ~300 nodes, and allocations (docs/learning.md, "One gradient step"). Here each forward pass
is a few matmuls and each backward pass the matmuls autograd would run, in one function: no graph,
no saved tensors, no cast nodes, and the input gradient of the critic's first layer only for the
action columns (the actor loss needs nothing else). Two passes are merged, as autograd could not:
the actor runs once over ``[next_obs; obs]`` (the target's ``a'`` and the loss's ``a~``), and the
critic once over ``[(obs, action); (obs, a~)]`` (``Q`` for the Q loss, ``Q(s, a~)`` for the actor
loss, whose critic is detached: its rows add nothing to the critic's weight gradients).

The math is :meth:`TwinSAC.forward`'s (and so torchrl's ``SACLoss``'s), checked in
``tests/learner/test_networks.py``: the same noise (drawn in torchrl's order), the same losses,
the same gradient on every parameter, to fp32 rounding in fp32 and to bf16 rounding in bf16. The
precision follows the loss: in bf16 the hidden layers run on :class:`LowPrecisionCopies`' weights,
the output layers in fp32 (``proto.policy.fp32_layer``'s rule), the weight gradients of the hidden
layers in bf16 moved onto the fp32 weights (autocast's values); the optimizer, its state and the
checkpoint are the learner's as before. ``bev`` keeps autograd: its CNN dominates that update.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase

from learner.networks import LOG_SQRT_2PI, OBS_VECTOR, STAT_KEYS, TwinSAC
from proto.policy import LOG_STD_MAX, LOG_STD_MIN, PolicySpec, relu_

LOG_STD_HALF_RANGE = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)
"""``d log_std / d tanh(raw)`` of :class:`~proto.policy.PolicyNet`'s log-std squashing."""


def relu_backward_(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """ReLU's input gradient from its output, written over ``grad``; for bf16 on the int16 bit
    patterns (as ``proto.policy.relu_``'s backward: a bf16 ReLU output is positive exactly when its
    int16 is)."""
    g, o = (grad.view(torch.int16), out.view(torch.int16)) if grad.dtype == torch.bfloat16 else (grad, out)
    torch.ops.aten.threshold_backward.grad_input(g, o, 0, grad_input=g)
    return grad


def _pairs(tensors: list[torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return list(zip(tensors[::2], tensors[1::2], strict=True))


class VectorSACGradients:
    """:class:`TwinSAC`'s three losses on a vector batch and their gradients, by hand.

    ``grads(batch)`` writes every trainable parameter's ``.grad`` (buffers reused by every update)
    and returns the statistics ``TwinSAC.forward`` returns, stacked in ``STAT_KEYS`` order; the
    caller steps the optimizer. Built after :meth:`TwinSAC.low_precision` (it runs at the loss's
    precision) and after the weights reach their device; it holds references to the weights, which
    a checkpoint load and the optimizer update in place."""

    @staticmethod
    def applies(spec: PolicySpec) -> bool:
        """Vector observations through at least one hidden layer."""
        return spec.obs_type == "vector" and len(spec.hidden) > 0

    def __init__(self, sac: TwinSAC) -> None:
        if not self.applies(sac.spec):
            raise ValueError("hand-written gradients are for vector observations with hidden layers")
        self.sac = sac
        actor_masters = [t for pair in sac.actor.hidden_params() for t in pair]
        critic_masters = [t for pair in sac.critic.hidden_params() for t in pair]
        if sac.shadows is None:  # fp32: the weights themselves, their gradients into fp32 buffers
            self.dtype = torch.float32
            actor, critic = actor_masters, critic_masters
            target = [t for pair in sac.critic_target.hidden_params() for t in pair]
            master_grads = [torch.empty_like(t) for t in actor + critic]
            hidden_grads = master_grads
        else:  # bf16: the copies, their bf16 gradients moved onto the copies' fp32 gradient buffers
            self.dtype = sac.shadows.copies[0].dtype
            actor = sac.shadows.copies[: len(actor_masters)]
            critic = sac.shadows.copies[len(actor_masters) :]
            target = sac.shadows.frozen_copies
            master_grads = sac.shadows.grads
            hidden_grads = [torch.empty_like(t) for t in actor + critic]
        self.actor_hidden, self.critic_hidden = _pairs(actor), _pairs(critic)
        self.target_hidden = _pairs(target)
        n = len(actor)
        self.actor_hidden_grads = _pairs(hidden_grads[:n])
        self.critic_hidden_grads = _pairs(hidden_grads[n:])
        self.to_masters = ([], []) if sac.shadows is None else (master_grads, hidden_grads)
        """``(fp32 buffers, bf16 gradients)``: one ``_foreach_copy_`` per update (bf16 only)."""
        head = sac.actor.mlp[-1]
        self.actor_out = (head.weight, head.bias)
        self.critic_out = sac.critic.output_params()
        self.target_out = sac.critic_target.output_params()
        self.actor_out_grads = (torch.empty_like(head.weight), torch.empty_like(head.bias))
        self.critic_out_grads = tuple(torch.empty_like(t) for t in self.critic_out)
        self.log_alpha_grad = torch.empty_like(sac.log_alpha)
        self._workspace: dict[str, torch.Tensor] = {}
        """Every activation and activation gradient of an update, kept for the next one: a fresh
        half-MB output costs a matmul more than its math here (first-touch pages, cold cache)."""
        self.param_grads = [
            *zip(actor_masters + critic_masters, master_grads, strict=True),
            *zip(self.actor_out, self.actor_out_grads, strict=True),
            *zip(self.critic_out, self.critic_out_grads, strict=True),
            (sac.log_alpha, self.log_alpha_grad),
        ]
        """``(parameter, its gradient buffer)`` for every trainable parameter."""

    def _buffer(
        self, name: str, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device
    ) -> torch.Tensor:
        """The workspace tensor ``name`` (allocated at the first update and when the batch changes)."""
        buf = self._workspace.get(name)
        if buf is None or buf.shape != shape or buf.dtype != dtype or buf.device != device:
            buf = self._workspace[name] = torch.empty(shape, dtype=dtype, device=device)
        return buf

    def _fp32(self, name: str, t: torch.Tensor) -> torch.Tensor:
        """``t.float()``, into the workspace."""
        if t.dtype == torch.float32:
            return t
        return self._buffer(name, tuple(t.shape), torch.float32, t.device).copy_(t)

    @torch.no_grad()
    def grads(self, batch: TensorDictBase) -> torch.Tensor:
        """The losses on a replay batch and every parameter's gradient (see the class docstring)."""
        sac, lp = self.sac, self.dtype
        obs, next_obs = batch.get(OBS_VECTOR), batch.get(("next", *OBS_VECTOR))
        action = batch.get("action")
        reward, terminated = batch.get(("next", "reward")), batch.get(("next", "terminated"))
        (n, dim), adim = obs.shape, action.shape[-1]
        device = obs.device

        def buf(name: str, *shape: int, dtype: torch.dtype = lp) -> torch.Tensor:
            return self._buffer(name, shape, dtype, device)

        alpha = sac.log_alpha.exp()
        # The noise in torchrl's order: a' first, then a~ (one draw gives both: the same numbers).
        eps = torch.empty(2 * n, adim, device=device).normal_()

        # The actor over [next_obs; obs]: rows :n give a' (no gradient), rows n: give a~.
        h = [buf("actor_in", 2 * n, dim)]
        h[0][:n].copy_(next_obs)
        h[0][n:].copy_(obs)
        for i, (w, b) in enumerate(self.actor_hidden):
            h.append(relu_(torch.addmm(b, h[-1], w.t(), out=buf(f"actor_h{i}", 2 * n, w.shape[0]))))
        top = self._fp32("actor_top", h[-1])  # the output layer in fp32
        out = torch.addmm(self.actor_out[1], top, self.actor_out[0].t())
        loc, raw = out[:, :adim], out[:, adim:]
        tanh_raw = raw.tanh()
        log_std = (tanh_raw + 1.0).mul_(LOG_STD_HALF_RANGE).add_(LOG_STD_MIN)
        scale = log_std.exp()
        u = loc + eps * scale
        tanh_u = u.tanh()
        lim = 1.0 - torch.finfo(u.dtype).resolution  # torchrl's safe tanh
        act = tanh_u.clamp(-lim, lim)
        # log pi = sum(-eps^2/2 - log sqrt(2 pi) - log_std - 2 (log 2 - u - softplus(-2u)))
        terms = eps.square().mul_(-0.5).sub_(LOG_SQRT_2PI + 2.0 * math.log(2.0)).sub_(log_std)
        terms += (F.softplus(-2.0 * u) + u).mul_(2.0)
        log_prob = terms.sum(-1)
        next_log_prob, log_prob_pi = log_prob[:n], log_prob[n:]

        # The TD(0) target on terminated (torchrl's td0_return_estimate), the target critic.
        g = buf("target_in", 2, n, dim + adim)
        g[:, :, :dim].copy_(next_obs.expand(2, -1, -1))
        g[:, :, dim:].copy_(act[:n].expand(2, -1, -1))
        for i, (w, b) in enumerate(self.target_hidden):
            g = relu_(torch.baddbmm(b, g, w, out=buf(f"target_h{i}", 2, n, w.shape[-1])))
        q_next = torch.baddbmm(
            self.target_out[1], self._fp32("target_top", g), self.target_out[0]
        )  # (2, n, 1)
        next_value = torch.minimum(*(q_next - alpha * next_log_prob.unsqueeze(-1)).unbind(0))
        target = reward + sac.gamma * (~terminated).int() * next_value  # (n, 1)

        # The critic over [(obs, action); (obs, a~)] for both heads: (2, 2n, in).
        c = [buf("critic_in", 2, 2 * n, dim + adim)]
        c[0][:, :, :dim].view(2, 2, n, dim).copy_(obs.expand(2, 2, -1, -1))
        c[0][:, :n, dim:].copy_(action.expand(2, -1, -1))
        c[0][:, n:, dim:].copy_(act[n:].expand(2, -1, -1))
        for i, (w, b) in enumerate(self.critic_hidden):
            c.append(relu_(torch.baddbmm(b, c[-1], w, out=buf(f"critic_h{i}", 2, 2 * n, w.shape[-1]))))
        top_q = self._fp32("critic_top", c[-1])
        q = torch.baddbmm(self.critic_out[1], top_q, self.critic_out[0])  # (2, 2n, 1)
        td_error = q[:, :n] - target
        first = q[0, n:] <= q[1, n:]  # min over the heads of Q(s, a~); its gradient goes to the smaller
        q_pi = torch.where(first, q[0, n:], q[1, n:])

        # d loss / d q: the Q loss's 2 (q - y) / n, the actor loss's -1/n on the smaller head.
        grad_q = torch.empty_like(q)
        torch.mul(td_error, 2.0 / n, out=grad_q[:, :n])
        grad_q[0, n:] = first.to(grad_q.dtype).mul_(-1.0 / n)
        grad_q[1, n:] = (~first).to(grad_q.dtype).mul_(-1.0 / n)

        # The critic's backward: weight gradients from the Q loss's rows :n only (the actor loss
        # sees the critic detached), input gradients from all rows (rows n: lead to a~).
        gw, gb = self.critic_out_grads
        torch.bmm(top_q[:, :n].transpose(1, 2), grad_q[:, :n], out=gw)
        torch.sum(grad_q[:, :n], 1, keepdim=True, out=gb)
        grad_h = buf("critic_grad_top", 2, 2 * n, top_q.shape[-1])
        torch.mul(grad_q, self.critic_out[0].transpose(1, 2), out=grad_h)  # fp32 product, rounded once
        for i in reversed(range(len(self.critic_hidden))):
            grad_pre = relu_backward_(grad_h, c[i + 1])
            (w, _), (gw, gb) = self.critic_hidden[i], self.critic_hidden_grads[i]
            for k in range(2):  # per head: a row slice of (2, 2n, .) is not a plain batch for bmm
                torch.mm(c[i][k, :n].t(), grad_pre[k, :n], out=gw[k])
            torch.sum(grad_pre[:, :n], 1, keepdim=True, out=gb)
            if i > 0:
                grad_h = torch.bmm(
                    grad_pre, w.transpose(1, 2), out=buf(f"critic_grad_h{i - 1}", 2, 2 * n, w.shape[1])
                )
            else:  # the input gradient of the action columns only, rows n: (a~), both heads summed
                grad_act = torch.bmm(grad_pre[:, n:], w[:, dim:].transpose(1, 2)).float().sum(0)

        # The actor's backward through a~ = safe_tanh(loc + eps * scale) and log pi (rows n:).
        grad_log_prob = alpha / n  # the actor loss's alpha * mean(log pi)
        grad_u = grad_act * (1.0 - act[n:].square()) + (2.0 * grad_log_prob) * tanh_u[n:]
        grad_log_std = grad_u * eps[n:] * scale[n:] - grad_log_prob
        grad_out = torch.empty(n, 2 * adim, device=device)
        grad_out[:, :adim] = grad_u
        d_tanh_raw = (1.0 - tanh_raw[n:].square()).mul_(LOG_STD_HALF_RANGE)  # d log_std / d raw
        torch.mul(grad_log_std, d_tanh_raw, out=grad_out[:, adim:])
        gw, gb = self.actor_out_grads
        torch.mm(grad_out.t(), top[n:], out=gw)
        torch.sum(grad_out, 0, out=gb)
        grad_top = torch.mm(
            grad_out, self.actor_out[0], out=buf("actor_grad_top32", n, top.shape[-1], dtype=torch.float32)
        )
        grad_h = grad_top if lp == torch.float32 else buf("actor_grad_top", n, top.shape[-1]).copy_(grad_top)
        for i in reversed(range(len(self.actor_hidden))):
            grad_pre = relu_backward_(grad_h, h[i + 1][n:])
            (w, _), (gw, gb) = self.actor_hidden[i], self.actor_hidden_grads[i]
            torch.mm(grad_pre.t(), h[i][n:], out=gw)
            torch.sum(grad_pre, 0, out=gb)
            if i > 0:
                grad_h = torch.mm(grad_pre, w, out=buf(f"actor_grad_h{i - 1}", n, w.shape[1]))

        # The entropy coefficient's loss sees log pi detached.
        torch.neg((log_prob_pi + sac.target_entropy).mean(), out=self.log_alpha_grad)
        if self.to_masters[0]:
            torch._foreach_copy_(*self.to_masters)
        for param, grad in self.param_grads:
            param.grad = grad
        stats = {
            "loss_qvalue": td_error.square().sum(0).mean(),
            "loss_actor": (alpha * log_prob_pi - q_pi.squeeze(-1)).mean(),
            "loss_alpha": sac.log_alpha * self.log_alpha_grad,  # -log_alpha * mean(log pi + target)
            "alpha": alpha,
            "entropy": -log_prob_pi.mean(),
        }
        return torch.stack([stats[k] for k in STAT_KEYS])
