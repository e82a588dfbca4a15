"""Pieces shared by the recurrent stereo networks (RAFT-Stereo and IGEV-Stereo).

After L. Lipson, Z. Teed, J. Deng, "RAFT-Stereo: Multilevel Recurrent Field Transforms for Stereo
Matching", 3DV 2021 (code: github.com/princeton-vl/RAFT-Stereo, ``core/extractor.py``,
``core/update.py``, ``core/corr.py``), which IGEV-Stereo (Xu et al., CVPR 2023, code
github.com/gangweiX/IGEV) reuses for its context network and update block. Own implementation;
the submodules carry the published attribute names (``conv1``, ``norm1``, ``layer1`` ...,
``outputs08``, ``gru08``, ``convc1`` ...) so that a ``state_dict`` has the official checkpoint's
keys and shapes. Channel counts below are those of the published nets for ``width = 64``.

* :class:`ResidualBlock` / :class:`FeatureEncoder` / :class:`ContextEncoder`: RAFT's residual
  encoders (7x7 stem, stages ``w, 1.5 w, 2 w``); the context encoder continues with two more
  stride-2 stages and gives a hidden-state and a context map per GRU level (1/4, 1/8, 1/16).
* :class:`ConvGRU`, :class:`MotionEncoder`, :class:`MultiLevelUpdate`: the multilevel GRU update
  (the coarse GRUs see the pooled finer state and the upsampled coarser state).
* :class:`CorrPyramid1D`, :func:`sample_level`, :func:`sample_1d`: the row-wise all-pairs
  correlation pyramid, pooled level ``l`` sampled at ``x / 2^l`` as the published code does.
* :func:`convex_upsample`: RAFT's learned convex upsampling.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dms_ray.depth.backbones.common import norm_layer

#: level names of the GRUs / context heads, finest first, as the official code spells them
RAFT_LEVELS = ("08", "16", "32")
IGEV_LEVELS = ("04", "08", "16")


def to_signed(image: Tensor) -> Tensor:
    """``[0, 1]`` -> the published ``2 (x / 255) - 1`` of ``x = 255 image`` (RAFT-Stereo, IGEV),
    written as the official code computes it: ``2 * image - 1`` differs by float rounding, which
    32 iterations of a random network amplify to ~0.1 px."""
    return 2 * (image * 255.0 / 255.0) - 1.0


def _norm(kind: str | None, channels: int, groups: int) -> nn.Module:
    """RAFT's norms: batch / instance (not affine) / group (``groups`` groups) / none."""
    if kind == "group":
        if groups < 1 or channels % groups:
            groups = math.gcd(channels, 8)
        return nn.GroupNorm(groups, channels)
    return norm_layer(None if kind == "none" else kind, channels)


class ResidualBlock(nn.Module):
    """RAFT residual block: conv-norm-ReLU twice (ReLU also after the second norm), a 1x1
    projection skip ``downsample = (conv, norm3)`` when the shape changes, ReLU of the sum.
    Convs keep their bias (as RAFT). ``norm3`` is also an attribute, so it appears twice in the
    ``state_dict`` (``norm3.*`` and ``downsample.1.*``), as in the official checkpoints."""

    def __init__(self, in_ch: int, out_ch: int, norm: str | None, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1)
        self.norm1 = _norm(norm, out_ch, out_ch // 8)
        self.norm2 = _norm(norm, out_ch, out_ch // 8)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.norm3 = _norm(norm, out_ch, out_ch // 8)
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride),
                                            self.norm3)

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return F.relu(x + y)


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


class _Trunk(nn.Module):
    """7x7 stem (``conv1``, ``norm1``) + stages ``layer1..3`` ``(w, 1.5 w, 2 w)`` down to
    ``1 / 2^n_downsample`` (the stem has stride 2 only when ``n_downsample > 2``)."""

    def _build_trunk(self, width: int, norm: str | None, n_downsample: int) -> int:
        w1, w2, w3 = width, (3 * width) // 2, 2 * width
        self.norm1 = _norm(norm, w1, 8)
        self.conv1 = nn.Conv2d(3, w1, 7, stride=1 + (n_downsample > 2), padding=3)
        self.layer1 = _stage(w1, w1, norm, 1)
        self.layer2 = _stage(w1, w2, norm, 1 + (n_downsample > 1))
        self.layer3 = _stage(w2, w3, norm, 1 + (n_downsample > 0))
        return w3

    def trunk(self, x: Tensor) -> Tensor:
        x = F.relu(self.norm1(self.conv1(x)))
        return self.layer3(self.layer2(self.layer1(x)))


