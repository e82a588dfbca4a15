"""PASMnet's parallax attention: PAB blocks, the cascade, the output module and the valid mask.

Reference: L. Wang, Y. Guo, Y. Wang, Z. Liang, Z. Lin, J. Yang, W. An, "Parallax Attention for
Unsupervised Stereo Correspondence Learning", IEEE TPAMI 2020 (sections 3.1-3.3); published code
github.com/The-Learning-And-Vision-Atelier-LAVA/PAM. Own implementation.

Conventions: a cost / attention map ``[B, h, w, w']`` holds, for row ``y`` and left pixel ``x``,
the logits / weights of every right pixel ``x'`` (``r2l``), or for right pixel ``x'`` every left
pixel ``x`` (``l2r``, ``[B, h, w', w]``). Admissible disparities ``0 <= x - x' < num_disp``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: Negative slope of PASMnet's leaky ReLUs.
SLOPE = 0.1


def conv_bn(in_ch: int, out_ch: int, kernel: int, stride: int = 1, bias: bool = False,
            act: bool = True) -> nn.Sequential:
    """Conv (same padding) + batch norm (+ leaky ReLU 0.1), PASMnet's basic layer."""
    layers: list[nn.Module] = [nn.Conv2d(in_ch, out_ch, kernel, stride, kernel // 2, bias=bias),
                               nn.BatchNorm2d(out_ch)]
    if act:
        layers.append(nn.LeakyReLU(SLOPE, inplace=True))
    return nn.Sequential(*layers)


class ParallaxAttentionBlock(nn.Module):
    """PAB (section 3.2): a shared two-layer head per view (residual output), 1x1 conv + BN query
    and key, and row-wise costs ``Q_l K_r^T / C`` (r2l) and ``Q_r K_l^T / C`` (l2r) added to the
    incoming costs."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.head = nn.Sequential(conv_bn(ch, ch, 3, bias=True), conv_bn(ch, ch, 3, bias=True))
        self.query = conv_bn(ch, ch, 1, bias=True, act=False)
        self.key = conv_bn(ch, ch, 1, bias=True, act=False)

    def forward(self, x_left: Tensor, x_right: Tensor, cost: tuple[Tensor, Tensor]
                ) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor]]:
        fl, fr = self.head(x_left), self.head(x_right)  # [B, C, h, w]
        c = fl.shape[1]
        r2l = torch.einsum("bchx,bchv->bhxv", self.query(fl), self.key(fr)) / c  # [B, h, w, w']
        l2r = torch.einsum("bchv,bchx->bhvx", self.query(fr), self.key(fl)) / c  # [B, h, w', w]
        return x_left + fl, x_right + fr, (cost[0] + r2l, cost[1] + l2r)


class CascadedPAM(nn.Module):
    """CAS-PAM (section 3.2): one stage of ``blocks`` PABs at each of 1/16, 1/8, 1/4. Between
    stages the features of the stage are upsampled x2 (bilinear), concatenated with the
    hourglass features of the next scale and squeezed by a 1x1 conv; the costs are upsampled x2
    in ``(h, w, w')`` (trilinear)."""

    def __init__(self, channels: tuple[int, int, int], blocks: int) -> None:
        super().__init__()
        self.stages = nn.ModuleList([nn.ModuleList([ParallaxAttentionBlock(c)
                                                    for _ in range(blocks)])
                                     for c in channels])
        self.bottlenecks = nn.ModuleList([conv_bn(channels[i] + channels[i + 1],
                                                  channels[i + 1], 1, bias=True)
                                          for i in range(len(channels) - 1)])

    def forward(self, feats_left: list[Tensor], feats_right: list[Tensor]
                ) -> list[tuple[Tensor, Tensor]]:
        """Features coarse to fine -> the costs ``(r2l, l2r)`` of every stage, coarse first."""
        costs: list[tuple[Tensor, Tensor]] = []
        fl = fr = None
        for i, blocks in enumerate(self.stages):
            sl, sr = feats_left[i], feats_right[i]
            b, _, h, w = sl.shape
            if i == 0:
                fl, fr = sl, sr
                cost = (sl.new_zeros(b, h, w, w), sl.new_zeros(b, h, w, w))
            else:
                fl = self.bottlenecks[i - 1](torch.cat([_up2(fl), sl], 1))
                fr = self.bottlenecks[i - 1](torch.cat([_up2(fr), sr], 1))
                cost = (upsample_cost(costs[-1][0], (h, w, w)),
                        upsample_cost(costs[-1][1], (h, w, w)))
            for block in blocks:
                fl, fr, cost = block(fl, fr, cost)
            costs.append(cost)
        return costs


def _up2(x: Tensor) -> Tensor:
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)


def upsample_cost(cost: Tensor, size: tuple[int, int, int]) -> Tensor:
    """Trilinear upsampling of a cost ``[B, h, w, w']`` to ``[B, *size]``."""
    return F.interpolate(cost.unsqueeze(1), size=size, mode="trilinear",
                         align_corners=False).squeeze(1)


def disparity_band_mask(width: int, num_disp: int | None, device: torch.device) -> Tensor:
    """``[w, w']`` bool: ``True`` where ``0 <= x - x' < num_disp`` (left x, right x'); with
    ``num_disp`` ``None`` or ``<= 0`` (the published ``max_disp = 0``) only ``x' <= x``."""
    x = torch.arange(width, device=device)
    offset = x[:, None] - x[None, :]  # [w, w'] = x - x'
    if num_disp is None or num_disp <= 0:
        return offset >= 0
    return (offset >= 0) & (offset < num_disp)


def band_softmax(cost: Tensor, band: Tensor) -> Tensor:
    """Softmax over the last axis restricted to ``band`` (zero elsewhere), computed as the
    published ``Output`` module does: costs outside the band are set to 0 (``torch.tril``), the
    row maximum is taken over all of them, and the sum is offset by ``1e-8``."""
    cost = torch.where(band, cost, cost.new_zeros(()))
    weights = torch.exp(cost - cost.max(dim=-1, keepdim=True).values)
    weights = torch.where(band, weights, weights.new_zeros(()))
    return weights / (weights.sum(dim=-1, keepdim=True) + 1e-8)


def attention_disparity(attention_r2l: Tensor) -> Tensor:
    """Expected disparity ``x - sum_x' M(x, x') x'``: ``[B, h, w, w']`` -> ``[B, 1, h, w]``."""
    width = attention_r2l.shape[-1]
    x = torch.arange(width, device=attention_r2l.device, dtype=attention_r2l.dtype)
    return (x - (attention_r2l * x).sum(dim=-1)).unsqueeze(1)


#: skimage ``disk(3)``: the 7x7 footprint of the published closing.
_DISK3 = (np.add.outer(np.arange(-3, 4) ** 2, np.arange(-3, 4) ** 2) <= 9).astype(np.uint8)


def _remove_small(mask: np.ndarray, min_size: int) -> np.ndarray:
    """Drop the 8-connected components of ``mask`` (uint8 {0, 1}) with fewer than ``min_size``
    pixels (skimage ``remove_small_objects(mask, min_size, connectivity=2)``)."""
    import cv2  # OpenCV (a dependency of the project), imported when first needed

    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_size
    keep[0] = False  # label 0 is the background (mask == 0)
    return keep[labels].astype(np.uint8)


def clean_valid_mask(valid: Tensor) -> Tensor:
    """The published morphology on a ``[B, 1, h, w]`` bool valid mask -> float {0, 1}: on the
    *invalid* pixels, remove components < 20 px, fill holes < 10 px, close with a radius-3 disk
    (per image; the published code labels the whole batch as one 4-D array)."""
    import cv2

    invalid = (~valid).detach().to("cpu", torch.uint8).numpy()
    out = np.empty_like(invalid)
    for i in range(invalid.shape[0]):
        m = _remove_small(invalid[i, 0], 20)
        m = 1 - _remove_small(1 - m, 10)
        out[i, 0] = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _DISK3)
    return torch.from_numpy(1 - out).to(valid.device, torch.float32)


