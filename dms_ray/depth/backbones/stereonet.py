"""StereoNet: a low-resolution cost volume plus edge-aware hierarchical refinement.

Reference: S. Khamis, S. Fanello, C. Rhemann, A. Kowdle, J. Valentin, S. Izadi,
"StereoNet: Guided Hierarchical Refinement for Real-Time Edge-Aware Depth Prediction", ECCV 2018.
No authors' code exists; the default build computes the forward pass of the public
reimplementation meteorshowers/StereoNet-ActiveStereoNet, 8X multi-refinement (k = 3, r = 3:
``models/StereoNet8Xmulti.py`` at commit 8db6ad9, the last complete version of the file that
its ``main8Xmulti.py`` trains; ``models/StereoNet_single.py`` is the single-refinement variant,
``hierarchical=False`` / preset ``"single"``). Own implementation; module names are the
official ones, so checkpoint keys map one to one (``StereoNet.official``).

1. Input: the [0, 1] images as they are (``main8Xmulti.py`` normalises with mean 0, std 1).
2. A shared Siamese tower: ``K`` 5x5 stride-2 convs with biases and no activation (to 1/2^K,
   K = 3 -> 1/8), six residual blocks ``x + leaky(BN(conv(x)))`` (conv with bias, no
   activation after the sum; each block's ``conv2`` is built by the official code but never
   used: it is not built here, and written as zeros on export), a final 3x3 conv.
3. Cost volume of feature differences ``f_l(x) - f_r(x - d)`` over ``d = 0 .. (D + 1) // 2^K - 1``
   (zeros where ``x < d``).
4. Four 3D conv (with bias) + BN + leaky-ReLU layers and a 3D conv to one channel.
5. ``softmax(cost)`` over the candidates (not of ``-cost``) and its expected index: the coarse
   disparity, px at 1/2^K.
6. Refinement at 1/4, 1/2, 1 (hierarchical; else once at full resolution): the disparity is
   upsampled (bilinear) to the level and scaled by the resolution ratio, concatenated *raw*
   (px, not normalised) with the bilinearly resized left image; a 3x3 conv + BN + leaky ReLU,
   six dilated residual blocks (dilations 1, 2, 4, 8, 1, 1) and a 3x3 conv give a residual;
   output ``ReLU(d + residual)``: ``>= 0``, no upper bound (the [0, max_disp] clamp is the
   training loop's ``common.clamp_output``).

Output: the official code returns the 4 maps (coarse, each refinement) upsampled to full
resolution and scaled to full-resolution px; here ``disp_scales`` holds the same maps at their
own resolution, finest first (``[1, 1/2, 1/4, 1/8]``; ``upsample_disp`` of each is the official
map), ``disp`` the last refinement.

Official checkpoint: ``{"epoch", "state_dict": <module.-prefixed>, "optimizer"}``
(``main8Xmulti.py``). Parameters of the default build: 402 884 (the official 626 372 less the
24 unused ``conv2`` blocks' 223 488; the previous dms-ray build had 624 612); ``"single"``:
288 066.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dms_ray.depth.backbones.common import (
    build_volume,
    check_common_args,
    check_pair,
    disp_output,
    soft_argmin,
)
from dms_ray.depth.backbones.official import OfficialFormat
from dms_ray.depth.backbones.registry import register

#: Negative slope of the reimplementation's leaky ReLUs.
SLOPE = 0.2


def _conv_bn(in_ch: int, out_ch: int, dilation: int = 1) -> nn.Sequential:
    """3x3 conv with bias (padding = dilation) + BN: the official ``convbn``."""
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 3, padding=dilation, dilation=dilation),
                         nn.BatchNorm2d(out_ch))


class BasicBlock(nn.Module):
    """The official ``BasicBlock`` as it computes: ``x + leaky(BN(conv(x)))`` (its ``conv2`` is
    never called, so it is not built; no activation after the sum)."""

    def __init__(self, ch: int, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(_conv_bn(ch, ch, dilation), nn.LeakyReLU(SLOPE, inplace=True))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv1(x)


class FeatureExtraction(nn.Module):
    """``[B, 3, H, W]`` -> ``[B, width, H / 2^K, W / 2^K]`` (official ``FeatureExtraction``)."""

    def __init__(self, width: int, num_downsample: int, num_res_blocks: int) -> None:
        super().__init__()
        self.downsample = nn.ModuleList([nn.Conv2d(3 if i == 0 else width, width, 5, stride=2,
                                                   padding=2) for i in range(num_downsample)])
        self.residual_blocks = nn.ModuleList([BasicBlock(width) for _ in range(num_res_blocks)])
        self.conv_alone = nn.Conv2d(width, width, 3, padding=1)

    def forward(self, image: Tensor) -> Tensor:
        x = image
        for conv in self.downsample:
            x = conv(x)
        for block in self.residual_blocks:
            x = block(x)
        return self.conv_alone(x)


class EdgeAwareRefinement(nn.Module):
    """Residual update of an upsampled disparity guided by the colour image (official
    ``EdgeAwareRefinement``)."""

    def __init__(self, width: int, dilations: tuple[int, ...] = (1, 2, 4, 8, 1, 1)) -> None:
        super().__init__()
        self.conv2d_feature = nn.Sequential(_conv_bn(4, width), nn.LeakyReLU(SLOPE, inplace=True))
        self.residual_astrous_blocks = nn.ModuleList([BasicBlock(width, d) for d in dilations])
        self.conv2d_out = nn.Conv2d(width, 1, 3, padding=1)

    def forward(self, disp_px: Tensor, image: Tensor) -> Tensor:
        """``disp_px`` ``[B, 1, h, w]`` (px at its level), ``image`` ``[B, 3, H', W']`` ->
        refined ``[B, 1, H', W']`` in px of the image's level, ``>= 0``."""
        up = F.interpolate(disp_px, size=image.shape[-2:], mode="bilinear", align_corners=False)
        ratio = image.shape[-1] / disp_px.shape[-1]
        if ratio >= 1.5:  # as the official code: x2 (multi), x8 (single, K = 3)
            up = up * ratio
        x = self.conv2d_feature(torch.cat([up, image], dim=1))  # raw px, not normalised
        for block in self.residual_astrous_blocks:
            x = block(x)
        return F.relu(up + self.conv2d_out(x))


