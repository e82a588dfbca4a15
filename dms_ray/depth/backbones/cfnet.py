"""CFNet: cascade and fused cost volume with uncertainty-based disparity range refinement.

Reference: Z. Shen, Y. Dai, Z. Rao, "CFNet: Cascade and Fused Cost Volume for Robust Stereo
Matching", CVPR 2021; published code github.com/gallenszl/CFNet (``models/cfnet.py``), followed
here (own implementation; blocks in :mod:`~dms_ray.depth.backbones.cfnet_parts` and
:mod:`~dms_ray.depth.backbones.gwcnet_parts`). Mish is ``x * tanh(softplus(x))`` written out,
as published (torch's fused Mish differs by a rounding step, which flips integer samples).

The published forward pass:

0. Input: ImageNet mean / std normalisation of the [0, 1] RGB images (inside the network).
1. Feature pyramid of each view (one call per view): one-block residual stages at 1/2 .. 1/32,
   pyramid pooling at 1/32, a decoder to 1/2; group-correlation features ``gw2 .. gw6`` and
   concatenation features ``concat2 .. concat6``.
2. Fused cost volume: combined volumes (40 groups + 2 x 12 concatenation channels) at 1/8,
   1/16, 1/32 over ``max_disp / 8, / 16, / 32`` planes, each filtered (``dres0_*`` /
   ``dres1_*``, no activation after the residual sum), fused by ``combine1`` (an hourglass
   descending from 1/8 to 1/32 that takes the coarser volumes in), then ``dres3``;
   ``classif2`` and soft-argmin over the ``max_disp / 8`` planes give ``d_1/8``.
3. Cascade (1/4 with 14 + 2 samples, then 1/2 with 10 + 2): the uncertainty ``sigma`` (the
   standard deviation of the previous distribution) sets the range ``d -/+ ((gamma + 1) sigma
   + beta)``, upsampled x2, widened to at least N + 1 px, clamped to ``[0, max_disp // stride -
   1]``; the samples are integers (``floor(lo)``, N truncated inner samples, ``ceil(hi)``); a
   volume of group correlation, concatenation and the sample values at the right features'
   integer columns ``x - d`` is filtered (``confidence0/1``), regularised by two hourglasses
   (``confidence2/3``) and regressed over the samples (``confidence_classif1``). The 1/2
   stage's result, bilinearly upsampled x2 (corners aligned), is the output (unclamped).

Outputs: ``disp`` full resolution; ``disp_scales`` ``[disp, d_1/4, d_1/8]`` (px of their own
scale); ``disp_iters`` in training mode the published nine deep-supervision predictions at full
resolution (1/8: ``classif0`` of the filtered volume and ``classif1`` of the fused one, both
upsampled trilinearly to ``max_disp`` planes, and ``d_1/8`` x 8; 1/4: after the filter, after
the first hourglass, final, x 4; 1/2: the same three, x 2), in eval mode ``[disp]``.

Official checkpoint (``main.py``): ``{"epoch", "model": <nn.DataParallel state dict, module.
prefix>, "optimizer"}``; module names here are the official ones. The official ``combine1``
(``hourglassup``) also builds ``combine3`` (a 3D convbn 192 -> 128 with Mish, 663 808
parameters) and ``redir3`` (a 1x1x1 convbn 128 -> 128, 16 640 parameters), never used in its
forward pass: they are not built here, dropped on load and written as zeros on export
(``CFNet.official``). Parameters of the default build: 22 370 948 (official 23 051 396 =
22 370 948 + 680 448 of those two).

Generalisations (identical for the published ``max_disp`` multiple of 32): the fused volumes
have ``4, 2, 1 x ceil(max_disp / 32)`` planes and the 1/8 regression runs over the first
``ceil(max_disp / 8)`` of them; a 1-pixel side at 1/32 (32-pixel inputs, where the official
pyramid pooling fails) pools with kernel 1. Checked against the official code (gallenszl/CFNet
at 982230d, CPU): bit for bit equal outputs, all nine in training mode and the three in eval
mode, at 64x128 and 96x160.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dms_ray.depth.backbones.cfnet_parts import (
    FeatureExtraction,
    HourglassUp,
    disparity_samples,
    expectation,
    filter_pair,
    sampled_volume,
    search_range,
    spread,
)
from dms_ray.depth.backbones.common import (
    BackboneError,
    build_volume,
    check_common_args,
    check_pair,
    disp_output,
    group_correlation,
    num_candidates,
    soft_argmin,
)
from dms_ray.depth.backbones.gwcnet_parts import Hourglass, classifier, published_init
from dms_ray.depth.backbones.official import OfficialFormat
from dms_ray.depth.backbones.registry import register

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


def _unused(net: nn.Module) -> dict[str, Tensor]:
    """The official ``combine1.combine3`` and ``combine1.redir3`` (built, never used), as
    zeros of their official shapes for the net's width."""
    c = net.width
    out = {}
    for name, conv in (("combine1.combine3.0.0", (4 * c, 6 * c, 3, 3, 3)),
                       ("combine1.redir3.0", (4 * c, 4 * c, 1, 1, 1))):
        bn = name[:-1] + "1"
        out[f"{name}.weight"] = torch.zeros(conv)
        for leaf in ("weight", "bias", "running_mean", "running_var"):
            out[f"{bn}.{leaf}"] = torch.zeros(4 * c)
        out[f"{bn}.num_batches_tracked"] = torch.zeros((), dtype=torch.long)
    return out