def attention_valid_mask(attention: Tensor, threshold: float = 0.1,
                         morphology: bool = True) -> Tensor:
    """Valid (non-occluded) mask of the view attended *to*: pixel ``x`` of that view is valid
    where the other view's attention mass on it, ``sum_x' M(x', x)``, exceeds ``threshold``.
    ``attention`` ``[B, h, w', w]`` -> ``[B, 1, h, w]`` float {0, 1} (no gradient)."""
    with torch.no_grad():
        valid = (attention.sum(dim=-2) > threshold).unsqueeze(1)
        return clean_valid_mask(valid) if morphology else valid.float()


#: The published partial-convolution fill divides by ``valid count + 1e-4`` at each step.
FILL_EPS = 1e-4


def fill_invalid(disp: Tensor, valid: Tensor, eps: float = FILL_EPS) -> Tensor:
    """Replace invalid pixels by the nearest valid value on the left in the row (else on the
    right; 0 for a row without valid pixel), divided by ``(1 + eps)`` per pixel of distance:
    the result of the published partial-convolution loops (``regress_disp``: each step divides
    by the valid count ``1`` plus ``1e-4``), vectorised. ``disp``, ``valid`` ``[B, 1, h, w]``."""
    width = disp.shape[-1]
    ok = valid > 0.5
    idx = torch.arange(width, device=disp.device).expand_as(disp)
    before = torch.where(ok, idx, -1).cummax(dim=-1).values  # last valid at or before x
    after = torch.where(ok, idx, width).flip(-1).cummin(dim=-1).values.flip(-1)
    from_left = disp.gather(-1, before.clamp(min=0))
    from_right = disp.gather(-1, after.clamp(max=width - 1))
    base = torch.tensor(1.0, dtype=disp.dtype, device=disp.device) + eps  # as the code rounds
    fill = torch.where(before >= 0, from_left / base ** (idx - before).to(disp.dtype),
                       torch.where(after < width, from_right / base ** (after - idx).to(disp.dtype),
                                   torch.zeros_like(disp)))
    return torch.where(ok, disp, fill)


