"""Stage 2, sigmoid fusion: ``T_base`` and ``T_B`` -> ``T_curve`` (see the package docstring)."""

from __future__ import annotations

import numpy as np

from editor_service.postprocess.limits import as_path


def sigmoid_weights(n: int, m: float) -> np.ndarray:
    """``w_i = 1 / (1 + exp(m (2i - n) / n))`` for ``i = 0 .. n-1``: ~1 at the start, ~0 at the end."""
    if n < 1:
        raise ValueError(f"n must be positive, got {n}")
    i = np.arange(n, dtype=float)
    return 1.0 / (1.0 + np.exp(m * (2.0 * i - n) / n))


def sigmoid_fusion(t_base: np.ndarray, t_b: np.ndarray, m: float) -> np.ndarray:
    """Per-frame blend ``w T_base + (1 - w) T_B``: T_base near now (continuity), T_B later (the edit)."""
    base = as_path(t_base, "t_base")
    smooth = as_path(t_b, "t_b")
    if base.shape != smooth.shape:
        raise ValueError(f"t_base has {len(base)} frames but t_b has {len(smooth)}")
    w = sigmoid_weights(len(base), m)[:, None]
    return w * base + (1.0 - w) * smooth
