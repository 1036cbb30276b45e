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

import functools
import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase

from learner.config import cpu_flags
from learner.networks import LOG_SQRT_2PI, OBS_VECTOR, STAT_KEYS, TwinSAC
from learner.parallel import Helper, InlineHelper, Task
from proto.policy import LOG_STD_MAX, LOG_STD_MIN, PolicySpec, relu_

LOG_STD_HALF_RANGE = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)
"""``d log_std / d tanh(raw)`` of :class:`~proto.policy.PolicyNet`'s log-std squashing."""
BOTH = slice(None)
"""The part of an update that is both Q heads (or both halves of the actor's rows) at once."""


def relu_backward_(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """ReLU's input gradient from its output, written over ``grad``; for bf16 on the int16 bit
    patterns (as ``proto.policy.relu_``'s backward: a bf16 ReLU output is positive exactly when its
    int16 is)."""
    g, o = (grad.view(torch.int16), out.view(torch.int16)) if grad.dtype == torch.bfloat16 else (grad, out)
    torch.ops.aten.threshold_backward.grad_input(g, o, 0, grad_input=g)
    return grad


ONEDNN_FP32_FEATURE = "avx512f"
"""The CPU flag under which oneDNN's fp32 linear beats MKL's sgemm on the update's products."""

ONEDNN_FP32 = (
    torch.backends.mkldnn.is_available()
    and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    and ONEDNN_FP32_FEATURE in cpu_flags()
)
"""Whether the hidden layers' fp32 products on a CPU go through oneDNN's linear, not torch's own
``mm`` (MKL). With AVX-512, oneDNN took 0.38-0.45 of MKL's time per product of the update; on an
AVX2-only AMD EPYC it took 1.07-1.17 (1 thread, best of 5; docs/learning.md). bf16 products always
run on oneDNN."""


def matmul(
    a: torch.Tensor, b: torch.Tensor, bias: torch.Tensor | None = None, *, out: torch.Tensor | None = None
) -> torch.Tensor:
    """``a @ b (+ bias)`` (2-D, or 3-D for both Q heads at once; ``bias`` broadcast over the rows),
    into ``out`` where given. 2-D fp32 on a CPU through oneDNN (:data:`ONEDNN_FP32`), anything else
    through torch's ``addmm`` / ``mm`` / ``baddbmm`` / ``bmm``. The same products to fp32 rounding
    either way; oneDNN's own output is copied into ``out`` (at these sizes a copy costs a tenth of
    the product it replaces)."""
    if ONEDNN_FP32 and a.dim() == 2 and a.dtype == torch.float32 and a.device.type == "cpu":
        flat_bias = None if bias is None else bias.reshape(-1)
        product = torch.ops.mkldnn._linear_pointwise(a, b.t(), flat_bias, "none", [], "")
        return product if out is None else out.copy_(product)
    if a.dim() == 3:  # both heads at once: (2, N, in) @ (2, in, out)
        if bias is None:
            return torch.bmm(a, b) if out is None else torch.bmm(a, b, out=out)
        return torch.baddbmm(bias, a, b) if out is None else torch.baddbmm(bias, a, b, out=out)
    if bias is None:
        return torch.mm(a, b) if out is None else torch.mm(a, b, out=out)
    return torch.addmm(bias, a, b) if out is None else torch.addmm(bias, a, b, out=out)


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

    def __init__(self, sac: TwinSAC, helper: Helper | None = None) -> None:
        if not self.applies(sac.spec):
            raise ValueError("hand-written gradients are for vector observations with hidden layers")
        self.sac = sac
        self.helper: Helper = helper or InlineHelper()
        """Where the second Q head's layers run (``learner.parallel``); inline = one thread."""
        self.fuse_heads: bool | None = None
        """Both heads in one batched product per layer (True), one product per head (False), or
        :meth:`fused`'s rule (None). The same update to fp32 rounding either way."""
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
        out = self._fp32_buffer(name, t)
        return out if out is t else out.copy_(t)

    def _fp32_buffer(self, name: str, t: torch.Tensor) -> torch.Tensor:
        """``t`` itself if fp32, else the workspace's fp32 tensor of its shape (not yet written)."""
        if t.dtype == torch.float32:
            return t
        return self._buffer(name, tuple(t.shape), torch.float32, t.device)

    def _actor_weight_grad(self, i: int, grad_pre: torch.Tensor, layer_in: torch.Tensor) -> None:
        gw, gb = self.actor_hidden_grads[i]
        matmul(grad_pre.t(), layer_in, out=gw)
        torch.sum(grad_pre, 0, out=gb)

    def fused(self) -> bool:
        """Whether the next update runs each layer of both Q heads (and both halves of the actor's
        rows) as one batched product: where no helper thread takes half. Two intra-op threads share
        one bigger product better than two smaller ones in a row (1.5x the update on the AVX2 EPYC;
        the same speed on one thread). Not where 2-D fp32 products go through oneDNN
        (:data:`ONEDNN_FP32`), which has no batched form here; bf16 products are batched either way."""
        if self.fuse_heads is not None:
            return self.fuse_heads
        onednn_fp32 = ONEDNN_FP32 and self.dtype == torch.float32
        return isinstance(self.helper, InlineHelper) and not onednn_fp32

    def _in_parallel(self, part: Callable[[int | slice], None]) -> None:
        """``part(0)`` here and ``part(1)`` on the helper thread, at once; or ``part(BOTH)`` alone
        where the update is :meth:`fused`."""
        if self.fused():
            part(BOTH)
            return
        other = self.helper.submit(functools.partial(part, 1))
        part(0)
        other.result()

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
        # Its hidden layers by halves of the rows, one per thread (a GEMM's rows are independent).
        h = [buf("actor_in", 2 * n, dim)]
        h += [buf(f"actor_h{i}", 2 * n, w.shape[0]) for i, (w, _) in enumerate(self.actor_hidden)]
        h[0][:n].copy_(next_obs)
        h[0][n:].copy_(obs)

        def actor_rows(half: int | slice) -> None:
            rows = slice(0, 2 * n) if half == BOTH else slice(half * n, (half + 1) * n)
            for i, (w, b) in enumerate(self.actor_hidden):
                relu_(matmul(h[i][rows], w.t(), b, out=h[i + 1][rows]))

        self._in_parallel(actor_rows)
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

        # The twin critics, one head per thread (``self.helper``): the target critic's hidden
        # layers over (next_obs, a') and the critic's over [(obs, action); (obs, a~)], per head.
        # Every buffer exists before a task starts (the workspace dict is not shared across threads).
        target_in = buf("target_in", 2, n, dim + adim)
        target_h = [buf(f"target_h{i}", 2, n, w.shape[-1]) for i, (w, _) in enumerate(self.target_hidden)]
        critic_in = buf("critic_in", 2, 2 * n, dim + adim)
        c = [critic_in]
        c += [buf(f"critic_h{i}", 2, 2 * n, w.shape[-1]) for i, (w, _) in enumerate(self.critic_hidden)]
        target_top = self._fp32_buffer("target_top", target_h[-1])
        top_q = self._fp32_buffer("critic_top", c[-1])
        a_next, a_pi = act[:n], act[n:]

        # Indexed from the end, so that one code serves a head (k = 0, 1: 2-D) and both (BOTH: 3-D).
        def forward_head(k: int | slice) -> None:
            g = target_in[k]
            g[..., :dim].copy_(next_obs)
            g[..., dim:].copy_(a_next)
            for i, (w, b) in enumerate(self.target_hidden):
                g = relu_(matmul(g, w[k], b[k], out=target_h[i][k]))
            if target_top is not target_h[-1]:  # bf16: the output layer's fp32 input
                target_top[k].copy_(g)
            x = critic_in[k]
            x[..., :dim].unflatten(-2, (2, n)).copy_(obs)
            x[..., :n, dim:].copy_(action)
            x[..., n:, dim:].copy_(a_pi)
            for i, (w, b) in enumerate(self.critic_hidden):
                x = relu_(matmul(x, w[k], b[k], out=c[i + 1][k]))
            if top_q is not c[-1]:
                top_q[k].copy_(x)

        self._in_parallel(forward_head)
        # The output layers in fp32, both heads in one baddbmm; the TD(0) target on terminated
        # (torchrl's td0_return_estimate).
        q_next = torch.baddbmm(self.target_out[1], target_top, self.target_out[0])  # (2, n, 1)
        next_value = torch.minimum(*(q_next - alpha * next_log_prob.unsqueeze(-1)).unbind(0))
        target = reward + sac.gamma * (~terminated).int() * next_value  # (n, 1)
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
        critic_grad_hidden = {
            i: buf(f"critic_grad_h{i - 1}", 2, 2 * n, w.shape[1])
            for i, (w, _) in enumerate(self.critic_hidden)
            if i
        }

        grad_act_heads = buf("critic_grad_action", 2, n, adim, dtype=torch.float32)

        def backward_head(k: int | slice) -> None:
            """Head ``k``'s hidden layers backward; the input gradient of its action columns, rows n:."""
            gh = grad_h[k]
            for i in reversed(range(len(self.critic_hidden))):
                grad_pre = relu_backward_(gh, c[i + 1][k])
                (w, _), (gw, gb) = self.critic_hidden[i], self.critic_hidden_grads[i]
                matmul(c[i][k][..., :n, :].transpose(-1, -2), grad_pre[..., :n, :], out=gw[k])
                torch.sum(grad_pre[..., :n, :], -2, keepdim=True, out=gb[k])
                if i > 0:
                    gh = matmul(grad_pre, w[k].transpose(-1, -2), out=critic_grad_hidden[i][k])
            grad_act_heads[k] = matmul(grad_pre[..., n:, :], w[k][..., dim:, :].transpose(-1, -2))

        self._in_parallel(backward_head)
        grad_act = grad_act_heads.sum(0)  # both heads' a~ gradients, summed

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
        # Each layer's weight gradient on the helper while this thread carries the input gradient on.
        grad_hidden = {
            i: buf(f"actor_grad_h{i - 1}", n, w.shape[1]) for i, (w, _) in enumerate(self.actor_hidden) if i
        }
        weight_grads: list[Task[None]] = []
        for i in reversed(range(len(self.actor_hidden))):
            grad_pre = relu_backward_(grad_h, h[i + 1][n:])
            weight_grad = functools.partial(self._actor_weight_grad, i, grad_pre, h[i][n:])
            weight_grads.append(self.helper.submit(weight_grad))
            if i > 0:
                grad_h = matmul(grad_pre, self.actor_hidden[i][0], out=grad_hidden[i])
        for task in weight_grads:
            task.result()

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
