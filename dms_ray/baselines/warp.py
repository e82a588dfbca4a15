"""Geometric baselines the generated views are compared with.

* :func:`forward_warp` — splat a source image to another baseline position with a disparity map
  and a z-buffer, then fill the disoccluded holes along the row from the background side. This is
  the classical "depth-image-based rendering" baseline (Fehn, "Depth-image-based rendering,
  compression and transmission for a new approach on 3D-TV", SPIE 2004) that the DMS paper's
  generated views are meant to beat: it cannot invent what neither camera saw.
* :func:`sgm_disparities` — left and right disparities from this project's SGM, holes filled,
  for warping from either source view.
* :func:`opencv_sgbm` — OpenCV's StereoSGBM with the settings of
  ``benchmarks/sgm_vs_opencv.py`` (8 paths, penalties 8·3·b² / 32·3·b²).

Geometry (docs/DESIGN.md contract): a left pixel ``x`` with disparity ``d`` is seen by the view at
position ``s`` at ``x - s·d``. A right pixel ``x_r`` with right disparity ``d_r`` is the left
pixel ``x_r + d_r``, so the view at ``s`` sees it at ``x_r - (s - 1)·d_r``. Hence
``shift = s - base(source)``: ``s`` from the left image, ``s - 1`` from the right image.
"""

from __future__ import annotations

import cv2
import numpy as np

from dms_ray.baselines.sgm import fill_holes_rowwise, sgm

SPLAT_MODES = ("two_tap", "nearest")


class BaselineInputError(ValueError):
    """An image or disparity map the baselines cannot use."""


def _check(image: np.ndarray, disp_src_px: np.ndarray) -> None:
    if image.ndim != 3 or image.shape[2] != 3:
        raise BaselineInputError(f"forward_warp: image must be (H, W, 3), got {image.shape}")
    if disp_src_px.shape != image.shape[:2]:
        raise BaselineInputError(f"forward_warp: disparity {disp_src_px.shape} does not match "
                                 f"image {image.shape[:2]}")
    if not np.isfinite(disp_src_px).all():
        raise BaselineInputError("forward_warp: disparity has non-finite values "
                                 "(fill holes first, e.g. fill_holes_rowwise)")


