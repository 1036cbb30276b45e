"""Replay: observation frames stored once, binary channels bit-packed, uniform sampling.

Why numpy and not torchrl's storages: a ``LazyTensorStorage`` of transitions keeps ``observation`` and
``next.observation`` per transition (every frame twice), and bit-packing plus frame sharing would have
to be bolted on with transforms at sampling time. Here the layout *is* the chunk layout:

- ``frames``: a ring of ``capacity_frames`` slots, one observation each (the BEV as
  ``np.packbits`` bytes: 4x120x80 bits = 4800 B instead of 38400 B).
- per slot, the transition that *starts* at that frame (action, reward, terminated, truncated) and
  ``valid``. A chunk of ``T`` steps writes ``T + 1`` consecutive slots; its last frame has no
  transition of its own (``valid`` false), so slot ``i`` and slot ``i + 1`` always belong to the same
  chunk when ``valid[i]``. Writing is FIFO, so overwriting the oldest chunk never leaves a valid
  transition pointing at a frame of another chunk.
- sampling draws valid slots uniformly (rejection: >= T/(T+1) of the slots are valid) from a seeded
  ``np.random.Generator`` that checkpoints with the buffer.

``capacity`` is in transitions; the ring holds ``capacity * 65 / 64`` frames, i.e. ``capacity``
transitions of full 64-step chunks (shorter chunks at episode ends hold slightly fewer).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from tensordict import TensorDict

from proto.chunks import TransitionChunk


class FrameReplay:
    """A ring of frames with the transitions between consecutive frames of a chunk."""

    def __init__(
        self,
        capacity: int,
        obs_shapes: Mapping[str, tuple[int, ...]],
        obs_dtypes: Mapping[str, np.dtype | type],
        binary: tuple[str, ...] = (),
        action_dim: int = 2,
        nominal_chunk: int = 64,
        seed: int = 0,
    ) -> None:
        self.capacity = capacity
        self.frames_capacity = capacity + -(-capacity // nominal_chunk)
        self.obs_shapes = {k: tuple(v) for k, v in obs_shapes.items()}
        self.obs_dtypes = {k: np.dtype(v) for k, v in obs_dtypes.items()}
        self.binary = tuple(binary)
        n = self.frames_capacity
        self.frames: dict[str, np.ndarray] = {}
        for key, shape in self.obs_shapes.items():
            if key in self.binary:
                self.frames[key] = np.zeros((n, -(-int(np.prod(shape)) // 8)), np.uint8)
            else:
                self.frames[key] = np.zeros((n, *shape), self.obs_dtypes[key])
        self.action = np.zeros((n, action_dim), np.float32)
        self.reward = np.zeros(n, np.float32)
        self.terminated = np.zeros(n, np.bool_)
        self.truncated = np.zeros(n, np.bool_)
        self.valid = np.zeros(n, np.bool_)
        self.cursor = 0
        self.written = 0  # frames ever written (the ring is full once it reaches frames_capacity)
        self.rng = np.random.default_rng(seed)

    @property
    def transitions(self) -> int:
        return int(self.valid.sum())

    def __len__(self) -> int:
        return self.transitions

    @property
    def nbytes(self) -> int:
        arrays = [
            *self.frames.values(),
            self.action,
            self.reward,
            self.terminated,
            self.truncated,
            self.valid,
        ]
        return int(sum(a.nbytes for a in arrays))

    @property
    def bytes_per_transition(self) -> float:
        """Memory per stored transition when the ring is full of nominal chunks."""
        return self.nbytes / self.capacity

    def extend(self, chunk: TransitionChunk) -> None:
        """Write the chunk's ``T + 1`` frames and ``T`` transitions at the cursor (FIFO)."""
        t = chunk.steps
        if set(chunk.obs) != set(self.obs_shapes):
            raise ValueError(f"chunk obs keys {sorted(chunk.obs)} != replay's {sorted(self.obs_shapes)}")
        if t + 1 > self.frames_capacity:
            raise ValueError(f"a chunk of {t} steps does not fit a ring of {self.frames_capacity} frames")
        slots = (self.cursor + np.arange(t + 1)) % self.frames_capacity
        for key, value in chunk.obs.items():
            if key in self.binary:
                self.frames[key][slots] = np.packbits(value.reshape(t + 1, -1) > 127, axis=1)
            else:
                self.frames[key][slots] = value
        steps = slots[:-1]
        self.action[steps] = chunk.action
        self.reward[steps] = chunk.reward
        self.terminated[steps] = chunk.terminated
        self.truncated[steps] = chunk.truncated
        self.valid[steps] = True
        self.valid[slots[-1]] = False
        self.cursor = int((slots[-1] + 1) % self.frames_capacity)
        self.written += t + 1

    def _frames(self, slots: np.ndarray) -> dict[str, torch.Tensor]:
        out = {}
        for key, store in self.frames.items():
            shape = self.obs_shapes[key]
            if key in self.binary:
                bits = np.unpackbits(store[slots], axis=1, count=int(np.prod(shape)))
                out[key] = torch.from_numpy((bits * np.uint8(255)).reshape(len(slots), *shape))
            else:
                out[key] = torch.from_numpy(store[slots])
        return out

    def sample_indices(self, batch_size: int) -> np.ndarray:
        if not self.valid.any():
            raise ValueError("cannot sample from an empty replay buffer")
        filled = min(self.written, self.frames_capacity)
        picked: list[np.ndarray] = []
        need = batch_size
        while need > 0:  # rejection sampling over the filled slots
            draw = self.rng.integers(0, filled, size=need + need // 8 + 8)
            draw = draw[self.valid[draw]][:need]
            picked.append(draw)
            need -= len(draw)
        return np.concatenate(picked)

    def sample(self, batch_size: int, device: torch.device | str = "cpu", pin: bool = False) -> TensorDict:
        """A batch in the layout torchrl's SACLoss reads (``next.reward`` etc. shaped ``(B, 1)``); see
        :meth:`gather` for ``pin``."""
        idx = self.sample_indices(batch_size)
        return self.gather(idx, device, pin)

    def gather(self, idx: np.ndarray, device: torch.device | str = "cpu", pin: bool = False) -> TensorDict:
        """The transitions starting at slots ``idx``, on ``device``. ``pin``: through page-locked
        host memory on the way to an accelerator (an asynchronous copy), where torch can pin; a
        plain copy elsewhere (a CPU-only build has no pinned memory)."""
        nxt = (idx + 1) % self.frames_capacity
        terminated = torch.from_numpy(self.terminated[idx]).unsqueeze(-1)
        truncated = torch.from_numpy(self.truncated[idx]).unsqueeze(-1)
        batch = TensorDict(
            {
                "observation": self._frames(idx),
                "action": torch.from_numpy(self.action[idx]),
                "next": {
                    "observation": self._frames(nxt),
                    "reward": torch.from_numpy(self.reward[idx]).unsqueeze(-1),
                    "terminated": terminated,
                    "truncated": truncated,
                    "done": terminated | truncated,
                },
            },
            batch_size=[len(idx)],
        )
        if torch.device(device).type == "cpu":
            return batch
        if pin and torch.cuda.is_available():
            batch = batch.pin_memory()
        return batch.to(device, non_blocking=True)

    # -- checkpointing: tensors only (zero-copy views), so torch.load(weights_only=True) reads it --
    def state_dict(self) -> dict[str, object]:
        arrays = {f"frames.{k}": v for k, v in self.frames.items()} | {
            "action": self.action,
            "reward": self.reward,
            "terminated": self.terminated,
            "truncated": self.truncated,
            "valid": self.valid,
        }
        return {
            "arrays": {k: torch.from_numpy(v) for k, v in arrays.items()},
            "cursor": self.cursor,
            "written": self.written,
            "frames_capacity": self.frames_capacity,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: Mapping[str, object]) -> None:
        if state["frames_capacity"] != self.frames_capacity:
            raise ValueError(
                f"checkpoint replay holds {state['frames_capacity']} frames; this one {self.frames_capacity}"
            )
        arrays = state["arrays"]
        assert isinstance(arrays, Mapping)
        for key in self.frames:
            self.frames[key][...] = arrays[f"frames.{key}"].numpy()
        for name in ("action", "reward", "terminated", "truncated", "valid"):
            getattr(self, name)[...] = arrays[name].numpy()
        self.cursor = int(state["cursor"])  # type: ignore[arg-type]
        self.written = int(state["written"])  # type: ignore[arg-type]
        self.rng.bit_generator.state = state["rng"]
