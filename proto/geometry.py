"""Plane geometry every room shares (one definition each)."""

from __future__ import annotations

import math
from typing import overload

import numpy as np
from numpy.typing import ArrayLike

TWO_PI = 2.0 * math.pi


@overload
def wrap_angle(angle: float) -> float: ...
@overload
def wrap_angle(angle: np.ndarray) -> np.ndarray: ...
def wrap_angle(angle: float | ArrayLike) -> float | np.ndarray:
    """An angle (or an array of them) in ``[-pi, pi)``; a float stays a float."""
    if isinstance(angle, float | int):
        return (angle + math.pi) % TWO_PI - math.pi
    return (np.asarray(angle, dtype=float) + math.pi) % TWO_PI - math.pi
