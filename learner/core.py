"""The learner: ingest chunks, train SAC at a held update-to-data ratio, version the weights.

Transport-free (the process, ``learner.process``, wires it to a Bus), in the spirit of Acme's
``Learner``; the loop that drives it reads::

    learner = Learner(settings, spec)
    bus.put(POLICY, learner.weights())                 # version 0: actors act at random until `learning`
    while learner.env_steps < settings.steps:
        for chunk in received():                        # decoded TransitionChunks, any actor
            learner.ingest(chunk)                       # replay, loss accounting, lag, episodes
        while learner.ready_to_train():                 # never runs ahead of the data
            learner.train_phase()                       # gradient_steps updates, version += 1
            bus.put(POLICY, learner.weights())
        log(learner.metrics())
        if due: learner.checkpoint(path)

UTD is held on the learner's side by a budget: after ``learning_starts`` the learner may have done at
most ``utd * (env_steps - learning_starts)`` updates, and a phase starts only when a whole phase of
``gradient_steps`` fits the budget (64 updates per 64 new env steps). The other side (actors pausing
when the learner falls ``max_policy_lag`` versions behind) uses the ``WeightsHeader`` it broadcasts.

Lost chunks (docs/architecture.md, "The flow of one transition chunk"): per ``(actor_id,
incarnation)`` stream, sequence numbers start at 0;
``lost = (highest seq seen + 1) - chunks received``, plus, once an actor announces how many it sent
(its ``drained`` message), whatever of those never came.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from collections import defaultdict, deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from learner.config import LearnerSettings
from learner.networks import make_loss
from learner.replay import FrameReplay
from proto.chunks import EpisodeSummary, TransitionChunk
from proto.policy import PolicySpec, WeightsHeader, encode_weights

CHECKPOINT_FORMAT = 3
"""3: one optimizer and one scheduler, a param group per loss part; 2 (still read): one Adam and one
schedule per part; the loss is learner.networks.TwinSAC since 2 (1 held torchrl's parameter stacks)."""
PARTS = ("actor", "critic", "alpha")
"""The loss parts, each its own param group (the order of the optimizer's groups)."""
EPISODE_WINDOW = 20  # episodes behind the windowed means of metrics rows (~6k steps: a curve, not a blur)


class Stream:
    """One ``(actor_id, incarnation)`` sequence of chunks."""

    def __init__(self) -> None:
        self.seqs: set[int] = set()
        self.announced: int | None = None  # chunks the actor says it sent (from `drained`)
        self.duplicates = 0
        self.steps = 0  # env steps ingested: the actor paces itself by it (WeightsHeader.stream_steps)

    @property
    def received(self) -> int:
        return len(self.seqs)

    @property
    def expected(self) -> int:
        top = max(self.seqs) + 1 if self.seqs else 0
        return max(top, self.announced or 0)

    @property
    def lost(self) -> int:
        return self.expected - self.received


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
        """``torch.bfloat16``: forward passes under autocast; ``torch.float32``: plain fp32."""
        # One fused Adam over every parameter, one param group per loss part (each may take its own
        # lr). Adam is elementwise per parameter, so this is the same math as torchrl's and SB3's one
        # Adam per part, in one step and one schedule.
        self.optimizer = torch.optim.Adam(
            [{"params": self.loss.parameters_of(part), "name": part} for part in PARTS],
            lr=settings.lr,
            fused=True,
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
        # counters
        self.env_steps = 0
        self.updates = 0
        self.version = 0
        self.chunks = 0
        self.streams: dict[tuple[str, str], Stream] = defaultdict(Stream)
        self.dropped_by_actors: dict[str, int] = {}
        self.episodes_total: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.edits_total: dict[str, int] = defaultdict(int)
        self.recent_episodes: deque[EpisodeSummary] = deque(maxlen=EPISODE_WINDOW)
        self.lag_sum = self.lag_count = self.lag_max = 0
        self.acted_version_max = 0
        """The newest policy version any ingested chunk was acted with (0 = the initial weights)."""
        self._window: dict[str, list[float]] = defaultdict(list)
        self._rate_mark = (time.monotonic(), 0, 0)
        self.train_seconds = 0.0

    # -- data -------------------------------------------------------------------------------------
    def ingest(self, chunk: TransitionChunk) -> None:
        """Store a chunk; count its stream, policy lag and finished episodes."""
        stream = self.streams[(chunk.actor_id, chunk.incarnation)]
        if chunk.seq in stream.seqs:
            stream.duplicates += 1  # a retransmission: the data is already in the replay
            return
        self.replay.extend(chunk)
        stream.seqs.add(chunk.seq)
        stream.steps += chunk.steps
        self.chunks += 1
        self.env_steps += chunk.steps
        lag = max(0, self.version - chunk.policy_version)
        self.lag_sum += lag * chunk.steps
        self.lag_count += chunk.steps
        self.lag_max = max(self.lag_max, lag)
        self.acted_version_max = max(self.acted_version_max, chunk.policy_version)
        self._window["policy_lag"].append(lag)
        for episode in chunk.episodes:
            self._episode(episode)

    def _episode(self, episode: EpisodeSummary) -> None:
        total = self.episodes_total[episode.kind]
        total["episodes"] += 1
        total["return"] += episode.episode_return
        total["route_completion"] += episode.route_completion
        total["crashes"] += float(episode.collided)
        total["steps"] += episode.steps
        for status, n in episode.edits.items():
            self.edits_total[status] += n
        self.recent_episodes.append(episode)

    def announce(self, actor_id: str, sent: dict[str, int], dropped: int = 0) -> None:
        """An actor's ``drained``: how many chunks each of its incarnations sent."""
        for incarnation, n in sent.items():
            self.streams[(actor_id, incarnation)].announced = int(n)
        self.dropped_by_actors[actor_id] = int(dropped)

    def missing(self) -> int:
        """Announced chunks not received yet (the drain waits for 0)."""
        return sum(s.lost for s in self.streams.values() if s.announced is not None)

    @property
    def lost_chunks(self) -> int:
        return sum(s.lost for s in self.streams.values())

    @property
    def learning(self) -> bool:
        return self.env_steps >= self.settings.learning_starts

    # -- training ---------------------------------------------------------------------------------
    def update_budget(self) -> int:
        """Updates the data allows so far (UTD held: never ahead of the data)."""
        if not self.learning:
            return 0
        return math.floor(self.settings.utd * (self.env_steps - self.settings.learning_starts))

    @property
    def trained_steps(self) -> int:
        """The env steps the updates so far stand for (all ingested steps before learning starts)."""
        if not self.learning:
            return self.env_steps
        return self.settings.learning_starts + math.floor(self.updates / self.settings.utd)

    def ready_to_train(self) -> bool:
        return (
            self.learning
            and len(self.replay) >= min(self.settings.batch_size, self.settings.learning_starts or 1)
            and self.update_budget() - self.updates >= self.settings.gradient_steps
        )

    def update(self) -> dict[str, float]:
        """One SAC gradient step (critic, actor, entropy coefficient) and a soft target update."""
        batch = self.replay.sample(self.settings.batch_size, self.device)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.dtype == torch.bfloat16):
            out = self.loss(batch)
        total = out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]
        self.optimizer.zero_grad(set_to_none=True)
        # One backward is exact: the actor loss sees the critic detached and the alpha loss the
        # log-prob detached, so each part's gradient reaches only its own parameters.
        total.backward()
        self.optimizer.step()
        self.scheduler.step()
        self.loss.soft_update(self.settings.tau)
        self.updates += 1
        keys = ("loss_qvalue", "loss_actor", "loss_alpha", "alpha", "entropy")
        values = torch.stack([out[k].detach().float() for k in keys]).tolist()  # one device sync
        return dict(zip(keys, values, strict=True))

    def train_phase(self) -> dict[str, float]:
        """``gradient_steps`` updates (fewer if the budget ends), then a new policy version."""
        start = time.perf_counter()
        n = min(self.settings.gradient_steps, self.update_budget() - self.updates)
        stats: dict[str, list[float]] = defaultdict(list)
        for _ in range(n):
            for key, value in self.update().items():
                stats[key].append(value)
        self.version += 1
        self.train_seconds += time.perf_counter() - start
        means = {k: float(np.mean(v)) for k, v in stats.items()}
        for k, v in means.items():
            self._window[k].append(v)
        return means

    def weights(self) -> bytes:
        return encode_weights(self.policy, self.header())

    def header(self) -> WeightsHeader:
        s = self.settings
        return WeightsHeader(
            version=self.version,
            updates=self.updates,
            env_steps=self.env_steps,
            trained_steps=self.trained_steps,
            stream_steps={f"{a}/{i}": st.steps for (a, i), st in self.streams.items()},
            learning=self.learning,
            train_every=s.train_every,
            max_policy_lag=s.max_policy_lag,
            layout_hash=self.spec.layout_hash,
            spec=self.spec,
        )

    def lr(self, part: str = "actor") -> float:
        """The current learning rate of one loss part's param group."""
        return next(g["lr"] for g in self.optimizer.param_groups if g["name"] == part)

    # -- logging ----------------------------------------------------------------------------------
    def metrics(self) -> dict[str, float | int]:
        """One metrics row; the windowed figures cover the time since the previous row."""
        now = time.monotonic()
        t0, steps0, updates0 = self._rate_mark
        dt = max(now - t0, 1e-9)
        row: dict[str, float | int] = {
            "env_steps": self.env_steps,
            "updates": self.updates,
            "version": self.version,
            "chunks": self.chunks,
            "replay_transitions": len(self.replay),
            "sps": (self.env_steps - steps0) / dt,
            "updates_per_s": (self.updates - updates0) / dt,
            "lost_chunks": self.lost_chunks,
            "policy_lag.mean_total": self.lag_sum / max(self.lag_count, 1),
            "policy_lag.max": self.lag_max,
            "lr": self.lr("actor"),
        }
        for key, values in self._window.items():
            if values:
                row[key if key != "policy_lag" else "policy_lag.mean"] = float(np.mean(values))
        self._window.clear()
        self._rate_mark = (now, self.env_steps, self.updates)
        recent = list(self.recent_episodes)
        if recent:
            row["episode.return"] = float(np.mean([e.episode_return for e in recent]))
            row["episode.route_completion"] = float(np.mean([e.route_completion for e in recent]))
            row["episode.steps"] = float(np.mean([e.steps for e in recent]))
        for kind in ("normal", "challenging"):
            of_kind = [e for e in recent if e.kind == kind]
            if of_kind:
                row[f"crash_rate.{kind}"] = float(np.mean([e.collided for e in of_kind]))
            row[f"episodes.{kind}"] = (
                int(self.episodes_total[kind]["episodes"]) if kind in self.episodes_total else 0
            )
        for status, n in self.edits_total.items():
            row[f"edits.{status}"] = n
        return row

    def summary(self) -> dict[str, Any]:
        kinds = {}
        for kind, total in self.episodes_total.items():
            n = max(total["episodes"], 1)
            kinds[kind] = {
                "episodes": int(total["episodes"]),
                "mean_return": total["return"] / n,
                "route_completion": total["route_completion"] / n,
                "crash_rate": total["crashes"] / n,
            }
        return {
            "env_steps": self.env_steps,
            "updates": self.updates,
            "versions": self.version,
            "chunks": self.chunks,
            "lost_chunks": self.lost_chunks,
            "dropped_by_actors": sum(self.dropped_by_actors.values()),
            "duplicates": sum(s.duplicates for s in self.streams.values()),
            "streams": len(self.streams),
            "episodes": kinds,
            "edits": dict(self.edits_total),
            "policy_lag_mean": self.lag_sum / max(self.lag_count, 1),
            "policy_lag_max": self.lag_max,
            "acted_version_max": self.acted_version_max,
            "train_seconds": self.train_seconds,
        }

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
            "counters": {
                "env_steps": self.env_steps,
                "updates": self.updates,
                "version": self.version,
                "chunks": self.chunks,
                "lag": [self.lag_sum, self.lag_count, self.lag_max],
                "acted_version_max": self.acted_version_max,
                "train_seconds": self.train_seconds,
            },
            "streams": [
                [a, i, sorted(s.seqs), s.announced, s.duplicates, s.steps]
                for (a, i), s in self.streams.items()
            ],
            "dropped_by_actors": dict(self.dropped_by_actors),
            "episodes_total": {k: dict(v) for k, v in self.episodes_total.items()},
            "edits_total": dict(self.edits_total),
            "recent_episodes": json.dumps([e.model_dump(mode="json") for e in self.recent_episodes]),
            "rng": rng,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("format") not in (2, CHECKPOINT_FORMAT):
            raise ValueError(
                f"checkpoint format {state.get('format')!r}; this build reads 2 and {CHECKPOINT_FORMAT}"
            )
        if PolicySpec.from_json(state["spec"]) != self.spec:
            raise ValueError("checkpoint was written for another policy spec (obs type or sizes differ)")
        self.loss.load_state_dict(state["loss"])
        if state["format"] == 2:
            state = state | merge_part_optimizers(state["optimizers"], state["schedulers"], PARTS)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.replay.load_state_dict(state["replay"])
        c = state["counters"]
        self.env_steps, self.updates, self.version, self.chunks = (
            c["env_steps"], c["updates"], c["version"], c["chunks"],
        )  # fmt: skip
        self.lag_sum, self.lag_count, self.lag_max = c["lag"]
        self.acted_version_max = int(c.get("acted_version_max", 0))
        self.train_seconds = c["train_seconds"]
        self.streams.clear()
        for actor, inc, seqs, announced, duplicates, *steps in state["streams"]:
            stream = self.streams[(actor, inc)]
            stream.seqs, stream.announced, stream.duplicates = set(seqs), announced, duplicates
            stream.steps = int(steps[0]) if steps else 0
        self.dropped_by_actors = dict(state["dropped_by_actors"])
        self.episodes_total.clear()
        for kind, total in state["episodes_total"].items():
            self.episodes_total[kind].update(total)
        self.edits_total.clear()
        self.edits_total.update(state["edits_total"])
        self.recent_episodes.clear()
        self.recent_episodes.extend(
            EpisodeSummary.model_validate(e) for e in json.loads(state["recent_episodes"])
        )
        torch.set_rng_state(state["rng"]["torch"])
        random.setstate(state["rng"]["python"])
        if "cuda" in state["rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["rng"]["cuda"])
        self._rate_mark = (time.monotonic(), self.env_steps, self.updates)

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
