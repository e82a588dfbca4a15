"""Matching costs of SGM (:mod:`dms_ray.baselines.sgm`), including the DMS multi-view cost.

Census codes and their Hamming distance (SWAR popcount), truncated absolute colour difference, the
per-view cost volumes between ``ref(x)`` and ``view_t(x - t·d)`` at any relative position ``t``
(linear interpolation between the two neighbouring integer offsets), the paper's minimum over
views, the z-buffer visibility of each view given a disparity map, and the mean over the views
that see a pixel. :class:`SGMInputError` is raised here and by :func:`dms_ray.baselines.sgm.sgm`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

_M1 = 0x5555555555555555
_M2 = 0x3333333333333333
_M4 = 0x0F0F0F0F0F0F0F0F


class SGMInputError(ValueError):
    """Images or parameters that SGM cannot use."""


# ----------------------------------------------------------------------------------------------
# 1. Matching costs
# ----------------------------------------------------------------------------------------------


def to_gray(image: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` or ``(H, W)`` uint8 → float32 ``(H, W)`` luminance (Rec. 601 weights)."""
    if image.ndim == 2:
        return image.astype(np.float32)
    return (image[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32))


def census_transform(gray: torch.Tensor, window: tuple[int, int] = (7, 9),
                     compiled: bool = False) -> torch.Tensor:
    """Census codes: bit i = (neighbour i < centre) over an odd ``(h, w)`` window, replicate border.

    Args:
        gray: ``[H, W]`` float.
        window: odd window height and width with ``h·w - 1 <= 63`` (one int64 per pixel).
        compiled: the numba kernel (CPU tensors; the same codes).
    Returns:
        ``[H, W]`` int64 codes (non-negative).
    """
    wh, ww = window
    if wh % 2 == 0 or ww % 2 == 0 or wh * ww - 1 > 63 or wh < 1 or ww < 1:
        raise SGMInputError(f"census window must be odd with h*w - 1 <= 63, got {window}")
    if compiled and gray.device.type == "cpu":
        from dms_ray.baselines.sgm_kernels import census_codes

        return torch.from_numpy(census_codes(gray.numpy(), (wh, ww)))
    h, w = gray.shape
    rh, rw = wh // 2, ww // 2
    padded = torch.nn.functional.pad(gray[None, None], (rw, rw, rh, rh), mode="replicate")[0, 0]
    code = torch.zeros((h, w), dtype=torch.int64, device=gray.device)
    bit = 0
    for dy in range(wh):
        for dx in range(ww):
            if dy == rh and dx == rw:
                continue
            neighbour = padded[dy : dy + h, dx : dx + w]
            code |= (neighbour < gray).to(torch.int64) << bit
            bit += 1
    return code


def popcount64(x: torch.Tensor) -> torch.Tensor:
    """Number of set bits of non-negative int64 values < 2**63 (SWAR, no overflow)."""
    x = x - ((x >> 1) & _M1)
    x = (x & _M2) + ((x >> 2) & _M2)
    x = (x + (x >> 4)) & _M4
    x = x + (x >> 8)
    x = x + (x >> 16)
    x = x + (x >> 32)
    return x & 0x7F


def _pixel_cost(ref: torch.Tensor, other: torch.Tensor, cost: str, ad_cap: float) -> torch.Tensor:
    """Cost between aligned feature maps: census ``[H, w]`` int64 or colour ``[3, H, w]`` float."""
    if cost == "census":
        return popcount64(ref ^ other).to(torch.float32)
    return (ref - other).abs().mean(0).clamp(max=ad_cap)


def _integer_offset_costs(
    ref: torch.Tensor, other: torch.Tensor, offsets: list[int], cost: str, cost_max: float,
    ad_cap: float, compiled: bool = False,
) -> torch.Tensor:
    """``out[i, y, x] = cost(ref(x), other(x - offsets[i]))``, ``cost_max`` where out of frame.

    Args:
        ref, other: census ``[H, W]`` int64 or colour ``[3, H, W]`` float.
        offsets: K integer pixel offsets.
        compiled: census costs by the numba kernel (CPU tensors; the same values).
    Returns:
        ``[K, H, W]`` float32.
    """
    if compiled and cost == "census" and ref.device.type == "cpu":
        from dms_ray.baselines.sgm_kernels import census_offset_costs

        hwk = census_offset_costs(ref.numpy(), other.numpy(), np.asarray(offsets, np.int64),
                                  cost_max)  # [H, W, K]: a [K, H, W] view, no copy
        return torch.from_numpy(hwk).permute(2, 0, 1)
    h, w = ref.shape[-2:]
    out = torch.full((len(offsets), h, w), cost_max, dtype=torch.float32, device=ref.device)
    for i, k in enumerate(offsets):
        if abs(k) >= w:
            continue
        if k >= 0:  # columns x >= k see other(x - k)
            out[i, :, k:] = _pixel_cost(ref[..., k:], other[..., : w - k], cost, ad_cap)
        else:
            out[i, :, : w + k] = _pixel_cost(ref[..., : w + k], other[..., -k:], cost, ad_cap)
    return out