def _official_unused(net: nn.Module) -> dict[str, Tensor]:
    """Every official ``BasicBlock``'s ``conv2`` (conv + BN), built but never used."""
    out: dict[str, Tensor] = {}
    blocks = [f"feature_extraction.residual_blocks.{i}"
              for i in range(len(net.feature_extraction.residual_blocks))]
    blocks += [f"edge_aware_refinements.{r}.residual_astrous_blocks.{i}"
               for r, refine in enumerate(net.edge_aware_refinements)
               for i in range(len(refine.residual_astrous_blocks))]
    c = net.width
    for block in blocks:
        out[f"{block}.conv2.0.weight"] = torch.zeros(c, c, 3, 3)
        out[f"{block}.conv2.0.bias"] = torch.zeros(c)
        for leaf in ("weight", "bias", "running_mean", "running_var"):
            out[f"{block}.conv2.1.{leaf}"] = torch.zeros(c)
        out[f"{block}.conv2.1.num_batches_tracked"] = torch.zeros((), dtype=torch.long)
    return out


@register("stereonet", tiny={"width": 8, "num_res_blocks": 1, "refine_blocks": 2,
                             "max_disp": 32},
          presets={"single": {"hierarchical": False}})
class StereoNet(nn.Module):
    """StereoNet (Khamis et al. 2018) as meteorshowers/StereoNet-ActiveStereoNet computes it;
    see the module docstring.

    Args:
        max_disp: largest disparity, px at input resolution (official ``maxdisp``: the volume
            has ``(max_disp + 1) // 2^K`` candidates).
        width: channels of the tower, the 3D filter and the refinement (official: 32).
        num_downsample: K, the tower downsamples by 2^K (official 8X: 3).
        num_res_blocks: residual blocks in the tower (official: 6).
        num_filter_3d: 3D conv layers before the last one (official: 4).
        hierarchical: refine at every level 1/2^(K-1) .. 1 (``StereoNet8Xmulti``, r = K) or
            once at full resolution (``StereoNet_single``; preset ``"single"``).
        refine_blocks: dilated residual blocks per refinement (official: 6).
    """

    is_stereo = True
    official = OfficialFormat("meteorshowers/StereoNet-ActiveStereoNet", wrapper="state_dict",
                              prefix="module.", extras={"epoch": 0, "optimizer": {}},
                              unused=_official_unused)

    def __init__(self, max_disp: float = 192, width: int = 32, num_downsample: int = 3,
                 num_res_blocks: int = 6, num_filter_3d: int = 4, hierarchical: bool = True,
                 refine_blocks: int = 6) -> None:
        super().__init__()
        check_common_args("stereonet", max_disp, width)
        if not 1 <= num_downsample <= 5:
            raise ValueError(f"stereonet: num_downsample must be in 1..5, got {num_downsample}")
        self.max_disp = float(max_disp)
        self.width = width
        self.stride = 2 ** num_downsample
        self.num_disp = max(1, (int(max_disp) + 1) // self.stride)  # official (maxdisp+1)//2^k
        self.feature_extraction = FeatureExtraction(width, num_downsample, num_res_blocks)
        self.filter = nn.ModuleList([
            nn.Sequential(nn.Sequential(nn.Conv3d(width, width, 3, padding=1),
                                        nn.BatchNorm3d(width)),
                          nn.LeakyReLU(SLOPE, inplace=True))
            for _ in range(num_filter_3d)])
        self.conv3d_alone = nn.Conv3d(width, 1, 3, padding=1)
        dilations = (1, 2, 4, 8, 1, 1)[:refine_blocks] + (1,) * max(0, refine_blocks - 6)
        num_refine = num_downsample if hierarchical else 1
        self.edge_aware_refinements = nn.ModuleList([EdgeAwareRefinement(width, dilations)
                                                     for _ in range(num_refine)])

    def forward(self, left: Tensor, right: Tensor) -> dict:
        """``left``, ``right`` ``[B, 3, H, W]`` in [0, 1] -> the contract dict."""
        height, width = check_pair(left, right, "stereonet")
        # 1.-2. features at 1 / stride (the [0, 1] images as they are)
        fl = self.feature_extraction(left)  # [B, C, h, w]
        fr = self.feature_extraction(right)
        # 3.-4. difference cost volume, filtered to one channel
        cost = build_volume(fl, fr, self.num_disp, torch.sub)  # [B, C, D, h, w]
        for layer in self.filter:
            cost = layer(cost)
        cost = self.conv3d_alone(cost).squeeze(1)  # [B, D, h, w]
        # 5. softmax(cost) (as published, not of -cost), px at 1 / stride
        disp = soft_argmin(cost)  # [B, 1, h, w]
        scales = [disp]
        # 6. refinement, coarse to fine
        for k, refine in enumerate(self.edge_aware_refinements):
            level = len(self.edge_aware_refinements) - 1 - k  # refine at 1 / 2^level
            image = left if level == 0 else F.interpolate(
                left, size=(height >> level, width >> level), mode="bilinear",
                align_corners=False)
            disp = refine(disp, image)
            scales.append(disp)
        return disp_output(disp, scales[::-1])
