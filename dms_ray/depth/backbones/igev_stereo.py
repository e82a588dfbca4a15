"""IGEV-Stereo: iterative geometry encoding volume for stereo matching.

Reference: G. Xu, X. Wang, X. Ding, X. Yang, "Iterative Geometry Encoding Volume for Stereo
Matching", CVPR 2023; published code github.com/gangweiX/IGEV (``IGEV-Stereo/``, followed at
commit e61a675). Own implementation of the published forward pass (the default build computes
it); module names are the official ones.

0. Input ``[0, 255]`` mapped to ``[-1, 1]`` by ``2 (x / 255) - 1`` (here the ``[0, 1]`` input is
   scaled to ``[0, 255]`` first: :func:`.recurrent.to_signed`).
1. Features ``feature``: timm 0.5.4's ``mobilenetv2_100`` stages with an upsampling path
   (:mod:`.mobilenet`; 1/4, 1/8, 1/16, 1/32), concatenated at 1/4 with a small instance-norm
   stem (``stem_2`` 1/2 -> ``stem_4`` 1/4); ``conv`` (3x3) + ``desc`` (1x1) give the matching
   descriptors. Each view runs through on its own.
2. Geometry encoding volume: group-wise correlation (8 groups) at 1/4 over ``max_disp // 4``
   candidates, ``corr_stem`` (3D conv), channel attention from the 2D features
   (``corr_feature_att``), a 3D hourglass with feature attention at 1/8, 1/16, 1/32
   (``cost_agg``). The softmax regression of ``classifier`` gives the initial disparity.
3. Combined geometry encoding volume: the regularised volume pooled along the disparity axis
   and the all-pairs correlation of the descriptors (not scaled) pooled along ``x'``,
   ``corr_levels`` = 2 levels, level ``l`` read at ``d / 2^l + k`` and ``(x - d) / 2^l + k``,
   ``|k| <= corr_radius`` (4); per level the volume samples, then the correlation samples.
4. Context network ``cnet`` and ConvGRU updates ``update_block`` as in RAFT-Stereo
   (:mod:`.recurrent`; GRUs ``gru04``, ``gru08``, ``gru16``; the disparity itself, 1 channel, is
   the motion input), ``iters`` = 22 in training, ``test_iters`` = 32 in eval mode, from the
   initial disparity, detached between iterations.
5. Upsampling by learned 3x3 weights at full resolution (``update_block.mask_feat_4`` ->
   ``spx_2_gru`` with the 1/2 stem -> ``spx_gru``, "context upsampling"); in training the
   initial disparity is upsampled the same way from the features (``spx_4``, ``spx_2``,
   ``spx``).

Outputs: ``disp_iters`` = ``[initial, iterate 1, ..., iterate N]`` in training mode (the
published ``(init_disp, disp_preds)``), the last iterate in eval mode (the published test-mode
output); ``disp_scales`` ``[disp]``; not clamped (``common.clamp_output`` is the training-time
clamp). The MobileNetV2 starts without ImageNet weights (the published training starts from
timm's; nothing is downloaded here). For ``max_disp`` that is not a multiple of 32 the volume
is padded to a multiple of 8 candidates and the regression runs over ``ceil(max_disp / 4)``
(the published code needs ``max_disp // 4`` divisible by 8).

Official checkpoint (``IGEVStereo.official``): ``torch.save`` of an ``nn.DataParallel``'s
``state_dict()``: a bare dict, every key prefixed ``module.``, keys one to one with dms-ray's;
``cost_agg.conv1_up.bn`` (a batch norm the official ``BasicConv(bn=False)`` builds but never
applies) is ``official.unused``: dropped on load, zeros on export. Parameters of the default
build: 12 598 098 (official 12 598 114, the 16 of that unused norm).

Checked side by side with the official code (commit e61a675, timm 0.5.4 with
``pretrained=False``, run outside the project, random official weights, 64x128): identical
outputs (max abs difference 0.0) in eval mode (32 iterations) and training mode.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dms_ray.depth.backbones.common import (
    BackboneError,
    build_volume,
    check_common_args,
    check_pair,
    disp_output,
    group_correlation,
    num_candidates,
)
from dms_ray.depth.backbones.mobilenet import BasicConv, Conv2x, MobileNetV2Pyramid, scaled
from dms_ray.depth.backbones.official import OfficialFormat
from dms_ray.depth.backbones.recurrent import (
    IGEV_LEVELS,
    ContextEncoder,
    CorrPyramid1D,
    MultiLevelUpdate,
    pool_levels,
    sample_level,
    to_signed,
)
from dms_ray.depth.backbones.registry import register

GROUPS = 8  # correlation groups = channels of the geometry encoding volume


class FeatureAtt(nn.Module):
    """Channel attention of a cost volume ``[B, C, D, h, w]`` from 2D features ``[B, F, h, w]``."""

    def __init__(self, cv_ch: int, feat_ch: int) -> None:
        super().__init__()
        self.feat_att = nn.Sequential(BasicConv(feat_ch, feat_ch // 2, 1, padding=0),
                                      nn.Conv2d(feat_ch // 2, cv_ch, 1))

    def forward(self, cv: Tensor, feat: Tensor) -> Tensor:
        return torch.sigmoid(self.feat_att(feat).unsqueeze(2)) * cv


def _conv3d(in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1) -> BasicConv:
    return BasicConv(in_ch, out_ch, kernel, stride, kernel // 2, is_3d=True)


class Hourglass3D(nn.Module):
    """IGEV's 3D hourglass: three stride-2 stages (2c, 4c, 6c) with feature attention, two
    transposed-conv stages with concatenation and aggregation, a last transposed conv to 8
    (``conv1_up``: no norm, no activation; the official one builds a batch norm ``bn`` it never
    uses, see ``IGEVStereo.official``)."""

    def __init__(self, c: int, feat_ch: tuple[int, int, int]) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(_conv3d(c, 2 * c, stride=2), _conv3d(2 * c, 2 * c))
        self.conv2 = nn.Sequential(_conv3d(2 * c, 4 * c, stride=2), _conv3d(4 * c, 4 * c))
        self.conv3 = nn.Sequential(_conv3d(4 * c, 6 * c, stride=2), _conv3d(6 * c, 6 * c))
        self.conv3_up = BasicConv(6 * c, 4 * c, 4, 2, 1, is_3d=True, deconv=True)
        self.conv2_up = BasicConv(4 * c, 2 * c, 4, 2, 1, is_3d=True, deconv=True)
        self.conv1_up = BasicConv(2 * c, GROUPS, 4, 2, 1, is_3d=True, deconv=True, norm=None,
                                  act=False)
        self.agg_0 = nn.Sequential(_conv3d(8 * c, 4 * c, 1), _conv3d(4 * c, 4 * c),
                                  _conv3d(4 * c, 4 * c))
        self.agg_1 = nn.Sequential(_conv3d(4 * c, 2 * c, 1), _conv3d(2 * c, 2 * c),
                                  _conv3d(2 * c, 2 * c))
        self.feature_att_8 = FeatureAtt(2 * c, feat_ch[0])
        self.feature_att_16 = FeatureAtt(4 * c, feat_ch[1])
        self.feature_att_32 = FeatureAtt(6 * c, feat_ch[2])
        self.feature_att_up_16 = FeatureAtt(4 * c, feat_ch[1])
        self.feature_att_up_8 = FeatureAtt(2 * c, feat_ch[0])

    def forward(self, x: Tensor, feats: list[Tensor]) -> Tensor:
        c1 = self.feature_att_8(self.conv1(x), feats[1])
        c2 = self.feature_att_16(self.conv2(c1), feats[2])
        c3 = self.feature_att_32(self.conv3(c2), feats[3])
        c2 = self.feature_att_up_16(self.agg_0(torch.cat([self.conv3_up(c3), c2], 1)), feats[2])
        c1 = self.feature_att_up_8(self.agg_1(torch.cat([self.conv2_up(c2), c1], 1)), feats[1])
        return self.conv1_up(c1)


class GeometryLookup:
    """Combined geometry encoding volume (IGEV section 3.3; ``Combined_Geo_Encoding_Volume`` of
    the published code): the regularised volume ``[B, C, D, h, w]`` pooled along ``D`` and the
    all-pairs correlation (not scaled) pooled along ``x'``; level ``l`` is sampled at
    ``d / 2^l + k`` and ``(x - d) / 2^l + k``, ``|k| <= radius``. Channels, as published: per
    level the ``C (2r + 1)`` volume samples, then the ``2r + 1`` correlation samples."""

    def __init__(self, geo: Tensor, match_left: Tensor, match_right: Tensor, levels: int,
                 radius: int) -> None:
        b, c, d, h, w = geo.shape
        vol = geo.float().permute(0, 3, 4, 1, 2).reshape(b * h * w, c, 1, d)
        self.geo = pool_levels(vol, levels)
        self.corr = CorrPyramid1D(match_left, match_right, levels, radius, scale=False)
        self.levels, self.radius, self.shape, self.channels_geo = levels, radius, (b, h, w), c

    @staticmethod
    def channels(levels: int, radius: int) -> int:
        return levels * (2 * radius + 1) * (GROUPS + 1)

    def __call__(self, disp: Tensor) -> Tensor:
        """``disp`` ``[B, 1, h, w]`` px at 1/4 -> ``[B, channels, h, w]``."""
        b, h, w = self.shape
        centre = disp.float().permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, 1)
        x = torch.arange(w, device=disp.device, dtype=torch.float32).view(1, 1, 1, w)
        target = (x - disp.float()).permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, 1)
        out = []
        for level in range(self.levels):
            if level < len(self.geo):
                out.append(sample_level(self.geo[level], centre, level, self.radius))
            else:  # a level too narrow to exist
                out.append(centre.new_zeros(b * h * w, self.channels_geo * (2 * self.radius + 1)))
            out.append(self.corr.lookup_level(target, level))
        out = torch.cat(out, dim=1)  # [BHW, L (C + 1) (2r+1)]
        return out.view(b, h, w, -1).permute(0, 3, 1, 2).contiguous()


def context_upsample(disp: Tensor, weights: Tensor) -> Tensor:
    """``disp`` ``[B, 1, h, w]`` (px at full resolution) and softmax ``weights``
    ``[B, 9, 4h, 4w]`` -> ``[B, 1, 4h, 4w]``: each full-res pixel mixes the 3x3 neighbourhood of
    its 1/4 pixel."""
    b, _, h, w = disp.shape
    patches = F.unfold(disp, 3, padding=1).view(b, 9, h, w)
    patches = F.interpolate(patches, scale_factor=4, mode="nearest")
    return (patches * weights).sum(1, keepdim=True)


@register("igev_stereo", tiny={"width": 8, "iters": 3, "test_iters": 3, "max_disp": 32})
class IGEVStereo(nn.Module):
    """IGEV-Stereo (Xu et al. 2023); see the module docstring.

    Args:
        max_disp: candidates of the geometry volume cover ``[0, max_disp)`` (paper: 192).
        width: context-encoder base channels (paper: 64; hidden states ``2 width``); the other
            published channel counts (MobileNetV2, stems, descriptors) scale with ``width / 64``.
        iters, test_iters: GRU iterations in training (22) and eval mode (32).
        n_gru_layers: GRU levels 1..3 (paper: 3). corr_levels, corr_radius: 2 and 4.
        slow_fast: run the coarser GRUs more often (off in the paper).
    """

    is_stereo = True
    official = OfficialFormat("gangweiX/IGEV", prefix="module.",
                              unused=lambda net: net.unused_official())

    def __init__(self, max_disp: float = 192, width: int = 64, iters: int = 22,
                 test_iters: int = 32, n_gru_layers: int = 3, corr_levels: int = 2,
                 corr_radius: int = 4, slow_fast: bool = False) -> None:
        super().__init__()
        check_common_args("igev_stereo", max_disp, width, min_width=4)
        if iters < 1 or test_iters < 1 or corr_levels < 1 or corr_radius < 0:
            raise BackboneError(f"igev_stereo: need iters, test_iters, corr_levels >= 1 and "
                                f"corr_radius >= 0; got {iters}, {test_iters}, {corr_levels}, "
                                f"{corr_radius}")
        if n_gru_layers not in (1, 2, 3):
            raise BackboneError(f"igev_stereo: n_gru_layers must be 1..3, got {n_gru_layers}")
        self.max_disp = float(max_disp)
        self.width, self.iters, self.test_iters = width, iters, test_iters
        self.n_gru_layers, self.slow_fast = n_gru_layers, slow_fast
        self.corr_levels, self.corr_radius = corr_levels, corr_radius
        self.num_disp4 = num_candidates(max_disp, 4)  # regression candidates at 1/4
        self.volume_disp4 = num_candidates(max_disp, 4, multiple=8)  # 3 stride-2 stages
        s = width / 64
        self.feature = MobileNetV2Pyramid(s)
        f4, f8, f16, f32 = self.feature.channels
        s2, s4, sx4 = scaled(32, s), scaled(48, s), scaled(24, s)
        self.stem_2 = nn.Sequential(BasicConv(3, s2, 3, 2, 1, norm="instance"),
                                    nn.Conv2d(s2, s2, 3, 1, 1, bias=False),
                                    nn.InstanceNorm2d(s2), nn.ReLU())
        self.stem_4 = nn.Sequential(BasicConv(s2, s4, 3, 2, 1, norm="instance"),
                                    nn.Conv2d(s4, s4, 3, 1, 1, bias=False),
                                    nn.InstanceNorm2d(s4), nn.ReLU())
        feat4 = f4 + s4
        self.conv = BasicConv(feat4, feat4, 3, norm="instance")
        self.desc = nn.Conv2d(feat4, scaled(96, s, GROUPS), 1)
        self.corr_stem = BasicConv(GROUPS, GROUPS, 3, is_3d=True)
        self.corr_feature_att = FeatureAtt(GROUPS, feat4)
        self.cost_agg = Hourglass3D(GROUPS, (f8, f16, f32))
        self.classifier = nn.Conv3d(GROUPS, 1, 3, 1, 1, bias=False)
        # upsampling weights of the initial disparity (from the features) ...
        self.spx_4 = nn.Sequential(BasicConv(feat4, sx4, 3, norm="instance"),
                                   nn.Conv2d(sx4, sx4, 3, 1, 1, bias=False),
                                   nn.InstanceNorm2d(sx4), nn.ReLU())
        self.spx_2 = Conv2x(sx4, s2, deconv=True, norm="instance")
        self.spx = nn.Sequential(nn.ConvTranspose2d(2 * s2, 9, 4, stride=2, padding=1))
        # ... and of the iterates (from the GRU state: update_block.mask_feat_4)
        hidden = 2 * width
        self.spx_2_gru = Conv2x(s2, s2, deconv=True)
        self.spx_gru = nn.Sequential(nn.ConvTranspose2d(2 * s2, 9, 4, stride=2, padding=1))
        # context network and update block
        self.cnet = ContextEncoder(width, [hidden, hidden], "batch", 2, n_gru_layers,
                                   IGEV_LEVELS)
        self.context_zqr_convs = nn.ModuleList([nn.Conv2d(hidden, 3 * hidden, 3, padding=1)
                                                for _ in range(n_gru_layers)])
        geo_ch = GeometryLookup.channels(corr_levels, corr_radius)
        mask_feat = nn.Sequential(nn.Conv2d(hidden, s2, 3, padding=1), nn.ReLU(inplace=True))
        self.update_block = MultiLevelUpdate(hidden, geo_ch, width, n_gru_layers, 4 * width,
                                             flow_ch=1, names=IGEV_LEVELS,
                                             head_name="disp_head", tag="d", mask=mask_feat,
                                             mask_name="mask_feat_4")

    def unused_official(self) -> dict[str, Tensor]:
        """``cost_agg.conv1_up.bn``: the batch norm the official ``BasicConv(bn=False)`` builds
        but never applies; zeros (dropped on load, written on export)."""
        n = GROUPS
        return {"cost_agg.conv1_up.bn.weight": torch.zeros(n),
                "cost_agg.conv1_up.bn.bias": torch.zeros(n),
                "cost_agg.conv1_up.bn.running_mean": torch.zeros(n),
                "cost_agg.conv1_up.bn.running_var": torch.zeros(n),
                "cost_agg.conv1_up.bn.num_batches_tracked": torch.zeros((), dtype=torch.long)}

    def features(self, image: Tensor) -> tuple[list[Tensor], Tensor, Tensor]:
        """One view in [-1, 1] -> pyramid (1/4 level with the stem features), 1/2 stem,
        matching descriptors at 1/4."""
        feats = self.feature(image)
        stem2 = self.stem_2(image)
        feats[0] = torch.cat([feats[0], self.stem_4(stem2)], 1)
        return feats, stem2, self.desc(self.conv(feats[0]))

    def upsample(self, disp4: Tensor, mask_feat: Tensor, stem2: Tensor) -> Tensor:
        """An iterate ``[B, 1, h, w]`` px at 1/4 -> ``[B, 1, 4h, 4w]`` px at full resolution."""
        weights = torch.softmax(self.spx_gru(self.spx_2_gru(mask_feat, stem2)), 1)
        return context_upsample(disp4 * 4, weights)

    def forward(self, left: Tensor, right: Tensor, iters: int | None = None) -> dict:
        """``left``, ``right`` ``[B, 3, H, W]`` in [0, 1] -> the contract dict."""
        check_pair(left, right, "igev_stereo")
        if iters is None:
            iters = self.iters if self.training else self.test_iters
        image_left, image_right = to_signed(left), to_signed(right)
        feats_left, stem2_left, match_left = self.features(image_left)  # each view on its own
        _, _, match_right = self.features(image_right)  # (batch norm), as published
        groups = GROUPS
        volume = build_volume(match_left, match_right, self.volume_disp4,
                              lambda fl, fr: group_correlation(fl, fr, groups))
        volume = self.corr_feature_att(self.corr_stem(volume), feats_left[0])
        geo = self.cost_agg(volume, feats_left)  # [B, 8, D/4, H/4, W/4]
        prob = torch.softmax(self.classifier(geo).squeeze(1)[:, : self.num_disp4], dim=1)
        index = torch.arange(self.num_disp4, device=prob.device, dtype=prob.dtype)
        disp = (prob * index.view(1, -1, 1, 1)).sum(1, keepdim=True)  # [B, 1, H/4, W/4]
        init_disp = disp

        levels, _ = self.cnet(image_left)
        net = [torch.tanh(lv[0]) for lv in levels]
        context = [list(conv(torch.relu(lv[1])).chunk(3, dim=1))
                   for conv, lv in zip(self.context_zqr_convs, levels, strict=True)]
        lookup = GeometryLookup(geo, match_left, match_right, self.corr_levels, self.corr_radius)
        n = self.n_gru_layers
        iterates = []
        for itr in range(iters):
            disp = disp.detach()
            geo_feat = lookup(disp)
            if self.slow_fast and n == 3:
                net, _ = self.update_block(net, context, level0=False, level1=False,
                                           update=False)
            if self.slow_fast and n >= 2:
                net, _ = self.update_block(net, context, level0=False, level2=n == 3,
                                           update=False)
            net, delta = self.update_block(net, context, geo_feat, disp)
            disp = disp + delta
            if not self.training and itr < iters - 1:
                continue
            up = self.upsample(disp, self.update_block.mask_of(net[0]), stem2_left)
            iterates.append(up)
        if self.training:
            weights = torch.softmax(self.spx(self.spx_2(self.spx_4(feats_left[0]), stem2_left)), 1)
            iterates.insert(0, context_upsample(init_disp * 4, weights))
        return disp_output(iterates[-1], [iterates[-1]], iterates)
