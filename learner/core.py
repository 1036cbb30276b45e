"""The learner: ingest chunks, train SAC at a held update-to-data ratio, version the weights.

Transport-free (the process, ``learner.process``, wires it to a Bus), in the spirit of Acme's
``Learner``; the loop that drives it reads::

    learner = Learner(settings, spec)
    bus.put(POLICY, learner.weights())                 # version 0: actors act at random until `learning`
    while learner.counters.env_steps < settings.steps:
        for chunk in received():                        # decoded TransitionChunks, any actor
            learner.ingest(chunk)                       # replay; streams, lag, episodes accounted
        while learner.ready_to_train():                 # never runs ahead of the data
            learner.train_phase()                       # gradient_steps updates, version += 1
            bus.put(POLICY, learner.weights())
        log(learner.metrics())
        if due: learner.checkpoint(path)

UTD is held on the learner's side by a budget: after ``learning_starts`` the learner may have done at
most ``utd * (env_steps - learning_starts)`` updates, and a phase starts only when a whole phase of
``gradient_steps`` fits the budget (64 updates per 64 new env steps). The other side (actors pausing
when the learner falls ``max_policy_lag`` versions behind) uses the ``WeightsHeader`` it broadcasts.

The counters, the chunk streams (lost chunks), the policy lag, the episodes and the metrics rows are
``learner.accounting``'s.
"""

from __future__ import annotations

import logging
import math
import os
import random
import threading
import time
import weakref
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from learner.accounting import Accounting, Counters, accounting_before_format_4
from learner.config import LearnerSettings, emulated_bf16_warning
from learner.manual_grad import VectorSACGradients
from learner.networks import STAT_KEYS, make_loss
from learner.parallel import Helper, HelperProbe, InlineHelper, UpdateHelper
from learner.replay import FrameReplay
from proto.chunks import TransitionChunk
from proto.policy import PolicySpec, WeightsHeader, encode_weights

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 4
"""4: the accounting as ``Accounting.state_dict`` (its counters one ``Counters``); 3: one optimizer and
one scheduler, a param group per loss part; 2: one Adam and one schedule per part, the loss
learner.networks.TwinSAC (1 held torchrl's parameter stacks). 2 and 3 are still read."""
READ_FORMATS = (2, 3, CHECKPOINT_FORMAT)
FUSED_ADAM_DEVICES = ("cpu", "cuda")
"""Where the optimizer is torch's fused Adam (one kernel over every parameter); elsewhere (``meta``,
the device tests' stand-in for a GPU) the same Adam unfused."""
PARTS = ("actor", "critic", "alpha")
"""The loss parts, each its own param group (the order of the optimizer's groups)."""


def merge_part_optimizers(
    optimizers: dict[str, dict[str, Any]], schedulers: dict[str, dict[str, Any]], parts: tuple[str, ...]
) -> dict[str, dict[str, Any]]:
    """A format-2 checkpoint's one Adam and one ``LinearLR`` per loss part as the state of one Adam
    with a param group per part (in ``parts`` order) and its one schedule: ``{"optimizer": ...,
    "scheduler": ...}``. Adam's state is per parameter, so only the parameter indices move."""
    state: dict[int, Any] = {}
    groups: list[dict[str, Any]] = []
    for part in parts:
        old = optimizers[part]
        (group,) = old["param_groups"]
        offset = sum(len(g["params"]) for g in groups)
        state |= {offset + group["params"].index(i): v for i, v in old["state"].items()}
        groups.append(group | {"name": part, "params": [offset + j for j in range(len(group["params"]))]})
    scheduler = dict(schedulers[parts[0]])
    for key in ("base_lrs", "_last_lr"):
        scheduler[key] = [lr for part in parts for lr in schedulers[part][key]]
    return {"optimizer": {"state": state, "param_groups": groups}, "scheduler": scheduler}


