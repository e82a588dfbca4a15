"""A MobileNetV2-like feature pyramid for IGEV-Stereo (no timm / torchvision).

References: M. Sandler, A. Howard, M. Zhu, A. Zhmoginov, L.-C. Chen, "MobileNetV2: Inverted
Residuals and Linear Bottlenecks", CVPR 2018 (the ``mobilenetv2_100`` layout: stem 32, stages
16, 24, 32, 64, 96, 160 with 1, 2, 3, 4, 3, 3 blocks, expansion 6); G. Xu, X. Wang, X. Ding,
X. Yang, "Iterative Geometry Encoding Volume for Stereo Matching", CVPR 2023 (its ``Feature``
module: the MobileNetV2 stages up to 1/32 and an upsampling path with instance norm). Own
implementation; no pretrained weights (the published IGEV starts from ImageNet weights).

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
    """Conv (2D/3D, optionally transposed, no bias) + norm (batch / instance / none) +
    leaky ReLU (slope 0.01) if ``act``."""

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
        self.norm = norm_cls[norm](out_ch) if norm else nn.Identity()
        self.act = nn.LeakyReLU(inplace=True) if act else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.norm(self.conv(x)))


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


def _cbr6(in_ch: int, out_ch: int, kernel: int, stride: int = 1, groups: int = 1,
          act: bool = True) -> list[nn.Module]:
    layers: list[nn.Module] = [nn.Conv2d(in_ch, out_ch, kernel, stride, kernel // 2,
                                         groups=groups, bias=False), nn.BatchNorm2d(out_ch)]
    if act:
        layers.append(nn.ReLU6(inplace=True))
    return layers


class InvertedResidual(nn.Module):
    """MobileNetV2 block: 1x1 expansion (``expand`` x, skipped when 1), 3x3 depthwise conv with
    ``stride``, linear 1x1 projection; identity skip when the shape is kept."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, expand: int) -> None:
        super().__init__()
        mid = in_ch * expand
        layers = _cbr6(in_ch, mid, 1) if expand != 1 else []
        layers += _cbr6(mid, mid, 3, stride, groups=mid)
        layers += _cbr6(mid, out_ch, 1, act=False)
        self.body = nn.Sequential(*layers)
        self.skip = stride == 1 and in_ch == out_ch

    def forward(self, x: Tensor) -> Tensor:
        out = self.body(x)
        return x + out if self.skip else out


#: (expansion, channels, blocks, stride) of the MobileNetV2 stages used (to 1/32, 160 channels).
MOBILENET_V2 = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1),
                (6, 160, 3, 2))


class MobileNetV2Pyramid(nn.Module):
    """IGEV ``Feature``: MobileNetV2 stages to 1/2, 1/4, 1/8, 1/16, 1/32 (16, 24, 32, 96, 160
    channels x ``scale``), then transposed-conv fusion back to 1/4.

    ``forward(x)`` -> ``[f4 (2 c24), f8 (2 c32), f16 (2 c96), f32 (c160)]``.
    """

    def __init__(self, scale: float = 1.0) -> None:
        super().__init__()
        stem = scaled(32, scale)
        self.stem = nn.Sequential(*_cbr6(3, stem, 3, 2))
        stages, in_ch, chans = [], stem, []
        for expand, ch, blocks, stride in MOBILENET_V2:
            out_ch = scaled(ch, scale)
            stage = [InvertedResidual(in_ch if i == 0 else out_ch, out_ch,
                                      stride if i == 0 else 1, expand) for i in range(blocks)]
            stages.append(nn.Sequential(*stage))
            chans.append(out_ch)
            in_ch = out_ch
        # IGEV's grouping: 1/2 | 1/4 | 1/8 | 1/16 (the 64- and 96-channel stages) | 1/32
        self.blocks = nn.ModuleList([stages[0], stages[1], stages[2],
                                     nn.Sequential(stages[3], stages[4]), stages[5]])
        c4, c8, c16, c32 = chans[1], chans[2], chans[4], chans[5]
        self.deconv32_16 = Conv2x(c32, c16, deconv=True, norm="instance")
        self.deconv16_8 = Conv2x(2 * c16, c8, deconv=True, norm="instance")
        self.deconv8_4 = Conv2x(2 * c8, c4, deconv=True, norm="instance")
        self.conv4 = BasicConv(2 * c4, 2 * c4, 3, norm="instance")
        self.channels = (2 * c4, 2 * c8, 2 * c16, c32)

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.stem(x)
        feats = []
        for block in self.blocks:
            x = block(x)
            feats.append(x)
        _, x4, x8, x16, x32 = feats
        x16 = self.deconv32_16(x32, x16)
        x8 = self.deconv16_8(x16, x8)
        x4 = self.conv4(self.deconv8_4(x8, x4))
        return [x4, x8, x16, x32]