class FeatureEncoder(_Trunk):
    """RAFT ``BasicEncoder``: residual trunk and a 1x1 head ``conv2`` to ``out_ch`` (matching
    features)."""

    def __init__(self, width: int, out_ch: int, norm: str | None, n_downsample: int) -> None:
        super().__init__()
        ch = self._build_trunk(width, norm, n_downsample)
        self.conv2 = nn.Conv2d(ch, out_ch, 1)
        _init_encoder(self)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(self.trunk(x))


class ContextEncoder(_Trunk):
    """RAFT-Stereo ``MultiBasicEncoder``: the trunk, then two stride-2 stages ``layer4``,
    ``layer5``; per GRU level ``i`` (at ``1 / 2^(n_downsample + i)``) a ``ModuleList``
    ``outputs<names[i]>`` with one head per entry of ``out_dims`` (hidden state, context).
    Heads of levels 0 and 1 are a residual block + 3x3 conv, level 2 a 3x3 conv. Only the
    ``levels`` levels used are built.

    ``forward(x)`` -> ``[[head_0(level 0), head_1(level 0), ...], [... level 1], ...]``;
    with ``dual=True`` the batch holds both views, the heads see only its first half and the
    trunk output of the whole batch is returned too (RAFT-Stereo's shared backbone).
    """

    def __init__(self, width: int, out_dims: Sequence[int], norm: str | None, n_downsample: int,
                 levels: int, names: Sequence[str] = RAFT_LEVELS) -> None:
        super().__init__()
        ch = self._build_trunk(width, norm, n_downsample)
        self.levels = levels
        self.names = tuple(names)
        if levels > 1:
            self.layer4 = _stage(ch, ch, norm, 2)
        if levels > 2:
            self.layer5 = _stage(ch, ch, norm, 2)
        for level in range(levels):
            heads = []
            for dim in out_dims:
                conv = nn.Conv2d(ch, dim, 3, padding=1)
                heads.append(nn.Sequential(ResidualBlock(ch, ch, norm), conv) if level < 2
                             else conv)
            setattr(self, f"outputs{self.names[level]}", nn.ModuleList(heads))
        _init_encoder(self)

    def forward(self, x: Tensor, dual: bool = False) -> tuple[list[list[Tensor]], Tensor | None]:
        shared = self.trunk(x)
        x = shared[: shared.shape[0] // 2] if dual else shared
        outs = []
        for level in range(self.levels):
            if level > 0:
                x = getattr(self, f"layer{level + 3}")(x)
            outs.append([head(x) for head in getattr(self, f"outputs{self.names[level]}")])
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
    """Correlation (or geometry) features + the current flow / disparity (``flow_ch``
    channels) -> ``out_ch`` motion features, the flow itself being the last ``flow_ch``
    channels (RAFT ``BasicMotionEncoder``; widths 64 / 128). The flow convs are
    ``conv<tag>1``, ``conv<tag>2``: RAFT-Stereo's ``convf*`` on its 2-channel flow ``(-d, 0)``,
    IGEV's ``convd*`` on the 1-channel disparity."""

    def __init__(self, corr_ch: int, width: int, out_ch: int, flow_ch: int = 2,
                 tag: str = "f") -> None:
        super().__init__()
        self.tag = tag
        self.convc1 = nn.Conv2d(corr_ch, width, 1)
        self.convc2 = nn.Conv2d(width, width, 3, padding=1)
        setattr(self, f"conv{tag}1", nn.Conv2d(flow_ch, width, 7, padding=3))
        setattr(self, f"conv{tag}2", nn.Conv2d(width, width, 3, padding=1))
        self.conv = nn.Conv2d(2 * width, out_ch - flow_ch, 3, padding=1)

    def forward(self, corr: Tensor, flow: Tensor) -> Tensor:
        c = F.relu(self.convc2(F.relu(self.convc1(corr))))
        f1, f2 = getattr(self, f"conv{self.tag}1"), getattr(self, f"conv{self.tag}2")
        f = F.relu(f2(F.relu(f1(flow))))
        return torch.cat([F.relu(self.conv(torch.cat([c, f], dim=1))), flow], dim=1)


class Head(nn.Module):
    """RAFT's ``FlowHead`` / IGEV's ``DispHead``: 3x3 conv, ReLU, 3x3 conv."""

    def __init__(self, in_ch: int, hidden: int, out_ch: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, out_ch, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(F.relu(self.conv1(x)))


def pool2x(x: Tensor) -> Tensor:
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def interp(x: Tensor, like: Tensor) -> Tensor:
    return F.interpolate(x, like.shape[2:], mode="bilinear", align_corners=True)


class MultiLevelUpdate(nn.Module):
    """RAFT-Stereo ``BasicMultiUpdateBlock``: the motion ``encoder``, GRUs ``gru<names[i]>`` at
    ``levels`` (1..3) resolutions, a head ``<head_name>`` (3x3 conv to ``head_ch``, ReLU, 3x3
    conv to ``flow_ch``) and the network's upsampling-mask module ``<mask_name>`` (``mask``),
    which the caller evaluates on the finest state when it needs it."""

    def __init__(self, hidden: int, corr_ch: int, motion_width: int, levels: int,
                 head_ch: int, flow_ch: int = 2, names: Sequence[str] = RAFT_LEVELS,
                 head_name: str = "flow_head", tag: str = "f", mask: nn.Module | None = None,
                 mask_name: str = "mask") -> None:
        super().__init__()
        if levels not in (1, 2, 3):
            raise ValueError(f"need 1 to 3 GRU levels, got {levels}")
        self.levels, self.names = levels, tuple(names)
        self.head_name, self.mask_name = head_name, mask_name
        motion_ch = 2 * motion_width
        self.encoder = MotionEncoder(corr_ch, motion_width, motion_ch, flow_ch, tag)
        n0, n1, n2 = self.names
        setattr(self, f"gru{n0}", ConvGRU(hidden, motion_ch + hidden * (levels > 1)))
        if levels > 1:
            setattr(self, f"gru{n1}", ConvGRU(hidden, hidden + hidden * (levels == 3)))
        if levels == 3:
            setattr(self, f"gru{n2}", ConvGRU(hidden, hidden))
        setattr(self, head_name, Head(hidden, head_ch, flow_ch))
        if mask is not None:
            setattr(self, mask_name, mask)

    def gru(self, level: int) -> ConvGRU:
        return getattr(self, f"gru{self.names[level]}")

    def mask_of(self, net0: Tensor) -> Tensor:
        """The mask module on the finest hidden state."""
        return getattr(self, self.mask_name)(net0)

    def forward(self, net: list[Tensor], context: list[Sequence[Tensor]],
                corr: Tensor | None = None, flow: Tensor | None = None, level0: bool = True,
                level1: bool = True, level2: bool = True, update: bool = True
                ) -> tuple[list[Tensor], Tensor | None]:
        """One (partial) update; ``net`` is changed in place and returned with the head's
        delta (``None`` unless ``update``). ``level*`` pick the GRUs run (slow-fast schedule)."""
        if level2 and self.levels == 3:
            net[2] = self.gru(2)(net[2], context[2], pool2x(net[1]))
        if level1 and self.levels > 1:
            extra = [interp(net[2], net[1])] if self.levels == 3 else []
            net[1] = self.gru(1)(net[1], context[1], pool2x(net[0]), *extra)
        if level0:
            motion = self.encoder(corr, flow)
            extra = [interp(net[1], net[0])] if self.levels > 1 else []
            net[0] = self.gru(0)(net[0], context[0], motion, *extra)
        if not update:
            return net, None
        return net, getattr(self, self.head_name)(net[0])


class CorrPyramid1D:
    """All-pairs row correlation ``<f_l(x), f_r(x')> / sqrt(C)`` as ``[B*h*w, 1, 1, w']`` and its
    average-pooled levels (RAFT-Stereo section 3.2; ``CorrBlock1D`` of the published code),
    computed in float32."""

    def __init__(self, fl: Tensor, fr: Tensor, num_levels: int, radius: int,
                 scale: bool = True) -> None:
        b, c, h, w = fl.shape
        with torch.autocast(fl.device.type, enabled=False):
            corr = torch.einsum("bchx,bchv->bhxv", fl.float(), fr.float())
        if scale:
            corr = corr / math.sqrt(c)
        corr = corr.reshape(b * h * w, 1, 1, w)
        self.levels = pool_levels(corr, num_levels)
        self.num_levels = num_levels
        self.radius = radius
        self.shape = (b, h, w)

    @property
    def out_channels(self) -> int:
        return self.num_levels * (2 * self.radius + 1)

    def lookup_level(self, target: Tensor, level: int) -> Tensor:
        """Level ``level`` sampled around ``target`` (``[B*h*w, 1, 1, 1]`` level-0 px of the
        right view) -> ``[B*h*w, 2r + 1]``; zeros for a level too narrow to exist."""
        if level >= len(self.levels):
            return target.new_zeros(target.shape[0], 2 * self.radius + 1)
        return sample_level(self.levels[level], target, level, self.radius)

    def lookup(self, disp: Tensor) -> Tensor:
        """Correlation around ``x - disp`` (``[B, 1, h, w]`` px at this resolution) ->
        ``[B, L (2r + 1), h, w]``; linear interpolation, zeros outside the row."""
        b, h, w = self.shape
        x = torch.arange(w, device=disp.device, dtype=torch.float32).view(1, 1, 1, w)
        return self.lookup_at(x - disp.float())

    def lookup_at(self, target: Tensor) -> Tensor:
        """Correlation around the right-view positions ``target`` ``[B, 1, h, w]`` (px)."""
        b, h, w = self.shape
        target = target.permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, 1)
        out = torch.cat([self.lookup_level(target, level) for level in range(self.num_levels)],
                        dim=1)  # [BHW, L (2r+1)]
        return out.view(b, h, w, -1).permute(0, 3, 1, 2).contiguous()


def pool_levels(volume: Tensor, num_levels: int) -> list[Tensor]:
    """``volume`` ``[N, C, 1, n]`` and up to ``num_levels - 1`` average poolings by 2 along
    ``n`` (stops before a level would be empty)."""
    levels = [volume]
    for _ in range(num_levels - 1):
        if levels[-1].shape[-1] < 2:
            break
        levels.append(F.avg_pool2d(levels[-1], (1, 2), stride=(1, 2)))
    return levels


def sample_level(volume: Tensor, centre: Tensor, level: int, radius: int) -> Tensor:
    """Samples of a pooled level ``volume`` ``[N, C, 1, n]`` at ``2r + 1`` unit steps around
    ``centre / 2^level`` (``centre`` ``[N, 1, 1, 1]`` in level-0 px) -> ``[N, C (2r + 1)]``.

    As the published RAFT-Stereo / IGEV code: level ``l`` is read at ``x / 2^l`` (not at the
    centre ``(x - (2^l - 1) / 2) / 2^l`` of the pooled cells)."""
    offsets = torch.arange(-radius, radius + 1, device=centre.device,
                           dtype=centre.dtype).view(1, 1, -1, 1)
    pos = centre / 2 ** level + offsets  # [N, 1, 2r+1, 1] level px
    return sample_1d(volume, pos)


def sample_1d(row: Tensor, pos: Tensor) -> Tensor:
    """Linear interpolation of ``row`` ``[N, C, 1, w]`` at pixel positions ``pos``
    ``[N, 1, K, 1]`` (centres at integers, zeros outside) -> ``[N, C K]``.

    Normalised as the published code's ``bilinear_sampler`` (``align_corners=True``,
    ``2 pos / (w - 1) - 1``); a row of one pixel uses the equivalent ``align_corners=False``
    form (the published code would divide by zero)."""
    width = row.shape[-1]
    if width > 1:
        x_norm, corners = 2 * pos / (width - 1) - 1, True
    else:
        x_norm, corners = (2 * pos + 1) / width - 1, False
    grid = torch.cat([x_norm, torch.zeros_like(x_norm)], dim=-1)  # [N, 1, K, 2]
    out = F.grid_sample(row, grid, mode="bilinear", padding_mode="zeros", align_corners=corners)
    return out.reshape(out.shape[0], -1)


def convex_upsample(flow: Tensor, mask: Tensor, factor: int) -> Tensor:
    """RAFT convex upsampling: ``flow`` ``[B, D, h, w]`` (px at 1/factor), ``mask``
    ``[B, 9 f^2, h, w]`` logits -> ``[B, D, f h, f w]`` px at full resolution."""
    b, d, h, w = flow.shape
    weights = torch.softmax(mask.view(b, 1, 9, factor, factor, h, w), dim=2)
    patches = F.unfold(factor * flow, 3, padding=1).view(b, d, 9, 1, 1, h, w)
    up = (weights * patches).sum(dim=2)  # [B, D, f, f, h, w]
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, d, factor * h, factor * w)
