"""Monodepth2 monocular disparity network with its own ResNet-18 encoder.

Reference: C. Godard, O. Mac Aodha, M. Firman, G. Brostow, "Digging Into Self-Supervised
Monocular Depth Estimation", ICCV 2019 (encoder: K. He et al., "Deep Residual Learning",
CVPR 2016); the published code is nianticlabs/monodepth2 (``networks/resnet_encoder.py``,
``networks/depth_decoder.py``), which this module follows. No torchvision and no pretrained
weights: the encoder is built here.

Published forward pass (the default build computes it):

1. Input ``(x - 0.45) / 0.225`` of the [0, 1] image. Encoder: 7x7 stride-2 conv + BN + ReLU
   (1/2), 3x3 max-pool, four stages of BasicBlocks (``layers``, ResNet-18: 2, 2, 2, 2) at
   1/4 .. 1/32 with channels (1, 1, 2, 4, 8) x width.
2. Decoder: for i = 4 .. 0, a reflection-padded 3x3 conv + ELU, nearest x2 upsampling, the
   encoder skip, another conv + ELU; channels (1/4, 1/2, 1, 2, 4) x width (Monodepth2: 16 .. 256).
3. At scales 0 .. 3 a 3x3 conv + sigmoid gives ``s_i`` in (0, 1).

Output convention. The official code returns ``s_i`` itself and reads it as a normalised
inverse depth, the same at every scale (``layers.disp_to_depth``: inverse depth
``1 / max_depth + (1 / min_depth - 1 / max_depth) * s`` with min_depth 0.1, max_depth 100, in
the training's units; a stereo-trained model's depth times 5.4 is metres). dms-ray keeps its
px contract instead: disparity in px of scale i's own resolution is ``s_i * max_disp / 2^i``
(full resolution: ``s_0 * max_disp``), linear in ``s`` (s = 0 is 0 px), never clamped beyond
the sigmoid's range.

Official checkpoint (``Monodepth2.official``): two files, ``encoder.pth`` (torchvision ResNet
keys under ``encoder.``, its unused ``fc`` classifier, and the non-tensor ``height``, ``width``,
``use_stereo`` the trainer writes) and ``depth.pth`` (the decoder: ``decoder.<k>.conv.conv`` for
the ten ConvBlocks in the order upconv (4, 0), (4, 1), .., (0, 1), ``decoder.<10 + s>.conv``
for dispconv s). ``init_weights`` may be their folder, or ``encoder.pth`` alone (encoder only).
In :func:`official.official_state` the keys carry the file as ``encoder.`` / ``depth.``.
Parameters of the default build: 14 329 236 (the official 14 842 236 less ``fc``'s 513 000).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dms_ray.depth.backbones.common import (
    ResBlock,
    check_common_args,
    check_image,
    conv_norm_act,
    disp_output,
)
from dms_ray.depth.backbones.official import OfficialFormat
from dms_ray.depth.backbones.registry import register


class ResNetEncoder(nn.Module):
    """ResNet-style encoder: ``[B, 3, H, W]`` -> 5 features at 1/2, 1/4, 1/8, 1/16, 1/32."""

    def __init__(self, width: int, layers: tuple[int, int, int, int]) -> None:
        super().__init__()
        self.channels = (width, width, 2 * width, 4 * width, 8 * width)
        self.stem = conv_norm_act(3, width, 7, stride=2)  # 1/2
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)  # 1/4
        stages = []
        in_ch = width
        for i, (out_ch, blocks) in enumerate(zip(self.channels[1:], layers, strict=True)):
            stride = 1 if i == 0 else 2
            stage = [ResBlock(in_ch, out_ch, stride=stride)]
            stage += [ResBlock(out_ch, out_ch) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*stage))
            in_ch = out_ch
        self.stages = nn.ModuleList(stages)

    def forward(self, image: Tensor) -> list[Tensor]:
        feats = [self.stem(image)]
        x = self.pool(feats[0])
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


class ConvELU(nn.Module):
    """Monodepth2 ``ConvBlock``: reflection-padded 3x3 conv followed by ELU (replicate padding
    for a 1-pixel map, e.g. the 1/32 level of a 32-pixel input, which cannot be reflected)."""

    def __init__(self, in_ch: int, out_ch: int, act: bool = True) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, 3)
        self.act = nn.ELU(inplace=True) if act else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        mode = "reflect" if min(x.shape[-2:]) > 1 else "replicate"
        return self.act(self.conv(F.pad(x, (1, 1, 1, 1), mode=mode)))


def _official_renames(max_blocks: int = 8) -> tuple[tuple[str, str], ...]:
    """(official key prefix, dms-ray key prefix) pairs: ``encoder.pth``'s torchvision ResNet
    names (``encoder.conv1``, ``encoder.layer2.0.downsample.1`` ...) and ``depth.pth``'s
    ``decoder.<k>`` list (nianticlabs/monodepth2 ``DepthDecoder``: its ``convs`` OrderedDict
    in insertion order)."""
    enc = "encoder.encoder."
    pairs = [(enc + "conv1.", "encoder.stem.0."), (enc + "bn1.", "encoder.stem.1.")]
    parts = (("conv1.", "conv1.0."), ("bn1.", "conv1.1."), ("conv2.", "conv2.0."),
             ("bn2.", "conv2.1."), ("downsample.", "skip."))
    for layer in range(4):
        for block in range(max_blocks):
            pairs += [(f"{enc}layer{layer + 1}.{block}.{a}", f"encoder.stages.{layer}.{block}.{b}")
                      for a, b in parts]
    for i in range(4, -1, -1):  # ConvBlock.conv is a Conv3x3 whose .conv is the Conv2d
        for j in range(2):
            pairs.append((f"depth.decoder.{2 * (4 - i) + j}.conv.", f"upconv{j}.{i}."))
    for scale in range(5):
        pairs.append((f"depth.decoder.{10 + scale}.", f"dispconv.{scale}."))
    return tuple(pairs)


def _official_unused(net: nn.Module) -> dict[str, Tensor]:
    """torchvision's ``fc`` classifier, saved in ``encoder.pth`` but never used."""
    channels = net.encoder.channels[-1]
    return {"encoder.encoder.fc.weight": torch.zeros(1000, channels),
            "encoder.encoder.fc.bias": torch.zeros(1000)}


