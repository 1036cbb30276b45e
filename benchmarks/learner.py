"""Learner figures: standalone SAC updates/s against the plain-torch anchor step
(``benchmarks.sac_reference``), in fp32 and at the default precision; replay bytes per transition;
actor->learner transport over a real Zenoh router on loopback; the single-process torchrl SAC
baseline (env steps/s).

Torch threads are set explicitly (``BENCH_TORCH_THREADS``, default: all cores) and reported.
"""

from __future__ import annotations

import os
import queue
import socket
import threading
import time
from collections.abc import Callable

import gymnasium
import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

import actors  # noqa: F401  (registers vilta/Town-v0)
from benchmarks.machine import bf16_arithmetic
from benchmarks.sac_reference import PlainSACStep
from learner.config import LearnerSettings, policy_spec
from learner.core import Learner
from learner.networks import make_actor
from learner.replay import FrameReplay
from proto.bus import open_bus
from proto.chunks import TransitionChunk
from proto.keys import TRANSITIONS_ALL, transitions_key
from proto.observation import BEV_CHANNELS, observation_shapes
from proto.zenoh_session import open_session

TARGETS = {
    "replay_bytes_per_transition.bev": ("<=", 15_000.0),
    "learner_updates_per_s.vector": (">=", 30.0),
    # issue 10: the goal is 3x the plain-torch fp32 step; 2x is the floor this target checks
    "learner_vs_plain_fp32": (">=", 2.0),
    "transport_lost_chunks.vector": ("<=", 0.0),
    "transport_lost_chunks.bev": ("<=", 0.0),
}


def synthetic_chunk(obs: str, steps: int = 64, seq: int = 0, seed: int = 0) -> TransitionChunk:
    """A chunk shaped like the town's (``obs``'s vector; 4x120x80 0/255 BEV, ~15% set like a real
    raster)."""
    rng = np.random.default_rng(seed)
    vector_dim, _ = observation_shapes(None, obs)
    frames = {"vector": rng.normal(size=(steps + 1, vector_dim)).astype(np.float32)}
    if obs == "bev":
        frames["bev"] = (rng.random((steps + 1, len(BEV_CHANNELS), 120, 80)) > 0.85).astype(np.uint8) * 255
    return TransitionChunk(
        actor_id="bench", incarnation="bench", seq=seq, policy_version=0, obs=frames,
        action=rng.uniform(-1, 1, (steps, 2)).astype(np.float32),
        reward=rng.normal(size=steps).astype(np.float32),
        terminated=np.zeros(steps, bool), truncated=np.zeros(steps, bool),
        binary=("bev",) if obs == "bev" else (),
    )  # fmt: skip


def standalone_learner(obs: str, precision: str | None = None, device: str = "cpu") -> Learner:
    """A learner at the paper's sizes (batch 256, MLP [500, 300], CNN for bev) over synthetic data;
    ``precision`` None = the learner's default (what a training run uses)."""
    chosen = {} if precision is None else {"precision": precision}
    settings = LearnerSettings(
        obs=obs, device=device, learning_starts=0, buffer_size=20_000, progress=False, **chosen
    )
    learner = Learner(settings, policy_spec(settings), device=torch.device(device))
    for i in range(8):
        learner.ingest(synthetic_chunk(obs, seq=i, seed=i))
    learner.update()  # warm-up (allocations, first-call overheads)
    return learner


def _rate(step: Callable[[], object], n: int) -> float:
    start = time.perf_counter()
    for _ in range(n):
        step()
    return n / (time.perf_counter() - start)


def _updates_rate(learner: Learner, n: int) -> float:
    """``n`` updates in a row (``Learner.updates``, as a training phase runs them), per second."""
    start = time.perf_counter()
    learner.updates(n)
    return n / (time.perf_counter() - start)


def updates_per_s(obs: str, updates: int, precision: str | None = None) -> float:
    """Standalone learner updates/s."""
    return _updates_rate(standalone_learner(obs, precision), updates)


def learner_vs_plain(obs: str, updates: int, rounds: int = 3) -> dict[str, float | str]:
    """The learner (default precision and fp32) against the plain-torch fp32 SAC step of the same
    sizes (``benchmarks.sac_reference``), interleaved in rounds; medians, so a busy moment of the
    shared machine hits all three alike."""
    learners = {p: standalone_learner(obs, p) for p in ("fp32", "bf16")}
    default_bf16 = standalone_learner(obs).dtype == torch.bfloat16  # what a run's settings choose
    plain = PlainSACStep(obs=obs, obs_dim=observation_shapes(None, obs)[0])
    plain.step()
    rates: dict[str, list[float]] = {"plain": [], "fp32": [], "bf16": []}
    for _ in range(rounds):
        rates["plain"].append(_rate(plain.step, updates))
        for precision, learner in learners.items():
            rates[precision].append(_updates_rate(learner, updates))
    med = {k: float(np.median(v)) for k, v in rates.items()}
    best = max(med["fp32"], med["bf16"])
    suffix = "" if obs == "vector" else f".{obs}"
    return {
        # the learner as a run uses it (its default precision), and each precision
        f"learner_updates_per_s.{obs}": med["bf16"] if default_bf16 else med["fp32"],
        f"learner_updates_per_s.{obs}.fp32": med["fp32"],
        f"learner_updates_per_s.{obs}.bf16": med["bf16"],
        f"plain_sac_fp32_updates_per_s.{obs}": med["plain"],
        f"learner_vs_plain_fp32{suffix}": best / med["plain"],  # the learner at its faster precision
        f"learner_bf16_vs_fp32{suffix}": med["bf16"] / med["fp32"],
        # whether the bf16 rows above ran on native bf16 (AMX, avx512_bf16) or emulated
        f"learner_bf16_arithmetic{suffix}": bf16_arithmetic(),
    }


