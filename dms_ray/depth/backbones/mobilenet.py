"""The MobileNetV2 feature pyramid of IGEV-Stereo (no timm / torchvision needed).

References: M. Sandler, A. Howard, M. Zhu, A. Zhmoginov, L.-C. Chen, "MobileNetV2: Inverted
Residuals and Linear Bottlenecks", CVPR 2018 (the ``mobilenetv2_100`` layout: stem 32, stages
16, 24, 32, 64, 96, 160 with 1, 2, 3, 4, 3, 3 blocks, expansion 6); G. Xu, X. Wang, X. Ding,
X. Yang, "Iterative Geometry Encoding Volume for Stereo Matching", CVPR 2023 (its ``Feature``
module, github.com/gangweiX/IGEV ``IGEV-Stereo/core/extractor.py``: timm 0.5.4's
``mobilenetv2_100`` stages up to 1/32 and an upsampling path with instance norm). Own
implementation with timm's module names and shapes, so IGEV's checkpoints load; no ImageNet
weights are downloaded (the published IGEV starts its training from timm's).

Also IGEV's small layers: :class:`BasicConv` (conv + norm + leaky ReLU, 2D or 3D, optionally
transposed) and :class:`Conv2x` (stride-2 conv or transposed conv, then concatenation with a skip
and a 3x3 conv).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def scaled(channels: int, scale: float, quantum: int = 4) -> int:
    """``channels * scale`` rounded to a multiple of ``quantum`` (at least ``quantum``)."""
    return max(quantum, int(round(channels * scale / quantum)) * quantum)


class BasicConv(nn.Module):
    """IGEV's ``BasicConv`` / ``BasicConv_IN``: conv ``conv`` (2D/3D, optionally transposed, no
    bias) + norm ``bn`` (batch / instance / none; named ``bn`` for every kind, the published
    name of the batch norm that holds weights) + leaky ReLU (slope 0.01) if ``act``."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int | tuple = 3, stride: int = 1,
                 padding: int | tuple = 1, is_3d: bool = False, deconv: bool = False,
                 norm: str | None = "batch", act: bool = True) -> None:
        super().__init__()
        if is_3d:
            conv_cls = nn.ConvTranspose3d if deconv else nn.Conv3d
            norm_cls = {"batch": nn.BatchNorm3d, "instance": nn.InstanceNorm3d}
        else:
            conv_cls = nn.ConvTranspose2d if deconv else nn.Conv2d
            norm_cls = {"batch": nn.BatchNorm2d, "instance": nn.InstanceNorm2d}
        self.conv = conv_cls(in_ch, out_ch, kernel, stride=stride, padding=padding, bias=False)
        self.bn = norm_cls[norm](out_ch) if norm else nn.Identity()
        self.act = act

    def forward(self, x: Tensor) -> Tensor:
        x = self.bn(self.conv(x))
        return F.leaky_relu(x, 0.01) if self.act else x


class Conv2x(nn.Module):
    """x2 resampling (4x4 transposed conv if ``deconv``, else a stride-2 3x3 conv) to ``out_ch``,
    concatenation with the skip ``rem`` (``out_ch`` channels), 3x3 conv to ``2 out_ch``."""

    def __init__(self, in_ch: int, out_ch: int, deconv: bool, norm: str = "batch") -> None:
        super().__init__()
        kernel = 4 if deconv else 3
        self.conv1 = BasicConv(in_ch, out_ch, kernel, stride=2, padding=1, deconv=deconv,
                               norm=norm)
        self.conv2 = BasicConv(2 * out_ch, 2 * out_ch, 3, norm=norm)

    def forward(self, x: Tensor, rem: Tensor) -> Tensor:
        x = self.conv1(x)
        if x.shape[-2:] != rem.shape[-2:]:
            x = F.interpolate(x, size=rem.shape[-2:], mode="nearest")
        return self.conv2(torch.cat([x, rem], 1))


