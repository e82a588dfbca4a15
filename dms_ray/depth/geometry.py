"""Disparity geometry on the left image (docs/DESIGN.md, convention **contract**).

Disparity ``d >= 0`` lives on the left image, in pixels of the image it is given at. A left pixel
``(x, y)`` is seen by the view at baseline position ``s`` (left 0, right 1, ll -1, rr 2, c 0.5, …)
at ``(x - s * d, y)``. Pixel centres sit at integer coordinates ``0 … W-1``.

Warping a view to the left is a 1-D linear interpolation along each row, written here with
``gather`` so that the sample position is exactly ``x - s * d`` in pixel units. (The published DMS
code builds a ``grid_sample`` grid whose normalisation is off by a sub-pixel scale; sampling in
pixel units directly avoids the normalise/unnormalise round trip altogether.)
"""

from __future__ import annotations

import torch

# The SSIM stabilisers of Monodepth2's 3x3 SSIM (C1 = (0.01 L)^2, C2 = (0.03 L)^2 with L = 1),
# shared by the torch loss (dms_ray.depth.losses, warped_error) and the numba kernels
# (dms_ray.depth.photometric_kernels), which must agree bit for bit.
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2

Position = float | torch.Tensor


class GeometryError(ValueError):
    """Tensors of the wrong shape or type handed to a geometry function."""


def _check_pair(src: torch.Tensor, disp: torch.Tensor, where: str) -> None:
    if src.ndim != 4:
        raise GeometryError(f"{where}: src must be [B, C, H, W], got shape {tuple(src.shape)}")
    b, _, h, w = src.shape
    if disp.shape != (b, 1, h, w):
        raise GeometryError(
            f"{where}: disp must be [B, 1, H, W] = {(b, 1, h, w)}, got {tuple(disp.shape)}"
        )
    if not (src.is_floating_point() and disp.is_floating_point()):
        raise GeometryError(f"{where}: src and disp must be floating point tensors")


def _position_tensor(position: Position, disp: torch.Tensor, where: str) -> torch.Tensor:
    """Baseline position(s) as a tensor broadcastable to ``disp`` ([B, 1, 1, 1] or scalar)."""
    if isinstance(position, torch.Tensor):
        if position.ndim == 0:
            return position.to(disp)
        if position.shape != (disp.shape[0],):
            raise GeometryError(
                f"{where}: position must be a float or a tensor [B={disp.shape[0]}], "
                f"got shape {tuple(position.shape)}"
            )
        return position.to(disp).view(-1, 1, 1, 1)
    return torch.as_tensor(float(position), dtype=disp.dtype, device=disp.device)


def _coordinate_precision(t: torch.Tensor) -> torch.Tensor:
    """Half-precision tensors promoted to float32: fp16 spacing at x ≈ 1000 is 0.5 px (AMP)."""
    return t.float() if t.dtype in (torch.float16, torch.bfloat16) else t


def sample_x(disp: torch.Tensor, position: Position) -> torch.Tensor:
    """Horizontal sample coordinate ``x - position * d`` in pixels.

    Args:
        disp: ``[B, 1, H, W]`` disparity in pixels.
        position: baseline position s (float, or tensor ``[B]``, one per sample).
    Returns:
        ``[B, 1, H, W]`` sample coordinates (pixel centres at integers).
    """
    disp = _coordinate_precision(disp)
    pos = _position_tensor(position, disp, "sample_x")
    w = disp.shape[-1]
    x = torch.arange(w, dtype=disp.dtype, device=disp.device).view(1, 1, 1, w)
    return x - pos * disp  # [B, 1, H, W]


