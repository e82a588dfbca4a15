"""CFNet: cascade and fused cost volume with uncertainty-based disparity range refinement.

Reference: Z. Shen, Y. Dai, Z. Rao, "CFNet: Cascade and Fused Cost Volume for Robust Stereo
Matching", CVPR 2021; published code github.com/gallenszl/CFNet. Own implementation of the
published architecture (blocks in :mod:`~dms_ray.depth.backbones.cfnet_parts`).

1. Feature pyramid (Mish activations, pyramid pooling at 1/32, decoder to 1/2) giving
   group-correlation and concatenation features at 1/2 .. 1/32.
2. Fused cost volume: combined volumes (40 groups + 2 x 12 concatenation channels) at 1/8,
   1/16, 1/32 over ``max_disp / s`` candidates, each filtered by 3D convs, fused by a 3D
   hourglass that descends from 1/8 to 1/32 taking the coarser volumes in, then one more 3D
   hourglass; soft-argmin gives ``d_1/8``.
3. Cascade cost volumes: the variance of the 1/8 disparity distribution gives the uncertainty
   ``sigma``; the next stage searches ``[d - (gamma + 1) sigma - beta, d + (gamma + 1) sigma +
   beta]`` (learned ``gamma``, ``beta``; upsampled x2, widened to at least ``N + 1`` px) with
   ``N + 2`` samples (N = 14 at 1/4, 10 at 1/2); a volume of group correlation, concatenation and
   the sample values is regularised by two 3D hourglasses and regressed over the samples. The
   1/2 stage's result is the output (bilinearly upsampled x2).

Outputs: ``disp`` full resolution; ``disp_scales`` ``[disp, d_1/4, d_1/8]`` (px of their own
scale); ``disp_iters`` in training mode the published nine deep-supervision predictions at full
resolution (1/8: two intermediate volumes and the fused one; 1/4 and 1/2: three each), in eval
mode ``[disp]``.

Differences from the published code: disparity samples stay real-valued, evenly spaced from
the range's lower to its upper end, and the right features are interpolated linearly at
``x - d`` (the code rounds the samples to integers, with ``floor`` / ``ceil`` end points, which
leaves ``gamma`` and ``beta`` without gradient and makes the output jump with the range); the
uncertainty ``sigma`` carries no gradient; ranges are clamped to ``max_disp`` at each scale's
resolution (the code clamps to the full-resolution ``max_disp`` at every scale); the 1/2 stage's
intermediate prediction is upsampled with factor 2 (the code multiplies it by 4); the unused
layer of the published code (``combine3``) is not built; the 1/8 regression runs over
``ceil(max_disp / 8)`` candidates of a volume padded to a multiple of 4; outputs are clamped to
``[0, max_disp]`` (straight-through gradient).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dms_ray.depth.backbones.cfnet_parts import (
    FeaturePyramid,
    FusionHourglass,
    Hourglass,
    classifier,
    convbn3d,
    disparity_samples,
    expectation,
    sampled_volume,
    search_range,
    spread,
)
from dms_ray.depth.backbones.common import (
    BackboneError,
    build_volume,
    check_common_args,
    check_pair,
    clamp_disp,
    disp_output,
    group_correlation,
    num_candidates,
    soft_argmin,
)
from dms_ray.depth.backbones.registry import register

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


def _filter(in_ch: int, out_ch: int) -> tuple[nn.Sequential, nn.Sequential]:
    """``dres0`` / ``dres1`` pair: two 3D convs, then a residual pair."""
    return (nn.Sequential(convbn3d(in_ch, out_ch), convbn3d(out_ch, out_ch)),
            nn.Sequential(convbn3d(out_ch, out_ch), convbn3d(out_ch, out_ch, mish=False)))


class CascadeStage(nn.Module):
    """One cascade stage: filter (``dres0/1``) + two hourglasses + classifiers of the samples."""

    def __init__(self, in_ch: int, c: int) -> None:
        super().__init__()
        self.dres0, self.dres1 = _filter(in_ch, c)
        self.hourglass1 = Hourglass(c)
        self.hourglass2 = Hourglass(c)
        self.classif0, self.classif_mid, self.classif1 = classifier(c), classifier(c), \
            classifier(c)

    def forward(self, volume: Tensor, samples: Tensor, extras: bool
                ) -> tuple[list[Tensor], Tensor]:
        """-> predictions ``[final]`` (``[after filter, mid, final]`` with ``extras``), each
        ``[B, 1, h, w]``, and the final distribution over the samples ``[B, N, h, w]``."""
        cost0 = self.dres0(volume)
        cost0 = self.dres1(cost0) + cost0
        out1 = self.hourglass1(cost0)
        out2 = self.hourglass2(out1)
        heads = [(self.classif0, cost0), (self.classif_mid, out1)] if extras else []
        heads.append((self.classif1, out2))
        probs = [torch.softmax(head(x).squeeze(1), 1) for head, x in heads]
        return [expectation(p, samples) for p in probs], probs[-1]


@register("cfnet", tiny={"width": 8, "max_disp": 32, "samples_s3": 6, "samples_s2": 2})
class CFNet(nn.Module):
    """CFNet (Shen et al. 2021); see the module docstring.

    Args:
        max_disp: candidates of the fused volume cover ``[0, max_disp)`` (paper: 192).
        width: base channels (paper: 32); features ``w .. 16w``, 3D volumes ``w`` (1/8, 1/4),
            ``2w`` (1/16, 1/32), ``w / 2`` (1/2); 40 groups and 12 concatenation channels scale
            with ``width / 32``.
        samples_s3, samples_s2: inner disparity samples of the 1/4 and 1/2 stages (14, 10).
    """

    is_stereo = True

    def __init__(self, max_disp: float = 192, width: int = 32, samples_s3: int = 14,
                 samples_s2: int = 10) -> None:
        super().__init__()
        check_common_args("cfnet", max_disp, width, min_width=4)
        if samples_s3 < 2 or samples_s2 < 2 or (samples_s3 + 2) % 4 or (samples_s2 + 2) % 4:
            raise BackboneError(f"cfnet: samples_s3 + 2 and samples_s2 + 2 must be multiples of "
                                f"4 (two stride-2 stages), got {samples_s3}, {samples_s2}")
        self.max_disp = float(max_disp)
        self.width = width
        self.samples_s3, self.samples_s2 = samples_s3, samples_s2
        w = width
        s = w / 32
        self.groups = max(1, round(40 * s))  # 4 channels per group, as published
        gw_ch = {2: 2 * self.groups, 3: 4 * self.groups, 4: 4 * self.groups, 5: 8 * self.groups,
                 6: 8 * self.groups}
        self.concat_ch = max(2, 2 * round(6 * s))
        self.features = FeaturePyramid(w, gw_ch, self.concat_ch)
        n32 = math.ceil(max_disp / 32)
        self.num_disp = {8: 4 * n32, 16: 2 * n32, 32: n32}  # volume candidates per stride
        self.num_regress8 = num_candidates(max_disp, 8)
        vol_ch = self.groups + 2 * self.concat_ch
        self.dres0, self.dres1 = _filter(vol_ch, w)
        self.dres0_5, self.dres1_5 = _filter(vol_ch, 2 * w)
        self.dres0_6, self.dres1_6 = _filter(vol_ch, 2 * w)
        self.fuse = FusionHourglass(w, 2 * w, 2 * w)
        self.dres3 = Hourglass(w)
        self.classif0, self.classif1, self.classif2 = classifier(w), classifier(w), classifier(w)
        self.stage_s3 = CascadeStage(self.groups + 2 * self.concat_ch + 1, w)
        self.stage_s2 = CascadeStage(self.groups // 2 + self.concat_ch + 1, max(2, w // 2))
        self.gamma_s3 = nn.Parameter(torch.zeros(1))
        self.beta_s3 = nn.Parameter(torch.zeros(1))
        self.gamma_s2 = nn.Parameter(torch.zeros(1))
        self.beta_s2 = nn.Parameter(torch.zeros(1))
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1), persistent=False)
        for m in self.modules():  # published initialisation
            if isinstance(m, (nn.Conv2d, nn.Conv3d)):
                n = math.prod(m.kernel_size) * m.out_channels
                nn.init.normal_(m.weight, 0, math.sqrt(2.0 / n))

    def _volume(self, fl: dict, fr: dict, s: int, stride: int) -> Tensor:
        groups = self.groups
        gwc = build_volume(fl[f"gw{s}"], fr[f"gw{s}"], self.num_disp[stride],
                           lambda a, b: group_correlation(a, b, groups))
        cat = build_volume(fl[f"concat{s}"], fr[f"concat{s}"], self.num_disp[stride],
                           lambda a, b: torch.cat([a, b], 1))
        return torch.cat([gwc, cat], 1)

    def _full_res(self, cost: Tensor, size: tuple[int, int]) -> Tensor:
        """A 1/8 classifier output ``[B, 1, D/8, h, w]`` -> full-res soft-argmin (published)."""
        up = F.interpolate(cost, size=(8 * cost.shape[2], *size), mode="trilinear",
                           align_corners=True)
        return soft_argmin(up[:, 0, : math.ceil(self.max_disp)])

    def forward(self, left: Tensor, right: Tensor) -> dict:
        """``left``, ``right`` ``[B, 3, H, W]`` in [0, 1] -> the contract dict."""
        height, width = check_pair(left, right, "cfnet")
        fl = self.features((left - self.mean) / self.std)
        fr = self.features((right - self.mean) / self.std)
        # fused cost volume at 1/8 (with 1/16 and 1/32)
        cost4 = self.dres0(self._volume(fl, fr, 4, 8))
        cost4 = self.dres1(cost4) + cost4
        cost5 = self.dres0_5(self._volume(fl, fr, 5, 16))
        cost5 = self.dres1_5(cost5) + cost5
        cost6 = self.dres0_6(self._volume(fl, fr, 6, 32))
        cost6 = self.dres1_6(cost6) + cost6
        out1 = self.fuse(cost4, cost5, cost6)
        out2 = self.dres3(out1)
        prob8 = torch.softmax(self.classif2(out2).squeeze(1)[:, : self.num_regress8], 1)
        cand8 = torch.arange(prob8.shape[1], device=prob8.device, dtype=prob8.dtype)
        cand8 = cand8.view(1, -1, 1, 1)
        disp8 = expectation(prob8, cand8)  # [B, 1, H/8, W/8], px at 1/8
        # cascade: 1/4 then 1/2
        preds = {}
        centre, sigma = disp8.detach(), spread(prob8, cand8, disp8.detach())
        stages = ((3, 4, self.samples_s3, self.gamma_s3, self.beta_s3, self.stage_s3,
                   self.groups),
                  (2, 2, self.samples_s2, self.gamma_s2, self.beta_s2, self.stage_s2,
                   self.groups // 2))
        for s, stride, count, gamma, beta, stage, groups in stages:
            lo, hi = search_range(centre, sigma, gamma, beta, (height // stride, width // stride),
                                  count + 1, self.max_disp / stride)
            samples = disparity_samples(lo, hi, count)  # [B, N + 2, h, w]
            volume = torch.cat([sampled_volume(fl[f"gw{s}"], fr[f"gw{s}"], samples, groups),
                                sampled_volume(fl[f"concat{s}"], fr[f"concat{s}"], samples,
                                               None),
                                samples.unsqueeze(1)], 1)
            preds[stride], prob = stage(volume, samples, self.training)
            centre = preds[stride][-1].detach()  # its uncertainty sets the next range
            sigma = spread(prob, samples, centre)
        disp = clamp_disp(self._up(preds[2][-1], 2, (height, width)), self.max_disp)
        scales = [disp, clamp_disp(preds[4][-1], self.max_disp / 4),
                  clamp_disp(disp8, self.max_disp / 8)]
        if not self.training:
            return disp_output(disp, scales)
        size = (height, width)
        iters = [self._full_res(self.classif0(cost4), size),
                 self._full_res(self.classif1(out1), size), self._up(disp8, 8, size)]
        iters += [self._up(p, 4, size) for p in preds[4]]
        iters += [self._up(p, 2, size) for p in preds[2][:-1]]
        iters = [clamp_disp(d, self.max_disp) for d in iters] + [disp]
        return disp_output(disp, scales, iters)

    @staticmethod
    def _up(disp: Tensor, factor: int, size: tuple[int, int]) -> Tensor:
        return F.interpolate(disp * factor, size=size, mode="bilinear", align_corners=True)
