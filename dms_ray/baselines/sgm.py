"""Semi-Global Matching in vectorised torch, with the DMS multi-view matching cost.

Hirschmüller, "Stereo Processing by Semiglobal Matching and Mutual Information", TPAMI 2008:
a per-pixel matching cost ``C(p, d)`` (here census Hamming distance or truncated absolute
difference), aggregated along 8 (or 4) straight paths with

    L_r(p, d) = C(p, d) + min(L_r(p-r, d), L_r(p-r, d±1) + P1, min_k L_r(p-r, k) + P2)
                - min_k L_r(p-r, k),

summed over paths, winner-take-all with a parabola sub-pixel fit, and a left-right check.

DMS extension (the paper's "SGM + DMS"; no published code): with extra views at baseline
positions s (ll = -1, rr = 2, c = 0.5, …), each view gives a cost between ``left(x)`` and
``view_s(x - s·d)``. Non-integer ``s·d`` interpolates linearly between the costs at the two
neighbouring integer offsets; each view's census is computed on its own image. Two ways to
combine them (``view_cost``):

- ``"min"``, the paper's: the per-pixel **minimum over the views** (an out-of-frame sample costs
  the maximum, so an in-frame view wins). It lets a pixel occluded in the right view match in
  ll, but it is also the *union* of every view's false matches: on a repetitive texture of period
  p the right view has a false minimum at d + p, rr at d + p/2, ll at d - p, c at d + 2p, and the
  minimum keeps them all. Measured on 16 held-out synthetic scenes (64×128, oracle views, no
  check): D1 on non-occluded pixels 13.6 % with the right view alone, 14.4 % with min over
  {r, ll, rr, c} (worse), while D1 on occluded / out-of-frame pixels fell 69.9 → 38.8 / 60.7 → 16.1 %.
- ``"visible_mean"`` (default): a first pass with the minimum gives a disparity map, whose
  z-buffer along each row says which views see each pixel (:func:`visibility_from_disparity`);
  the second pass uses the **mean over the views that see the pixel** and whose sample is in
  frame. That is multi-baseline stereo (Okutomi & Kanade, TPAMI 1993: false matches of different
  baselines sit at different disparities and average out) with visibility-based view selection
  (Kang, Szeliski & Chai, CVPR 2001). Same scenes: D1 noc 3.0 %, occ 39.6 %, oof 6.7 %, all
  16.8 → 5.1 %. One more aggregation per reference image.

Left-right check with views: a pixel is kept when its disparity agrees (within
``lr_threshold_px``) with the disparity computed with **some** view s as the reference (roles
swapped: the left image and the other views enter at positions ``t - s``), read at
``x - s·d``. With only the right view this is the classical check; with extra views a pixel
occluded in the right image but visible in ll survives through ll's own disparity map. Each
reference costs one more SGM pass.

Loops run over the rows and columns of a scan (one small tensor op per step), never over pixels.

The matching costs (census, AD, the per-view volumes, visibility) are in
:mod:`dms_ray.baselines.sgm_cost`; this module aggregates, selects, checks and fills.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import numpy as np
import torch

from dms_ray.baselines.sgm_cost import (
    SGMInputError,
    census_transform,
    to_gray,
    view_cost_volumes,
    visibility_from_disparity,
    visible_mean_cost,
)
from dms_ray.torch_utils import runs_numba

# Default penalties, chosen on the half-resolution Middlebury Motorcycle pair (benchmarks/):
# census P1/P2 from 6/64 to 10/128 change EPE by < 0.05 px; AD (cap 30) is ~0.25 px worse.
DEFAULT_PENALTIES: dict[str, tuple[float, float]] = {"census": (8.0, 96.0), "ad": (4.0, 48.0)}
VIEW_COSTS = ("visible_mean", "min")


# ----------------------------------------------------------------------------------------------
# 2. Path aggregation
# ----------------------------------------------------------------------------------------------


def _path_step(
    c: torch.Tensor, prev: torch.Tensor, p1: float, p2: torch.Tensor | float
) -> torch.Tensor:
    """One SGM recurrence step for a batch of paths. ``c``, ``prev``: ``[P, D, N]``."""
    m = prev.amin(1, keepdim=True)  # [P, 1, N]
    best = torch.minimum(prev, m + p2)
    best[:, 1:] = torch.minimum(best[:, 1:], prev[:, :-1] + p1)
    best[:, :-1] = torch.minimum(best[:, :-1], prev[:, 1:] + p1)
    return c + best - m


def _adaptive_p2(
    gray: torch.Tensor, dy: int, dx: int, p1: float, p2: float, gamma: float | None
) -> torch.Tensor | None:
    """Per-pixel P2 for the path whose predecessor of (y, x) is (y - dy, x - dx): ``[H, W]``.

    ``P2 / (1 + |ΔI| / gamma)``, at least P1 (Hirschmüller 2008 adapts P2 to the
    intensity change along the path; the ``1 +`` keeps it finite).
    """
    if gamma is None:
        return None
    h, w = gray.shape
    padded = torch.nn.functional.pad(gray[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    pred = padded[1 - dy : 1 - dy + h, 1 - dx : 1 - dx + w]
    return (p2 / (1.0 + (gray - pred).abs() / gamma)).clamp(min=p1)


def aggregate_costs(
    volume: torch.Tensor,
    p1: float,
    p2: float,
    paths: int = 8,
    gray: torch.Tensor | None = None,
    p2_gamma: float | None = None,
) -> torch.Tensor:
    """Sum of the path costs ``L_r`` over 4 or 8 directions.

    Args:
        volume: ``[D, H, W]`` matching cost.
        p1, p2: penalties for disparity changes of 1 and of more than 1.
        paths: 4 (horizontal, vertical) or 8 (plus diagonals).
        gray: ``[H, W]`` reference intensity, needed when ``p2_gamma`` is set.
        p2_gamma: intensity scale of the adaptive P2; None = constant P2.
    Returns:
        ``[D, H, W]`` aggregated cost.
    """
    if paths not in (4, 8):
        raise SGMInputError(f"paths must be 4 or 8, got {paths}")
    if p2_gamma is not None and gray is None:
        raise SGMInputError("aggregate_costs: p2_gamma needs the reference gray image")
    d, h, w = volume.shape
    total = torch.zeros_like(volume)

    # 2a. Row scans: top→bottom and bottom→top, straight (and diagonal) paths stepped together.
    # Path (dy, dx): predecessor of (y, x) is (y - dy, x - dx).
    dxs = [0, 1, -1] if paths == 8 else [0]
    row_paths = [(1, dx) for dx in dxs] + [(-1, dx) for dx in dxs]
    n_half = len(dxs)
    n_rp = len(row_paths)
    cols = torch.arange(w, device=volume.device)
    # index into a zero-padded previous row [P, D, W + 2]: column x - dx lives at x - dx + 1
    gather_idx = torch.stack([cols - dx + 1 for _, dx in row_paths]).view(n_rp, 1, w)
    gather_idx = gather_idx.expand(n_rp, d, w)
    p2_rows: torch.Tensor | float = p2
    if p2_gamma is not None:
        p2_rows = torch.stack([_adaptive_p2(gray, dy, dx, p1, p2, p2_gamma) for dy, dx in row_paths])
    prev_pad = torch.zeros((n_rp, d, w + 2), dtype=volume.dtype, device=volume.device)
    for i in range(h):
        j = h - 1 - i
        c = torch.cat((volume[:, i].expand(n_half, d, w), volume[:, j].expand(n_half, d, w)))
        prev = prev_pad.gather(2, gather_idx)  # [P, D, W]; zeros where no predecessor → L = C
        if isinstance(p2_rows, torch.Tensor):
            p2_i = torch.cat((p2_rows[:n_half, i], p2_rows[n_half:, j])).unsqueeze(1)  # [P, 1, W]
        else:
            p2_i = p2_rows
        cur = _path_step(c, prev, p1, p2_i)
        total[:, i] += cur[:n_half].sum(0)
        total[:, j] += cur[n_half:].sum(0)
        prev_pad[:, :, 1:-1] = cur

    # 2b. Column scans: left→right and right→left.
    p2_cols: torch.Tensor | float = p2
    if p2_gamma is not None:
        p2_cols = torch.stack([_adaptive_p2(gray, 0, dx, p1, p2, p2_gamma) for dx in (1, -1)])
    prev = torch.zeros((2, d, h), dtype=volume.dtype, device=volume.device)
    for i in range(w):
        j = w - 1 - i
        c = torch.stack((volume[:, :, i], volume[:, :, j]))  # [2, D, H]
        if isinstance(p2_cols, torch.Tensor):
            p2_i = torch.stack((p2_cols[0, :, i], p2_cols[1, :, j])).unsqueeze(1)  # [2, 1, H]
        else:
            p2_i = p2_cols
        prev = _path_step(c, prev, p1, p2_i) if i else c.clone()
        total[:, :, i] += prev[0]
        total[:, :, j] += prev[1]
    return total


# ----------------------------------------------------------------------------------------------
# 3. Disparity selection
# ----------------------------------------------------------------------------------------------


def winner_take_all(aggregated: torch.Tensor, subpixel: bool = True) -> torch.Tensor:
    """Argmin over disparities with an optional parabola fit through (d-1, d, d+1).

    Args:
        aggregated: ``[D, H, W]``.
    Returns:
        ``[H, W]`` float32 disparity.
    """
    num_disp = aggregated.shape[0]
    best = aggregated.argmin(0, keepdim=True)  # [1, H, W]
    if not subpixel or num_disp < 3:
        return best[0].to(torch.float32)
    lo = (best - 1).clamp(min=0)
    hi = (best + 1).clamp(max=num_disp - 1)
    c_m = aggregated.gather(0, lo)[0]
    c_0 = aggregated.gather(0, best)[0]
    c_p = aggregated.gather(0, hi)[0]
    return _parabola(best[0], c_m, c_0, c_p, num_disp)


def _parabola(best: torch.Tensor, c_m: torch.Tensor, c_0: torch.Tensor, c_p: torch.Tensor,
              num_disp: int) -> torch.Tensor:
    """Sub-pixel disparity from the winner ``best`` and the costs at ``best - 1, best, best + 1``."""
    disp = best.to(torch.float32)
    denom = c_m - 2 * c_0 + c_p
    interior = (best > 0) & (best < num_disp - 1) & (denom > 0)
    offset = torch.where(interior, (c_m - c_p) / (2 * denom.clamp(min=1e-6)), torch.zeros_like(c_0))
    return disp + offset.clamp(-0.5, 0.5)


def _aggregate_and_select(volume: torch.Tensor, p1: float, p2: float, paths: int,
                          gray: torch.Tensor, p2_gamma: float | None, subpixel: bool,
                          compiled: bool) -> torch.Tensor:
    """:func:`aggregate_costs` then :func:`winner_take_all`: ``[D, H, W]`` → ``[H, W]``.

    ``compiled``: the numba kernels of :mod:`dms_ray.baselines.sgm_kernels` on a ``[H, W, D]`` copy
    (the same arithmetic; bit-identical for integer costs and constant penalties).
    """
    if not compiled:
        return winner_take_all(aggregate_costs(volume, p1, p2, paths, gray, p2_gamma), subpixel)
    if paths not in (4, 8):
        raise SGMInputError(f"paths must be 4 or 8, got {paths}")
    from dms_ray.baselines.sgm_kernels import BACKWARD_PATHS, FORWARD_PATHS, aggregate_hwd, winner_hwd

    num_disp, h, w = volume.shape
    if p2_gamma is None:
        p2_paths = np.full((8, h, w), p2, np.float32)
    else:
        p2_paths = torch.stack([_adaptive_p2(gray, dy, dx, p1, p2, p2_gamma)
                                for dy, dx in FORWARD_PATHS + BACKWARD_PATHS]).cpu().numpy()
    hwd = volume.permute(1, 2, 0).contiguous().cpu().numpy()  # [H, W, D]
    best, c_m, c_0, c_p = (torch.from_numpy(a) for a in
                           winner_hwd(aggregate_hwd(hwd, p1, p2_paths, paths)))
    if not subpixel or num_disp < 3:
        return best.to(torch.float32)
    return _parabola(best, c_m, c_0, c_p, num_disp)


def _consistent(disp: torch.Tensor, other: torch.Tensor, s: float, threshold_px: float) -> torch.Tensor:
    """``|d(x) - D_s(round(x - s·d(x)))| <= threshold`` with the sample in frame: ``[H, W]`` bool."""
    w = disp.shape[-1]
    x = torch.arange(w, device=disp.device, dtype=torch.float32).view(1, w)
    xs = torch.round(x - s * disp)
    inside = (xs >= 0) & (xs <= w - 1)
    idx = xs.clamp(0, w - 1).long()
    return inside & ((disp - other.gather(1, idx)).abs() <= threshold_px)


# ----------------------------------------------------------------------------------------------
# 4. The full method
# ----------------------------------------------------------------------------------------------


@contextmanager
def _torch_threads(num_threads: int | None) -> Iterator[None]:
    """Temporarily set torch's intra-op CPU threads (process-wide; restored on exit)."""
    if num_threads is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _check_image(image: np.ndarray, name: str, shape: tuple[int, ...] | None) -> None:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise SGMInputError(f"sgm: {name} must be a uint8 numpy array, got {type(image).__name__}"
                            f" {getattr(image, 'dtype', '')}")
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise SGMInputError(f"sgm: {name} must be (H, W, 3) or (H, W), got {image.shape}")
    if shape is not None and image.shape != shape:
        raise SGMInputError(f"sgm: {name} has shape {image.shape}, left has {shape}")


