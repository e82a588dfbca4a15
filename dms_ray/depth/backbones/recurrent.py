"""Pieces shared by the recurrent stereo networks (RAFT-Stereo and IGEV-Stereo).

After L. Lipson, Z. Teed, J. Deng, "RAFT-Stereo: Multilevel Recurrent Field Transforms for Stereo
Matching", 3DV 2021 (code: github.com/princeton-vl/RAFT-Stereo), which IGEV-Stereo (Xu et al.,
CVPR 2023) reuses for its context network and update block. Written from the papers and the
published architecture; channel counts below are those of the published nets for ``width = 64``.

* :class:`ResidualBlock` / :class:`FeatureEncoder` / :class:`ContextEncoder`: RAFT's residual
  encoders (7x7 stem, stages ``w, 1.5 w, 2 w``); the context encoder continues with two more
  stride-2 stages and gives a hidden-state and a context map per GRU level (1/4, 1/8, 1/16).
* :class:`ConvGRU`, :class:`MotionEncoder`, :class:`MultiLevelUpdate`: the multilevel GRU update
  (the coarse GRUs see the pooled finer state and the upsampled coarser state).
* :class:`CorrPyramid1D`, :func:`sample_1d`: the row-wise all-pairs correlation pyramid.
* :func:`convex_upsample`: RAFT's learned convex upsampling.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dms_ray.depth.backbones.common import norm_layer


class ResidualBlock(nn.Module):
    """RAFT residual block: conv-norm-ReLU twice (ReLU also after the second norm), a 1x1
    projection skip when the shape changes, ReLU of the sum. Convs keep their bias (as RAFT)."""

    def __init__(self, in_ch: int, out_ch: int, norm: str | None, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1)
        self.norm1 = norm_layer(norm, out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1)
        self.norm2 = norm_layer(norm, out_ch)
        self.skip: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.skip = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride),
                                      norm_layer(norm, out_ch))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        return F.relu(self.skip(x) + y)


def _stage(in_ch: int, out_ch: int, norm: str | None, stride: int) -> nn.Sequential:
    return nn.Sequential(ResidualBlock(in_ch, out_ch, norm, stride),
                         ResidualBlock(out_ch, out_ch, norm))


def _init_encoder(module: nn.Module) -> None:
    """RAFT's initialisation: Kaiming (fan-out) convs, unit norms."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, (nn.BatchNorm2d, nn.InstanceNorm2d, nn.GroupNorm)):
            if m.weight is not None:
                nn.init.ones_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class ResidualTrunk(nn.Module):
    """7x7 stem + stages ``(w, 1.5 w, 2 w)`` down to ``1 / 2^n_downsample`` (RAFT's ``conv1``,
    ``layer1..3``; the stem has stride 2 only when ``n_downsample > 2``)."""

    def __init__(self, width: int, norm: str | None, n_downsample: int) -> None:
        super().__init__()
        w1, w2, w3 = width, (3 * width) // 2, 2 * width
        self.out_channels = w3
        self.stem = nn.Sequential(
            nn.Conv2d(3, w1, 7, stride=1 + (n_downsample > 2), padding=3),
            norm_layer(norm, w1), nn.ReLU(inplace=True))
        self.layer1 = _stage(w1, w1, norm, 1)
        self.layer2 = _stage(w1, w2, norm, 1 + (n_downsample > 1))
        self.layer3 = _stage(w2, w3, norm, 1 + (n_downsample > 0))

    def forward(self, x: Tensor) -> Tensor:
        return self.layer3(self.layer2(self.layer1(self.stem(x))))


class FeatureEncoder(nn.Module):
    """RAFT ``BasicEncoder``: residual trunk and a 1x1 head to ``out_ch`` (matching features)."""

    def __init__(self, width: int, out_ch: int, norm: str | None, n_downsample: int) -> None:
        super().__init__()
        self.trunk = ResidualTrunk(width, norm, n_downsample)
        self.head = nn.Conv2d(self.trunk.out_channels, out_ch, 1)
        _init_encoder(self)

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.trunk(x))


