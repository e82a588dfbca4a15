"""RAFT-Stereo: multilevel recurrent field transforms for stereo matching.

Reference: L. Lipson, Z. Teed, J. Deng, "RAFT-Stereo: Multilevel Recurrent Field Transforms for
Stereo Matching", 3DV 2021 (after Teed & Deng, "RAFT", ECCV 2020); published code
github.com/princeton-vl/RAFT-Stereo. Own implementation of the published architecture
(pieces in :mod:`dms_ray.depth.backbones.recurrent`); the default build has ~11.1 M parameters
like the paper's model.

1. Feature encoder (instance norm, both views in one batch) to ``1 / 2^n_downsample`` (1/4),
   ``4 width`` = 256 channels. Context encoder (batch norm, left view only) giving a hidden state
   (``tanh``) and a context (``ReLU``) per GRU level at 1/4, 1/8, 1/16; the context is turned once
   into the three gate biases of each level's ConvGRU. ``shared_backbone`` (the real-time model):
   one trunk for both, matching features from a residual block + 3x3 conv on it.
2. All-pairs correlation along each row, ``<f_l(x), f_r(x')> / sqrt(C)``, average-pooled along
   ``x'`` into ``corr_levels`` (4) levels, looked up with radius ``corr_radius`` (4) around
   ``x - d``.
3. From ``d = 0``, ``iters`` updates (22 in training, ``test_iters`` = 32 in eval mode): motion
   features from the lookup and ``d``; the multilevel GRUs (``n_gru_layers`` = 3: 1/16 and 1/8
   GRUs see the pooled finer and the upsampled coarser hidden states); ``d += delta d`` from the
   1/4 state. ``slow_fast``: the coarser GRUs run one (1/8) and two (1/16) extra times per
   iteration. ``d`` is detached between iterations (as in RAFT).
4. Every iterate is upsampled by RAFT's convex combination of its 3x3 neighbourhood (masks from
   the finest hidden state, scaled by 0.25) and clamped to ``[0, max_disp]`` (straight-through
   gradient). Eval mode upsamples only the last iterate.

Differences from the published code, all small: the disparity is carried as a positive
``d`` (the code carries the flow ``-d`` plus an always-zero vertical channel: the motion encoder
and the head here have 1 channel where the code has 2); correlation pyramid levels are sampled at
the exact centres of their pooled cells, ``(x - (2^l - 1) / 2) / 2^l`` (the code uses
``x / 2^l``, a quarter-cell shift); context heads of GRU levels that are not used are not built;
outputs are clamped to ``max_disp``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dms_ray.depth.backbones.common import (
    BackboneError,
    check_common_args,
    check_pair,
    clamp_disp,
    disp_output,
)
from dms_ray.depth.backbones.recurrent import (
    ContextEncoder,
    CorrPyramid1D,
    FeatureEncoder,
    MultiLevelUpdate,
    ResidualBlock,
    convex_upsample,
)
from dms_ray.depth.backbones.registry import register

__all__ = ["RAFTStereo", "CorrPyramid1D", "convex_upsample"]

REALTIME = {"shared_backbone": True, "n_downsample": 3, "n_gru_layers": 2, "slow_fast": True,
            "test_iters": 7}


@register("raft_stereo",
          tiny={"width": 8, "iters": 3, "test_iters": 3, "corr_levels": 2, "corr_radius": 2,
                "max_disp": 32},
          presets={"realtime": REALTIME})
class RAFTStereo(nn.Module):
    """RAFT-Stereo (Lipson et al. 2021); see the module docstring.

    Args:
        max_disp: outputs are clamped to ``[0, max_disp]`` px at input resolution.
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
        hidden = self.hidden = 2 * width
        self.cnet = ContextEncoder(width, [hidden, hidden], context_norm, n_downsample,
                                   n_gru_layers)
        if shared_backbone:
            self.fnet_head = nn.Sequential(ResidualBlock(2 * width, 2 * width, "instance"),
                                           nn.Conv2d(2 * width, 4 * width, 3, padding=1))
        else:
            self.fnet = FeatureEncoder(width, 4 * width, "instance", n_downsample)
        self.context_zqr = nn.ModuleList([nn.Conv2d(hidden, 3 * hidden, 3, padding=1)
                                          for _ in range(n_gru_layers)])
        corr_ch = corr_levels * (2 * corr_radius + 1)
        self.update = MultiLevelUpdate(hidden, corr_ch, width, n_gru_layers, 4 * width)
        self.mask_head = nn.Sequential(nn.Conv2d(hidden, 4 * width, 3, padding=1),
                                       nn.ReLU(inplace=True),
                                       nn.Conv2d(4 * width, 9 * self.factor ** 2, 1))

    def encode(self, left: Tensor, right: Tensor
               ) -> tuple[Tensor, Tensor, list[Tensor], list[list[Tensor]]]:
        """Images in [-1, 1] -> matching features of both views, initial hidden states and the
        gate biases per GRU level."""
        b = left.shape[0]
        if self.shared_backbone:
            levels, trunk = self.cnet(torch.cat([left, right], 0), dual=True)
            fmaps = self.fnet_head(trunk)
        else:
            levels, _ = self.cnet(left)
            fmaps = self.fnet(torch.cat([left, right], 0))
        net = [torch.tanh(lv[0]) for lv in levels]
        context = [list(conv(torch.relu(lv[1])).chunk(3, dim=1))
                   for conv, lv in zip(self.context_zqr, levels, strict=True)]
        return fmaps[:b], fmaps[b:], net, context

    def forward(self, left: Tensor, right: Tensor, iters: int | None = None) -> dict:
        """``left``, ``right`` ``[B, 3, H, W]`` in [0, 1] -> the contract dict. ``disp_iters``
        holds every upsampled iterate in training mode, the last one in eval mode."""
        check_pair(left, right, "raft_stereo")
        if iters is None:
            iters = self.iters if self.training else self.test_iters
        fl, fr, net, context = self.encode(left * 2 - 1, right * 2 - 1)
        pyramid = CorrPyramid1D(fl, fr, self.corr_levels, self.corr_radius)
        n = self.n_gru_layers
        disp = fl.new_zeros(fl.shape[0], 1, fl.shape[2], fl.shape[3])  # px at 1/factor
        iterates = []
        for itr in range(iters):
            disp = disp.detach()
            corr = pyramid.lookup(disp)  # [B, L (2r+1), h, w]
            if self.slow_fast and n == 3:
                net, _ = self.update(net, context, level0=False, level1=False, update=False)
            if self.slow_fast and n >= 2:
                net, _ = self.update(net, context, level0=False, level2=n == 3, update=False)
            net, delta = self.update(net, context, corr, disp)
            disp = disp + delta
            if not self.training and itr < iters - 1:
                continue
            up = convex_upsample(disp, 0.25 * self.mask_head(net[0]), self.factor)
            iterates.append(clamp_disp(up, self.max_disp))
        return disp_output(iterates[-1], [iterates[-1]], iterates)
