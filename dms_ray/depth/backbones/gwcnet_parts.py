"""Layers of the GwcNet family (GwcNet and CFNet, which builds on it), nested as the published code
nests them so that ``state_dict()`` keys are the official checkpoint keys.

References: GwcNet, github.com/xy-guo/GwcNet ``models/submodule.py`` / ``models/gwcnet.py``;
CFNet, github.com/gallenszl/CFNet (the same blocks with Mish in place of ReLU). Own
implementation.

Nesting (the official key layout): a conv + BatchNorm pair is a ``Sequential(conv, bn)``
(:func:`convbn`, :func:`convbn3d`); an activated layer is ``Sequential(convbn(...), act)``, so its
conv is ``<name>.0.0`` and its BatchNorm ``<name>.0.1``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def mish(x: Tensor) -> Tensor:
    """Mish written out, ``x * tanh(softplus(x))``, as CFNet's code computes it (torch's fused
    ``F.mish`` differs by a rounding step, enough to flip CFNet's integer disparity samples)."""
    return x * torch.tanh(F.softplus(x))


class Mish(nn.Module):
    """:func:`mish` as a layer."""

    def forward(self, x: Tensor) -> Tensor:
        return mish(x)


def activation(kind: str) -> nn.Module:
    """``"relu"`` (GwcNet) or ``"mish"`` (CFNet) as a layer."""
    return nn.ReLU(inplace=True) if kind == "relu" else Mish()


def activate(kind: str, x: Tensor) -> Tensor:
    """``"relu"`` or ``"mish"`` applied to ``x`` (after a residual sum)."""
    return F.relu(x) if kind == "relu" else mish(x)


def convbn(in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, dilation: int = 1
           ) -> nn.Sequential:
    """2D conv (no bias; padding ``dilation`` for a 3x3, 0 for a 1x1) + BatchNorm."""
    pad = dilation * (kernel // 2)
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, kernel, stride, pad, dilation, bias=False),
                         nn.BatchNorm2d(out_ch))


def convbn3d(in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    """3D conv (no bias, same padding) + BatchNorm."""
    return nn.Sequential(nn.Conv3d(in_ch, out_ch, kernel, stride, kernel // 2, bias=False),
                         nn.BatchNorm3d(out_ch))


def convbn_act(in_ch: int, out_ch: int, act: str, kernel: int = 3, stride: int = 1,
               dilation: int = 1) -> nn.Sequential:
    """``Sequential(convbn(...), act)``: keys ``.0.0`` (conv), ``.0.1`` (BatchNorm)."""
    return nn.Sequential(convbn(in_ch, out_ch, kernel, stride, dilation), activation(act))


def convbn3d_act(in_ch: int, out_ch: int, act: str, kernel: int = 3, stride: int = 1
                 ) -> nn.Sequential:
    """``Sequential(convbn3d(...), act)``."""
    return nn.Sequential(convbn3d(in_ch, out_ch, kernel, stride), activation(act))


def deconvbn3d(in_ch: int, out_ch: int) -> nn.Sequential:
    """x2 transposed 3D conv + BatchNorm (no activation)."""
    return nn.Sequential(nn.ConvTranspose3d(in_ch, out_ch, 3, padding=1, output_padding=1,
                                            stride=2, bias=False), nn.BatchNorm3d(out_ch))


class BasicBlock(nn.Module):
    """PSMNet / GwcNet residual block: ``conv2(act(conv1(x))) + downsample(x)``, with no
    activation after the sum (as published)."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, dilation: int, act: str) -> None:
        super().__init__()
        self.conv1 = convbn_act(in_ch, out_ch, act, 3, stride, dilation)
        self.conv2 = convbn(out_ch, out_ch, 3, 1, dilation)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False),
                                            nn.BatchNorm2d(out_ch))

    def forward(self, x: Tensor) -> Tensor:
        skip = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x)) + skip


def make_layer(in_ch: int, out_ch: int, blocks: int, stride: int, dilation: int, act: str
               ) -> nn.Sequential:
    """``blocks`` :class:`BasicBlock` s, the first with the stride / projection."""
    return nn.Sequential(BasicBlock(in_ch, out_ch, stride, dilation, act),
                         *[BasicBlock(out_ch, out_ch, 1, dilation, act)
                           for _ in range(blocks - 1)])


class Hourglass(nn.Module):
    """3D hourglass: two stride-2 stages (``2c``, ``4c``), two transposed convs with 1x1x1
    skips, the activation after each skip sum (``hourglass`` of both repositories)."""

    def __init__(self, c: int, act: str) -> None:
        super().__init__()
        self.act = act
        self.conv1 = convbn3d_act(c, 2 * c, act, stride=2)
        self.conv2 = convbn3d_act(2 * c, 2 * c, act)
        self.conv3 = convbn3d_act(2 * c, 4 * c, act, stride=2)
        self.conv4 = convbn3d_act(4 * c, 4 * c, act)
        self.conv5 = deconvbn3d(4 * c, 2 * c)
        self.conv6 = deconvbn3d(2 * c, c)
        self.redir1 = convbn3d(c, c, 1)
        self.redir2 = convbn3d(2 * c, 2 * c, 1)

    def forward(self, x: Tensor) -> Tensor:
        c2 = self.conv2(self.conv1(x))
        c4 = self.conv4(self.conv3(c2))
        c5 = activate(self.act, self.conv5(c4) + self.redir2(c2))
        return activate(self.act, self.conv6(c5) + self.redir1(x))


def classifier(c: int, act: str) -> nn.Sequential:
    """``convbn3d + act`` then a bias-free 3D conv to one score channel (keys ``.0.0``, ``.0.1``,
    ``.2``)."""
    return nn.Sequential(convbn3d(c, c), activation(act), nn.Conv3d(c, 1, 3, padding=1,
                                                                     bias=False))


def published_init(net: nn.Module) -> None:
    """The published initialisation: 2D / 3D conv weights ``N(0, 2 / (k^d out_channels))``,
    BatchNorm weight 1 and bias 0 (transposed convs keep torch's default)."""
    for m in net.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d)):
            n = math.prod(m.kernel_size) * m.out_channels
            nn.init.normal_(m.weight, 0, math.sqrt(2.0 / n))
        elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