class ContextEncoder(nn.Module):
    """RAFT-Stereo ``MultiBasicEncoder``: the trunk, then two stride-2 stages; per GRU level
    ``i`` (at ``1 / 2^(n_downsample + i)``) one head per entry of ``out_dims`` (hidden state,
    context). Heads of levels 0 and 1 are a residual block + 3x3 conv, level 2 a 3x3 conv.

    ``forward(x)`` -> ``[[head_0(level 0), head_1(level 0), ...], [... level 1], ...]``;
    with ``dual=True`` the batch holds both views, the heads see only its first half and the
    trunk output of the whole batch is returned too (RAFT-Stereo's shared backbone).
    """

    def __init__(self, width: int, out_dims: Sequence[int], norm: str | None, n_downsample: int,
                 levels: int) -> None:
        super().__init__()
        self.trunk = ResidualTrunk(width, norm, n_downsample)
        ch = self.trunk.out_channels
        self.levels = levels
        self.down = nn.ModuleList([_stage(ch, ch, norm, 2) for _ in range(levels - 1)])
        self.heads = nn.ModuleList()
        for level in range(levels):
            heads = []
            for dim in out_dims:
                conv = nn.Conv2d(ch, dim, 3, padding=1)
                heads.append(nn.Sequential(ResidualBlock(ch, ch, norm), conv) if level < 2
                             else conv)
            self.heads.append(nn.ModuleList(heads))
        _init_encoder(self)

    def forward(self, x: Tensor, dual: bool = False) -> tuple[list[list[Tensor]], Tensor | None]:
        shared = self.trunk(x)
        x = shared[: shared.shape[0] // 2] if dual else shared
        outs = []
        for level in range(self.levels):
            if level > 0:
                x = self.down[level - 1](x)
            outs.append([head(x) for head in self.heads[level]])
        return outs, (shared if dual else None)


class ConvGRU(nn.Module):
    """Convolutional GRU whose gates get precomputed context biases ``cz, cr, cq``."""

    def __init__(self, hidden: int, inp: int) -> None:
        super().__init__()
        self.convz = nn.Conv2d(hidden + inp, hidden, 3, padding=1)
        self.convr = nn.Conv2d(hidden + inp, hidden, 3, padding=1)
        self.convq = nn.Conv2d(hidden + inp, hidden, 3, padding=1)

    def forward(self, h: Tensor, context: Sequence[Tensor], *inputs: Tensor) -> Tensor:
        cz, cr, cq = context
        x = torch.cat(inputs, dim=1)
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx) + cz)
        r = torch.sigmoid(self.convr(hx) + cr)
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)) + cq)
        return (1 - z) * h + z * q


class MotionEncoder(nn.Module):
    """Correlation (or geometry) features + current disparity -> ``out_ch`` motion features,
    the disparity itself being the last channel (RAFT ``BasicMotionEncoder``; widths 64 / 128)."""

    def __init__(self, corr_ch: int, width: int, out_ch: int) -> None:
        super().__init__()
        self.convc1 = nn.Conv2d(corr_ch, width, 1)
        self.convc2 = nn.Conv2d(width, width, 3, padding=1)
        self.convd1 = nn.Conv2d(1, width, 7, padding=3)
        self.convd2 = nn.Conv2d(width, width, 3, padding=1)
        self.conv = nn.Conv2d(2 * width, out_ch - 1, 3, padding=1)

    def forward(self, corr: Tensor, disp: Tensor) -> Tensor:
        c = F.relu(self.convc2(F.relu(self.convc1(corr))))
        d = F.relu(self.convd2(F.relu(self.convd1(disp))))
        return torch.cat([F.relu(self.conv(torch.cat([c, d], dim=1))), disp], dim=1)


def pool2x(x: Tensor) -> Tensor:
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def interp(x: Tensor, like: Tensor) -> Tensor:
    return F.interpolate(x, like.shape[2:], mode="bilinear", align_corners=True)


class MultiLevelUpdate(nn.Module):
    """RAFT-Stereo ``BasicMultiUpdateBlock`` without the mask head: GRUs at ``levels`` (1..3)
    resolutions and a disparity head (3x3 conv to ``head_ch``, ReLU, 3x3 conv to 1)."""

    def __init__(self, hidden: int, corr_ch: int, motion_width: int, levels: int,
                 head_ch: int) -> None:
        super().__init__()
        if levels not in (1, 2, 3):
            raise ValueError(f"need 1 to 3 GRU levels, got {levels}")
        self.levels = levels
        motion_ch = 2 * motion_width
        self.encoder = MotionEncoder(corr_ch, motion_width, motion_ch)
        self.gru0 = ConvGRU(hidden, motion_ch + hidden * (levels > 1))
        self.gru1 = ConvGRU(hidden, hidden + hidden * (levels == 3)) if levels > 1 else None
        self.gru2 = ConvGRU(hidden, hidden) if levels == 3 else None
        self.disp_head = nn.Sequential(nn.Conv2d(hidden, head_ch, 3, padding=1),
                                       nn.ReLU(inplace=True),
                                       nn.Conv2d(head_ch, 1, 3, padding=1))

    def forward(self, net: list[Tensor], context: list[Sequence[Tensor]],
                corr: Tensor | None = None, disp: Tensor | None = None, level0: bool = True,
                level1: bool = True, level2: bool = True, update: bool = True
                ) -> tuple[list[Tensor], Tensor | None]:
        """One (partial) update; ``net`` is changed in place and returned with ``delta d``
        (``None`` unless ``update``). ``level*`` pick the GRUs run (slow-fast schedule)."""
        if level2 and self.gru2 is not None:
            net[2] = self.gru2(net[2], context[2], pool2x(net[1]))
        if level1 and self.gru1 is not None:
            extra = [interp(net[2], net[1])] if self.gru2 is not None else []
            net[1] = self.gru1(net[1], context[1], pool2x(net[0]), *extra)
        if level0:
            motion = self.encoder(corr, disp)
            extra = [interp(net[1], net[0])] if self.gru1 is not None else []
            net[0] = self.gru0(net[0], context[0], motion, *extra)
        if not update:
            return net, None
        return net, self.disp_head(net[0])


