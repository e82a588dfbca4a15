"""Monocular depth metrics of the Eigen-split protocol (the DMS paper's Table 7).

Monodepth2's ``evaluate_depth.py`` conventions (Godard et al., ICCV 2019): per image, the valid
ground truth is ``min_depth < gt < max_depth`` (1e-3 and 80 m), inside the Garg crop (Garg et
al., ECCV 2016; the fractions of Monodepth2's ``eigen`` evaluation); the prediction is optionally
multiplied by ``median(gt) / median(pred)`` over those pixels, then clipped to
``[min_depth, max_depth]``; AbsRel, SqRel, RMSE, RMSE log and δ < 1.25, 1.25², 1.25³ are
computed per image and averaged over the images. NaN (or 0) ground truth is never valid.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from dms_ray.depth.config import DepthEvalOptions
from dms_ray.depth.metrics import ArrayLike, MetricInputError, _as_batch, _to_numpy

# Garg crop as fractions of (H, H, W, W): rows top..bottom, columns left..right.
EIGEN_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)
DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")


def eigen_crop_mask(height: int, width: int) -> np.ndarray:
    """The Garg crop as a bool ``(H, W)`` mask (Monodepth2's int32 truncation of the fractions)."""
    top, bottom, left, right = (
        np.array(EIGEN_CROP) * np.array([height, height, width, width])
    ).astype(np.int32)
    mask = np.zeros((height, width), dtype=bool)
    mask[top:bottom, left:right] = True
    return mask


def _errors(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "delta1": float(np.mean(thresh < 1.25)),
        "delta2": float(np.mean(thresh < 1.25**2)),
        "delta3": float(np.mean(thresh < 1.25**3)),
    }


def image_depth_errors(pred_depth: np.ndarray, gt_depth: np.ndarray,
                       options: DepthEvalOptions | None = None, where: str = "image"
                       ) -> dict[str, float] | None:
    """The Table 7 errors of one image (``(H, W)`` metres, same shape), ``None`` when it has no
    valid ground truth pixel. With median scaling the ratio is returned as ``median_ratio``."""
    options = options or DepthEvalOptions()
    p = np.asarray(pred_depth, np.float64)
    g = np.asarray(gt_depth, np.float64)
    if p.shape != g.shape or g.ndim != 2:
        raise MetricInputError(f"{where}: pred {p.shape} and gt {g.shape} must be one (H, W)")
    with np.errstate(invalid="ignore"):
        valid = (g > options.min_depth) & (g < options.max_depth)
    if options.eigen_crop:
        valid &= eigen_crop_mask(*g.shape)
    if not valid.any():
        return None
    gi, pi = g[valid], p[valid]
    if not np.isfinite(pi).all():
        raise MetricInputError(f"{where}: non-finite predicted depth inside the evaluated pixels")
    out: dict[str, float] = {}
    if options.median_scaling:
        ratio = float(np.median(gi) / np.median(pi))
        pi = pi * ratio
        out["median_ratio"] = ratio
    pi = np.clip(pi, options.min_depth, options.max_depth)
    return {**_errors(gi, pi), **out}


def mean_depth_errors(per_image: Sequence[dict[str, float] | None]) -> dict[str, float]:
    """Average of :func:`image_depth_errors` results over the images that had ground truth:
    the ``DEPTH_KEYS`` (NaN when none had), ``n_images`` and, if present, ``median_ratio``."""
    used = [m for m in per_image if m is not None]
    out = {k: float(np.mean([m[k] for m in used])) if used else float("nan") for k in DEPTH_KEYS}
    out["n_images"] = len(used)
    if any("median_ratio" in m for m in used):
        out["median_ratio"] = float(np.mean([m["median_ratio"] for m in used]))
    return out


def depth_metrics(pred_depth: ArrayLike, gt_depth: ArrayLike,
                  options: DepthEvalOptions | None = None, **fields: Any) -> dict[str, float]:
    """Table 7 metrics of ``(H, W)`` or ``(B, H, W)`` depth maps (metres, prediction resized to
    the ground truth first), per image then averaged (see the module docstring).

    ``options`` (:class:`~dms_ray.depth.config.DepthEvalOptions`, default: the Eigen protocol
    with the Garg crop), with any of its ``fields`` replaced (``eigen_crop=False``, …).
    Returns ``abs_rel``, ``sq_rel``, ``rmse``, ``rmse_log``, ``delta1``–``delta3`` (fractions);
    ``n_images``; ``median_ratio`` (mean ratio) with ``median_scaling``. NaN metrics when no
    image has a valid pixel.
    """
    options = dataclasses.replace(options or DepthEvalOptions(), **fields)
    where = "depth_metrics"
    p = _as_batch(_to_numpy(pred_depth, "pred_depth"), "pred_depth", where)
    g = _as_batch(_to_numpy(gt_depth, "gt_depth"), "gt_depth", where)
    if p.shape != g.shape:
        raise MetricInputError(f"{where}: pred {p.shape} and gt {g.shape} differ in shape")
    out = mean_depth_errors([image_depth_errors(p[i], g[i], options, f"{where}: image {i}")
                             for i in range(g.shape[0])])
    if options.median_scaling and "median_ratio" not in out:
        out["median_ratio"] = float("nan")
    return out


def depth_from_disparity(disp_px: np.ndarray, focal_baseline: float,
                         min_disp: float = 1e-3) -> np.ndarray:
    """Predicted depth (metres) ``f·B / max(disparity, min_disp)``: a prediction of 0 px is a
    very far point (clipped to ``max_depth`` when scored), never a hole."""
    if not focal_baseline > 0:
        raise MetricInputError(f"depth_from_disparity: focal_baseline must be > 0, got "
                               f"{focal_baseline}")
    return (focal_baseline / np.maximum(np.asarray(disp_px, np.float64), min_disp)).astype(np.float32)


__all__ = [
    "DEPTH_KEYS", "EIGEN_CROP", "DepthEvalOptions", "depth_from_disparity", "depth_metrics",
    "eigen_crop_mask", "image_depth_errors", "mean_depth_errors",
]
