"""Evaluation masks derived from ground-truth disparity (docs/DESIGN.md convention).

Left pixel ``(x, y)`` with disparity ``d >= 0`` is seen by the view at baseline position ``s``
at ``(x - s*d, y)``; the right view is ``s = 1``.

- :func:`out_of_frame_mask`: the match ``x - s*d`` falls outside the pixel centres ``[0, W-1]``.
- :func:`occlusion_mask`: left-right consistency fails, ``|d_l(x) - d_r(x - d_l(x))| >= 1 px``
  (the DMS paper prints ``x + d``, a sign slip under this convention; docs/DESIGN.md).

Both are False where the left disparity is NaN (no ground truth: neither class is known), and
the two are disjoint: a pixel whose match leaves the frame is out-of-frame, never occluded.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Interpolation = Literal["nearest", "linear"]


def _check_disp(disp: np.ndarray, name: str) -> None:
    if disp.ndim != 2:
        raise ValueError(f"{name} must be (H, W), got shape {disp.shape}")


def match_x(disp_left: np.ndarray, position: float = 1.0) -> np.ndarray:
    """x coordinate of each left pixel's match in the view at ``position``: ``x - s*d``."""
    _check_disp(disp_left, "disp_left")
    w = disp_left.shape[1]
    xs = np.arange(w, dtype=np.float64)[None, :]  # [1, W]
    return xs - float(position) * disp_left.astype(np.float64)  # [H, W], NaN stays NaN


def out_of_frame_mask(disp_left: np.ndarray, position: float = 1.0) -> np.ndarray:
    """bool (H, W): True where ``x - s*d`` lies outside ``[0, W-1]``; False where d is NaN.

    Args:
        disp_left: float (H, W) left disparity in px, NaN = no ground truth.
        position: baseline position ``s`` of the other view (1 = right, -1 = left-left, ...).
    """
    xm = match_x(disp_left, position)
    w = disp_left.shape[1]
    with np.errstate(invalid="ignore"):
        return np.isfinite(xm) & ((xm < 0.0) | (xm > w - 1))


def sample_rows(values: np.ndarray, x: np.ndarray, interpolation: Interpolation) -> np.ndarray:
    """``values[y, x[y, i]]`` along each row; x in ``[0, W-1]`` (finite), float64 result.

    ``nearest`` rounds half up (``floor(x + 0.5)``); ``linear`` blends the two neighbours and is
    NaN if a neighbour with non-zero weight is NaN.
    """
    h, w = values.shape
    rows = np.arange(h)[:, None]  # [H, 1]
    v = values.astype(np.float64)
    if interpolation == "nearest":
        xi = np.clip(np.floor(x + 0.5), 0, w - 1).astype(np.int64)
        return v[rows, xi]
    if interpolation == "linear":
        x0 = np.clip(np.floor(x), 0, w - 1).astype(np.int64)
        x1 = np.minimum(x0 + 1, w - 1)
        t = x - x0
        left = v[rows, x0]
        right = v[rows, x1]
        # t == 0 must not pull in a NaN neighbour: 0 * NaN is NaN.
        out = np.where(t > 0, (1.0 - t) * left + t * right, left)
        return out
    raise ValueError(f"interpolation must be 'nearest' or 'linear', got {interpolation!r}")


def occlusion_mask(
    disp_left: np.ndarray,
    disp_right: np.ndarray,
    threshold_px: float = 1.0,
    interpolation: Interpolation = "nearest",
) -> np.ndarray:
    """bool (H, W): left pixels that fail the left-right consistency check (occluded in right).

    True where ``|d_l(x) - d_r(x - d_l(x))| >= threshold_px``. ``d_r`` (the right view's own
    disparity, on right pixels) is sampled at the match ``x - d_l(x)``: rounded to the nearest
    pixel by default, which never blends a foreground and a background value across a depth
    edge; ``interpolation="linear"`` interpolates between the two neighbours instead.

    False where ``d_l`` is NaN, where the sampled ``d_r`` is NaN (undecidable), and where the
    match lies outside ``[0, W-1]`` (that pixel is out-of-frame: :func:`out_of_frame_mask`).
    """
    _check_disp(disp_left, "disp_left")
    _check_disp(disp_right, "disp_right")
    if disp_left.shape != disp_right.shape:
        raise ValueError(f"disp_left {disp_left.shape} and disp_right {disp_right.shape} differ")
    w = disp_left.shape[1]
    xm = match_x(disp_left, 1.0)  # [H, W]
    with np.errstate(invalid="ignore"):
        inside = np.isfinite(xm) & (xm >= 0.0) & (xm <= w - 1)
    d_r = sample_rows(disp_right, np.where(inside, xm, 0.0), interpolation)  # [H, W]
    with np.errstate(invalid="ignore"):
        inconsistent = np.abs(disp_left.astype(np.float64) - d_r) >= threshold_px
    return inside & np.isfinite(d_r) & inconsistent
