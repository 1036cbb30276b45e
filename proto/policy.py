"""The policy network that learner and actors both build, its weight layout and its wire codec.

The only module of ``proto`` that imports torch. The learner wraps :class:`PolicyNet` for torchrl
(``learner.networks``); an actor runs it directly through :class:`PolicyRunner` (a plain module is
3-4x faster per observation than a ``ProbabilisticActor``)::

    runner = PolicyRunner(spec)                           # actor, once
    header = runner.load(payload)                         # on every vilta/policy sample
    actions = runner.act({"vector": obs[None]}, deterministic=False)   # (1, 2) in [-1, 1]

    payload = encode_weights(net, WeightsHeader(version=3, ..., spec=spec))   # learner

Wire format (like ``proto.chunks``): ``uint32`` little-endian header length, the JSON header
(:class:`WeightsHeader` plus the tensor names and shapes), then every tensor of
``net.state_dict()`` as raw little-endian fp32, in state-dict order (fixed by the architecture).

Architecture (the paper's "Hyperparameters" table, SB3 ``MultiInputPolicy`` conventions):

- ``vector`` observations go straight into the MLP (SB3's ``FlattenExtractor``: no feature layer).
- ``bev`` observations: :class:`BevEncoder`, the paper's 5-layer CNN (C16 k5 s2, C32 k3 s2, C64 k3 s2,
  C128 k3 s2, C256 k3 s1, ReLU after each, no padding: 120x80 -> 4x1), flattened, a linear layer to
  ``features`` (256) + ReLU, concatenated with the raw vector (SB3's ``CombinedExtractor``).
- MLP ``hidden`` = (500, 300) with ReLU, then a linear layer to ``2 * action_dim``: the location and
  the log-std of a tanh-normal. The log-std is squashed into ``[LOG_STD_MIN, LOG_STD_MAX]`` by a tanh
  (CleanRL's choice: smooth and bounded, so the scale never collapses to 0 nor explodes);
  ``scale = exp(log_std)``. The action is ``tanh(loc + scale * eps)``; deterministic: ``tanh(loc)``,
  which is what torchrl's ``TanhNormal.deterministic_sample`` gives for bounds [-1, 1].
"""

from __future__ import annotations

import hashlib
import itertools
import json
import struct
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import nn

from proto.observation import observation_shapes

WEIGHTS_FORMAT = 1
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


FEATURES = 256
"""The CNN's feature dimension by default (the paper's)."""
HIDDEN = (500, 300)
"""The MLP's hidden sizes by default (the paper's)."""


