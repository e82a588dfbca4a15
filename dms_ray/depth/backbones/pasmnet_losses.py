"""PASMnet's own unsupervised losses, as pure functions.

Reference: L. Wang et al., "Parallax Attention for Unsupervised Stereo Correspondence Learning",
IEEE TPAMI 2020, section 3.4 (published code github.com/The-Learning-And-Vision-Atelier-LAVA/PAM,
``loss.py`` / ``train.py``). Own implementation. The published total is

    L = L_P + 0.1 L_S + (L_PAM_P + L_PAM_S + L_PAM_C)

with the photometric loss ``L_P`` of the full-resolution disparity masked by the valid mask
(``0.15 L1 + 0.85 (1 - SSIM) / 2``, SSIM on an 11x11 Gaussian window),
the edge-aware disparity smoothness ``L_S``, and for the attention maps of the three cascade
stages (weights 0.2, 0.3, 0.5 from coarse to fine) the attention photometric loss
``L_PAM_P`` (each view rebuilt from the other by the attention), the cycle loss ``L_PAM_C``
(``M_r2l M_l2r`` and ``M_l2r M_r2l`` close to the identity on valid pixels) and the attention
smoothness ``L_PAM_S`` (neighbouring rows, and diagonal neighbours along the row).

**With DMS views** (:func:`pasmnet_loss` given ``views``) the per-pixel minimum over the views
*replaces* ``L_P`` (it is not added to it, which would count the right view twice):
:func:`min_photometric_loss`, each view's per-pixel error in ``L_P``'s own form, the right view
only on its valid-mask pixels as in ``L_P``, the generated views everywhere; with the right
view alone it *is* ``L_P``. The other four terms are unchanged:

    L = L_min + 0.1 L_S + (L_PAM_P + L_PAM_S + L_PAM_C)

Images ``[B, C, H, W]`` (the published code feeds ImageNet-normalised images; [0, 1] images work
as well), disparity ``[B, 1, H, W]`` px, convention of :mod:`dms_ray.depth.geometry` (left pixel
``x`` is seen by the right view at ``x - d``). Attention maps ``[B, h, w, w]`` as produced by
:func:`~dms_ray.depth.backbones.pasmnet_attention.output_module`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from dms_ray.depth.geometry import warp_by_disparity

#: Weights of the 1/16, 1/8, 1/4 attention losses.
SCALE_WEIGHTS = (0.2, 0.3, 0.5)


def _l1(a: Tensor, b: Tensor) -> Tensor:
    return (a - b).abs().mean()


def gaussian_ssim(x: Tensor, y: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Per-pixel SSIM index with an 11x11 Gaussian window (zero padding), ``[B, C, H, W]``."""
    c = x.shape[1]
    g = torch.tensor([math.exp(-((i - window // 2) ** 2) / (2 * sigma ** 2))
                      for i in range(window)], dtype=x.dtype, device=x.device)
    g = g / g.sum()
    kernel = (g[:, None] * g[None, :]).expand(c, 1, window, window).contiguous()

    def blur(t: Tensor) -> Tensor:
        return F.conv2d(t, kernel, padding=window // 2, groups=c)

    mu_x, mu_y = blur(x), blur(y)
    sxx = blur(x * x) - mu_x ** 2
    syy = blur(y * y) - mu_y ** 2
    sxy = blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    return ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1)
                                                        * (sxx + syy + c2))


def photometric_loss(left: Tensor, right: Tensor, disp: Tensor, valid_mask: Tensor | None = None,
                     mask: Tensor | None = None) -> Tensor:
    """``L_P``: the right view warped by ``disp`` against the left,
    ``0.15 L1 + 0.85 (1 - SSIM) / 2`` on the pixels of ``valid_mask`` (and ``mask``)."""
    warped, _ = warp_by_disparity(right, disp, 1.0)
    valid = torch.ones_like(disp) if valid_mask is None else valid_mask
    if mask is not None:
        valid = valid * mask
    return (0.15 * _l1(warped * valid, left * valid)
            + 0.85 * (valid * (1 - gaussian_ssim(left, warped)) / 2).mean())


def photometric_error(left: Tensor, view: Tensor, disp: Tensor, position: float = 1.0) -> Tensor:
    """``L_P``'s per-pixel error of ``view`` (at baseline ``position``) warped to the left:
    ``0.15 |I - I_l| + 0.85 (1 - SSIM) / 2``, each averaged over the channels, ``[B, 1, H, W]``."""
    warped, _ = warp_by_disparity(view, disp, position)
    l1 = (warped - left).abs().mean(1, keepdim=True)
    dssim = ((1 - gaussian_ssim(left, warped)) / 2).mean(1, keepdim=True)
    return 0.15 * l1 + 0.85 * dssim


def min_photometric_loss(left: Tensor, views: Mapping[float, Tensor], disp: Tensor,
                         valid_mask: Tensor | None = None, mask: Tensor | None = None) -> Tensor:
    """The DMS per-pixel minimum in ``L_P``'s form, ``views`` ``{position: [B, C, H, W]}``
    (``1.0`` the real right view). The right view competes only on the pixels of
    ``valid_mask`` (PASMnet's visibility of the left pixels in the right view, as ``L_P``);
    the other views on every pixel; a pixel no view covers costs 0; the mean is over all
    pixels (and ``mask``), as ``L_P``'s. With ``{1.0: right}`` alone this equals
    :func:`photometric_loss`."""
    if not views:
        raise ValueError("min_photometric_loss: no views")
    errors = []
    for s, img in sorted(views.items()):
        err = photometric_error(left, img, disp, float(s))  # [B, 1, H, W]
        if float(s) == 1.0 and valid_mask is not None:
            err = torch.where(valid_mask > 0.5, err, torch.full_like(err, math.inf))
        errors.append(err)
    best = torch.stack(errors).amin(0)  # [B, 1, H, W]
    best = torch.where(torch.isfinite(best), best, torch.zeros_like(best))
    if mask is not None:
        best = best * mask
    return best.mean()


def smoothness_loss(disp: Tensor, image: Tensor) -> Tensor:
    """``L_S``: ``|grad d|`` weighted by ``exp(-|grad I|)``, normalised by the weights' sum."""
    wx = torch.exp(-(image[..., :-1] - image[..., 1:]).abs().mean(1, keepdim=True))
    wy = torch.exp(-(image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True))
    dx = (disp[..., :-1] - disp[..., 1:]).abs()
    dy = (disp[..., :-1, :] - disp[..., 1:, :]).abs()
    return ((dx * wx).sum() + (dy * wy).sum()) / (wx.sum() + wy.sum())


def _resize(image: Tensor, size: tuple[int, int]) -> Tensor:
    if tuple(image.shape[-2:]) == size:
        return image
    return F.interpolate(image, size=size, mode="bilinear", align_corners=False)


def _rows(image: Tensor) -> Tensor:
    return image.permute(0, 2, 3, 1)  # [B, h, w, C]


def pam_photometric_loss(left: Tensor, right: Tensor, att: Sequence[tuple[Tensor, Tensor]],
                         valid: Sequence[tuple[Tensor, Tensor]],
                         mask: tuple[Tensor, Tensor] | None = None,
                         weights: Sequence[float] = SCALE_WEIGHTS) -> Tensor:
    """``L_PAM_P``: at each scale, ``M_r2l I_r`` against ``I_l`` and ``M_l2r I_l`` against
    ``I_r`` (images resized to the scale), L1 on the valid pixels of each view."""
    loss = left.new_zeros(())
    for (att_r2l, att_l2r), (v_left, v_right), w in zip(att, valid, weights, strict=True):
        h, width = v_left.shape[-2:]
        if mask is not None:
            factor = left.shape[-2] // h
            v_left = v_left * (F.avg_pool2d(mask[0].float(), factor) > 0).float()
            v_right = v_right * (F.avg_pool2d(mask[1].float(), factor) > 0).float()
        il, ir = _resize(left, (h, width)), _resize(right, (h, width))
        right_to_left = (att_r2l @ _rows(ir)).permute(0, 3, 1, 2)  # [B, C, h, w]
        left_to_right = (att_l2r @ _rows(il)).permute(0, 3, 1, 2)
        loss = loss + w * (_l1(il * v_left, right_to_left * v_left)
                           + _l1(ir * v_right, left_to_right * v_right))
    return loss


def pam_cycle_loss(att_cycle: Sequence[tuple[Tensor, Tensor]],
                   valid: Sequence[tuple[Tensor, Tensor]],
                   weights: Sequence[float] = SCALE_WEIGHTS) -> Tensor:
    """``L_PAM_C``: ``M_l2r2l`` and ``M_r2l2r`` against the identity on the valid rows."""
    loss = att_cycle[0][0].new_zeros(())
    for (lrl, rlr), (v_left, v_right), w in zip(att_cycle, valid, weights, strict=True):
        eye = torch.eye(lrl.shape[-1], dtype=lrl.dtype, device=lrl.device)
        vl, vr = _rows(v_left), _rows(v_right)  # [B, h, w, 1]
        loss = loss + w * (_l1(lrl * vl, eye * vl) + _l1(rlr * vr, eye * vr))
    return loss


def pam_smoothness_loss(att: Sequence[tuple[Tensor, Tensor]],
                        weights: Sequence[float] = SCALE_WEIGHTS) -> Tensor:
    """``L_PAM_S``: attention of neighbouring rows, and of ``(x, x')`` vs ``(x+1, x'+1)``."""
    loss = att[0][0].new_zeros(())
    for pair, w in zip(att, weights, strict=True):
        for m in pair:
            loss = loss + w * (_l1(m[:, :-1], m[:, 1:]) + _l1(m[:, :, :-1, :-1], m[:, :, 1:, 1:]))
    return loss


def pasmnet_loss(out: Mapping, left: Tensor, right: Tensor, smoothness_weight: float = 0.1,
                 mask: tuple[Tensor, Tensor] | None = None,
                 views: Mapping[float, Tensor] | None = None) -> tuple[Tensor, dict[str, float]]:
    """The published total loss of a training-mode PASMnet output ``out`` (needs ``"pam"``).

    ``mask``: optional ``(left, right)`` ``[B, 1, H, W]`` pixels to use (the published code
    passes the ground-truth range mask; ``None`` uses every pixel). ``views``: the DMS views
    ``{position: image}`` with the right view at ``1.0``; with more than the right view, the
    photometric term is :func:`min_photometric_loss` over them instead of ``L_P`` (logged as
    ``photometric`` and ``dms_min``); the attention terms always use the real pair.
    Returns the scalar loss and its terms as floats.
    """
    if "pam" not in out:
        raise ValueError("pasmnet_loss needs the 'pam' attention outputs of a PASMnet in "
                         "training mode")
    pam = out["pam"]
    disp = out["disp"]
    dms = views is not None and len(views) > 1
    if dms:
        if 1.0 not in views:  # type: ignore[operator]
            raise ValueError("pasmnet_loss: views must hold the real right view at 1.0")
        loss_p = min_photometric_loss(left, views, disp, out.get("valid_mask"),  # type: ignore[arg-type]
                                      None if mask is None else mask[0])
    else:
        loss_p = photometric_loss(left, right, disp, out.get("valid_mask"),
                                  None if mask is None else mask[0])
    loss_s = smoothness_loss(disp, left)
    loss_pam_p = pam_photometric_loss(left, right, pam["att"], pam["valid"], mask)
    loss_pam_c = pam_cycle_loss(pam["att_cycle"], pam["valid"])
    loss_pam_s = pam_smoothness_loss(pam["att"])
    total = loss_p + smoothness_weight * loss_s + loss_pam_p + loss_pam_s + loss_pam_c
    logs = {"loss": float(total.detach()), "photometric": float(loss_p.detach()),
            "smoothness": float(loss_s.detach()), "pam_photometric": float(loss_pam_p.detach()),
            "pam_cycle": float(loss_pam_c.detach()), "pam_smoothness": float(loss_pam_s.detach())}
    if dms:
        logs["dms_min"] = logs["photometric"]
    return total, logs