def warp_by_disparity(
    src: torch.Tensor, disp: torch.Tensor, position: Position
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample the view at ``position`` onto the left image grid: ``Î(x, y) = src(x - s·d(x, y), y)``.

    Linear interpolation along the row between the two neighbouring pixel centres, so an integer
    shift reproduces ``src`` exactly and a linear ramp is reproduced exactly at any sub-pixel shift.
    Samples outside ``[0, W-1]`` take the border value (``grid_sample``'s ``padding_mode="border"``)
    and are reported in ``in_frame``. Differentiable with respect to ``src`` and ``disp``.
    Coordinates and interpolation run in at least float32 (also under AMP); ``warped`` has
    ``src``'s dtype.

    Args:
        src: ``[B, C, H, W]`` the view at baseline position ``position``.
        disp: ``[B, 1, H, W]`` left disparity in pixels (at this resolution).
        position: baseline position s of ``src`` (float, or tensor ``[B]``).
    Returns:
        warped: ``[B, C, H, W]`` the view resampled on the left grid.
        in_frame: ``[B, 1, H, W]`` bool, sample position within ``[0, W-1]``.
    """
    _check_pair(src, disp, "warp_by_disparity")
    b, c, h, w = src.shape
    xs = sample_x(disp, position)  # [B, 1, H, W]
    in_frame = (xs >= 0) & (xs <= w - 1)
    xs_clamped = xs.clamp(0, w - 1)
    x0 = xs_clamped.detach().floor()
    frac = xs_clamped - x0  # [B, 1, H, W], carries the gradient w.r.t. disp
    i0 = x0.long().clamp(0, w - 1)
    i1 = (i0 + 1).clamp(max=w - 1)
    values = _coordinate_precision(src)
    v0 = values.gather(3, i0.expand(b, c, h, w))  # [B, C, H, W]
    v1 = values.gather(3, i1.expand(b, c, h, w))
    warped = v0 + frac.to(values.dtype) * (v1 - v0)
    return warped.to(src.dtype), in_frame


def out_of_frame_mask(disp: torch.Tensor, position: Position = 1.0) -> torch.Tensor:
    """Left pixels whose match in the view at ``position`` falls outside the frame.

    For the right view (s = 1) this is the paper's out-of-frame region ``x - d(x) < 0`` (and, for
    completeness, ``x - d > W - 1``).

    Args:
        disp: ``[B, 1, H, W]`` left disparity in pixels.
    Returns:
        ``[B, 1, H, W]`` bool.
    """
    if disp.ndim != 4 or disp.shape[1] != 1:
        raise GeometryError(f"out_of_frame_mask: disp must be [B, 1, H, W], got {tuple(disp.shape)}")
    xs = sample_x(disp, position)
    return (xs < 0) | (xs > disp.shape[-1] - 1)


def left_right_occlusion(
    disp_left: torch.Tensor, disp_right: torch.Tensor, threshold_px: float = 1.0
) -> torch.Tensor:
    """Left pixels that fail the left-right consistency check (docs/DESIGN.md, Evaluation).

    A left pixel is occluded when ``|d_l(x) - d_r(x - d_l(x))| >= threshold_px``; ``d_r`` is read
    at the nearest pixel. Out-of-frame pixels (``x - d_l < 0``) are not flagged here (see
    :func:`out_of_frame_mask`); pixels where either disparity is NaN are flagged.

    Args:
        disp_left: ``[B, 1, H, W]`` left disparity (pixels).
        disp_right: ``[B, 1, H, W]`` right disparity (pixels), right pixel ``x_r`` seen by the left
            view at ``x_r + d_r``.
    Returns:
        ``[B, 1, H, W]`` bool, True = occluded / inconsistent.
    """
    _check_pair(disp_right, disp_left, "left_right_occlusion")
    w = disp_left.shape[-1]
    xs = sample_x(torch.nan_to_num(disp_left, nan=0.0), 1.0)
    idx = xs.round().clamp(0, w - 1).long()
    d_r = disp_right.gather(3, idx)  # [B, 1, H, W]
    inframe = (xs.round() >= 0) & (xs.round() <= w - 1)
    diff = (disp_left - d_r).abs()
    bad = ~(diff < threshold_px)  # NaN -> bad
    return bad & inframe | (torch.isnan(disp_left))