class CorrPyramid1D:
    """All-pairs row correlation ``<f_l(x), f_r(x')> / sqrt(C)`` as ``[B*h*w, 1, 1, w']`` and its
    average-pooled levels (RAFT-Stereo section 3.2), computed in float32."""

    def __init__(self, fl: Tensor, fr: Tensor, num_levels: int, radius: int,
                 scale: bool = True) -> None:
        b, c, h, w = fl.shape
        with torch.autocast(fl.device.type, enabled=False):
            corr = torch.einsum("bchx,bchv->bhxv", fl.float(), fr.float())
        if scale:
            corr = corr / math.sqrt(c)
        corr = corr.reshape(b * h * w, 1, 1, w)
        self.levels = [corr]
        for _ in range(num_levels - 1):
            if self.levels[-1].shape[-1] < 2:
                break
            self.levels.append(F.avg_pool2d(self.levels[-1], (1, 2), stride=(1, 2)))
        self.num_levels = num_levels
        self.radius = radius
        self.shape = (b, h, w)

    @property
    def out_channels(self) -> int:
        return self.num_levels * (2 * self.radius + 1)

    def lookup(self, disp: Tensor) -> Tensor:
        """Correlation around ``x - disp`` (``[B, 1, h, w]`` px at this resolution) ->
        ``[B, L (2r + 1), h, w]``; linear interpolation, zeros outside the row. Level ``l`` is
        sampled at ``(p - (2^l - 1) / 2) / 2^l``, the exact centre of its pooled cells."""
        b, h, w = self.shape
        x = torch.arange(w, device=disp.device, dtype=torch.float32).view(1, 1, 1, w)
        target = (x - disp.float()).permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, 1)
        samples = [sample_level(corr, target, level, self.radius)
                   for level, corr in enumerate(self.levels)]
        samples += [samples[-1].new_zeros(samples[-1].shape)] * (self.num_levels
                                                                 - len(self.levels))
        out = torch.cat(samples, dim=1)  # [BHW, L (2r+1)]
        return out.view(b, h, w, -1).permute(0, 3, 1, 2).contiguous()


def sample_level(volume: Tensor, centre: Tensor, level: int, radius: int) -> Tensor:
    """Samples of a pooled level ``volume`` ``[N, C, 1, n]`` at ``2r + 1`` unit steps around
    ``centre`` ``[N, 1, 1, 1]`` (level-0 px) -> ``[N, C (2r + 1)]``."""
    scale = 2 ** level
    offsets = torch.arange(-radius, radius + 1, device=centre.device,
                           dtype=centre.dtype).view(1, 1, -1, 1)
    pos = (centre - (scale - 1) / 2) / scale + offsets  # [N, 1, 2r+1, 1] level px
    return sample_1d(volume, pos)


def sample_1d(row: Tensor, pos: Tensor) -> Tensor:
    """Linear interpolation of ``row`` ``[N, C, 1, w]`` at pixel positions ``pos``
    ``[N, 1, K, 1]`` (centres at integers, zeros outside) -> ``[N, C K]``."""
    width = row.shape[-1]
    x_norm = (2 * pos + 1) / width - 1  # align_corners=False normalisation
    grid = torch.cat([x_norm, torch.zeros_like(x_norm)], dim=-1)  # [N, 1, K, 2]
    out = F.grid_sample(row, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.reshape(out.shape[0], -1)


def convex_upsample(disp: Tensor, mask: Tensor, factor: int) -> Tensor:
    """RAFT convex upsampling: ``disp`` ``[B, 1, h, w]`` (px at 1/factor), ``mask``
    ``[B, 9 f^2, h, w]`` logits -> ``[B, 1, f h, f w]`` px at full resolution."""
    b, _, h, w = disp.shape
    weights = torch.softmax(mask.view(b, 1, 9, factor, factor, h, w), dim=2)
    patches = F.unfold(factor * disp, 3, padding=1).view(b, 1, 9, 1, 1, h, w)
    up = (weights * patches).sum(dim=2)  # [B, 1, f, f, h, w]
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 1, factor * h, factor * w)