@register("cfnet", tiny={"width": 8, "max_disp": 32, "samples_s3": 6, "samples_s2": 2})
class CFNet(nn.Module):
    """CFNet (Shen et al. 2021); see the module docstring.

    Args:
        max_disp: candidates of the fused volume cover ``[0, max_disp)`` (published: 192).
        width: base channels (published: 32); features ``w .. 16w``, 3D volumes ``w`` (1/8,
            1/4), ``2w`` (1/16, 1/32), ``w / 2`` (1/2); 40 groups and 12 concatenation
            channels scale with ``width / 32``.
        samples_s3, samples_s2: inner disparity samples of the 1/4 and 1/2 stages (14, 10).
    """

    is_stereo = True
    official = OfficialFormat("gallenszl/CFNet", wrapper="model", prefix="module.",
                              extras={"epoch": 0, "optimizer": {}}, unused=_unused)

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
        self.num_groups = max(1, round(40 * s))  # 4 channels per group (8 at 1/16, 1/32)
        gw_ch = {2: 2 * self.num_groups, 3: 4 * self.num_groups, 4: 4 * self.num_groups,
                 5: 8 * self.num_groups, 6: 8 * self.num_groups}
        self.concat_channels = max(2, 2 * round(6 * s))
        self.feature_extraction = FeatureExtraction(w, gw_ch, self.concat_channels)
        n32 = math.ceil(max_disp / 32)
        self.num_disp = {8: 4 * n32, 16: 2 * n32, 32: n32}  # volume planes per stride
        self.num_regress8 = num_candidates(max_disp, 8)
        vol_ch = self.num_groups + 2 * self.concat_channels
        self.dres0, self.dres1 = filter_pair(vol_ch, w)
        self.dres0_5, self.dres1_5 = filter_pair(vol_ch, 2 * w)
        self.dres0_6, self.dres1_6 = filter_pair(vol_ch, 2 * w)
        self.combine1 = HourglassUp(w, 2 * w, 2 * w)
        self.dres3 = Hourglass(w, "mish")
        for tag, in_ch, c in (("s3", vol_ch + 1, w),
                              ("s2", self.num_groups // 2 + self.concat_channels + 1,
                               max(2, w // 2))):
            first, second = filter_pair(in_ch, c)
            self.add_module(f"confidence0_{tag}", first)
            self.add_module(f"confidence1_{tag}", second)
            self.add_module(f"confidence2_{tag}", Hourglass(c, "mish"))
            self.add_module(f"confidence3_{tag}", Hourglass(c, "mish"))
            for head in ("0", "1", "mid"):
                self.add_module(f"confidence_classif{head}_{tag}", classifier(c, "mish"))
        self.classif0, self.classif1, self.classif2 = (classifier(w, "mish") for _ in range(3))
        self.gamma_s3 = nn.Parameter(torch.zeros(1))
        self.beta_s3 = nn.Parameter(torch.zeros(1))
        self.gamma_s2 = nn.Parameter(torch.zeros(1))
        self.beta_s2 = nn.Parameter(torch.zeros(1))
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1), persistent=False)
        published_init(self)

    def _volume(self, fl: dict, fr: dict, s: int, stride: int) -> Tensor:
        groups = self.num_groups
        gwc = build_volume(fl[f"gw{s}"], fr[f"gw{s}"], self.num_disp[stride],
                           lambda a, b: group_correlation(a, b, groups))
        cat = build_volume(fl[f"concat{s}"], fr[f"concat{s}"], self.num_disp[stride],
                           lambda a, b: torch.cat([a, b], 1))
        return torch.cat([gwc, cat], 1)

    def _full_res(self, cost: Tensor, size: tuple[int, int]) -> Tensor:
        """A 1/8 classifier output ``[B, 1, D/8, h, w]`` -> full-res soft-argmin (trilinear,
        corners aligned, over ``0 .. max_disp - 1``)."""
        up = F.interpolate(cost, size=(8 * cost.shape[2], *size), mode="trilinear",
                           align_corners=True)
        return soft_argmin(up[:, 0, : math.ceil(self.max_disp)])

    def _stage(self, tag: str, fl: dict, fr: dict, s: int, groups: int, samples: Tensor,
               extras: bool) -> tuple[list[Tensor], Tensor]:
        """One cascade stage on its integer ``samples`` ``[B, N, h, w]`` -> predictions
        ``[final]`` (``[after the filter, mid, final]`` with ``extras``), each ``[B, 1, h, w]``
        px of this scale, and the final distribution over the samples ``[B, N, h, w]``."""
        volume = torch.cat([sampled_volume(fl[f"gw{s}"], fr[f"gw{s}"], samples, groups),
                            sampled_volume(fl[f"concat{s}"], fr[f"concat{s}"], samples, None),
                            samples.unsqueeze(1)], 1)
        part = {k: getattr(self, f"{k}_{tag}") for k in (
            "confidence0", "confidence1", "confidence2", "confidence3", "confidence_classif0",
            "confidence_classifmid", "confidence_classif1")}
        cost0 = part["confidence0"](volume)
        cost0 = part["confidence1"](cost0) + cost0
        out1 = part["confidence2"](cost0)
        out2 = part["confidence3"](out1)
        heads = [(part["confidence_classif0"], cost0), (part["confidence_classifmid"], out1)] \
            if extras else []
        heads.append((part["confidence_classif1"], out2))
        probs = [F.softmax(head(x).squeeze(1), dim=1) for head, x in heads]
        return [expectation(p, samples) for p in probs], probs[-1]

    def forward(self, left: Tensor, right: Tensor) -> dict:
        """``left``, ``right`` ``[B, 3, H, W]`` in [0, 1] -> the contract dict."""
        height, width = check_pair(left, right, "cfnet")
        fl = self.feature_extraction((left - self.mean) / self.std)
        fr = self.feature_extraction((right - self.mean) / self.std)
        # fused cost volume at 1/8 (with 1/16 and 1/32)
        cost4 = self.dres0(self._volume(fl, fr, 4, 8))
        cost4 = self.dres1(cost4) + cost4
        cost5 = self.dres0_5(self._volume(fl, fr, 5, 16))
        cost5 = self.dres1_5(cost5) + cost5
        cost6 = self.dres0_6(self._volume(fl, fr, 6, 32))
        cost6 = self.dres1_6(cost6) + cost6
        out1 = self.combine1(cost4, cost5, cost6)
        out2 = self.dres3(out1)
        prob8 = F.softmax(self.classif2(out2).squeeze(1)[:, : self.num_regress8], dim=1)
        cand8 = torch.arange(0, prob8.shape[1], device=prob8.device, dtype=prob8.dtype)
        cand8 = cand8.view(1, -1, 1, 1)
        disp8 = expectation(prob8, cand8)  # [B, 1, H/8, W/8], px at 1/8
        # cascade: 1/4 then 1/2, each on integer samples of the previous stage's range
        preds = {}
        centre = disp8.detach()
        sigma = spread(prob8, cand8, centre)
        stages = (("s3", 3, 4, self.samples_s3, self.gamma_s3, self.beta_s3, self.num_groups),
                  ("s2", 2, 2, self.samples_s2, self.gamma_s2, self.beta_s2,
                   self.num_groups // 2))
        for tag, s, stride, count, gamma, beta, groups in stages:
            with torch.no_grad():  # integer samples: no gradient, as published
                lo, hi = search_range(centre, sigma, gamma, beta,
                                      (height // stride, width // stride), count + 1,
                                      int(self.max_disp) // stride - 1)
                samples = disparity_samples(lo, hi, count)  # [B, N + 2, h, w]
            preds[stride], prob = self._stage(tag, fl, fr, s, groups, samples, self.training)
            centre = preds[stride][-1].detach()  # its uncertainty sets the next range
            sigma = spread(prob, samples, centre)
        size = (height, width)
        disp = self._up(preds[2][-1], 2, size)
        scales = [disp, preds[4][-1], disp8]
        if not self.training:
            return disp_output(disp, scales)
        iters = [self._full_res(self.classif0(cost4), size),
                 self._full_res(self.classif1(out1), size), self._up(disp8, 8, size)]
        iters += [self._up(p, 4, size) for p in preds[4]]
        iters += [self._up(p, 2, size) for p in preds[2][:-1]] + [disp]
        return disp_output(disp, scales, iters)

    @staticmethod
    def _up(disp: Tensor, factor: int, size: tuple[int, int]) -> Tensor:
        return F.interpolate(disp * factor, size=size, mode="bilinear", align_corners=True)
