"""GwcNet: a 3D cost-volume network with group-wise correlation and stacked 3D hourglasses.

Reference: X. Guo, K. Yang, W. Yang, X. Wang, H. Li, "Group-wise Correlation Stereo Network",
CVPR 2019; published code github.com/xy-guo/GwcNet (``models/gwcnet.py``, followed here; own
implementation, blocks in :mod:`~dms_ray.depth.backbones.gwcnet_parts`).

The published forward pass (GwcNet-GC, the default; ``concat=False`` or ``preset="g"`` is
GwcNet-G, group-wise correlation only):

0. Input: ImageNet mean / std normalisation of the [0, 1] RGB images (the repository's
   ``get_transform``), done inside the network.
1. PSMNet-style residual features to 1/4 (no SPP; ``BasicBlock`` with no activation after the
   residual sum): stages of 3, 16, 3, 3 blocks (32, 64, 128, 128 channels, the last dilated 2);
   the outputs of the last three are concatenated into the 320-channel group-correlation
   feature, and ``lastconv`` gives the 12-channel concatenation feature (GC only). Each view
   is its own call (training-mode BatchNorm statistics per view, as published).
2. Volume at 1/4 over ``max_disp / 4`` planes: group-wise correlation (40 groups of 8
   channels) stacked with the concatenation volume ``[f_l(x), f_r(x - d)]`` (GC), zeros where
   ``x - d`` leaves the image.
3. ``dres0`` (two 3D conv + ReLU), ``cost0 = dres1(cost0) + cost0`` with no activation after
   the sum, three stacked 3D hourglasses (``dres2 .. dres4``, ReLU after their skip sums),
   a classifier per output (``classif0 .. classif3``, bias-free last conv).
4. Each classifier's score ``[B, 1, D/4, H/4, W/4]`` is upsampled trilinearly
   (``align_corners=False``) to ``[max_disp, H, W]`` and regressed by soft-argmin over
   ``0 .. max_disp - 1``. Training mode returns all four (deep supervision), eval the last.
   Output unclamped (softmax expectation, so within ``[0, max_disp - 1]`` anyway).

Official checkpoint (``main.py``): ``{"epoch", "model": <nn.DataParallel state dict, module.
prefix>, "optimizer"}``; the module names here are the official ones, so keys map one to one
(``GwcNet.official``). Parameters of the default build: 6 909 728 (GwcNet-GC), 6 518 560
(GwcNet-G), as the official models.

Generalisation (identical for the published ``max_disp``, a multiple of 16): the 1/4 volume has
``ceil(max_disp / 4)`` planes rounded up to a multiple of 4 (two stride-2 stages), upsampled to
4 x as many and regressed over the first ``max_disp``. Checked against the official code
(xy-guo/GwcNet at 0987074, CPU): bit for bit equal outputs, eval and training mode, GC and G.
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
    soft_argmin,
)
from dms_ray.depth.backbones.gwcnet_parts import (
    Hourglass,
    classifier,
    convbn,
    convbn3d,
    make_layer,
    published_init,
)
from dms_ray.depth.backbones.official import OfficialFormat
from dms_ray.depth.backbones.registry import register

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


class FeatureExtraction(nn.Module):
    """``[B, 3, H, W]`` -> ``(gwc features [B, 10w, H/4, W/4], concat features [B, Cc, ...]
    or None)`` (official ``feature_extraction``)."""

    def __init__(self, width: int, blocks: tuple[int, int, int, int], concat_ch: int | None
                 ) -> None:
        super().__init__()
        w = width
        self.firstconv = nn.Sequential(convbn(3, w, stride=2), nn.ReLU(True),
                                       convbn(w, w), nn.ReLU(True),
                                       convbn(w, w), nn.ReLU(True))  # 1/2
        self.layer1 = make_layer(w, w, blocks[0], 1, 1, "relu")  # 1/2
        self.layer2 = make_layer(w, 2 * w, blocks[1], 2, 1, "relu")  # 1/4
        self.layer3 = make_layer(2 * w, 4 * w, blocks[2], 1, 1, "relu")  # 1/4
        self.layer4 = make_layer(4 * w, 4 * w, blocks[3], 1, 2, "relu")  # 1/4, dilated
        self.lastconv: nn.Module | None = None
        if concat_ch is not None:
            self.lastconv = nn.Sequential(convbn(10 * w, 4 * w), nn.ReLU(True),
                                          nn.Conv2d(4 * w, concat_ch, 1, bias=False))

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor | None]:
        x = self.layer1(self.firstconv(image))
        l2 = self.layer2(x)
        l3 = self.layer3(l2)
        l4 = self.layer4(l3)
        gwc = torch.cat([l2, l3, l4], dim=1)  # [B, 10w, H/4, W/4]
        return gwc, None if self.lastconv is None else self.lastconv(gwc)


@register("gwcnet", tiny={"width": 8, "blocks": (1, 1, 1, 1), "num_hourglass": 1,
                          "max_disp": 32},
          presets={"g": {"concat": False}})
class GwcNet(nn.Module):
    """GwcNet-GC / GwcNet-G (Guo et al. 2019); see the module docstring.

    Args:
        max_disp: candidates ``0 .. max_disp - 1`` px at input resolution (published: 192).
        width: base channels (published: 32); gwc features 10 x width, 3D volumes width.
        blocks: residual blocks of the four feature stages (published: 3, 16, 3, 3).
        group_channels: channels per correlation group (published: 8, i.e. 40 groups of 320).
        concat_channels: concatenation features per view (published: 12); ``None``:
            12 x width / 32.
        num_hourglass: stacked 3D hourglasses (published: 3).
        concat: the concatenation volume (GwcNet-GC, default); ``False``: GwcNet-G (preset
            ``"g"``).
    """

    is_stereo = True
    official = OfficialFormat("xy-guo/GwcNet", wrapper="model", prefix="module.",
                              extras={"epoch": 0, "optimizer": {}})

    def __init__(self, max_disp: float = 192, width: int = 32,
                 blocks: tuple[int, int, int, int] = (3, 16, 3, 3), group_channels: int = 8,
                 concat_channels: int | None = None, num_hourglass: int = 3,
                 concat: bool = True) -> None:
        super().__init__()
        check_common_args("gwcnet", max_disp, width)
        if (10 * width) % group_channels:
            raise BackboneError(f"gwcnet: 10 x width = {10 * width} is not divisible by "
                                f"group_channels = {group_channels}")
        if len(blocks) != 4 or min(blocks) < 1:
            raise BackboneError(f"gwcnet: blocks must be four counts >= 1, got {blocks}")
        if num_hourglass < 1:
            raise BackboneError(f"gwcnet: num_hourglass must be >= 1, got {num_hourglass}")
        self.max_disp = float(max_disp)
        self.width = width
        self.concat = bool(concat)
        self.num_hourglass = num_hourglass
        self.num_disp = int(max_disp)  # full-resolution candidates 0 .. max_disp - 1
        self.num_disp4 = num_candidates(max_disp, 4, multiple=4)  # divisible for 2 stride-2
        self.num_groups = 10 * width // group_channels
        concat_ch = concat_channels if concat_channels else max(2, round(12 * width / 32))
        self.feature_extraction = FeatureExtraction(width, tuple(blocks),
                                                    concat_ch if concat else None)
        vol_ch = self.num_groups + (2 * concat_ch if concat else 0)
        self.dres0 = nn.Sequential(convbn3d(vol_ch, width), nn.ReLU(True),
                                   convbn3d(width, width), nn.ReLU(True))
        self.dres1 = nn.Sequential(convbn3d(width, width), nn.ReLU(True),
                                   convbn3d(width, width))
        for i in range(num_hourglass):  # official names dres2, dres3, dres4
            self.add_module(f"dres{i + 2}", Hourglass(width, "relu"))
        for i in range(num_hourglass + 1):  # classif0 .. classif3
            self.add_module(f"classif{i}", classifier(width, "relu"))
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1), persistent=False)
        published_init(self)

    def regress(self, cost4: Tensor, size: tuple[int, int]) -> Tensor:
        """``[B, 1, D/4, H/4, W/4]`` score -> ``[B, 1, H, W]`` disparity, px at full res."""
        d4 = cost4.shape[2]
        cost = F.interpolate(cost4, size=(4 * d4, *size), mode="trilinear",
                             align_corners=False)  # [B, 1, D', H, W]
        return soft_argmin(cost[:, 0, : self.num_disp])  # [B, 1, H, W]

    def forward(self, left: Tensor, right: Tensor) -> dict:
        """``left``, ``right`` ``[B, 3, H, W]`` in [0, 1] -> the contract dict."""
        size = check_pair(left, right, "gwcnet")
        # 1. features of each view (ImageNet normalisation; one view per call, as published,
        # so that training-mode BatchNorm statistics are per view)
        gwc_l, cat_l = self.feature_extraction((left - self.mean) / self.std)
        gwc_r, cat_r = self.feature_extraction((right - self.mean) / self.std)
        # 2. cost volume at 1/4
        groups = self.num_groups
        volume = build_volume(gwc_l, gwc_r, self.num_disp4,
                              lambda fl, fr: group_correlation(fl, fr, groups))
        if cat_l is not None and cat_r is not None:
            cat_vol = build_volume(cat_l, cat_r, self.num_disp4,
                                   lambda fl, fr: torch.cat([fl, fr], dim=1))
            volume = torch.cat([volume, cat_vol], dim=1)  # [B, G + 2Cc, D/4, H/4, W/4]
        # 3. 3D aggregation (no activation after the dres1 residual sum, as published)
        x = self.dres0(volume)
        x = self.dres1(x) + x
        outs = [x]
        for i in range(self.num_hourglass):
            outs.append(getattr(self, f"dres{i + 2}")(outs[-1]))
        # 4. regression (all outputs while training, the last one otherwise)
        heads = [(getattr(self, f"classif{i}"), feat) for i, feat in enumerate(outs)]
        if not self.training:
            heads = heads[-1:]
        preds = [self.regress(classify(feat), size) for classify, feat in heads]
        return disp_output(preds[-1], [preds[-1]], preds)