def view_cost_volumes(
    ref: torch.Tensor,
    others: Mapping[float, torch.Tensor],
    num_disp: int,
    cost: str = "census",
    cost_max: float = 63.0,
    ad_cap: float = 255.0,
    compiled: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-view cost between ``ref(x)`` and ``view_t(x - t·d)``, and where that sample is in frame.

    Non-integer ``t·d`` interpolates linearly between the costs at the two neighbouring integer
    offsets (each view's census is computed on its own image, never on an interpolated one).

    Args:
        ref: reference features (census ``[H, W]`` int64, or colour ``[3, H, W]`` float).
        others: ``{relative position t: features}``; ``t = s_view - s_ref``, t != 0.
        num_disp: candidates ``d = 0 … num_disp - 1``.
        cost_max: cost of an out-of-frame sample (the largest possible cost).
        compiled: census costs by the numba kernel (:func:`_integer_offset_costs`).
    Returns:
        ``([V, D, H, W]`` float32 costs, ``[V, D, W]`` bool: ``0 <= x - t·d <= W - 1``), views in
        the order of ``others``.
    """
    if not others:
        raise SGMInputError("matching_cost_volume: no views to match against")
    w = ref.shape[-1]
    disps = torch.arange(num_disp, dtype=torch.float64, device=ref.device)
    x = torch.arange(w, dtype=torch.float64, device=ref.device)
    volumes, in_frame = [], []
    for t, feat in others.items():
        offsets = float(t) * disps  # [D] pixel offsets t·d
        k0 = torch.floor(offsets)
        frac = (offsets - k0).to(torch.float32)  # [D]
        k0 = k0.long()
        if not bool((frac > 0).any()):  # integer t: one distinct offset per candidate, no copy
            c_t = _integer_offset_costs(ref, feat, k0.tolist(), cost, cost_max, ad_cap, compiled)
            volumes.append(c_t)
            u = x.view(1, w) - offsets.view(-1, 1)
            in_frame.append((u >= 0) & (u <= w - 1))
            continue
        # only the integer offsets that some candidate needs (every other one for t = 2, …)
        needed = torch.unique(torch.cat((k0, k0[frac > 0] + 1)))  # sorted [K]
        per_k = _integer_offset_costs(ref, feat, needed.tolist(), cost, cost_max, ad_cap,
                                      compiled)
        i0 = torch.searchsorted(needed, k0)
        c_t = per_k[i0]  # [D, H, W]
        if bool((frac > 0).any()):
            i1 = torch.searchsorted(needed, k0 + 1).clamp(max=len(needed) - 1)
            f = frac.view(-1, 1, 1)
            c_t = c_t * (1 - f) + per_k[i1] * f
        volumes.append(c_t)
        u = x.view(1, w) - offsets.view(-1, 1)  # [D, W] sample position in the view
        in_frame.append((u >= 0) & (u <= w - 1))
    if len(volumes) == 1:  # no copy for the classical two-view case
        return volumes[0][None], in_frame[0][None]
    return torch.stack(volumes), torch.stack(in_frame)


def matching_cost_volume(
    ref: torch.Tensor,
    others: Mapping[float, torch.Tensor],
    num_disp: int,
    cost: str = "census",
    cost_max: float = 63.0,
    ad_cap: float = 255.0,
) -> torch.Tensor:
    """Minimum over views of the cost between ``ref(x)`` and ``view_t(x - t·d)`` (the paper's cost).

    Args: as :func:`view_cost_volumes`.
    Returns:
        ``[D, H, W]`` float32; an out-of-frame sample costs ``cost_max``, so an in-frame view wins.
    """
    volumes, _ = view_cost_volumes(ref, others, num_disp, cost, cost_max, ad_cap)
    return volumes[0] if len(volumes) == 1 else volumes.amin(0)


def visibility_from_disparity(disp: torch.Tensor, t: float, tolerance_px: float = 0.5
                              ) -> torch.Tensor:
    """Which reference pixels the view at relative position ``t`` sees, given reference disparity.

    Z-buffer along each row: reference pixel x lands on view column ``round(x - t·d(x))``; of all
    pixels landing on one column the nearest (largest d) is seen, and so is any within
    ``tolerance_px`` of it (the same surface); a pixel landing outside the frame is not seen.

    Args:
        disp: ``[H, W]`` float disparity of the reference image.
    Returns:
        ``[H, W]`` bool.
    """
    h, w = disp.shape
    x = torch.arange(w, device=disp.device, dtype=disp.dtype).view(1, w)
    u = torch.round(x - float(t) * disp)  # [H, W]
    inside = (u >= 0) & (u <= w - 1)
    col = u.clamp(0, w - 1).long()
    nearest = torch.full((h, w), -float("inf"), dtype=disp.dtype, device=disp.device)
    lands = torch.where(inside, disp, torch.full_like(disp, -float("inf")))
    nearest.scatter_reduce_(1, col, lands, reduce="amax")  # [H, W] per view column
    return inside & (disp >= nearest.gather(1, col) - tolerance_px)


def visible_mean_cost(volumes: torch.Tensor, in_frame: torch.Tensor, visible: torch.Tensor
                      ) -> torch.Tensor:
    """Mean over the views that see a pixel (and sample in frame at d) of their costs.

    Multi-baseline stereo sums the costs of all views (Okutomi & Kanade, TPAMI 1993: a repetitive
    texture's false matches sit at different disparities in different baselines and cancel);
    Kang, Szeliski & Chai (CVPR 2001) drop the views that do not see the pixel. Where no view
    qualifies the minimum over all views is used.

    Args:
        volumes: ``[V, D, H, W]`` per-view costs; in_frame: ``[V, D, W]``; visible: ``[V, H, W]``.
    Returns:
        ``[D, H, W]``.
    """
    use = (in_frame[:, :, None, :] & visible[:, None]).to(volumes.dtype)  # [V, D, H, W]
    count = use.sum(0)  # [D, H, W]
    mean = (volumes * use).sum(0) / count.clamp(min=1)
    return torch.where(count > 0, mean, volumes.amin(0))
