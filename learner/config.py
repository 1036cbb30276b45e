"""The learner's one typed config: the paper's SAC hyperparameters as defaults, names as Make variables.

``LearnerSettings()`` reads the environment (``STEPS=50000 OBS=bev python -m learner``);
:func:`load_settings` also applies the ``learner:`` section of ``configs/<CONFIG>.yaml``, under the
environment (a variable set explicitly wins over the file), like the other rooms.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Literal

import torch
from pydantic import AliasChoices, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from proto.cpus import learner_threads
from proto.policy import PolicySpec, policy_spec_for
from proto.runconfig import RunConfig, apply_section, load_run_config


def _alias(name: str) -> AliasChoices:
    # The Make variable's name, and VILTA_LEARNER_<NAME> for when a bare name collides on a host.
    return AliasChoices(name, f"VILTA_LEARNER_{name}")


class LearnerSettings(BaseSettings):
    """SAC learner settings (the paper's "Hyperparameters" table; docs/learning.md)."""

    model_config = SettingsConfigDict(
        extra="ignore", populate_by_name=True, frozen=True, env_ignore_empty=True
    )

    # -- the run ---------------------------------------------------------------------------------
    steps: int = Field(100_000, ge=0, validation_alias=_alias("STEPS"))
    """Env steps to ingest before the run drains and ends; 0 = no limit (``make up``). The default
    is the budget at which ``sac`` learned to drive town-a (RC 0.86, CR 0.15 on its 20 evaluation
    routes; ``reports/learning/exp-comparison-sac-s0``): about 50 min on 2 cores at UTD 1."""
    obs: Literal["vector", "bev"] = Field("vector", validation_alias=_alias("OBS"))
    """Observation type (``proto.observation``): ``vector`` (the ego, its route and its six nearest
    cars' exact states, one MLP) or ``bev`` (the paper's input: the raster through a CNN, and the
    ego's steer, throttle, speed and route waypoints, no neighbour state); ``bev`` wants a GPU
    learner."""
    device: Literal["auto", "cpu", "cuda"] = Field("auto", validation_alias=_alias("DEVICE"))
    """Where the networks train; ``auto`` = cuda when available."""
    precision: Literal["auto", "fp32", "bf16"] = Field("fp32", validation_alias=_alias("PRECISION"))
    """Arithmetic of the gradient steps: ``bf16`` runs the forward passes under autocast (matmuls on
    AMX / tensor cores; weights, optimizer state and losses stay fp32), ``fp32`` runs everything in
    fp32. ``auto`` = bf16 where the hardware multiplies bf16 natively (a CPU with AMX or
    avx512_bf16, a CUDA device with bf16 support), else fp32. ``make bench`` measures each one's speed
    (``learner_updates_per_s.*``); why the default is ``fp32``: reports/experiments/precision.md."""
    seed: int = Field(0, validation_alias=_alias("SEED"))
    """Seeds torch, numpy (replay sampling) and the network init."""
    run_id: str = Field("", validation_alias=_alias("RUN_ID"))
    """Names ``runs/<run_id>/``; empty = a UTC timestamp (or the resumed run's id)."""
    runs_dir: str = Field("runs", validation_alias=_alias("RUNS_DIR"))
    """Where runs live."""
    resume: str = Field("", validation_alias=_alias("RESUME"))
    """``runs/<id>`` to continue from its last checkpoint (counters, replay, optimizers, RNG)."""
    config: str = Field("", validation_alias=_alias("CONFIG"))
    """A named configuration ``configs/<name>.yaml`` (its ``env:`` and ``learner:`` sections); empty
    = defaults."""

    # -- SAC (the paper's "Hyperparameters" table) ---------------------------------------------
    learning_starts: int = Field(10_000, ge=0, validation_alias=_alias("LEARNING_STARTS"))
    """Env steps of uniform-random actions before the first gradient step."""
    lr: float = Field(1e-4, gt=0, validation_alias=_alias("LR"))
    """Initial learning rate of every optimizer (actor, critic, entropy coefficient)."""
    lr_end: float = Field(5e-7, gt=0, validation_alias=_alias("LR_END"))
    """Final learning rate: linear decay from ``lr`` to this over ``lr_decay_steps`` updates (SB3's
    linear schedule, as in the paper)."""
    lr_decay_steps: int = Field(1_000_000, gt=0, validation_alias=_alias("LR_DECAY_STEPS"))
    """Updates over which the learning rate decays (paper: its 1M-step budget at UTD 1). Fixed, not
    the run's own length: a shorter run is the first part of the paper's schedule. Decaying over a
    40k-step run instead left an average lr of half the paper's and ~0 for the last quarter."""
    gamma: float = Field(0.98, gt=0, le=1, validation_alias=_alias("GAMMA"))
    """Discount factor."""
    tau: float = Field(0.02, gt=0, le=1, validation_alias=_alias("TAU"))
    """Target network soft-update rate (per gradient step)."""
    buffer_size: int = Field(100_000, gt=0, validation_alias=_alias("BUFFER_SIZE"))
    """Replay capacity in transitions."""
    batch_size: int = Field(256, gt=0, validation_alias=_alias("BATCH_SIZE"))
    """Transitions per gradient step."""
    train_every: int = Field(64, gt=0, validation_alias=_alias("TRAIN_EVERY"))
    """Env steps per training phase; one new policy version is broadcast after each phase."""
    gradient_steps: int = Field(64, gt=0, validation_alias=_alias("GRADIENT_STEPS"))
    """Gradient steps per training phase (UTD = gradient_steps / train_every = 1)."""
    alpha_init: float = Field(1.0, gt=0, validation_alias=_alias("ALPHA_INIT"))
    """Initial entropy coefficient (auto-tuned towards target entropy -action_dim, SB3's default)."""
    features: int = Field(256, gt=0, validation_alias=_alias("FEATURES"))
    """CNN feature dimension (``bev``)."""
    hidden: tuple[int, ...] = Field((500, 300), validation_alias=_alias("HIDDEN"))
    """MLP hidden sizes of actor and critic (JSON list in the environment: ``HIDDEN=[500,300]``)."""

    # -- distributed pacing, logging, checkpoints -----------------------------------------------
    max_policy_lag: int = Field(4, gt=0, validation_alias=_alias("MAX_POLICY_LAG"))
    """Actors pause when their steps since the newest version exceed
    ``max_policy_lag * train_every / n_alive_actors``: the learner is never more than this many
    versions behind the data."""
    parallel_update: Literal["auto", "on", "off"] = Field("auto", validation_alias=_alias("PARALLEL_UPDATE"))
    """A second learner thread for each update's independent parts (``learner.parallel``): one Q
    head's layers while the main thread runs the other's, the next replay batch sampled (and, on a
    GPU, copied through pinned memory) while an update runs. The updates are the single-threaded
    per-head ones, bit for bit; inline, the vector update runs both heads in one batched product
    (``VectorSACGradients.fused``: the same to fp32 rounding, bit for bit on MKL). ``auto`` = on
    for a CUDA learner (the CPU prepares the next batch while the GPU computes); on a CPU,
    whichever of the two trains this run faster, measured on its own phases and again every few
    minutes (``learner.parallel.HelperProbe``): the helper pays where the actors leave their core
    idle and costs where they need it (docs/learning.md, "The learner on the second core");
    ``on`` / ``off`` force it."""
    torch_threads: int = Field(0, ge=0, validation_alias=_alias("TORCH_THREADS"))
    """Torch intra-op threads of the learner; 0 = half the cores (the actors, one thread each, use
    the rest)."""
    checkpoint_every: int = Field(5_000, gt=0, validation_alias=_alias("CHECKPOINT_EVERY"))
    """Gradient steps between checkpoints (one more at a clean stop)."""
    broadcast_every_s: float = Field(2.0, gt=0, validation_alias=_alias("BROADCAST_EVERY_S"))
    """Re-broadcast the current weights this often, so late-joining actors get them."""
    log_every_s: float = Field(5.0, gt=0, validation_alias=_alias("LOG_EVERY_S"))
    """Seconds between metrics rows (``metrics.jsonl`` and TensorBoard)."""
    drain_grace_s: float = Field(30.0, gt=0, validation_alias=_alias("DRAIN_GRACE_S"))
    """At the end of a finite run: how long to wait for ``drained`` answers and their chunks."""
    progress: bool = Field(True, validation_alias=_alias("PROGRESS"))
    """Show a tqdm progress bar over ``steps`` on the console."""

    @property
    def utd(self) -> float:
        """Update-to-data ratio: gradient steps per ingested env step."""
        return self.gradient_steps / self.train_every

    @property
    def planned_updates(self) -> int:
        """Updates the learning-rate schedule spans."""
        return self.lr_decay_steps

    def torch_device(self) -> torch.device:
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)

    def torch_precision(self, device: torch.device) -> torch.dtype:
        """The autocast dtype (``torch.bfloat16``) or ``torch.float32`` for this device."""
        if self.precision == "auto":
            return torch.bfloat16 if fast_bf16(device) else torch.float32
        return torch.bfloat16 if self.precision == "bf16" else torch.float32

    def parallel(self, device: torch.device) -> Literal["on", "off", "probe"]:
        """Whether the update on ``device`` takes a second thread (:attr:`parallel_update`):
        ``probe`` = measured on the run (``learner.parallel.HelperProbe``)."""
        if self.parallel_update == "auto":
            return "on" if device.type == "cuda" else "probe"
        return self.parallel_update

    def threads(self) -> int:
        return learner_threads(self.torch_threads)