def splat(image: np.ndarray, disp_src_px: np.ndarray, shift: float, mode: str = "two_tap",
          z_tol_px: float = 0.5, min_weight: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Forward-splat ``image`` to ``x - shift·d`` with a z-buffer (no hole filling).

    Args:
        image: uint8 or float ``(H, W, 3)`` source view.
        disp_src_px: float ``(H, W)`` disparity of the source view (px, finite, >= 0).
        shift: baseline distance from the source to the target view (``s - base(source)``).
        mode: ``"two_tap"`` (linear splat onto the two neighbouring pixels) or ``"nearest"``
            (each source pixel lands on ``round(x - shift·d)``).
        z_tol_px: a contribution is kept when its disparity is within this of the largest
            (nearest) disparity that reaches the target pixel: nearer surfaces win.
        min_weight: target pixels whose kept splat weight is below this are holes.
    Returns:
        ``(colour, disp_target)``: float32 ``(H, W, 3)`` splatted colour (0 in holes) and
        float32 ``(H, W)`` disparity of the surface seen at each target pixel, NaN in holes.
    """
    _check(image, disp_src_px)
    if mode not in SPLAT_MODES:
        raise BaselineInputError(f"forward_warp: mode must be one of {SPLAT_MODES}, got {mode!r}")
    h, w = disp_src_px.shape
    d = disp_src_px.astype(np.float64)
    u = np.arange(w, dtype=np.float64)[None, :] - shift * d  # [H, W] target column
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    if mode == "nearest":
        taps = [(np.rint(u), np.ones_like(u))]
    else:
        u0 = np.floor(u)
        frac = u - u0
        taps = [(u0, 1.0 - frac), (u0 + 1.0, frac)]
    # 1. every (source pixel, tap) with a positive weight inside the frame
    target, weight, disp, colour = [], [], [], []
    src = image.astype(np.float32).reshape(h * w, 3)
    for cols, wt in taps:
        ok = (wt > 1e-6) & (cols >= 0) & (cols <= w - 1)
        target.append(rows[ok] * w + cols[ok].astype(np.int64))
        weight.append(wt[ok])
        disp.append(d[ok])
        colour.append(src[np.flatnonzero(ok.ravel())])
    t = np.concatenate(target)  # [N] flat target index
    wt = np.concatenate(weight)
    dz = np.concatenate(disp)
    col = np.concatenate(colour)  # [N, 3]
    # 2. z-buffer: the largest disparity reaching each target pixel
    zbuf = np.full(h * w, -np.inf)
    np.maximum.at(zbuf, t, dz)
    keep = dz >= zbuf[t] - z_tol_px
    t, wt, dz, col = t[keep], wt[keep], dz[keep], col[keep]
    # 3. normalised accumulation of the kept contributions
    wsum = np.bincount(t, weights=wt, minlength=h * w)
    out = np.stack([np.bincount(t, weights=wt * col[:, c], minlength=h * w) for c in range(3)], 1)
    dsum = np.bincount(t, weights=wt * dz, minlength=h * w)
    valid = wsum >= min_weight
    safe = np.where(valid, wsum, 1.0)
    out = np.where(valid[:, None], out / safe[:, None], 0.0).astype(np.float32)
    disp_t = np.where(valid, dsum / safe, np.nan).astype(np.float32)
    return out.reshape(h, w, 3), disp_t.reshape(h, w)


def fill_from_background(colour: np.ndarray, disp_target: np.ndarray,
                         fallback: np.ndarray | None = None) -> np.ndarray:
    """Fill holes (NaN ``disp_target``) with the colour of the nearest valid pixel on the same
    row on the background side: of the nearest valid left and right neighbours, the one with
    the smaller disparity (farther), or the only one that exists.

    Args:
        colour: float ``(H, W, 3)``; disp_target: float ``(H, W)`` with NaN holes.
        fallback: ``(H, W, 3)`` used on rows without any valid pixel (default: left as is).
    Returns:
        float32 ``(H, W, 3)``.
    """
    h, w = disp_target.shape
    valid = np.isfinite(disp_target)
    cols = np.broadcast_to(np.arange(w), (h, w))
    left_idx = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    right_idx = np.flip(np.minimum.accumulate(np.flip(np.where(valid, cols, w), 1), axis=1), 1)
    d_left = np.take_along_axis(disp_target, np.clip(left_idx, 0, w - 1), 1)
    d_right = np.take_along_axis(disp_target, np.clip(right_idx, 0, w - 1), 1)
    has_l, has_r = left_idx >= 0, right_idx < w
    use_left = has_l & (~has_r | (d_left <= d_right))
    src_idx = np.where(use_left, left_idx, right_idx).clip(0, w - 1)  # [H, W]
    filled = np.take_along_axis(colour, src_idx[:, :, None], 1)
    out = np.where(valid[:, :, None], colour, filled).astype(np.float32)
    if fallback is not None:
        empty = ~(has_l | has_r)
        out[empty] = fallback[empty]
    return out


def forward_warp(image: np.ndarray, disp_src_px: np.ndarray, shift: float, mode: str = "two_tap",
                 z_tol_px: float = 0.5) -> np.ndarray:
    """The source view moved by ``shift`` baselines: z-buffered splat + background-side fill.

    Args:
        image: uint8 ``(H, W, 3)`` source view (left or right).
        disp_src_px: float ``(H, W)`` disparity on the source view's own pixel grid (the left
            disparity for the left image, the right disparity for the right image), finite.
        shift: ``s - base(source)``: the target position ``s`` minus 0 (left) or 1 (right).
        mode, z_tol_px: see :func:`splat`.
    Returns:
        uint8 ``(H, W, 3)``; where the source had no pixel (disocclusions, out of frame) the
        colour comes from the background along the row.
    """
    colour, disp_t = splat(image, disp_src_px, shift, mode, z_tol_px)
    filled = fill_from_background(colour, disp_t, fallback=image.astype(np.float32))
    return np.clip(np.rint(filled), 0, 255).astype(np.uint8)


def sgm_disparities(left: np.ndarray, right: np.ndarray, max_disp: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Left and right disparity (px, float32 ``(H, W)``) by SGM, holes filled along the row.

    The right disparity swaps the roles by flipping the pair horizontally: in mirrored
    coordinates the right image is a "left" image whose pixel ``x'`` matches the mirrored left
    image at ``x' - d``, the docs/DESIGN.md convention. Rows SGM rejected entirely become 0.
    """
    disp_l = sgm(left, right, max_disp)
    flip_r = np.ascontiguousarray(right[:, ::-1])
    flip_l = np.ascontiguousarray(left[:, ::-1])
    disp_r = np.ascontiguousarray(sgm(flip_r, flip_l, max_disp)[:, ::-1])
    return (np.nan_to_num(fill_holes_rowwise(disp_l), nan=0.0).astype(np.float32),
            np.nan_to_num(fill_holes_rowwise(disp_r), nan=0.0).astype(np.float32))


def opencv_sgbm(left: np.ndarray, right: np.ndarray, max_disp: int, block: int = 5) -> np.ndarray:
    """OpenCV StereoSGBM (HH mode, 8 paths), as in ``benchmarks/sgm_vs_opencv.py``.

    left, right: uint8 ``(H, W, 3)``. Returns float32 ``(H, W)`` px, NaN where it rejects
    (including its leftmost ``numDisparities`` columns).
    """
    num_disp = int(np.ceil(max_disp / 16) * 16)
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disp, blockSize=block,
        P1=8 * 3 * block**2, P2=32 * 3 * block**2, disp12MaxDiff=1, uniquenessRatio=10,
        speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_HH,
    )
    raw = matcher.compute(left, right).astype(np.float32) / 16.0
    return np.where(raw >= 0, raw, np.nan).astype(np.float32)
