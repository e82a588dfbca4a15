"""CFNet's building blocks: the feature pyramid, the fusion hourglass, the uncertainty-based
disparity range, the integer disparity samples and the sampled (4-D) cost volumes.

Reference: Z. Shen, Y. Dai, Z. Rao, "CFNet: Cascade and Fused Cost Volume for Robust Stereo
Matching", CVPR 2021 (sections 3.1-3.3); published code github.com/gallenszl/CFNet
(``models/cfnet.py``, ``models/submodule.py``), followed here operation by operation (the same
order of floating-point operations, so that the integer samples round as there). Own
implementation; module names and nesting are the official ones (checkpoint keys map one to one);
channel counts are the published ones for ``width = 32``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dms_ray.depth.backbones.gwcnet_parts import (
    Mish,
    convbn,
    convbn3d,
    convbn3d_act,
    convbn_act,
    deconvbn3d,
    make_layer,
    mish,
)


class ConvBNMish(nn.Module):
    """Official ``conv2DBatchNormRelu`` (with Mish): ``cbr_unit = Sequential(conv, bn, Mish)``,
    a 1x1 conv without bias."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.cbr_unit = nn.Sequential(nn.Conv2d(ch, ch, 1, bias=False), nn.BatchNorm2d(ch),
                                      Mish())

    def forward(self, x: Tensor) -> Tensor:
        return self.cbr_unit(x)


