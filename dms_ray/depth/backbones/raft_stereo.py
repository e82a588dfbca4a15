"""RAFT-Stereo: multilevel recurrent field transforms for stereo matching.

Reference: L. Lipson, Z. Teed, J. Deng, "RAFT-Stereo: Multilevel Recurrent Field Transforms for
Stereo Matching", 3DV 2021 (after Teed & Deng, "RAFT", ECCV 2020); published code
github.com/princeton-vl/RAFT-Stereo (followed at commit 6068c1a). Own implementation of the
published forward pass (pieces in :mod:`dms_ray.depth.backbones.recurrent`).

Published forward pass (the default build computes it):

0. Input ``[0, 255]`` mapped to ``[-1, 1]`` by ``2 (x / 255) - 1`` (here the ``[0, 1]`` input
   is scaled to ``[0, 255]`` first: :func:`to_signed`).
1. Feature encoder ``fnet`` (instance norm, both views in one batch) to ``1 / 2^n_downsample``
   (1/4), ``4 width`` = 256 channels. Context encoder ``cnet`` (batch norm, left view only)
   giving a hidden state (``tanh``) and a context (``ReLU``) per GRU level at 1/4, 1/8, 1/16;
   ``context_zqr_convs`` turn the context once into the three gate biases of each level's
   ConvGRU. ``shared_backbone`` (the real-time model): one trunk for both, matching features
   from a residual block + 3x3 conv (``conv2``) on it.
2. All-pairs correlation along each row, ``<f_l(x), f_r(x')> / sqrt(C)``, average-pooled along
   ``x'`` into ``corr_levels`` (4) levels; level ``l`` is looked up at ``x' / 2^l + k``,
   ``|k| <= corr_radius`` (4), around the current match ``x' = x + flow``.
3. The flow is carried as 2 channels ``(-d, 0)`` (``coords1 - coords0``; the vertical channel
   stays 0): from ``flow = 0``, ``iters`` updates (22 in training, ``test_iters`` = 32 in eval
   mode): motion features from the lookup and the 2-channel flow (``convf1`` sees both
   channels, the motion conv gives 126 channels + the flow); the multilevel GRUs
   (``n_gru_layers`` = 3: 1/16 and 1/8 GRUs see the pooled finer and the upsampled coarser
   hidden states); ``flow += delta`` from the 2-channel ``flow_head`` with its vertical channel
   set to 0. ``slow_fast``: the coarser GRUs run one (1/8) and two (1/16) extra times per
   iteration. The flow is detached between iterations.
4. Every iterate is upsampled by RAFT's convex combination of its 3x3 neighbourhood (masks
   ``update_block.mask`` from the finest hidden state, scaled by 0.25); eval mode upsamples only
   the last iterate. The published test-time output is ``(flow at 1/4, flow_up)``: here
   ``disp = -flow_up`` (horizontal channel), not clamped (``common.clamp_output`` is the
   training-time clamp).

Official checkpoint (``RAFTStereo.official``): the released ``raftstereo-*.pth`` files are the
``state_dict`` of an ``nn.DataParallel``: a bare dict, every key prefixed ``module.``; the
module names here are the official ones, so keys map one to one (RAFT's residual blocks list
their projection norm twice, as ``norm3`` and ``downsample.1``). Parameters of the default
build: 11 116 176, as the official model. GRU levels that ``n_gru_layers < 3`` does not use are
not built (the official code builds them anyway: they are ``official.unused``, zeros on export),
so the released real-time checkpoint loads into ``preset="realtime"`` too.

Checked side by side with the official code (commit 6068c1a, run outside the project, random
official weights, 64x128): identical outputs (max abs difference 0.0) for the default build in
eval mode (32 iterations) and training mode, and for the real-time preset.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dms_ray.depth.backbones.common import (
    BackboneError,
    check_common_args,
    check_pair,
    disp_output,
)
from dms_ray.depth.backbones.official import OfficialFormat
from dms_ray.depth.backbones.recurrent import (
    RAFT_LEVELS,
    ContextEncoder,
    ConvGRU,
    CorrPyramid1D,
    FeatureEncoder,
    MultiLevelUpdate,
    ResidualBlock,
    convex_upsample,
    to_signed,
)
from dms_ray.depth.backbones.registry import register

__all__ = ["RAFTStereo", "CorrPyramid1D", "convex_upsample", "to_signed"]

REALTIME = {"shared_backbone": True, "n_downsample": 3, "n_gru_layers": 2, "slow_fast": True,
            "test_iters": 7}


@register("raft_stereo",
          tiny={"width": 8, "iters": 3, "test_iters": 3, "corr_levels": 2, "corr_radius": 2,
                "max_disp": 32},
          presets={"realtime": REALTIME})
class RAFTStereo(nn.Module):
    """RAFT-Stereo (Lipson et al. 2021); see the module docstring.

    Args:
        max_disp: kept for the common interface (RAFT-Stereo has no disparity range; the
            training-time clamp uses it).
        width: encoder base channels (paper: 64); stages ``w, 1.5 w, 2 w``, matching features
            ``4 w``, hidden state and context ``2 w`` per level, motion features ``2 w``.
        iters: GRU iterations in training mode (paper: 22); ``test_iters`` in eval mode (32).
        n_gru_layers: GRU levels 1..3 (at 1/4, 1/8, 1/16; paper: 3).
        n_downsample: the GRU resolution is ``1 / 2^n_downsample`` (paper: 2; real-time: 3).
        corr_levels, corr_radius: correlation pyramid levels (4) and lookup radius (4).
        slow_fast: run the coarser GRUs more often (real-time model).
        shared_backbone: one encoder trunk for context and matching features (real-time).
        context_norm: norm of the context encoder (``"batch"``; also instance, group, None).

    Preset ``"realtime"`` (``build_backbone("raft_stereo", preset="realtime")``): shared backbone,
    ``n_downsample=3``, 2 GRU levels, slow-fast, 7 iterations at test time, as the paper's
    real-time model.
    """

    is_stereo = True
    official = OfficialFormat("princeton-vl/RAFT-Stereo", prefix="module.",
                              unused=lambda net: net.unused_official())

    def __init__(self, max_disp: float = 192, width: int = 64, iters: int = 22,
                 test_iters: int = 32, n_gru_layers: int = 3, n_downsample: int = 2,
                 corr_levels: int = 4, corr_radius: int = 4, slow_fast: bool = False,
                 shared_backbone: bool = False, context_norm: str | None = "batch") -> None:
        super().__init__()
        check_common_args("raft_stereo", max_disp, width, min_width=2)
        if iters < 1 or test_iters < 1 or corr_levels < 1 or corr_radius < 0:
            raise BackboneError(f"raft_stereo: need iters, test_iters, corr_levels >= 1 and "
                                f"corr_radius >= 0; got {iters}, {test_iters}, {corr_levels}, "
                                f"{corr_radius}")
        if n_gru_layers not in (1, 2, 3) or n_downsample not in (2, 3):
            raise BackboneError(f"raft_stereo: n_gru_layers must be 1..3 and n_downsample 2 or "
                                f"3; got {n_gru_layers}, {n_downsample}")
        self.max_disp = float(max_disp)
        self.width, self.iters, self.test_iters = width, iters, test_iters
        self.n_gru_layers, self.factor = n_gru_layers, 2 ** n_downsample
        self.corr_levels, self.corr_radius = corr_levels, corr_radius
        self.slow_fast, self.shared_backbone = slow_fast, shared_backbone
        self.context_norm, self.n_downsample = context_norm, n_downsample
        hidden = self.hidden = 2 * width
        self.cnet = ContextEncoder(width, [hidden, hidden], context_norm, n_downsample,
                                   n_gru_layers, RAFT_LEVELS)
        corr_ch = corr_levels * (2 * corr_radius + 1)
        mask = nn.Sequential(nn.Conv2d(hidden, 4 * width, 3, padding=1), nn.ReLU(inplace=True),
                             nn.Conv2d(4 * width, 9 * self.factor ** 2, 1))
        self.update_block = MultiLevelUpdate(hidden, corr_ch, width, n_gru_layers, 4 * width,
                                             flow_ch=2, names=RAFT_LEVELS,
                                             head_name="flow_head", tag="f", mask=mask,
                                             mask_name="mask")
        self.context_zqr_convs = nn.ModuleList([nn.Conv2d(hidden, 3 * hidden, 3, padding=1)
                                                for _ in range(n_gru_layers)])
        if shared_backbone:
            self.conv2 = nn.Sequential(ResidualBlock(2 * width, 2 * width, "instance"),
                                       nn.Conv2d(2 * width, 4 * width, 3, padding=1))
        else:
            self.fnet = FeatureEncoder(width, 4 * width, "instance", n_downsample)

    def unused_official(self) -> dict[str, Tensor]:
        """The parameters the official code builds for GRU levels that ``n_gru_layers < 3``
        does not use (``cnet.layer5``, ``cnet.outputs32``, ``update_block.gru32`` ... of the
        real-time model), as zeros: dropped on load, written on export."""
        if self.n_gru_layers == 3:
            return {}
        hidden, n = self.hidden, self.n_gru_layers
        with torch.device("meta"):
            full = {"cnet": ContextEncoder(self.width, [hidden, hidden], self.context_norm,
                                           self.n_downsample, 3, RAFT_LEVELS),
                    "update_block.gru16": ConvGRU(hidden, hidden),
                    "update_block.gru32": ConvGRU(hidden, hidden)}
        if n == 2:
            del full["update_block.gru16"]
        ours = self.state_dict()
        return {f"{prefix}.{k}": torch.zeros(v.shape, dtype=v.dtype)
                for prefix, module in full.items() for k, v in module.state_dict().items()
                if f"{prefix}.{k}" not in ours}

    def encode(self, left: Tensor, right: Tensor
               ) -> tuple[Tensor, Tensor, list[Tensor], list[list[Tensor]]]:
        """Images in [-1, 1] -> matching features of both views, initial hidden states and the
        gate biases per GRU level."""
        b = left.shape[0]
        if self.shared_backbone:
            levels, trunk = self.cnet(torch.cat([left, right], 0), dual=True)
            fmaps = self.conv2(trunk)
        else:
            levels, _ = self.cnet(left)
            fmaps = self.fnet(torch.cat([left, right], 0))
        net = [torch.tanh(lv[0]) for lv in levels]
        context = [list(conv(torch.relu(lv[1])).chunk(3, dim=1))
                   for conv, lv in zip(self.context_zqr_convs, levels, strict=True)]
        return fmaps[:b], fmaps[b:], net, context

    def forward(self, left: Tensor, right: Tensor, iters: int | None = None) -> dict:
        """``left``, ``right`` ``[B, 3, H, W]`` in [0, 1] -> the contract dict. ``disp_iters``
        holds every upsampled iterate in training mode, the last one in eval mode."""
        check_pair(left, right, "raft_stereo")
        if iters is None:
            iters = self.iters if self.training else self.test_iters
        fl, fr, net, context = self.encode(to_signed(left), to_signed(right))
        pyramid = CorrPyramid1D(fl, fr, self.corr_levels, self.corr_radius)
        n = self.n_gru_layers
        b, _, h, w = fl.shape
        coords0 = torch.arange(w, device=fl.device, dtype=torch.float32).view(1, 1, 1, w)
        coords1 = coords0.expand(b, 1, h, w)  # x of the match in the right view (1/factor px)
        zeros = fl.new_zeros(b, 1, h, w, dtype=torch.float32)  # the flow's vertical channel
        iterates = []
        for itr in range(iters):
            coords1 = coords1.detach()
            corr = pyramid.lookup_at(coords1)  # [B, L (2r+1), h, w]
            flow = torch.cat([coords1 - coords0, zeros], dim=1)  # (-d, 0)
            if self.slow_fast and n == 3:
                net, _ = self.update_block(net, context, level0=False, level1=False,
                                           update=False)
            if self.slow_fast and n >= 2:
                net, _ = self.update_block(net, context, level0=False, level2=n == 3,
                                           update=False)
            net, delta = self.update_block(net, context, corr, flow)
            coords1 = coords1 + delta[:, :1]  # the vertical delta is dropped (epipolar)
            if not self.training and itr < iters - 1:
                continue
            mask = 0.25 * self.update_block.mask_of(net[0])
            flow_up = convex_upsample(coords1 - coords0, mask, self.factor)
            iterates.append(-flow_up)
        return disp_output(iterates[-1], [iterates[-1]], iterates)