class PolicySpec(BaseModel):
    """Everything that fixes the policy's architecture (and so its weight layout)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    obs_type: Literal["vector", "bev"]
    vector_dim: int = Field(gt=0)
    bev_shape: tuple[int, int, int] | None = None
    """``(C, H, W)`` of the raster, for ``bev`` only."""
    action_dim: int = Field(2, gt=0)
    features: int = Field(FEATURES, gt=0)
    """Output of the CNN's linear layer (``bev`` only)."""
    hidden: tuple[int, ...] = HIDDEN

    @model_validator(mode="after")
    def _bev_shape(self) -> PolicySpec:
        if (self.obs_type == "bev") != (self.bev_shape is not None):
            raise ValueError("bev_shape is required for obs_type 'bev' and forbidden for 'vector'")
        return self

    @property
    def interface(self) -> dict[str, object]:
        """What the env fixes (observation and action shapes); the rest (``hidden``, ``features``)
        is the learner's to choose, and an actor takes it from the weights header."""
        return self.model_dump(include={"obs_type", "vector_dim", "bev_shape", "action_dim"})

    def to_json(self) -> str:
        return self.model_dump_json()

    @classmethod
    def from_json(cls, text: str | bytes) -> PolicySpec:
        return cls.model_validate_json(text)

    @property
    def layout_hash(self) -> str:
        """Names and shapes of every tensor of :class:`PolicyNet` (built on the meta device: free)."""
        with torch.device("meta"):
            net = PolicyNet(self)
        layout = [[name, list(t.shape)] for name, t in net.state_dict().items()]
        text = json.dumps({"spec": self.model_dump(mode="json"), "layout": layout}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def policy_spec_for(
    obs: str,
    env_config: Mapping[str, Any] | None = None,
    *,
    features: int = FEATURES,
    hidden: tuple[int, ...] = HIDDEN,
) -> PolicySpec:
    """The one builder of a :class:`PolicySpec`: observation type ``obs`` of ``vilta/Town-v0`` with
    the env config ``env_config`` (overrides of its defaults; ``proto.observation`` gives the shapes),
    and the learner's ``features`` and ``hidden``. Actors, learner and benchmarks all build it here."""
    vector_dim, bev_shape = observation_shapes(dict(env_config or {}), obs)
    return PolicySpec(
        obs_type=obs,
        vector_dim=vector_dim,
        bev_shape=bev_shape if obs == "bev" else None,
        features=features,
        hidden=hidden,
    )


def bev_to_float(bev: torch.Tensor) -> torch.Tensor:
    """uint8 0/255 raster -> float in [0, 1]."""
    return bev.to(torch.float32).div_(255.0) if bev.dtype == torch.uint8 else bev.float() / 255.0


class BevEncoder(nn.Module):
    """The paper's 5-layer CNN on the raster, a linear layer to ``features``, and the raw vector."""

    def __init__(self, bev_shape: tuple[int, int, int], vector_dim: int, features: int = 256) -> None:
        super().__init__()
        channels = bev_shape[0]
        self.cnn = nn.Sequential(
            nn.Conv2d(channels, 16, kernel_size=5, stride=2),
            nn.ReLU(),
            nn.Conv2d(16, 32, kernel_size=3, stride=2),
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=3, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 128, kernel_size=3, stride=2),
            nn.ReLU(),
            nn.Conv2d(128, 256, kernel_size=3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.cnn(torch.zeros(1, *bev_shape)).shape[-1]  # meta-safe: follows the default device
        self.linear = nn.Sequential(nn.Linear(flat, features), nn.ReLU())
        self.out_dim = features + vector_dim

    def forward(self, vector: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
        # Leading batch dims of any rank (torchrl vmaps and expands): flatten them for the convs.
        batch = bev.shape[:-3]
        x = self.cnn(bev_to_float(bev).reshape(-1, *bev.shape[-3:]))
        x = self.linear(x).reshape(*batch, -1)
        return torch.cat([x, vector], dim=-1)


def mlp(sizes: list[int], out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [nn.Linear(a, b), nn.ReLU()]
    layers.append(nn.Linear(sizes[-1], out))
    return nn.Sequential(*layers)


def make_encoder(spec: PolicySpec) -> tuple[BevEncoder | None, int]:
    """The observation encoder of a spec and its output size: the CNN for ``bev``, none for
    ``vector`` (the vector goes to the MLP as it is). The critic builds its shared one the same way."""
    if spec.obs_type == "bev":
        assert spec.bev_shape is not None
        encoder = BevEncoder(spec.bev_shape, spec.vector_dim, spec.features)
        return encoder, encoder.out_dim
    return None, spec.vector_dim


BF16_NEGATIVE_BITS = -128
"""As int16, a bf16 is a negative number (``-0.0`` and ``-inf`` included) exactly when it is at most
-128 (0xFF80, ``-inf``); -127..-1 are the NaNs with the sign bit set, 0 upwards ``+0.0``, the
positive numbers, ``+inf`` and the positive NaNs."""


def _bf16_relu_bits_(x: torch.Tensor) -> torch.Tensor:
    torch.threshold_(x.view(torch.int16), BF16_NEGATIVE_BITS, 0)
    return x


class _Bf16Relu(torch.autograd.Function):
    """:func:`relu_` of a bf16 tensor under autograd; the backward is ReLU's own
    (``threshold_backward`` on the output), on the int16 bit patterns too."""

    @staticmethod
    def forward(ctx: torch.autograd.function.FunctionCtx, x: torch.Tensor) -> torch.Tensor:
        _bf16_relu_bits_(x)
        ctx.mark_dirty(x)
        ctx.save_for_backward(x)
        return x

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad: torch.Tensor) -> torch.Tensor:
        (out,) = ctx.saved_tensors  # type: ignore[attr-defined]
        bits = torch.ops.aten.threshold_backward(grad.view(torch.int16), out.view(torch.int16), 0)
        return bits.view(grad.dtype)


def relu_(x: torch.Tensor) -> torch.Tensor:
    """``x.relu_()``, for bf16 on its bit patterns as int16 (:data:`BF16_NEGATIVE_BITS`): one integer
    ``threshold_`` instead of torch's CPU bf16 kernel, which converts to fp32 and back (5x slower
    here). The same values (a ``-0.0`` becomes ``+0.0``; NaNs stay NaN) and the same gradients
    (except at a NaN, where the loss is NaN anyway)."""
    if x.dtype != torch.bfloat16:
        return x.relu_()
    if torch.is_grad_enabled() and x.requires_grad:
        return _Bf16Relu.apply(x)
    return _bf16_relu_bits_(x)


def fp32_layer(layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``layer(x)`` in fp32 even under a bf16 autocast: the output layers of the actor and the
    critic stay exact (a bf16 Q value near 50 is rounded to 0.25, coarser than the TD signal)."""
    with torch.autocast(x.device.type, enabled=False):
        return layer(x.float())


class PolicyNet(nn.Module):
    """obs -> ``(loc, scale)`` of a tanh-normal over ``[-1, 1]^action_dim``."""

    def __init__(self, spec: PolicySpec) -> None:
        super().__init__()
        self.spec = spec
        self.encoder: BevEncoder | None
        self.encoder, in_dim = make_encoder(spec)
        self.mlp = mlp([in_dim, *spec.hidden], 2 * spec.action_dim)

    def hidden_params(self) -> list[tuple[nn.Parameter, nn.Parameter]]:
        """The MLP's hidden layers as ``(weight, bias)`` pairs, in order (the output layer not)."""
        *body, _ = self.mlp
        return [(layer.weight, layer.bias) for layer in body if isinstance(layer, nn.Linear)]

    def forward(
        self,
        vector: torch.Tensor,
        bev: torch.Tensor | None = None,
        hidden: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)``; ``hidden``: ``(weight, bias)`` per hidden layer in place of the MLP's own
        (the learner's bf16 copies, :meth:`hidden_params`'s layout)."""
        x = vector if self.encoder is None else self.encoder(vector, bev)
        *body, head = self.mlp
        if hidden is None:
            for layer in body:
                x = layer(x)
        else:
            for weight, bias in hidden:
                x = relu_(F.linear(x, weight, bias))  # in place: addmm's backward does not need it
        loc, raw = fp32_layer(head, x).chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1.0)
        return loc, log_std.exp()


class WeightsHeader(BaseModel):
    """What travels with the weights on ``vilta/policy``; actors pace themselves by it.

    While ``learning`` is false actors act uniformly at random. An actor estimates the data made so
    far as ``env_steps + n_alive_actors * (its own steps the learner has not ingested)`` and pauses
    while that runs more than ``max_policy_lag * train_every`` steps ahead of ``trained_steps``.
    """

    model_config = ConfigDict(extra="forbid")

    version: int = Field(ge=0)
    updates: int = Field(0, ge=0)
    """Gradient steps so far."""
    env_steps: int = Field(0, ge=0)
    """Env steps the learner has ingested."""
    trained_steps: int = Field(0, ge=0)
    """Env steps its updates stand for (``learning_starts + updates / utd``): ``env_steps -
    trained_steps`` is the data the learner still owes updates for."""
    stream_steps: dict[str, int] = Field(default_factory=dict)
    """Env steps ingested per ``"{actor_id}/{incarnation}"``: what an actor made and the learner has
    not seen yet (in flight, queued, or in its unfinished chunks) is its own count minus this."""
    learning: bool = False
    """Past ``learning_starts``: the weights are the policy's (before: act at random)."""
    train_every: int = Field(64, gt=0)
    """Env steps per training phase."""
    max_policy_lag: int = Field(4, gt=0)
    layout_hash: str
    spec: PolicySpec


def _tensors(state: Mapping[str, torch.Tensor]) -> list[tuple[str, np.ndarray]]:
    return [(k, v.detach().to("cpu", torch.float32).contiguous().numpy()) for k, v in state.items()]


def encode_weights(net: nn.Module | Mapping[str, torch.Tensor], header: WeightsHeader) -> bytes:
    """``net``'s state dict (or a state dict) as raw fp32 in its fixed order, after a JSON header."""
    state = net.state_dict() if isinstance(net, nn.Module) else net
    arrays = _tensors(state)
    head = header.model_dump(mode="json") | {
        "format": WEIGHTS_FORMAT,
        "tensors": [[name, list(a.shape)] for name, a in arrays],
    }
    raw = json.dumps(head, separators=(",", ":")).encode()
    return b"".join(
        [struct.pack("<I", len(raw)), raw, *(a.astype("<f4", copy=False).tobytes() for _, a in arrays)]
    )


def decode_weights(payload: bytes | memoryview) -> tuple[WeightsHeader, dict[str, torch.Tensor]]:
    """``(header, state_dict)``; ``ValueError`` naming the problem for anything malformed.

    The tensors are read-only views of ``payload`` (no copy); ``PolicyRunner.load`` copies them in.
    """
    view = memoryview(payload)
    if len(view) < 4:
        raise ValueError("weights payload shorter than its 4-byte header length")
    (size,) = struct.unpack_from("<I", view, 0)
    if 4 + size > len(view):
        raise ValueError(f"weights header of {size} bytes runs past the {len(view)}-byte payload")
    try:
        head = json.loads(bytes(view[4 : 4 + size]))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"weights header is not JSON: {err}") from err
    if not isinstance(head, dict) or head.get("format") != WEIGHTS_FORMAT:
        fmt = head.get("format") if isinstance(head, dict) else None
        raise ValueError(f"weights format {fmt!r}; this build reads {WEIGHTS_FORMAT}")
    tensors = head.pop("tensors", None)
    head.pop("format")
    try:
        header = WeightsHeader.model_validate(head)
    except ValueError as err:
        raise ValueError(f"weights header invalid: {err}") from err
    if not isinstance(tensors, list):
        raise ValueError("weights header lacks its tensor list")
    offset = 4 + size
    state: dict[str, torch.Tensor] = {}
    for name, shape in tensors:
        count = int(np.prod(shape)) if shape else 1
        nbytes = 4 * count
        if offset + nbytes > len(view):
            raise ValueError(f"weights payload truncated in tensor {name!r}")
        array = np.frombuffer(view[offset : offset + nbytes], dtype="<f4").reshape(shape)
        offset += nbytes
        with _quiet_readonly():
            state[name] = torch.from_numpy(array)
    if offset != len(view):
        raise ValueError(f"weights payload has {len(view) - offset} trailing bytes")
    return header, state


class _quiet_readonly:
    """``torch.from_numpy`` warns on read-only arrays; we only ever copy out of them."""

    def __enter__(self) -> None:
        import warnings

        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.filterwarnings("ignore", message=".*not writable.*")

    def __exit__(self, *exc: object) -> None:
        self._ctx.__exit__(*exc)


class PolicyRunner:
    """Runs the policy on an actor: broadcast weights applied in place, batched numpy in and out.

    ``spec`` is the env's side of the contract (observation and action shapes, see
    :attr:`PolicySpec.interface`). The architecture is the learner's: weights whose header carries
    another ``hidden`` or ``features`` rebuild the network from ``header.spec``; weights for another
    observation are refused with the difference named."""

    def __init__(self, spec: PolicySpec, device: str | torch.device = "cpu", seed: int | None = None) -> None:
        self.device = torch.device(device)
        self._build(spec)
        self.header: WeightsHeader | None = None
        self._generator = torch.Generator(device=self.device)
        if seed is not None:
            self._generator.manual_seed(seed)

    @property
    def version(self) -> int:
        """The version of the weights applied; -1 before the first :meth:`load`."""
        return -1 if self.header is None else self.header.version

    def _build(self, spec: PolicySpec) -> None:
        self.spec = spec
        self.layout_hash = spec.layout_hash
        self.net = PolicyNet(spec).to(self.device).eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self._params = self.net.state_dict(keep_vars=False)

    def load(self, payload: bytes | memoryview) -> WeightsHeader:
        """Apply broadcast weights in place (rebuilding the net for the header's architecture);
        ``ValueError`` if they are for another observation or do not match their own header."""
        header, state = decode_weights(payload)
        if header.layout_hash != self.layout_hash:
            theirs, ours = header.spec.interface, self.spec.interface
            if theirs != ours:
                diff = {k: (theirs[k], ours[k]) for k in ours if theirs[k] != ours[k]}
                raise ValueError(
                    "weights are for another observation than this env's (learner, env): "
                    + ", ".join(f"{k} {a} vs {b}" for k, (a, b) in diff.items())
                    + "; the env config keys that shape the observation must be the same in both"
                )
            if header.spec.layout_hash != header.layout_hash:
                raise ValueError("weights header's layout_hash does not match its own spec")
            self._build(header.spec)
        if list(state) != list(self._params):
            raise ValueError("weights tensors do not match the policy's state dict")
        with torch.no_grad():
            for name, target in self._params.items():
                target.copy_(state[name])
        self.header = header
        return header

    def act(self, obs: Mapping[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        """``(B, action_dim)`` float32 actions in ``[-1, 1]`` for a batch of observations."""
        with torch.inference_mode():
            vector = torch.as_tensor(obs["vector"], device=self.device, dtype=torch.float32)
            bev = None
            if self.net.encoder is not None:
                bev = torch.as_tensor(obs["bev"], device=self.device)
            loc, scale = self.net(vector, bev)
            if not deterministic:
                noise = torch.randn(loc.shape, generator=self._generator, device=self.device)
                loc = loc + scale * noise
            return torch.tanh(loc).cpu().numpy()

    def random(self, batch: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform actions, for the actors while the learner is not yet ``learning``."""
        return rng.uniform(-1.0, 1.0, size=(batch, self.spec.action_dim)).astype(np.float32)