def _features(image: np.ndarray, cost: str, window: tuple[int, int], device: torch.device,
              compiled: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """(features for the cost, gray [H, W]) of one uint8 image."""
    gray = torch.from_numpy(to_gray(image)).to(device)
    if cost == "census":
        return census_transform(gray, window, compiled), gray
    rgb = image if image.ndim == 3 else image[..., None].repeat(3, axis=2)
    return torch.from_numpy(rgb.astype(np.float32)).permute(2, 0, 1).to(device), gray


def _checked_inputs(left: np.ndarray, right: np.ndarray, max_disp: int,
                    views: Mapping[float, np.ndarray] | None, cost: str, p1: float | None,
                    p2: float | None, view_cost: str
                    ) -> tuple[dict[float, np.ndarray], int, float, float]:
    """:func:`sgm`'s arguments checked: (views, candidates, P1, P2 with the cost's defaults)."""
    _check_image(left, "left", None)
    _check_image(right, "right", left.shape)
    views = dict(views or {})
    for s, image in views.items():
        if not np.isfinite(float(s)) or float(s) in (0.0, 1.0):
            raise SGMInputError(f"sgm: view position must be finite and not 0 or 1, got {s}")
        _check_image(image, f"view at s={s}", left.shape)
    if view_cost not in VIEW_COSTS:
        raise SGMInputError(f"sgm: view_cost must be one of {VIEW_COSTS}, got {view_cost!r}")
    if cost not in DEFAULT_PENALTIES:
        raise SGMInputError(f"sgm: cost must be one of {sorted(DEFAULT_PENALTIES)}, got {cost!r}")
    width = left.shape[1]
    if not 1 <= int(max_disp) < width:
        raise SGMInputError(f"sgm: max_disp must be in [1, W={width}), got {max_disp}")
    default_p1, default_p2 = DEFAULT_PENALTIES[cost]
    p1 = default_p1 if p1 is None else float(p1)
    p2 = default_p2 if p2 is None else float(p2)
    if not 0 <= p1 <= p2:
        raise SGMInputError(f"sgm: need 0 <= p1 <= p2, got p1={p1}, p2={p2}")
    return views, int(max_disp), p1, p2


def _disparity_maps(disparity_from: Callable[[float], torch.Tensor], refs: list[float],
                    compiled: bool) -> dict[float, torch.Tensor]:
    """The disparity map with each of ``refs`` as reference. The passes are independent: the
    compiled kernels release the GIL, so they run on parallel threads."""
    n_workers = min(len(refs), os.cpu_count() or 1) if compiled else 1
    if n_workers > 1:
        with ThreadPoolExecutor(n_workers) as pool:
            return dict(zip(refs, pool.map(disparity_from, refs), strict=True))
    return {s: disparity_from(s) for s in refs}


def sgm(
    left: np.ndarray,
    right: np.ndarray,
    max_disp: int,
    views: Mapping[float, np.ndarray] | None = None,
    cost: str = "census",
    p1: float | None = None,
    p2: float | None = None,
    paths: int = 8,
    lr_check: bool = True,
    lr_threshold_px: float = 1.0,
    subpixel: bool = True,
    census_window: tuple[int, int] = (7, 9),
    p2_gamma: float | None = None,
    ad_cap: float = 30.0,
    device: str | torch.device | None = None,
    num_threads: int | None = 1,
    view_cost: str = "visible_mean",
    kernel: str = "auto",
) -> np.ndarray:
    """Left disparity by SGM, optionally with the DMS minimum-over-views matching cost.

    Args:
        left, right: uint8 ``(H, W, 3)`` (or gray ``(H, W)``); left pixel x matches right x - d.
        max_disp: number of disparity candidates; ``d = 0 … max_disp - 1`` pixels.
        views: extra views ``{position s: image}`` (e.g. ``{-1: ll, 2: rr, 0.5: c}``); s ∉ {0, 1}.
        cost: ``"census"`` (Hamming distance of ``census_window`` codes) or ``"ad"`` (mean absolute
            RGB difference, truncated at ``ad_cap``).
        p1, p2: SGM penalties; defaults per cost in :data:`DEFAULT_PENALTIES`.
        paths: 8 (Hirschmüller) or 4.
        lr_check: reject pixels that fail the (multi-view) left-right check (module docstring).
        lr_threshold_px: largest accepted disagreement.
        subpixel: parabola fit around the winner.
        p2_gamma: adapt P2 to the intensity step along each path (None = constant P2).
        device: torch device (default CPU).
        num_threads: torch CPU threads while SGM runs (restored afterwards; None = leave as is).
            The path scans are ~10 small ops per row/column; on a shared or busy CPU, multi-threaded
            small ops wait for each other (measured on 2 busy cores: 100 s with 2 threads against
            1 s with 1 on the half-resolution Middlebury pair), so the default is 1.
        view_cost: how the views' costs combine when ``views`` are given (module docstring):
            ``"visible_mean"`` (default: a min-over-views pass gives the visibility of each
            view, then the mean over the views that see the pixel) or ``"min"`` (the paper's
            per-pixel minimum, one pass). Without extra views both are the classical cost.
        kernel: ``"auto"`` (the compiled numba kernels on a CPU device when numba is installed,
            else torch), ``"numba"`` or ``"torch"`` (the vectorised torch scans; any device).
            Both give the same disparities (bit-identical for census costs, integer view
            positions and constant P2; the order of float sums may differ otherwise).
    Returns:
        float32 ``(H, W)`` disparity in pixels, NaN where the left-right check rejects.
    """
    # 1. check inputs
    views, num_disp, p1, p2 = _checked_inputs(left, right, max_disp, views, cost, p1, p2, view_cost)
    dev = torch.device(device) if device is not None else torch.device("cpu")
    compiled = _use_kernels(kernel, dev)

    images = {0.0: left, 1.0: right, **{float(s): v for s, v in views.items()}}
    cost_max = float(census_window[0] * census_window[1] - 1) if cost == "census" else ad_cap

    with torch.no_grad(), _torch_threads(num_threads if dev.type == "cpu" else None):
        # 2. features of every image, keyed by baseline position
        feats = {s: _features(im, cost, census_window, dev, compiled) for s, im in images.items()}

        def disparity_from(ref_s: float) -> torch.Tensor:
            """WTA disparity with the image at ``ref_s`` as reference, the others as views."""
            others = {s - ref_s: f for s, (f, _) in feats.items() if s != ref_s}
            ref_feat, ref_gray = feats[ref_s]
            volumes, in_frame = view_cost_volumes(ref_feat, others, num_disp, cost, cost_max,
                                                  ad_cap, compiled)  # [V, D, H, W], [V, D, W]
            volume = volumes[0] if len(others) == 1 else volumes.amin(0)  # [D, H, W]
            disp_min = _aggregate_and_select(volume, p1, p2, paths, ref_gray, p2_gamma, subpixel,
                                             compiled)  # [H, W]
            if view_cost == "min" or len(others) == 1:
                return disp_min
            # second pass: mean over the views that see each pixel under the first estimate
            visible = torch.stack([visibility_from_disparity(disp_min, t) for t in others])
            volume = visible_mean_cost(volumes, in_frame, visible)  # [D, H, W]
            return _aggregate_and_select(volume, p1, p2, paths, ref_gray, p2_gamma, subpixel,
                                         compiled)

        # 3. left disparity: cost over the views (min, or visible mean), aggregation, WTA;
        # 4. the left-right check needs every other view's own disparity map
        refs = [0.0] + (sorted(s for s in images if s != 0.0) if lr_check else [])
        maps = _disparity_maps(disparity_from, refs, compiled)
        disp = maps[0.0]
        if lr_check:
            keep = torch.zeros_like(disp, dtype=torch.bool)
            for s in refs[1:]:
                keep |= _consistent(disp, maps[s], s, lr_threshold_px)
            disp = torch.where(keep, disp, torch.full_like(disp, float("nan")))
    return disp.cpu().numpy().astype(np.float32)


def _use_kernels(kernel: str, device: torch.device) -> bool:
    """Whether ``sgm`` runs the numba kernels (``kernel`` as :func:`sgm` documents)."""
    from dms_ray.baselines.sgm_kernels import HAVE_NUMBA

    return runs_numba(kernel, HAVE_NUMBA and device.type == "cpu", "sgm",
                      "numba and a CPU device", SGMInputError)


def fill_holes_rowwise(disp: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Fill non-finite disparities from the nearest valid pixel along the row, background side.

    Each hole takes the smaller (farther, background) of its nearest valid left and right
    neighbours on the same row, or the only one that exists; rows without any valid pixel stay
    NaN. Works along the last axis of numpy arrays or torch tensors (same type out).
    """
    is_torch = isinstance(disp, torch.Tensor)
    d = disp.detach().cpu().numpy() if is_torch else np.asarray(disp)
    d = d.astype(np.float32 if d.dtype != np.float64 else np.float64, copy=True)
    w = d.shape[-1]
    valid = np.isfinite(d)
    cols = np.broadcast_to(np.arange(w), d.shape)
    left_idx = np.maximum.accumulate(np.where(valid, cols, -1), axis=-1)
    right_idx = np.flip(np.minimum.accumulate(np.flip(np.where(valid, cols, w), -1), axis=-1), -1)
    left_val = np.take_along_axis(d, np.clip(left_idx, 0, w - 1), -1)
    right_val = np.take_along_axis(d, np.clip(right_idx, 0, w - 1), -1)
    left_val = np.where(left_idx >= 0, left_val, np.nan)
    right_val = np.where(right_idx < w, right_val, np.nan)
    filled = np.where(valid, d, np.fmin(left_val, right_val)).astype(d.dtype)
    if is_torch:
        return torch.from_numpy(filled).to(disp.device)
    return filled