def fast_bf16(device: torch.device) -> bool:
    """Whether ``device`` multiplies bf16 matrices natively: a CPU with one of
    :data:`BF16_CPU_FEATURES` (AMX's tiles or AVX-512's bf16 dot products, where the learner
    measured 1.4x fp32's updates/s on a Zen 5 EPYC, docs/learning.md), a CUDA GPU with bf16."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return native_bf16_feature() is not None


BF16_CPU_FEATURES = ("amx_bf16", "avx512_bf16")
"""The CPU flags (``/proc/cpuinfo``) under which bf16 matrix products run natively: AMX's tiles, or
AVX-512's bf16 dot products. Without either torch converts to fp32 and back around each product."""


def cpu_flags() -> set[str]:
    """The CPU's feature flags as ``/proc/cpuinfo`` names them (empty where there is no such file)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((ln for ln in text.splitlines() if ln.startswith(("flags", "Features"))), "")
    return set(line.partition(":")[2].split())


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name with its family and model numbers, e.g. ``AMD EPYC (family 26, model
    2)``: a virtual machine's model name alone does not tell a Zen 3 from a Zen 5. ``unknown``
    where ``cpuinfo`` cannot be read."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return "unknown"
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            break  # the first processor's block names the CPU
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or fields.get("Model") or "unknown"
    if "cpu family" in fields and "model" in fields:
        return f"{name} (family {fields['cpu family']}, model {fields['model']})"
    return name


def native_bf16_feature() -> str | None:
    """The first of :data:`BF16_CPU_FEATURES` this CPU has; None: bf16 is emulated here."""
    flags = cpu_flags()
    return next((feature for feature in BF16_CPU_FEATURES if feature in flags), None)


def bf16_matmul_cost(repeats: int = 5) -> float:
    """How many times an fp32 product's time a bf16 one takes on this CPU, measured now: the
    learner's largest hidden layer (256 x 500 @ 500 x 300), best of ``repeats`` each, interleaved
    (well under a second, emulated or not)."""
    a, b = torch.randn(256, 500), torch.randn(500, 300)
    pairs = {dtype: (a.to(dtype), b.to(dtype)) for dtype in (torch.float32, torch.bfloat16)}
    best = dict.fromkeys(pairs, math.inf)
    for _ in range(repeats + 1):  # interleaved, so a busy moment hits both; the first round warms up
        for dtype, (x, y) in pairs.items():
            start = time.perf_counter()
            torch.mm(x, y)
            best[dtype] = min(best[dtype], time.perf_counter() - start)
    return best[torch.bfloat16] / best[torch.float32]


def emulated_bf16_warning(device: torch.device, dtype: torch.dtype) -> str | None:
    """What to say at start when a CPU learner trains in bf16 on a CPU without native bf16
    (:data:`BF16_CPU_FEATURES`): the missing features and the measured cost; None otherwise."""
    if device.type != "cpu" or dtype != torch.bfloat16 or native_bf16_feature() is not None:
        return None
    return (
        f"PRECISION=bf16 on a CPU without native bf16 (no AMX: no amx_bf16 flag; no avx512_bf16): "
        f"torch emulates it, and a bf16 matmul of the update's size takes {bf16_matmul_cost():.1f}x "
        "the fp32 one here (measured now); PRECISION=fp32 (or auto) trains faster on this machine"
    )


def load_settings(**overrides: Any) -> tuple[LearnerSettings, RunConfig]:
    """Settings from the environment over ``configs/<CONFIG>.yaml``'s ``learner:`` section."""
    base = LearnerSettings(**overrides)
    run = load_run_config(base.config)
    merged = apply_section(base, run.learner, f"config {base.config!r} learner")
    return merged, run  # type: ignore[return-value]


def policy_spec(settings: LearnerSettings, env_overrides: dict[str, Any] | None = None) -> PolicySpec:
    """The policy's architecture for this run's observation type and env config."""
    return policy_spec_for(settings.obs, env_overrides, features=settings.features, hidden=settings.hidden)