def output_module(cost: tuple[Tensor, Tensor], num_disp: int | None, with_extras: bool,
                  morphology: bool = True) -> dict:
    """PASMnet output module (section 3.3) at one scale.

    ``cost`` ``(r2l [B, h, w, w'], l2r [B, h, w', w])``; admissible disparities
    ``0 <= x - x' < num_disp`` (``None`` / ``0``: every ``x' <= x``). Returns ``disp``
    ``[B, 1, h, w]`` (px of this scale; invalid pixels filled from their neighbours),
    ``valid_left``; with ``with_extras`` also ``att``
    ``(M_r2l, M_l2r)``, ``att_cycle`` ``(M_r2l M_l2r, M_l2r M_r2l)`` and ``valid``
    ``(valid_left, valid_right)`` for the attention losses.
    """
    cost_r2l, cost_l2r = cost
    band = disparity_band_mask(cost_r2l.shape[-1], num_disp, cost_r2l.device)
    att_r2l = band_softmax(cost_r2l, band)
    att_l2r = band_softmax(cost_l2r, band.T)
    valid_left = attention_valid_mask(att_l2r, morphology=morphology)
    disp = fill_invalid(attention_disparity(att_r2l), valid_left)
    out = {"disp": disp, "valid_left": valid_left}
    if with_extras:
        valid_right = attention_valid_mask(att_r2l, morphology=morphology)
        out["att"] = (att_r2l, att_l2r)
        out["att_cycle"] = (att_r2l @ att_l2r, att_l2r @ att_r2l)
        out["valid"] = (valid_left, valid_right)
    return out