class PyramidPooling(nn.Module):
    """ICNet-style pyramid pooling (official ``pyramidPooling``, ``fusion_mode="sum"``):
    ``mish((x + sum_i 0.25 up(path_i(avgpool_i(x)))) / 2)``, pooling kernels
    ``(h // s, w // s)`` for ``s`` in ``linspace(2, min(h, w), 4)`` (largest kernel first),
    bilinear upsampling with ``align_corners=False``. A 1-pixel side (a 32-pixel input, where
    the official code fails on a zero kernel) pools with kernel 1 there."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.path_module_list = nn.ModuleList([ConvBNMish(ch) for _ in range(4)])

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[2:]
        kernels = [(max(1, int(h / s)), max(1, int(w / s)))
                   for s in np.linspace(2, min(h, w), 4, dtype=int)]
        total = x
        for path, k in zip(self.path_module_list, kernels[::-1], strict=True):
            out = path(F.avg_pool2d(x, k, stride=k, padding=0))
            total = total + 0.25 * F.interpolate(out, size=(h, w), mode="bilinear",
                                                 align_corners=False)
        return mish(total / 2.0)


def _up(in_ch: int, out_ch: int) -> nn.Sequential:
    """``upconvN``: nearest x2, convbn, Mish (keys ``.1.0``, ``.1.1``)."""
    return nn.Sequential(nn.Upsample(scale_factor=2), convbn(in_ch, out_ch), Mish())


def _head(in_ch: int, mid: int, out_ch: int) -> nn.Sequential:
    """``gwN`` / ``concatN``: convbn, Mish, 1x1 conv (keys ``.0.0``, ``.0.1``, ``.2``)."""
    return nn.Sequential(convbn(in_ch, mid), Mish(), nn.Conv2d(mid, out_ch, 1, bias=False))


class FeatureExtraction(nn.Module):
    """CFNet ``feature_extraction``: one-block residual stages at 1/2 .. 1/32 (``w, 2w, 4w, 6w,
    8w, 16w`` channels; no activation after the residual sums), pyramid pooling at 1/32, a
    decoder back to 1/2, and per scale ``s`` in 2..6 (1/2 .. 1/32) group-correlation features
    ``gw{s}`` and concatenation features ``concat{s}``."""

    def __init__(self, w: int, gw_ch: dict[int, int], concat_ch: int) -> None:
        super().__init__()
        c = {1: w, 2: 2 * w, 3: 4 * w, 4: 6 * w, 5: 8 * w, 6: 16 * w}
        self.firstconv = nn.Sequential(convbn(3, c[1], 3, 2), Mish(), convbn(c[1], c[1]),
                                       Mish(), convbn(c[1], c[1]), Mish())
        for s in range(2, 7):
            self.add_module(f"layer{s}", make_layer(c[s - 1], c[s], 1, 1 if s == 2 else 2, 1,
                                                    "mish"))
        self.pyramid_pooling = PyramidPooling(c[6])
        for s in range(5, 1, -1):
            self.add_module(f"upconv{s + 1}", _up(c[s + 1], c[s]))
            self.add_module(f"iconv{s}", convbn_act(2 * c[s], c[s], "mish"))
        for s in range(2, 7):
            self.add_module(f"gw{s}", _head(c[s], gw_ch[s], gw_ch[s]))
        mid = {2: c[2] // 2, 3: c[3], 4: c[3], 5: c[3], 6: c[3]}
        for s in range(2, 7):
            self.add_module(f"concat{s}", _head(c[s], mid[s],
                                                concat_ch // 2 if s == 2 else concat_ch))

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        x = self.firstconv(x)
        enc = {}
        for s in range(2, 7):
            x = getattr(self, f"layer{s}")(x)
            enc[s] = x
        dec = {6: self.pyramid_pooling(enc[6])}
        for s in range(5, 1, -1):
            up = getattr(self, f"upconv{s + 1}")(dec[s + 1])
            dec[s] = getattr(self, f"iconv{s}")(torch.cat([enc[s], up], 1))
        out = {f"gw{s}": getattr(self, f"gw{s}")(dec[s]) for s in range(2, 7)}
        out.update({f"concat{s}": getattr(self, f"concat{s}")(dec[s]) for s in range(2, 7)})
        return out


class HourglassUp(nn.Module):
    """CFNet ``hourglassup`` (cost-volume fusion): the 1/8 volume goes down to 1/16 and 1/32,
    where the filtered 1/16 and 1/32 volumes are concatenated in (``combine1``, ``combine2``),
    and back up to 1/8. (The official module also builds ``combine3`` and ``redir3``, which its
    forward pass never uses: they are not built here, see ``CFNet.official``.)"""

    def __init__(self, c: int, c16: int, c32: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv3d(c, 2 * c, 3, stride=2, padding=1, bias=False)
        self.conv2 = convbn3d_act(2 * c, 2 * c, "mish")
        self.conv3 = nn.Conv3d(2 * c, 4 * c, 3, stride=2, padding=1, bias=False)
        self.conv4 = convbn3d_act(4 * c, 4 * c, "mish")
        self.conv8 = deconvbn3d(4 * c, 2 * c)
        self.conv9 = deconvbn3d(2 * c, c)
        self.combine1 = convbn3d_act(2 * c + c16, 2 * c, "mish")
        self.combine2 = convbn3d_act(4 * c + c32, 4 * c, "mish")
        self.redir1 = convbn3d(c, c, 1)
        self.redir2 = convbn3d(2 * c, 2 * c, 1)

    def forward(self, x: Tensor, v16: Tensor, v32: Tensor) -> Tensor:
        c2 = self.conv2(self.combine1(torch.cat([self.conv1(x), v16], 1)))
        c4 = self.conv4(self.combine2(torch.cat([self.conv3(c2), v32], 1)))
        c8 = mish(self.conv8(c4) + self.redir2(c2))
        return mish(self.conv9(c8) + self.redir1(x))


def filter_pair(in_ch: int, out_ch: int) -> tuple[nn.Sequential, nn.Sequential]:
    """``dres0`` / ``dres1`` (``confidence0`` / ``confidence1``): two 3D convs with Mish, then
    a pair whose sum with its input gets no activation."""
    return (nn.Sequential(convbn3d(in_ch, out_ch), Mish(), convbn3d(out_ch, out_ch), Mish()),
            nn.Sequential(convbn3d(out_ch, out_ch), Mish(), convbn3d(out_ch, out_ch)))


def search_range(centre: Tensor, sigma: Tensor, gamma: Tensor, beta: Tensor, size: tuple[int, int],
                 min_width: float, max_value: float) -> tuple[Tensor, Tensor]:
    """Uncertainty-based range (CFNet section 3.3; official ``generate_search_range``):
    ``d -/+ ((gamma + 1) sigma + beta)`` at the coarse scale, upsampled x2 (values doubled,
    bilinear, corners aligned) to ``size``, widened symmetrically to at least ``min_width``
    (the sample count + 1) and clamped to ``[0, max_value]`` (``max_disp // stride - 1``)."""
    lo = centre - (gamma + 1) * sigma - beta
    hi = centre + (gamma + 1) * sigma + beta
    hi = F.interpolate(hi * 2, size=size, mode="bilinear", align_corners=True)
    lo = F.interpolate(lo * 2, size=size, mode="bilinear", align_corners=True)
    grow = torch.clamp(min_width - hi + lo, min=0) / 2.0
    return (torch.clamp(lo - grow, min=0, max=max_value),
            torch.clamp(hi + grow, min=0, max=max_value))


def disparity_samples(lo: Tensor, hi: Tensor, count: int) -> Tensor:
    """``count + 2`` integer disparity samples ``[B, count + 2, h, w]`` (float dtype):
    ``floor(lo)``, ``count`` evenly spaced inner samples truncated to integers, ``ceil(hi)``
    (official ``UniformSampler`` + ``generate_disparity_samples``; no gradient flows through
    them, so ``gamma`` and ``beta`` get none, as published)."""
    step = (hi - lo) / (count + 1)
    k = torch.arange(1.0, count + 1, 1, device=lo.device, dtype=lo.dtype).view(count, 1, 1)
    inner = lo + step * k
    return torch.cat([torch.floor(lo), inner, torch.ceil(hi)], 1).long().to(lo.dtype)


def warp_samples(right: Tensor, samples: Tensor) -> Tensor:
    """Right features at ``x - d`` for every sample ``d``: ``[B, C, h, w]``, ``[B, N, h, w]`` ->
    ``[B, C, N, h, w]``; the column index is ``(x - d)`` truncated to an integer (the samples
    are integers), zero where ``x - d`` leaves ``[0, w - 1]`` (official
    ``SpatialTransformer``)."""
    b, c, h, w = right.shape
    n = samples.shape[1]
    x = torch.arange(0.0, w, device=right.device, dtype=samples.dtype).view(1, 1, 1, w)
    pos = x - samples  # [B, N, h, w]
    outside = ((pos < 0) | (pos > w - 1)).to(right.dtype).unsqueeze(1)
    index = pos.clamp(0, w - 1).long().unsqueeze(1).expand(b, c, n, h, w)
    warped = right.unsqueeze(2).expand(b, c, n, h, w).gather(4, index)
    return (1 - outside) * warped


def sampled_volume(left: Tensor, right: Tensor, samples: Tensor, groups: int | None) -> Tensor:
    """4-D cost volume at the samples: group-wise correlation (``groups``) or the concatenation
    ``[f_l, f_r(x - d)]`` (``groups=None``), ``[B, K, N, h, w]``."""
    warped = warp_samples(right, samples)
    n = samples.shape[1]
    expanded = left.unsqueeze(2).expand(-1, -1, n, -1, -1)
    if groups is None:
        return torch.cat([expanded, warped], 1)
    b, c, _, h, w = warped.shape
    return (expanded * warped).view(b, groups, c // groups, n, h, w).mean(2)


def expectation(prob: Tensor, values: Tensor) -> Tensor:
    """``sum_k p_k v_k`` over dim 1 -> ``[B, 1, h, w]``."""
    return torch.sum(prob * values, 1, keepdim=True)


def spread(prob: Tensor, values: Tensor, mean: Tensor) -> Tensor:
    """The uncertainty ``sqrt(sum_k p_k (mean - v_k)^2)`` (official ``disparity_variance`` /
    ``disparity_variance_confidence`` then ``sqrt``), without gradient: it only sets the next
    range, whose integer samples carry none in the published code either."""
    with torch.no_grad():
        return torch.sum(prob * (mean - values) ** 2, 1, keepdim=True).sqrt()
