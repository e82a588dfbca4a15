"""Self-supervised stereo losses: SSIM, photometric error, per-pixel minimum over views, smoothness.

Follows Monodepth2 (Godard et al., ICCV 2019; ``layers.py`` SSIM / smoothness, ``trainer.py``
minimum reprojection and auto-masking) with the DMS paper's loss (ICCV 2025): the
per-pixel minimum of the photometric error over every view used, each warped to the left by
``warp_by_disparity`` at its baseline position s (r = 1, ll = -1, rr = 2, c = 0.5, 1/3, 2/3, …).

Batch conventions: images ``[B, C, H, W]`` float (any range, typically [0, 1]); disparity
``[B, 1, H, W]`` in pixels of the image it is applied to.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F

from dms_ray.depth.geometry import SSIM_C1, SSIM_C2
from dms_ray.depth.warped_error import (
    CompiledWarpedPhotometricError,
    LossInputError,
    WarpedPhotometricError,
    at_least_fp32,
    check_image,
    gather_padded,
    padded_stats,
    pe_forward,
    sample_coords,
    stack_views,
    use_compiled,
)


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel, per-channel SSIM index on a 3×3 window (Monodepth2 style).

    Local means / variances / covariance by 3×3 average pooling after reflection padding,
    ``C1 = 0.01²``, ``C2 = 0.03²`` (constants for images in [0, 1]).

    Args:
        x, y: ``[B, C, H, W]``, same shape.
    Returns:
        ``[B, C, H, W]`` the SSIM **index** in [-1, 1] (1 = identical), float32 for half inputs.
        Monodepth2's ``SSIM`` layer returns the dissimilarity ``clamp((1 - SSIM) / 2, 0, 1)``
        instead, which equals ``(1 - ssim(x, y)) / 2`` here.
    """
    check_image(x, "x", "ssim")
    if x.shape != y.shape:
        raise LossInputError(f"ssim: shapes differ: {tuple(x.shape)} vs {tuple(y.shape)}")
    x, y = at_least_fp32(x), at_least_fp32(y)
    xp = F.pad(x, (1, 1, 1, 1), mode="reflect")
    yp = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(xp, 3, 1)  # [B, C, H, W]
    mu_y = F.avg_pool2d(yp, 3, 1)
    sigma_x = F.avg_pool2d(xp * xp, 3, 1) - mu_x * mu_x
    sigma_y = F.avg_pool2d(yp * yp, 3, 1) - mu_y * mu_y
    sigma_xy = F.avg_pool2d(xp * yp, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return (num / den).clamp(-1.0, 1.0)


def photometric_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """DMS / Monodepth2 photometric error ``α/2·(1 − SSIM) + (1 − α)·|pred − target|``.

    ``α/2·(1 − SSIM)`` is Monodepth2's ``α·(1 − SSIM)/2``. Both terms are averaged over channels.

    Args:
        pred, target: ``[B, C, H, W]``.
    Returns:
        ``[B, 1, H, W]`` per-pixel error (0 for identical images).
    """
    check_image(pred, "pred", "photometric_error")
    if pred.shape != target.shape:
        raise LossInputError(
            f"photometric_error: shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}"
        )
    if not 0.0 <= alpha <= 1.0:
        raise LossInputError(f"photometric_error: alpha must be in [0, 1], got {alpha}")
    pred, target = at_least_fp32(pred), at_least_fp32(target)
    l1 = (pred - target).abs().mean(1, keepdim=True)  # [B, 1, H, W]
    dssim = (1.0 - ssim(pred, target)).mean(1, keepdim=True)  # [B, 1, H, W]
    return alpha / 2.0 * dssim + (1.0 - alpha) * l1


# Added to the error of an out-of-frame sample only to rank the views: an in-frame view always wins.
_OUT_OF_FRAME_RANK = 1e4
# Largest stacked (maps x views x batch x channels x pixels) tensor of one pass; more disparity maps
# than fit are processed in chunks (bounds the SSIM intermediates kept for backward).
_MAX_STACK_ELEMENTS = 2**24


def min_reprojection_losses(
    left: torch.Tensor,
    views: Mapping[float, torch.Tensor],
    disps: Sequence[torch.Tensor],
    automask: bool = False,
    alpha: float = 0.85,
    kernel: str = "auto",
) -> tuple[torch.Tensor, dict[str, torch.Tensor | list[float]]]:
    """:func:`min_reprojection_loss` for several disparity maps at once: ``[N]`` losses.

    Every view is warped by every map in one ``gather`` (views and maps stacked along the batch
    dimension, each view at its own position), one SSIM runs over the whole stack (the left
    image's statistics computed once) and the per-pixel minimum is taken over the view
    dimension; the identity errors of auto-masking do not depend on the disparity and are
    computed once. Disparity maps are processed in chunks of at most ``_MAX_STACK_ELEMENTS``.

    Args:
        left, views, automask, alpha: as :func:`min_reprojection_loss`.
        disps: N ``[B, 1, H, W]`` left disparities in pixels (full resolution).
        kernel: ``"auto"`` (the numba kernels of :mod:`dms_ray.depth.photometric_kernels` on a
            CPU when numba is installed and the images need no gradient, else torch),
            ``"numba"`` or ``"torch"``.
    Returns:
        ``[N]`` losses and the extras of :func:`min_reprojection_loss` for ``disps[0]``.
    """
    where = "min_reprojection_loss"
    stacked, pos, positions = stack_views(left, views, where)
    v, b, c, h, w = stacked.shape
    if not disps:
        raise LossInputError(f"{where}: no disparity maps")
    for d in disps:
        if d.shape != (b, 1, h, w):
            raise LossInputError(f"{where}: disp must be {(b, 1, h, w)}, got {tuple(d.shape)}")
    target = left.to(stacked.dtype)
    stats = padded_stats(target)
    rows_padded = F.pad(stacked.view(v * b, c, h, w), (0, 0, 1, 1), mode="reflect")
    rows_padded = rows_padded.view(v, b, c, h + 2, w)
    identity = None
    if automask:
        with torch.no_grad():
            unwarped = F.pad(stacked.view(v * b, c, h, w), (1, 1, 1, 1), mode="reflect")
            identity = pe_forward(unwarped.view(v, b, c, h + 2, w + 2), stats, alpha)[0]
            identity = identity.amin(0)  # [B, 1, H, W]
    fused = not (torch.is_grad_enabled() and (left.requires_grad or stacked.requires_grad))
    compiled = use_compiled(kernel, stacked) and fused
    per_map = v * b * c * (h + 2) * (w + 2)
    chunk = max(1, _MAX_STACK_ELEMENTS // per_map)
    losses, first = [], {}
    for start in range(0, len(disps), chunk):
        group = torch.stack([d.to(stacked.dtype) for d in disps[start : start + chunk]])
        xs_p, in_frame = sample_coords(pos, group, w)
        if compiled:
            err = CompiledWarpedPhotometricError.apply(xs_p, rows_padded, stats, alpha)
        else:
            frac, v0, dv = gather_padded(rows_padded, xs_p)
            if fused:  # [n, V, B, 1, H, W]
                err = WarpedPhotometricError.apply(frac, v0, dv, stats, alpha)
            else:  # images that need a gradient themselves: plain autograd through the same steps
                err = pe_forward(v0 + frac * dv, stats, alpha)[0]
        rank = err.detach() + _OUT_OF_FRAME_RANK * (~in_frame).to(err.dtype)
        best, argmin = rank.min(1, keepdim=True)  # [n, 1, B, 1, H, W] (argmin(1) is slow on CPU)
        min_error = err.gather(1, argmin)[:, 0]  # [n, B, 1, H, W]
        if identity is not None:
            mask = min_error.detach() < identity
            loss = (min_error * mask).sum((1, 2, 3, 4)) / mask.sum((1, 2, 3, 4)).clamp(min=1)
        else:
            mask = torch.ones_like(min_error[:1], dtype=torch.bool)
            loss = min_error.mean((1, 2, 3, 4))
        losses.append(loss)
        if start == 0:
            first = {"min_error": min_error[0], "argmin": argmin[0, 0],
                     "positions": positions,
                     "in_frame_any": best[0, 0] < _OUT_OF_FRAME_RANK, "mask": mask[0]}
    return torch.cat(losses), first


def min_reprojection_loss(
    left: torch.Tensor,
    views: Mapping[float, torch.Tensor],
    disp: torch.Tensor,
    automask: bool = False,
    alpha: float = 0.85,
    kernel: str = "auto",
) -> tuple[torch.Tensor, dict[str, torch.Tensor | list[float]]]:
    """Per-pixel minimum photometric error over the views warped to the left (the DMS loss).

    Each view ``I_s`` (keyed by its baseline position s, any real s) is warped as
    ``warp_by_disparity(I_s, disp, s)`` and compared with ``left`` by :func:`photometric_error`;
    the loss at a pixel is the minimum over views (DMS, Sec. 3.3). All views go through one
    stacked warp and one SSIM (:func:`min_reprojection_losses`).

    Out-of-frame samples: a view whose sample ``x - s·d`` falls outside ``[0, W-1]`` only wins a
    pixel when no view is in frame there (it is ranked after every in-frame view). Where no view
    is in frame the minimum is taken over the border-padded samples, which is Monodepth2's
    behaviour, so a single-view loss ``{1.0: right}`` equals Monodepth2's stereo loss. (Masking
    such pixels out instead would let the network escape the loss by predicting disparities that
    push every sample out of frame.)

    Auto-masking (Monodepth2, ``trainer.py``): the identity error
    ``min_s pe(I_s, left)`` of the *unwarped* views is computed; pixels whose best warped error is
    not lower than it (static scenes, textureless regions, objects moving with the camera) are
    excluded. Ties count as masked. The loss is then the mean over the kept pixels (Monodepth2
    averages the min over warped and identity errors over every pixel; the gradients differ only
    by the normalisation).

    Args:
        left: ``[B, C, H, W]`` reference (left) image.
        views: ``{position s: [B, C, H, W]}``, at least one view.
        disp: ``[B, 1, H, W]`` left disparity in pixels.
        automask: apply identity auto-masking.
        alpha: SSIM weight of :func:`photometric_error`.
        kernel: ``"auto"``, ``"numba"`` or ``"torch"`` (as :func:`min_reprojection_losses`).
    Returns:
        loss: scalar.
        extras: ``min_error`` ``[B, 1, H, W]`` (per-pixel minimum error), ``argmin`` ``[B, 1, H, W]``
        long (index into ``positions``), ``positions`` list of floats (order of ``views``),
        ``in_frame_any`` ``[B, 1, H, W]`` bool, ``mask`` ``[B, 1, H, W]`` bool (pixels in the loss).
    """
    losses, extras = min_reprojection_losses(left, views, [disp], automask, alpha, kernel)
    return losses[0], extras


def smoothness_loss(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware first-order smoothness on mean-normalised disparity (Monodepth2).

    ``mean(|∂x d*| e^{-|∂x I|}) + mean(|∂y d*| e^{-|∂y I|})`` with ``d* = d / mean(d)`` per image
    (which makes the term invariant to the disparity's scale) and image gradients averaged over
    channels.

    Args:
        disp: ``[B, 1, H, W]``.
        image: ``[B, C, H, W]`` at the same resolution.
    Returns:
        scalar.
    """
    check_image(image, "image", "smoothness_loss")
    if disp.shape != (image.shape[0], 1, *image.shape[-2:]):
        raise LossInputError(
            f"smoothness_loss: disp {tuple(disp.shape)} does not match image {tuple(image.shape)}"
        )
    d = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    dx = (d[..., :, 1:] - d[..., :, :-1]).abs()  # [B, 1, H, W-1]
    dy = (d[..., 1:, :] - d[..., :-1, :]).abs()  # [B, 1, H-1, W]
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def scale_weights(num_scales: int, base: float = 0.5) -> list[float]:
    """Weights ``base**i`` for scales ``i = 0 … num_scales-1`` (full resolution first)."""
    if num_scales < 1:
        raise LossInputError(f"scale_weights: num_scales must be >= 1, got {num_scales}")
    return [base**i for i in range(num_scales)]


def upsample_disparity(disp: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear upsampling of ``[B, 1, h, w]`` disparity to ``size = (H, W)``, values × ``W / w``.

    Disparity in pixels of the coarse image becomes disparity in pixels of the full image.
    """
    if disp.ndim != 4 or disp.shape[1] != 1:
        raise LossInputError(f"upsample_disparity: disp must be [B, 1, h, w], got {tuple(disp.shape)}")
    if tuple(disp.shape[-2:]) == tuple(size):
        return disp
    scale = size[1] / disp.shape[-1]
    return F.interpolate(disp, size=size, mode="bilinear", align_corners=False) * scale


def multiscale_loss(
    left: torch.Tensor,
    views: Mapping[float, torch.Tensor],
    disps: Sequence[torch.Tensor],
    weights: Sequence[float] | None = None,
    smoothness_weight: float = 1e-3,
    automask: bool = False,
    alpha: float = 0.85,
    disp_in_scale_px: bool = True,
    scale_weighting: str = "equal",
    iterates: Sequence[tuple[torch.Tensor, float]] = (),
    kernel: str = "auto",
) -> tuple[torch.Tensor, dict[str, torch.Tensor | list[float]]]:
    """Weighted sum over scales of the minimum reprojection loss plus smoothness (Monodepth2 style).

    Each scale's disparity is upsampled to full resolution before warping the full-resolution
    views (Monodepth2's "multi-scale estimation"); its smoothness term is computed at the
    scale's own resolution against the left image resized there, weighted by
    ``smoothness_weight / 2**i`` as in Monodepth2. Scale ``i``'s term (photometric + smoothness)
    is weighted by ``weights[i]``; without ``weights``, ``scale_weighting`` picks them:
    ``"equal"`` (default): ``1 / num_scales`` each, the mean over scales as in Monodepth2;
    ``"halving"``: ``0.5**i`` (full resolution 1, then 0.5, 0.25, ...; the default before).

    Args:
        left: ``[B, C, H, W]``; views: ``{s: [B, C, H, W]}``.
        disps: ``[B, 1, h_i, w_i]`` per scale, full resolution (or finest) first.
        weights: explicit per-scale weights (override ``scale_weighting``).
        smoothness_weight: weight of the edge-aware smoothness at scale 0.
        disp_in_scale_px: disparities are in pixels of their own scale (multiplied by ``W / w_i``
            when upsampled); False if every scale already predicts full-resolution pixels.
        scale_weighting: ``"equal"`` or ``"halving"``.
        iterates: ``(disparity [B, 1, H, W] at full resolution, weight)`` pairs whose weighted
            minimum reprojection loss is added (the sequence loss of iterative networks); they
            are warped in the same stacked pass as the scales.
        kernel: as :func:`min_reprojection_losses`.
    Returns:
        loss: scalar. extras: ``photometric`` and ``smoothness`` ``[num_scales]`` (unweighted
        per-scale terms) plus the full-scale extras of :func:`min_reprojection_loss`.
    """
    if not disps:
        raise LossInputError("multiscale_loss: disps is empty")
    if scale_weighting not in ("equal", "halving"):
        raise LossInputError(
            f"multiscale_loss: scale_weighting must be 'equal' or 'halving', got {scale_weighting!r}"
        )
    if weights is None:
        n = len(disps)
        weights = [1.0 / n] * n if scale_weighting == "equal" else scale_weights(n)
    weights = list(weights)
    if len(weights) != len(disps):
        raise LossInputError(
            f"multiscale_loss: {len(weights)} weights for {len(disps)} disparity scales"
        )
    size = (left.shape[-2], left.shape[-1])
    fulls = []
    for disp_i in disps:
        full = upsample_disparity(disp_i, size)  # [B, 1, H, W], full-resolution pixels
        if not disp_in_scale_px:
            full = full * (disp_i.shape[-1] / size[1])  # undo the value rescaling
        fulls.append(full)
    pes, first = min_reprojection_losses(left, views, fulls + [d for d, _ in iterates],
                                         automask=automask, alpha=alpha,
                                         kernel=kernel)  # [scales + iterates]
    total = left.new_zeros(())
    smooth = []
    for i, (disp_i, w_i) in enumerate(zip(disps, weights, strict=True)):
        image_i = left if tuple(disp_i.shape[-2:]) == size else F.interpolate(
            left, size=disp_i.shape[-2:], mode="area")
        sm = smoothness_loss(disp_i, image_i)
        total = total + w_i * (pes[i] + smoothness_weight / 2**i * sm)
        smooth.append(sm.detach())
    for j, (_, g_j) in enumerate(iterates):
        total = total + g_j * pes[len(disps) + j]
    photo = pes[: len(disps)].detach()
    out: dict[str, torch.Tensor | list[float]] = dict(first)
    out["photometric"] = photo
    out["smoothness"] = torch.stack(smooth)
    return total, out