@register("monodepth2", tiny={"width": 8, "layers": (1, 1, 1, 1), "max_disp": 32})
class Monodepth2(nn.Module):
    """Monodepth2-style encoder-decoder (Godard et al. 2019); see the module docstring.

    Args:
        max_disp: the sigmoid's upper end, px at input resolution.
        width: encoder base channels (ResNet-18: 64).
        layers: BasicBlocks per encoder stage (ResNet-18: 2, 2, 2, 2).
        num_scales: disparity outputs at 1, 1/2, .., 1/2^(num_scales - 1) (Monodepth2: 4).
    """

    is_stereo = False
    official = OfficialFormat(
        "nianticlabs/monodepth2",
        files=(("encoder.pth", "encoder."), ("depth.pth", "depth.")),
        # trainer.save_model writes the training size and flag beside the encoder's weights;
        # dms-ray trains from stereo pairs, as the repository's --use_stereo
        extras={"encoder.pth": {"height": 192, "width": 640, "use_stereo": True}},
        renames=_official_renames(),
        unused=_official_unused,
    )

    def __init__(self, max_disp: float = 192, width: int = 64,
                 layers: tuple[int, int, int, int] = (2, 2, 2, 2), num_scales: int = 4) -> None:
        super().__init__()
        check_common_args("monodepth2", max_disp, width, min_width=4)
        if not 1 <= num_scales <= 5:
            raise ValueError(f"monodepth2: num_scales must be in 1..5, got {num_scales}")
        self.max_disp = float(max_disp)
        self.width = width
        self.num_scales = num_scales
        self.encoder = ResNetEncoder(width, tuple(layers))
        enc = self.encoder.channels
        dec = tuple(max(4, c) for c in (width // 4, width // 2, width, 2 * width, 4 * width))
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(5):  # index i = output at 1/2^i
            in0 = enc[4] if i == 4 else dec[i + 1]
            self.upconv0.append(ConvELU(in0, dec[i]))
            self.upconv1.append(ConvELU(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i]))
        self.dispconv = nn.ModuleList([ConvELU(dec[i], 1, act=False) for i in range(num_scales)])

    def forward(self, left: Tensor) -> dict:
        """``left`` ``[B, 3, H, W]`` in [0, 1] -> the contract dict."""
        check_image(left, "monodepth2")
        feats = self.encoder((left - 0.45) / 0.225)  # 5 x [B, C_i, H/2^(i+1), W/2^(i+1)]
        x = feats[4]
        disps: dict[int, Tensor] = {}
        for i in range(4, -1, -1):
            x = F.interpolate(self.upconv0[i](x), scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, feats[i - 1]], dim=1)
            x = self.upconv1[i](x)  # [B, dec_i, H/2^i, W/2^i]
            if i < self.num_scales:
                disps[i] = torch.sigmoid(self.dispconv[i](x)) * (self.max_disp / 2 ** i)
        scales = [disps[i] for i in range(self.num_scales)]
        return disp_output(scales[0], scales)
