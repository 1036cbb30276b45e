"""The anchor of the learner's speed: one SAC gradient step in plain torch, the way CleanRL writes it.

No torchrl, no tensordict, no replay: a fixed batch of random tensors at the learner's sizes (vector
obs 77, action 2, MLP 500-300, batch 256; for ``bev`` the paper's CNN on a 4x120x80 raster and the
33-d ego state beside it (``obs_dim=33``), one CNN for the actor and one shared by both Q heads, as
the learner does), twin Q networks, a tanh-normal
actor, auto entropy, one Adam per part, Polyak targets. ``learner_vs_plain_fp32`` in ``make bench``
divides the learner's updates/s by this step's, timed in the same run, so the ratio survives a noisy
shared machine::

    step = PlainSACStep(obs_dim=77)            # fp32 reference
    rate = step.updates_per_s(200)
    PlainSACStep(obs="bev", obs_dim=33).updates_per_s(5)   # the same with the CNN
"""

from __future__ import annotations

import time

import torch
import torch.nn.functional as F
from torch import nn

from proto.observation import BEV_CHANNELS
from proto.policy import BevEncoder

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Features(nn.Module):
    """The observation as the MLPs see it: the vector, or the CNN's features and the vector."""

    def __init__(self, obs_dim: int, bev_shape: tuple[int, int, int] | None) -> None:
        super().__init__()
        self.cnn = None if bev_shape is None else BevEncoder(bev_shape, obs_dim)
        self.out_dim = obs_dim if self.cnn is None else self.cnn.out_dim

    def forward(self, obs: tuple[torch.Tensor, torch.Tensor | None]) -> torch.Tensor:
        vector, bev = obs
        return vector if self.cnn is None else self.cnn(vector, bev)


class Actor(nn.Module):
    """A tanh-normal policy MLP over its own features."""

    def __init__(self, features: Features, action_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.features = features
        self.net = _mlp([features.out_dim, *hidden, 2 * action_dim])

    def forward(self, obs: tuple[torch.Tensor, torch.Tensor | None]) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised tanh-normal sample and its log-probability."""
        loc, raw = self.net(self.features(obs)).chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1.0)
        std = log_std.exp()
        u = loc + std * torch.randn_like(loc)
        action = torch.tanh(u)
        log_prob = (-0.5 * ((u - loc) / std) ** 2 - log_std - 0.9189385332046727).sum(-1)
        log_prob = log_prob - (2.0 * (0.6931471805599453 - u - F.softplus(-2.0 * u))).sum(-1)
        return action, log_prob


class TwinQ(nn.Module):
    """Two Q MLPs over one shared feature extractor (the identity for vector observations)."""

    def __init__(self, features: Features, action_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.features = features
        self.q1, self.q2 = (_mlp([features.out_dim + action_dim, *hidden, 1]) for _ in range(2))

    def forward(
        self, obs: tuple[torch.Tensor, torch.Tensor | None], action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        xa = torch.cat([self.features(obs), action], -1)
        return self.q1(xa), self.q2(xa)


class PlainSACStep:
    """One CleanRL-style SAC update on a fixed random batch; ``precision`` ``fp32`` or ``bf16``
    (autocast on the forward passes, fp32 master weights and optimizer state)."""

    def __init__(
        self,
        obs: str = "vector",
        obs_dim: int = 77,
        action_dim: int = 2,
        hidden: tuple[int, ...] = (500, 300),
        batch: int = 256,
        precision: str = "fp32",
        gamma: float = 0.98,
        tau: float = 0.02,
        lr: float = 1e-4,
    ) -> None:
        self.gamma, self.tau, self.precision = gamma, tau, precision
        bev_shape = (len(BEV_CHANNELS), 120, 80) if obs == "bev" else None
        self.actor = Actor(Features(obs_dim, bev_shape), action_dim, hidden)
        self.critic = TwinQ(Features(obs_dim, bev_shape), action_dim, hidden)
        self.critic_target = TwinQ(Features(obs_dim, bev_shape), action_dim, hidden)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.target_entropy = -float(action_dim)
        self.q_opt = torch.optim.Adam(self.critic.parameters(), lr=lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=lr)
        g = torch.Generator().manual_seed(0)

        def observation() -> tuple[torch.Tensor, torch.Tensor | None]:
            vector = torch.randn(batch, obs_dim, generator=g)
            if bev_shape is None:
                return vector, None
            return vector, (torch.rand(batch, *bev_shape, generator=g) > 0.85).to(torch.uint8) * 255

        self.obs, self.next_obs = observation(), observation()
        self.action = torch.rand(batch, action_dim, generator=g) * 2 - 1
        self.reward = torch.randn(batch, 1, generator=g)
        self.done = torch.zeros(batch, 1)

    def _autocast(self) -> torch.autocast:
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.precision == "bf16")

    def step(self) -> None:
        alpha = self.log_alpha.exp().detach()
        with self._autocast():
            with torch.no_grad():
                next_action, next_log_prob = self.actor(self.next_obs)
                q_next = torch.min(*self.critic_target(self.next_obs, next_action)).float()
                target = self.reward + self.gamma * (1 - self.done) * (
                    q_next - alpha * next_log_prob[:, None]
                )
            q1, q2 = self.critic(self.obs, self.action)
            q_loss = F.mse_loss(q1.float(), target) + F.mse_loss(q2.float(), target)
        self.q_opt.zero_grad(set_to_none=True)
        q_loss.backward()
        self.q_opt.step()
        with self._autocast():
            action, log_prob = self.actor(self.obs)
            q = torch.min(*self.critic(self.obs, action)).float()
            actor_loss = (alpha * log_prob[:, None] - q).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        alpha_loss = -(self.log_alpha.exp() * (log_prob.detach().float() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.critic_target.parameters(), strict=True):
                tp.lerp_(p, self.tau)

    def updates_per_s(self, updates: int) -> float:
        self.step()  # warm-up
        start = time.perf_counter()
        for _ in range(updates):
            self.step()
        return updates / (time.perf_counter() - start)