class DepthwiseSeparable(nn.Module):
    """MobileNetV2's first block (timm ``DepthwiseSeparableConv``): 3x3 depthwise conv ``conv_dw``
    + ``bn1`` + ReLU6, linear 1x1 projection ``conv_pw`` + ``bn2``; identity skip when the shape
    is kept."""

    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv_dw = nn.Conv2d(in_ch, in_ch, 3, stride, 1, groups=in_ch, bias=False)
        self.bn1 = nn.BatchNorm2d(in_ch)
        self.conv_pw = nn.Conv2d(in_ch, out_ch, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.skip = stride == 1 and in_ch == out_ch

    def forward(self, x: Tensor) -> Tensor:
        out = self.bn2(self.conv_pw(F.relu6(self.bn1(self.conv_dw(x)))))
        return x + out if self.skip else out


class InvertedResidual(nn.Module):
    """MobileNetV2 block (timm ``InvertedResidual``): 1x1 expansion ``conv_pw`` + ``bn1`` +
    ReLU6, 3x3 depthwise ``conv_dw`` with ``stride`` + ``bn2`` + ReLU6, linear 1x1 projection
    ``conv_pwl`` + ``bn3``; identity skip when the shape is kept."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, expand: int) -> None:
        super().__init__()
        mid = in_ch * expand
        self.conv_pw = nn.Conv2d(in_ch, mid, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(mid)
        self.conv_dw = nn.Conv2d(mid, mid, 3, stride, 1, groups=mid, bias=False)
        self.bn2 = nn.BatchNorm2d(mid)
        self.conv_pwl = nn.Conv2d(mid, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.skip = stride == 1 and in_ch == out_ch

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu6(self.bn1(self.conv_pw(x)))
        out = F.relu6(self.bn2(self.conv_dw(out)))
        out = self.bn3(self.conv_pwl(out))
        return x + out if self.skip else out


#: (expansion, channels, blocks, stride) of the MobileNetV2 stages used (to 1/32, 160 channels).
MOBILENET_V2 = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1),
                (6, 160, 3, 2))


class MobileNetV2Pyramid(nn.Module):
    """IGEV ``Feature``: MobileNetV2 stages to 1/2, 1/4, 1/8, 1/16, 1/32 (16, 24, 32, 96, 160
    channels x ``scale``), then transposed-conv fusion back to 1/4.

    Module names are timm 0.5.4 ``mobilenetv2_100``'s as IGEV groups them: ``conv_stem``,
    ``bn1`` (+ ReLU6), ``block0`` .. ``block4`` (``block<i>.<stage>.<block>``; ``block3`` holds the
    64- and 96-channel stages), then ``deconv32_16``, ``deconv16_8``, ``deconv8_4``, ``conv4``.

    ``forward(x)`` -> ``[f4 (2 c24), f8 (2 c32), f16 (2 c96), f32 (c160)]``.
    """

    def __init__(self, scale: float = 1.0) -> None:
        super().__init__()
        stem = scaled(32, scale)
        self.conv_stem = nn.Conv2d(3, stem, 3, 2, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        stages, in_ch, chans = [], stem, []
        for expand, ch, blocks, stride in MOBILENET_V2:
            out_ch = scaled(ch, scale)
            stage = [DepthwiseSeparable(in_ch, out_ch, stride) if expand == 1 else
                     InvertedResidual(in_ch if i == 0 else out_ch, out_ch,
                                      stride if i == 0 else 1, expand) for i in range(blocks)]
            stages.append(nn.Sequential(*stage))
            chans.append(out_ch)
            in_ch = out_ch
        # IGEV's grouping: 1/2 | 1/4 | 1/8 | 1/16 (the 64- and 96-channel stages) | 1/32
        self.block0 = nn.Sequential(stages[0])
        self.block1 = nn.Sequential(stages[1])
        self.block2 = nn.Sequential(stages[2])
        self.block3 = nn.Sequential(stages[3], stages[4])
        self.block4 = nn.Sequential(stages[5])
        c4, c8, c16, c32 = chans[1], chans[2], chans[4], chans[5]
        self.deconv32_16 = Conv2x(c32, c16, deconv=True, norm="instance")
        self.deconv16_8 = Conv2x(2 * c16, c8, deconv=True, norm="instance")
        self.deconv8_4 = Conv2x(2 * c8, c4, deconv=True, norm="instance")
        self.conv4 = BasicConv(2 * c4, 2 * c4, 3, norm="instance")
        self.channels = (2 * c4, 2 * c8, 2 * c16, c32)

    def forward(self, x: Tensor) -> list[Tensor]:
        x = F.relu6(self.bn1(self.conv_stem(x)))
        x2 = self.block0(x)
        x4 = self.block1(x2)
        x8 = self.block2(x4)
        x16 = self.block3(x8)
        x32 = self.block4(x16)
        x16 = self.deconv32_16(x32, x16)
        x8 = self.deconv16_8(x16, x8)
        x4 = self.conv4(self.deconv8_4(x8, x4))
        return [x4, x8, x16, x32]