def replay_bytes(obs: str) -> float:
    shapes: dict[str, tuple[int, ...]] = {"vector": (observation_shapes(None, obs)[0],)}
    dtypes: dict[str, type] = {"vector": np.float32}
    if obs == "bev":
        shapes["bev"], dtypes["bev"] = (len(BEV_CHANNELS), 120, 80), np.uint8
    replay = FrameReplay(100_000, shapes, dtypes, ("bev",) if obs == "bev" else ())  # np.zeros: lazy pages
    return replay.bytes_per_transition


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def transport(obs: str, chunks: int) -> dict[str, float]:
    """Chunks of 64 encoded and put by one client session, received and decoded by another, through a
    Python Zenoh router on loopback. The subscriber callback only enqueues; a thread decodes."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session(mode="router", listen=[endpoint])
    sender = open_bus(mode="client", connect=[endpoint])
    receiver = open_bus(mode="client", connect=[endpoint])
    inbox: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
    seqs: list[int] = []
    done = threading.Event()

    def decode() -> None:
        while (payload := inbox.get()) is not None:
            seqs.append(TransitionChunk.decode(payload).seq)
            if len(seqs) == chunks:
                done.set()

    worker = threading.Thread(target=decode, daemon=True)
    worker.start()
    sub = receiver.subscribe(TRANSITIONS_ALL, lambda _k, p: inbox.put(p))
    time.sleep(0.5)  # let the subscription reach the router
    templates = [synthetic_chunk(obs, seed=i) for i in range(4)]
    start = time.perf_counter()
    for seq in range(chunks):
        chunk = templates[seq % 4]
        chunk.seq = seq
        sender.put(transitions_key("bench"), chunk.encode())
    done.wait(timeout=30.0)
    elapsed = time.perf_counter() - start
    inbox.put(None)
    worker.join(timeout=5)
    sub.close()
    sender.close()
    receiver.close()
    router.close()
    received = len(set(seqs))
    return {
        f"transport_transitions_per_s.{obs}": received * 64 / elapsed,
        f"transport_lost_chunks.{obs}": float(chunks - received),
    }


def sac_single_process(obs: str = "vector", steps: int = 1_000, learning_starts: int = 200) -> float:
    """The baseline: one process steps the town and trains the same networks and loss at UTD 1 (one
    gradient step per env step after ``learning_starts``), acting through torchrl's actor module.
    Returns env steps/s over the training part. One thread of control, so no update helper: the
    helper's probe measures a stack's env rate, and here its windows would be 8 env steps long and
    its second thread's products would compete with this one's (0.87-0.92x of ``off`` measured)."""
    settings = LearnerSettings(
        obs=obs, device="cpu", learning_starts=learning_starts, train_every=1, gradient_steps=1,
        buffer_size=max(steps, 1_000), progress=False, parallel_update="off",
    )  # fmt: skip
    learner = Learner(settings, policy_spec(settings), device=torch.device("cpu"))
    actor = make_actor(learner.spec, learner.policy)  # torchrl's actor module over the trained net
    env = gymnasium.make("vilta/Town-v0", config={"map": "town-a", "obs": obs})
    o, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    episode = 0
    start = time.perf_counter()
    for seq in range(steps):
        if seq == learning_starts:
            start = time.perf_counter()  # time the training part only
        frame = dict(o) if isinstance(o, dict) else {"vector": o}
        if learner.learning:
            td = learner.replay.gather(np.array([0]))  # a template batch of one, overwritten below
            for key, value in frame.items():
                td["observation", key] = torch.as_tensor(value)[None]
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                action = actor(td.select("observation"))["action"][0].numpy()
        else:
            action = rng.uniform(-1, 1, 2).astype(np.float32)
        o, r, term, trunc, _ = env.step(action)
        nxt = dict(o) if isinstance(o, dict) else {"vector": o}
        learner.ingest(
            TransitionChunk(
                actor_id="single",
                incarnation="single",
                seq=seq,
                policy_version=learner.counters.version,
                obs={k: np.stack([frame[k], nxt[k]]) for k in frame},
                action=action[None].astype(np.float32),
                reward=np.array([r], np.float32),
                terminated=np.array([term]),
                truncated=np.array([trunc]),
                binary=("bev",) if obs == "bev" else (),
            )
        )
        while learner.ready_to_train():
            learner.train_phase()
        if term or trunc:
            episode += 1
            o, _ = env.reset(seed=episode)
    env.close()
    return (steps - learning_starts) / (time.perf_counter() - start)


def run(quick: bool = False) -> dict[str, float | str]:
    threads = int(os.environ.get("BENCH_TORCH_THREADS", os.cpu_count() or 1))
    torch.set_num_threads(threads)
    figures: dict[str, float | str] = {"learner.torch_threads": float(torch.get_num_threads())}
    figures["replay_bytes_per_transition.bev"] = replay_bytes("bev")
    figures["replay_bytes_per_transition.vector"] = replay_bytes("vector")
    figures["learner.precision"] = str(standalone_learner("vector").dtype).removeprefix("torch.")  # default
    figures.update(learner_vs_plain("vector", 20 if quick else 100))
    figures.update(learner_vs_plain("bev", 1 if quick else 3, rounds=1 if quick else 3))
    figures.update(transport("vector", 200 if quick else 1_000))
    figures.update(transport("bev", 50 if quick else 300))
    figures["sac_single_process_env_steps_per_s"] = sac_single_process(
        "vector", steps=400 if quick else 1_500, learning_starts=150 if quick else 500
    )
    return figures