class Learner:
    """SAC over a frame replay; see the module docstring for the loop."""

    def __init__(
        self, settings: LearnerSettings, spec: PolicySpec, device: torch.device | None = None
    ) -> None:
        self.settings, self.spec = settings, spec
        self.device = device or settings.torch_device()
        random.seed(settings.seed)
        torch.manual_seed(settings.seed)
        self.loss, self.policy = make_loss(spec, gamma=settings.gamma, alpha_init=settings.alpha_init)
        self.loss.to(self.device)
        self.dtype = settings.torch_precision(self.device)
        """``torch.bfloat16``: forward passes under autocast, the hidden layers on bf16 copies of
        their weights (``TwinSAC.low_precision``); ``torch.float32``: plain fp32."""
        if (warning := emulated_bf16_warning(self.device, self.dtype)) is not None:
            log.warning("learner: %s", warning)
        if self.dtype != torch.float32:
            self.loss.low_precision(self.dtype)  # bf16 copies of the hidden layers' weights
        # Hand-written gradients where they measured faster: vector updates, in both precisions
        # (bev's CNN dominates its update). docs/learning.md has the figures.
        self.helper: Helper = InlineHelper()
        """The update's second thread (``learner.parallel``): one Q head's layers, the next batch;
        inline until a probing run has chosen the thread."""
        self.probe: HelperProbe | None = None
        """Where the run measures which is faster, with the helper or without (``PARALLEL_UPDATE``)."""
        if (parallel := settings.parallel(self.device)) != "off":
            thread = UpdateHelper()
            weakref.finalize(self, thread.close)
            if parallel == "on":
                self.helper = thread
            else:
                self.probe = HelperProbe(thread, self.helper)
        by_hand = VectorSACGradients.applies(spec)
        self.manual = VectorSACGradients(self.loss, self.helper) if by_hand else None
        """The update's gradients by hand (``learner.manual_grad``); None: autograd."""
        # One fused Adam over every parameter, one param group per loss part (each may take its own
        # lr). Adam is elementwise per parameter, so this is the same math as torchrl's and SB3's one
        # Adam per part, in one step and one schedule.
        self.optimizer = torch.optim.Adam(
            [{"params": self.loss.parameters_of(part), "name": part} for part in PARTS],
            lr=settings.lr,
            fused=self.device.type in FUSED_ADAM_DEVICES,
        )
        # Linear decay lr -> lr_end over the planned updates (the paper's "Hyperparameters" table).
        self.scheduler = torch.optim.lr_scheduler.LinearLR(
            self.optimizer,
            start_factor=1.0,
            end_factor=settings.lr_end / settings.lr,
            total_iters=settings.planned_updates,
        )
        shapes = {"vector": (spec.vector_dim,)}
        dtypes: dict[str, Any] = {"vector": np.float32}
        binary: tuple[str, ...] = ()
        if spec.obs_type == "bev":
            assert spec.bev_shape is not None
            shapes["bev"], dtypes["bev"], binary = spec.bev_shape, np.uint8, ("bev",)
        self.replay = FrameReplay(
            settings.buffer_size, shapes, dtypes, binary, spec.action_dim, settings.train_every, settings.seed
        )
        self.accounting = Accounting()

    @property
    def counters(self) -> Counters:
        """The running totals (env steps, updates, version, lag...): the accounting's."""
        return self.accounting.counters

    # -- data -------------------------------------------------------------------------------------
    def ingest(self, chunk: TransitionChunk) -> None:
        """Store a chunk in the replay and account for it (stream, policy lag, finished episodes);
        a retransmission is counted, not stored twice."""
        if self.accounting.admit(chunk):
            self.replay.extend(chunk)
            self.accounting.ingested(chunk)

    @property
    def learning(self) -> bool:
        return self.counters.env_steps >= self.settings.learning_starts

    # -- training ---------------------------------------------------------------------------------
    def update_budget(self) -> int:
        """Updates the data allows so far (UTD held: never ahead of the data)."""
        if not self.learning:
            return 0
        return math.floor(self.settings.utd * (self.counters.env_steps - self.settings.learning_starts))

    @property
    def trained_steps(self) -> int:
        """The env steps the updates so far stand for (all ingested steps before learning starts)."""
        if not self.learning:
            return self.counters.env_steps
        return self.settings.learning_starts + math.floor(self.counters.updates / self.settings.utd)

    def ready_to_train(self) -> bool:
        return (
            self.learning
            and len(self.replay) >= min(self.settings.batch_size, self.settings.learning_starts or 1)
            and self.update_budget() - self.counters.updates >= self.settings.gradient_steps
        )

    def update(self) -> dict[str, float]:
        """One SAC gradient step (critic, actor, entropy coefficient) and a soft target update; its
        losses, ``alpha`` and ``entropy``."""
        return dict(zip(STAT_KEYS, self._update().tolist(), strict=True))

    def _sample(self) -> TensorDictBase:
        # Pinned host memory on the way to a GPU: the copy runs while the current update computes.
        return self.replay.sample(self.settings.batch_size, self.device, pin=self.device.type == "cuda")

    def updates(self, n: int, stop: threading.Event | None = None) -> list[torch.Tensor]:
        """``n`` updates in a row on the replay as it is (nothing ingested between them), each one's
        statistics as :meth:`_update` gives them. The helper samples and lays out the next batch
        while an update runs; the replay's generator draws the same batches in the same order as
        ``n`` calls of :meth:`update` would, so the updates are those calls' updates.

        ``stop`` set: no further batch is drawn, and the updates end with the one already drawn, so
        a run told to stop (Ctrl-C) checkpoints within two updates, not one phase (a bev phase on a
        CPU takes minutes)."""
        stats: list[torch.Tensor] = []

        def more(i: int) -> bool:
            return i < n and not (stop is not None and stop.is_set())

        upcoming = self.helper.submit(self._sample) if more(0) else None
        for i in range(n):
            if upcoming is None:
                break
            batch = upcoming.result()
            upcoming = self.helper.submit(self._sample) if more(i + 1) else None
            stats.append(self._update(batch))
        return stats

    def _update(self, batch: TensorDictBase | None = None) -> torch.Tensor:
        """:meth:`update` (on ``batch``, else a new sample), its statistics as one tensor in
        ``STAT_KEYS`` order (no device sync)."""
        if batch is None:
            batch = self._sample()
        if self.manual is not None:
            stats = self.manual.grads(batch)  # every parameter's .grad, no autograd graph
        else:
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.dtype == torch.bfloat16):
                out = self.loss(batch)
            total = out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]
            self.optimizer.zero_grad(set_to_none=True)
            # One backward is exact: the actor loss sees the critic detached and the alpha loss the
            # log-prob detached, so each part's gradient reaches only its own parameters.
            total.backward()
            self.loss.grads_to_weights()
            stats = torch.stack([out[k].detach().float() for k in STAT_KEYS])
        self.optimizer.step()
        self.scheduler.step()
        self.loss.soft_update(self.settings.tau)
        self.loss.refresh_copies()
        self.counters.updates += 1
        return stats

    def use_helper(self, helper: Helper) -> None:
        """Run the next updates with ``helper`` (the same updates either way, to fp32 rounding:
        inline runs both Q heads in one product, ``VectorSACGradients.fused``)."""
        self.helper = helper
        if self.manual is not None:
            self.manual.helper = helper

    def train_phase(self, stop: threading.Event | None = None) -> dict[str, float]:
        """``gradient_steps`` updates (fewer if the budget ends, or ``stop`` is set: see
        :meth:`updates`), then a new policy version."""
        if self.probe is not None:
            self.use_helper(self.probe.helper_for_phase(time.monotonic(), self.counters.env_steps))
        start = time.perf_counter()
        n = min(self.settings.gradient_steps, self.update_budget() - self.counters.updates)
        stats = self.updates(n, stop)
        if stats or n == 0:
            self.counters.version += 1
        means: dict[str, float] = {}
        if stats:  # the phase's means in one conversion (one device sync on a GPU, not one per update)
            means = dict(zip(STAT_KEYS, torch.stack(stats).double().mean(0).tolist(), strict=True))
        self.counters.train_seconds += time.perf_counter() - start
        self.accounting.record(means)
        return means

    def weights(self) -> bytes:
        return encode_weights(self.policy, self.header())

    def header(self) -> WeightsHeader:
        s, c = self.settings, self.counters
        return WeightsHeader(
            version=c.version,
            updates=c.updates,
            env_steps=c.env_steps,
            trained_steps=self.trained_steps,
            stream_steps=self.accounting.stream_steps(),
            learning=self.learning,
            train_every=s.train_every,
            max_policy_lag=s.max_policy_lag,
            layout_hash=self.spec.layout_hash,
            spec=self.spec,
        )

    def lr(self, part: str = "actor") -> float:
        """The current learning rate of one loss part's param group."""
        return next(g["lr"] for g in self.optimizer.param_groups if g["name"] == part)

    def metrics(self) -> dict[str, float | int]:
        """One metrics row (``Accounting.metrics``) with the replay's size, the learning rate,
        ``update_helper`` (1 while the updates take the second thread, 0 while they run inline) and,
        where the run measures which is faster, ``update_helper_probes`` (the choices made so far)."""
        learner: dict[str, float | int] = {
            "replay_transitions": len(self.replay),
            "lr": self.lr("actor"),
            "update_helper": int(isinstance(self.helper, UpdateHelper)),
        }
        if self.probe is not None:
            learner["update_helper_probes"] = self.probe.decisions
        return self.accounting.metrics(learner)

    # -- checkpoints ------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        rng: dict[str, Any] = {"torch": torch.get_rng_state(), "python": random.getstate()}
        if torch.cuda.is_available():
            rng["cuda"] = torch.cuda.get_rng_state_all()
        return {
            "format": CHECKPOINT_FORMAT,
            "spec": self.spec.to_json(),
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "replay": self.replay.state_dict(),
            "accounting": self.accounting.state_dict(),
            "rng": rng,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a checkpoint of any format in ``READ_FORMATS``."""
        if state.get("format") not in READ_FORMATS:
            raise ValueError(f"checkpoint format {state.get('format')!r}; this build reads {READ_FORMATS}")
        if PolicySpec.from_json(state["spec"]) != self.spec:
            raise ValueError("checkpoint was written for another policy spec (obs type or sizes differ)")
        if state["format"] == 2:
            state = state | merge_part_optimizers(state["optimizers"], state["schedulers"], PARTS)
        if state["format"] < 4:
            state = state | {"accounting": accounting_before_format_4(state)}
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.replay.load_state_dict(state["replay"])
        self.accounting.load_state_dict(state["accounting"])
        torch.set_rng_state(state["rng"]["torch"])
        random.setstate(state["rng"]["python"])
        if "cuda" in state["rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["rng"]["cuda"])

    def checkpoint(self, path: str | os.PathLike[str]) -> Path:
        """Write everything to ``path`` atomically (a temp file beside it, then ``os.replace``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            torch.save(self.state_dict(), tmp)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return path

    def restore(self, path: str | os.PathLike[str]) -> None:
        # On the CPU first: the RNG states must stay CPU tensors; load_state_dict moves the rest.
        self.load_state_dict(torch.load(path, map_location="cpu", weights_only=False))
