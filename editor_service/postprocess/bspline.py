"""Stage 1, B-spline smoothing: ``T_edit`` -> ``T_B`` (see the package docstring)."""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.interpolate import make_splprep

from editor_service.postprocess.limits import as_path

SMOOTHING_TOLERANCE_M = 0.5
"""Default B-spline smoothing: the fit may deviate ~this much (rms, per point) from ``T_edit``. It is
about the amplitude of the jitter a VLM's hand-written waypoints carry, and small next to a lane."""


RETIME_SIGMA_FRAMES = 1.5
"""Default width (frames) of the Gaussian that smooths T_B's timing: it removes frame-to-frame
speed jitter (a 2-frame period is filtered out entirely, 4 frames to ~6 %) and keeps deliberate speed
changes (a 6 m/s -> 0 brake at 8 m/s^2 spans 11 frames at 15 fps)."""


_PIN_WEIGHT = 100.0
"""Weight of frame 0 in the spline fit (others 1): keeps the fit's start near the data's, before the
exact shift."""


@functools.lru_cache(maxsize=16)
def _gaussian_kernel(sigma_frames: float) -> np.ndarray:
    """The normalised Gaussian of ``sigma_frames`` on ``-r .. r``, ``r = max(1, ceil(4 sigma))``
    (read-only: cached, as every call uses the same one or two sigmas)."""
    radius = max(1, math.ceil(4.0 * sigma_frames))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_frames) ** 2)
    kernel /= kernel.sum()
    kernel.flags.writeable = False
    return kernel


def _smoothed_timing(u: np.ndarray, sigma_frames: float) -> np.ndarray:
    """``u`` (non-decreasing, 0 .. 1) with its per-frame increments Gaussian-filtered over time.

    Filtering the increments, which are all >= 0, keeps the parameter non-decreasing (the car never
    goes backwards along the path) and keeps stops as near-zero increments; rescaling keeps the end.
    """
    du = np.diff(u)
    kernel = _gaussian_kernel(sigma_frames)
    radius = len(kernel) // 2
    padded = np.concatenate((np.full(radius, du[0]), du, np.full(radius, du[-1])))
    smooth = np.convolve(padded, kernel, mode="valid")
    return np.concatenate(([0.0], np.cumsum(smooth))) / smooth.sum()


def bspline_smooth(
    points: np.ndarray, smoothing: float | None = None, retime_sigma: float | None = RETIME_SIGMA_FRAMES
) -> np.ndarray:
    """Cubic smoothing B-spline through ``points`` (N, 2), one output point per frame.

    The spline is parameterised by cumulative chord length (the usual choice for a path: the
    parameter follows the geometry, and a monotone parameter cannot make the path run backwards). It
    is evaluated back at the frames' own parameter values, which keeps the frame count and the
    timing; by default those values are first smoothed over time (``retime_sigma`` frames, see
    :func:`_smoothed_timing`), because the chord lengths carry the waypoints' jitter along the path: a
    VLM's waypoints rounded to 0.1 m at 0.4 m per frame would otherwise leave +-25 % speed noise from
    frame to frame, which the LQR would chase with bang-bang accelerations. ``retime_sigma=None`` (or
    0) evaluates at the raw chord-length parameters. Consecutive duplicate points (a stop) share a
    parameter value: without retiming they map to one output point.

    The ends are clamped (the spline starts and ends at its end control points), and frame 0 is
    returned exactly: it is where the car is now. ``smoothing`` is FITPACK's ``s`` (the bound on the
    sum of squared residuals); by default ``m * SMOOTHING_TOLERANCE_M**2`` for ``m`` distinct
    consecutive points. Degenerate input (fewer than 4 distinct points, zero length) or a failed fit
    returns a copy of the input: there is nothing to smooth, and the later stages cope with anything
    finite. On wild input FITPACK may warn (``RuntimeWarning``) that its search for the smoothing
    factor did not converge; its approximation is used.
    """
    pts = as_path(points, "points")
    origin = pts[0].copy()
    rel = pts - origin  # fit near the origin: world coordinates can be large
    seg = np.hypot(np.diff(rel[:, 0]), np.diff(rel[:, 1]))
    total = float(seg.sum())
    # distinct points counted as a set of tuples: the same count as np.unique(axis=0), ~7x cheaper
    if len(pts) < 4 or not total > 1e-9 or len(set(map(tuple, pts.tolist()))) < 4:
        return pts.copy()
    u_all = np.concatenate(([0.0], np.cumsum(seg))) / total
    keep = np.concatenate(([True], seg > 1e-9 * max(total, 1.0)))  # strictly increasing parameter
    u_fit, x_fit = u_all[keep], rel[keep]
    weights = np.ones(len(u_fit))
    weights[0] = _PIN_WEIGHT
    s = len(u_fit) * SMOOTHING_TOLERANCE_M**2 if smoothing is None else float(smoothing)
    u_eval = u_all if not retime_sigma or retime_sigma <= 0 else _smoothed_timing(u_all, retime_sigma)
    try:
        spline, _ = make_splprep(x_fit.T, w=weights, u=u_fit, k=3, s=s)
        out = np.asarray(spline(u_eval), dtype=float).T
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        return pts.copy()
    if out.shape != pts.shape or not np.all(np.isfinite(out)):
        return pts.copy()
    out -= out[0]  # pin frame 0 exactly (the residual there is tiny thanks to the weight)
    return out + origin
