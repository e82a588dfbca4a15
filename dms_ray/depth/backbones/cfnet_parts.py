"""CFNet's building blocks: Mish layers, the feature pyramid, 3D hourglasses, the uncertainty-based
disparity range and the sampled (4-D) cost volumes.

Reference: Z. Shen, Y. Dai, Z. Rao, "CFNet: Cascade and Fused Cost Volume for Robust Stereo
Matching", CVPR 2021 (sections 3.1-3.3); published code github.com/gallenszl/CFNet. Own
implementation; channel counts are the published ones for ``width = 32``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn


def convbn(in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, mish: bool = True
           ) -> nn.Sequential:
    """2D conv (no bias, same padding) + BN (+ Mish)."""
    layers: list[nn.Module] = [nn.Conv2d(in_ch, out_ch, kernel, stride, kernel // 2, bias=False),
                               nn.BatchNorm2d(out_ch)]
    if mish:
        layers.append(nn.Mish())
    return nn.Sequential(*layers)


def convbn3d(in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, mish: bool = True
             ) -> nn.Sequential:
    """3D conv (no bias, same padding) + BN (+ Mish)."""
    layers: list[nn.Module] = [nn.Conv3d(in_ch, out_ch, kernel, stride, kernel // 2, bias=False),
                               nn.BatchNorm3d(out_ch)]
    if mish:
        layers.append(nn.Mish())
    return nn.Sequential(*layers)


def deconvbn3d(in_ch: int, out_ch: int) -> nn.Sequential:
    """x2 transposed 3D conv + BN (no activation)."""
    return nn.Sequential(nn.ConvTranspose3d(in_ch, out_ch, 3, padding=1, output_padding=1,
                                            stride=2, bias=False), nn.BatchNorm3d(out_ch))


class BasicBlock(nn.Module):
    """PSMNet/CFNet residual block: convbn + Mish, convbn, + (projected) x; no final activation."""

    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = convbn(in_ch, out_ch, 3, stride)
        self.conv2 = convbn(out_ch, out_ch, 3, mish=False)
        self.skip: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.skip = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False),
                                      nn.BatchNorm2d(out_ch))

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(self.conv1(x)) + self.skip(x)


class PyramidPooling(nn.Module):
    """ICNet-style pyramid pooling (sum fusion): ``Mish((x + sum_i 0.25 up(conv_i(pool_i(x))))
    / 2)`` over four pooling sizes ``linspace(2, min(h, w), 4)``."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.paths = nn.ModuleList([convbn(ch, ch, 1) for _ in range(4)])

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[2:]
        sizes = np.linspace(2, min(h, w), 4, dtype=int)[::-1]
        total = x
        for path, size in zip(self.paths, sizes, strict=True):
            k = (max(1, h // int(size)), max(1, w // int(size)))
            out = path(F.avg_pool2d(x, k, stride=k))
            total = total + 0.25 * F.interpolate(out, size=(h, w), mode="bilinear",
                                                 align_corners=False)
        return F.mish(total / 2)


def _head(in_ch: int, mid: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(convbn(in_ch, mid), nn.Conv2d(mid, out_ch, 1, bias=False))


class FeaturePyramid(nn.Module):
    """CFNet feature extraction: residual stages at 1/2 .. 1/32 (``w, 2w, 4w, 6w, 8w, 16w``),
    pyramid pooling at 1/32, a decoder back to 1/2, and per scale ``s`` in 2..6 (1/2 .. 1/32)
    group-correlation features ``gw{s}`` and concatenation features ``concat{s}``."""

    def __init__(self, w: int, gw_ch: dict[int, int], concat_ch: int) -> None:
        super().__init__()
        c = {1: w, 2: 2 * w, 3: 4 * w, 4: 6 * w, 5: 8 * w, 6: 16 * w}
        self.firstconv = nn.Sequential(convbn(3, c[1], 3, 2), convbn(c[1], c[1]),
                                       convbn(c[1], c[1]))
        self.layers = nn.ModuleList([BasicBlock(c[s - 1], c[s], 1 if s == 2 else 2)
                                     for s in range(2, 7)])
        self.pool = PyramidPooling(c[6])
        self.upconv = nn.ModuleDict({str(s): convbn(c[s + 1], c[s])
                                     for s in range(2, 6)})
        self.iconv = nn.ModuleDict({str(s): convbn(2 * c[s], c[s]) for s in range(2, 6)})
        self.gw = nn.ModuleDict({str(s): _head(c[s], gw_ch[s], gw_ch[s]) for s in range(2, 7)})
        mid = {2: c[2] // 2, 3: c[3], 4: c[3], 5: c[3], 6: c[3]}
        cat = {s: concat_ch // 2 if s == 2 else concat_ch for s in range(2, 7)}
        self.concat = nn.ModuleDict({str(s): _head(c[s], mid[s], cat[s]) for s in range(2, 7)})

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        x = self.firstconv(x)
        enc = {}
        for s, layer in zip(range(2, 7), self.layers, strict=True):
            x = layer(x)
            enc[s] = x
        dec = {6: self.pool(enc[6])}
        for s in range(5, 1, -1):
            up = self.upconv[str(s)](F.interpolate(dec[s + 1], scale_factor=2, mode="nearest"))
            dec[s] = self.iconv[str(s)](torch.cat([enc[s], up], 1))
        out = {f"gw{s}": self.gw[str(s)](dec[s]) for s in range(2, 7)}
        out.update({f"concat{s}": self.concat[str(s)](dec[s]) for s in range(2, 7)})
        return out


class Hourglass(nn.Module):
    """3D hourglass: two stride-2 stages (2c, 4c), two transposed convs with 1x1x1 skips."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = convbn3d(c, 2 * c, stride=2)
        self.conv2 = convbn3d(2 * c, 2 * c)
        self.conv3 = convbn3d(2 * c, 4 * c, stride=2)
        self.conv4 = convbn3d(4 * c, 4 * c)
        self.conv5 = deconvbn3d(4 * c, 2 * c)
        self.conv6 = deconvbn3d(2 * c, c)
        self.redir1 = convbn3d(c, c, 1, mish=False)
        self.redir2 = convbn3d(2 * c, 2 * c, 1, mish=False)

    def forward(self, x: Tensor) -> Tensor:
        c2 = self.conv2(self.conv1(x))
        c4 = self.conv4(self.conv3(c2))
        c5 = F.mish(self.conv5(c4) + self.redir2(c2))
        return F.mish(self.conv6(c5) + self.redir1(x))


class FusionHourglass(nn.Module):
    """CFNet ``hourglassup`` (cost-volume fusion): the 1/8 volume goes down to 1/16 and 1/32,
    where the (filtered) 1/16 and 1/32 volumes are concatenated in, and back up to 1/8."""

    def __init__(self, c: int, c16: int, c32: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv3d(c, 2 * c, 3, stride=2, padding=1, bias=False)
        self.combine1 = convbn3d(2 * c + c16, 2 * c)
        self.conv2 = convbn3d(2 * c, 2 * c)
        self.conv3 = nn.Conv3d(2 * c, 4 * c, 3, stride=2, padding=1, bias=False)
        self.combine2 = convbn3d(4 * c + c32, 4 * c)
        self.conv4 = convbn3d(4 * c, 4 * c)
        self.conv8 = deconvbn3d(4 * c, 2 * c)
        self.conv9 = deconvbn3d(2 * c, c)
        self.redir1 = convbn3d(c, c, 1, mish=False)
        self.redir2 = convbn3d(2 * c, 2 * c, 1, mish=False)

    def forward(self, x: Tensor, v16: Tensor, v32: Tensor) -> Tensor:
        c2 = self.conv2(self.combine1(torch.cat([self.conv1(x), v16], 1)))
        c4 = self.conv4(self.combine2(torch.cat([self.conv3(c2), v32], 1)))
        c8 = F.mish(self.conv8(c4) + self.redir2(c2))
        return F.mish(self.conv9(c8) + self.redir1(x))


def classifier(c: int) -> nn.Sequential:
    return nn.Sequential(convbn3d(c, c), nn.Conv3d(c, 1, 3, padding=1, bias=False))


def search_range(centre: Tensor, sigma: Tensor, gamma: Tensor, beta: Tensor, size: tuple[int, int],
                 min_width: float, max_value: float) -> tuple[Tensor, Tensor]:
    """Uncertainty-based range (CFNet section 3.3): ``d -/+ ((gamma + 1) sigma + beta)`` at the
    coarse scale, upsampled x2 (values doubled, bilinear, corners aligned) to ``size``, widened
    symmetrically to at least ``min_width`` and clamped to ``[0, max_value]``."""
    lo = centre - (gamma + 1) * sigma - beta
    hi = centre + (gamma + 1) * sigma + beta
    lo = F.interpolate(lo * 2, size=size, mode="bilinear", align_corners=True)
    hi = F.interpolate(hi * 2, size=size, mode="bilinear", align_corners=True)
    grow = (min_width - (hi - lo)).clamp(min=0) / 2
    return (lo - grow).clamp(0, max_value), (hi + grow).clamp(0, max_value)


def disparity_samples(lo: Tensor, hi: Tensor, count: int) -> Tensor:
    """``count + 2`` evenly spaced samples from ``lo`` to ``hi``: ``[B, count + 2, h, w]`` (the
    published code takes ``floor(lo)``, ``count`` inner samples and ``ceil(hi)``, rounded to
    integers; real-valued end points keep the output continuous in the range)."""
    k = torch.arange(count + 2, device=lo.device, dtype=lo.dtype).view(1, -1, 1, 1)
    return lo + (hi - lo) / (count + 1) * k


def warp_samples(right: Tensor, samples: Tensor) -> Tensor:
    """Right features at ``x - d`` for every sample ``d``: ``[B, C, h, w]``, ``[B, N, h, w]`` ->
    ``[B, C, N, h, w]``; linear interpolation along the row, zero outside the image."""
    b, c, h, w = right.shape
    n = samples.shape[1]
    x = torch.arange(w, device=right.device, dtype=samples.dtype).view(1, 1, 1, w)
    pos = x - samples  # [B, N, h, w]
    inside = ((pos >= 0) & (pos <= w - 1)).to(right.dtype).unsqueeze(1)
    pos = pos.clamp(0, w - 1)
    i0 = pos.detach().floor()
    frac = (pos - i0).unsqueeze(1).to(right.dtype)
    i0 = i0.long()
    i1 = (i0 + 1).clamp(max=w - 1)
    src = right.unsqueeze(2).expand(b, c, n, h, w)

    def take(index: Tensor) -> Tensor:
        return src.gather(4, index.unsqueeze(1).expand(b, c, n, h, w))

    v0 = take(i0)
    return (v0 + frac * (take(i1) - v0)) * inside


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
    return (prob * values).sum(1, keepdim=True)


def spread(prob: Tensor, values: Tensor, mean: Tensor) -> Tensor:
    """Standard deviation ``sqrt(sum_k p_k (v_k - mean)^2)`` (the uncertainty), without
    gradient (as in the published code, where it only sets the next range)."""
    with torch.no_grad():
        return ((prob * (values - mean) ** 2).sum(1, keepdim=True) + 1e-6).sqrt()
