"""PASMnet: stereo matching by cascaded parallax attention, as published.

Reference: L. Wang, Y. Guo, Y. Wang, Z. Liang, Z. Lin, J. Yang, W. An, "Parallax Attention for
Unsupervised Stereo Correspondence Learning", IEEE TPAMI 2020 (PASMnet; the DMS paper's
ablation baseline); published code github.com/The-Learning-And-Vision-Atelier-LAVA/PAM. Own
implementation of the published architecture (attention parts in
:mod:`~dms_ray.depth.backbones.pasmnet_attention`, losses in
:mod:`~dms_ray.depth.backbones.pasmnet_losses`); the default build computes the published
forward pass (``PASMnet/models/PASMnet.py``, ``modules.py`` at commit c3a69d4) and has its
7 818 432 parameters.

1. Hourglass feature extractor (each view on its own, as published): stride-2 encoder blocks
   to 1/2 .. 1/32 (channels ``w, 2w, 3w, 4w, 5w`` = 32 .. 160), a 1/32 block and decoder blocks
   with skips giving features at 1/16 (4w), 1/8 (3w) and 1/4 (2w).
2. CAS-PAM: three stages (1/16, 1/8, 1/4) of ``pam_blocks`` = 4 parallax-attention blocks with
   widths 128 / 96 / 64; each stage's features (upsampled, fused with the next scale's by a 1x1
   conv) and costs (trilinearly upsampled) pass to the next stage.
3. Output module at each scale: attention ``M_r2l`` / ``M_l2r`` = softmax of the costs over
   ``x' <= x`` (the published default ``max_disp = 0``: no disparity band; with ``band`` also
   ``x - x' < max_disp // s``), as the code computes it (masked costs set to 0, the row maximum
   over all, sum + 1e-8); disparity ``x - sum_x' M_r2l(x, x') x'``; valid mask = attention mass
   received > 0.1, cleaned by morphology; invalid pixels take the nearest valid disparity of
   their row divided by ``1 + 1e-4`` per pixel of distance (the partial-convolution fill).
4. Refinement (as published): an hourglass (1/4 .. 1/32 .. 1/4, then decoder blocks to 1/2 and
   1) on the 1/4 left features and ``d_1/4 / 32`` predicts a residual ``r = max(., 0)`` (not
   capped above) and a confidence ``c`` at full resolution; ``d = 128 (up(d_1/4 / 32) (1 - c) +
   r c)``: ``>= 0``, no upper bound (the [0, max_disp] clamp is the training loop's
   ``common.clamp_output``).

Input: the [0, 1] images normalised with the ImageNet mean / std (the published data loaders'
``transforms.Normalize``).

Outputs: ``disp`` full resolution; ``disp_scales`` ``[d, d_1/4, d_1/8, d_1/16]`` (the output
module's attention disparities, px of their own scale); ``valid_mask`` (the 1/4 left valid mask,
nearest-upsampled). In training mode also ``"pam"``: ``{"att", "att_cycle", "valid"}`` lists
(1/16, 1/8, 1/4) of pairs for :func:`~dms_ray.depth.backbones.pasmnet_losses.pasmnet_loss`.

Official checkpoint (``PASMnet.official``): ``{"epoch", "state_dict": <no prefix>, "loss",
"EPE"}`` (``train.py``'s ``.pth.tar``) or a bare state dict; module names map by prefix pairs
(``hourglass.E0`` = ``hourglass.enc.0``, ``cas_pam.stage1.pab1`` = ``cas_pam.stages.0.0``, ...).

Difference from the published code: the valid-mask morphology labels each image on its own
(the code labels the batch as one 4-D array, so its masks of a batch > 1 depend on the other
images; identical for a batch of one).
 use a
straight-through clamp (``common.clamp_disp``) instead of ``torch.clamp`` so that clamped pixels
keep a gradient.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dms_ray.depth.backbones.common import (
    check_common_args,
    check_pair,
    disp_output,
)
from dms_ray.depth.backbones.official import OfficialFormat
from dms_ray.depth.backbones.pasmnet_attention import (
    SLOPE,
    CascadedPAM,
    attention_disparity,
    attention_valid_mask,
    conv_bn,
    disparity_band_mask,
    fill_invalid,
    output_module,
)
from dms_ray.depth.backbones.registry import register

__all__ = ["PASMnet", "attention_disparity", "attention_valid_mask", "disparity_band_mask",
           "fill_invalid"]

#: ImageNet statistics (the published data loaders normalise with them).
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


class ResB(nn.Module):
    """Residual block: (3x3 conv, BN, leaky ReLU, 3x3 conv, BN) + x, leaky ReLU."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.body = nn.Sequential(conv_bn(ch, ch, 3), conv_bn(ch, ch, 3, act=False))

    def forward(self, x: Tensor) -> Tensor:
        return F.leaky_relu(self.body(x) + x, SLOPE)


def encoder_block(in_ch: int, out_ch: int, downsample: bool) -> nn.Sequential:
    """3x3 conv (stride 2 if ``downsample``) + BN + leaky ReLU, then a residual block."""
    return nn.Sequential(conv_bn(in_ch, out_ch, 3, stride=2 if downsample else 1), ResB(out_ch))


def decoder_block(in_ch: int, out_ch: int) -> nn.Sequential:
    """1x1 conv + BN + leaky ReLU, then a residual block."""
    return nn.Sequential(conv_bn(in_ch, out_ch, 1), ResB(out_ch))


def _up2(x: Tensor) -> Tensor:
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)


class Hourglass(nn.Module):
    """Feature extractor: ``[B, 3, H, W]`` -> ``[1/16, 1/8, 1/4]`` features, and the 1/4
    encoder features (guidance of the refinement)."""

    def __init__(self, ch: tuple[int, int, int, int, int]) -> None:
        super().__init__()
        self.enc = nn.ModuleList([encoder_block(3 if i == 0 else ch[i - 1], ch[i], True)
                                  for i in range(5)])  # 1/2 .. 1/32
        self.mid = encoder_block(ch[4], ch[4], False)  # 1/32
        self.dec = nn.ModuleList([decoder_block(ch[4] + ch[3], ch[3]),  # 1/16
                                  decoder_block(ch[3] + ch[2], ch[2]),  # 1/8
                                  decoder_block(ch[2] + ch[1], ch[1])])  # 1/4

    def forward(self, x: Tensor) -> tuple[list[Tensor], Tensor]:
        skips = []
        for block in self.enc:
            x = block(x)
            skips.append(x)
        x = self.mid(x)
        outs = []
        for block, skip in zip(self.dec, skips[3:0:-1], strict=True):  # 1/16, 1/8, 1/4 skips
            x = block(torch.cat([_up2(x), skip], 1))
            outs.append(x)
        return outs, skips[1]


class Refinement(nn.Module):
    """Published refinement hourglass; channels ``(2w, 3w, 4w, 5w, 5w, 4w, 3w, 2w, w, w/2)``."""

    def __init__(self, ch: tuple[int, ...]) -> None:
        super().__init__()
        self.enc = nn.ModuleList([encoder_block(ch[0] + 1, ch[0], False),  # 1/4
                                  encoder_block(ch[0], ch[1], True),  # 1/8
                                  encoder_block(ch[1], ch[2], True),  # 1/16
                                  encoder_block(ch[2], ch[3], True)])  # 1/32
        self.mid = encoder_block(ch[4], ch[4], False)  # 1/32
        self.dec = nn.ModuleList([decoder_block(ch[4] + ch[5], ch[5]),  # 1/16
                                  decoder_block(ch[5] + ch[6], ch[6]),  # 1/8
                                  decoder_block(ch[6] + ch[7], ch[7])])  # 1/4
        self.up = nn.ModuleList([decoder_block(ch[7], ch[8]),  # 1/2
                                 decoder_block(ch[8], ch[9])])  # 1
        self.confidence = nn.Sequential(conv_bn(ch[9], ch[9], 3),
                                        nn.Conv2d(ch[9], 1, 3, padding=1, bias=False),
                                        nn.Sigmoid())
        self.residual = nn.Sequential(conv_bn(ch[9], ch[9], 3),
                                      nn.Conv2d(ch[9], 1, 3, padding=1, bias=False))

    def forward(self, feat: Tensor, disp4: Tensor) -> Tensor:
        """``feat`` 1/4 left features, ``disp4`` ``[B, 1, H/4, W/4]`` px at 1/4 -> full-res px."""
        d = disp4 / 2 ** 5
        x = torch.cat([d, feat], 1)
        skips = []
        for block in self.enc:
            x = block(x)
            skips.append(x)
        x = self.mid(x)
        for block, skip in zip(self.dec, skips[2::-1], strict=True):
            x = block(torch.cat([_up2(x), skip], 1))
        for block in self.up:
            x = block(_up2(x))
        conf = self.confidence(x)
        res = torch.clamp(self.residual(x), min=0)  # published: no upper cap
        up = F.interpolate(d, scale_factor=4, mode="bilinear", align_corners=False)
        return (up * (1 - conf) + res * conf) * 2 ** 7


def _official_renames(max_pam_blocks: int = 8) -> tuple[tuple[str, str], ...]:
    """(official key prefix, dms-ray key prefix) pairs (PAM ``PASMnet/models``: ``EncoderB`` /
    ``DecoderB`` ``.body`` = (conv + BN + leaky ReLU, ``ResB``), ``ResB.body`` and ``PAB.head``
    flat ``Sequential`` s, stages ``stage1..3`` of ``pab1..4``, bottlenecks ``b2`` / ``b3``)."""
    flat = (("0.", "0.0."), ("1.", "0.1."), ("3.", "1.0."), ("4.", "1.1."))  # conv, BN, -, conv, BN
    blocks = {"hourglass": [("E0", "enc.0"), ("E1", "enc.1"), ("E2", "enc.2"), ("E3", "enc.3"),
                            ("E4", "enc.4"), ("D0", "mid"), ("D1", "dec.0"), ("D2", "dec.1"),
                            ("D3", "dec.2")],
              "refine": [("E0", "enc.0"), ("E1", "enc.1"), ("E2", "enc.2"), ("E3", "enc.3"),
                         ("D0", "mid"), ("D1", "dec.0"), ("D2", "dec.1"), ("D3", "dec.2"),
                         ("D4", "up.0"), ("D5", "up.1")]}
    pairs = []
    for net, names in blocks.items():
        for theirs, ours in names:
            src, dst = f"{net}.{theirs}.body.", f"{net}.{ours}."
            pairs.append((src + "0.", dst + "0."))
            pairs += [(f"{src}1.body.{a}", f"{dst}1.body.{b}") for a, b in flat]
    for stage in range(3):
        for block in range(max_pam_blocks):
            src = f"cas_pam.stage{stage + 1}.pab{block + 1}."
            dst = f"cas_pam.stages.{stage}.{block}."
            pairs += [(f"{src}head.{a}", f"{dst}head.{b}") for a, b in flat]
            pairs.append((src, dst))  # query, key
    pairs += [("cas_pam.b2.", "cas_pam.bottlenecks.0."), ("cas_pam.b3.", "cas_pam.bottlenecks.1.")]
    for theirs, ours in (("confidence", "confidence"), ("disp", "residual")):
        pairs += [(f"refine.{theirs}.0.", f"refine.{ours}.0.0."),
                  (f"refine.{theirs}.1.", f"refine.{ours}.0.1."),
                  (f"refine.{theirs}.3.", f"refine.{ours}.1.")]
    return tuple(pairs)


@register("pasmnet", tiny={"width": 8, "pam_blocks": 1, "max_disp": 32})
class PASMnet(nn.Module):
    """PASMnet (Wang et al. 2020); see the module docstring.

    Args:
        max_disp: largest disparity, px at input resolution (the attention band with
            ``band``; the training loop's clamp).
        width: base channels (paper: 32); hourglass ``(1..5) x width``, cascade ``4w, 3w, 2w``.
        pam_blocks: parallax-attention blocks per cascade stage (paper: 4).
        morphology: clean the valid masks with the published morphology (CPU round trip).
        band: limit the attention to ``x - x' < max_disp // s`` at scale 1/s (the published
            forward's ``max_disp > 0`` prior); off by default, as the published ``max_disp = 0``.
    """

    is_stereo = True
    official = OfficialFormat("The-Learning-And-Vision-Atelier-LAVA/PAM", wrapper="state_dict",
                              extras={"epoch": 0, "loss": [], "EPE": []},
                              renames=_official_renames())

    def __init__(self, max_disp: float = 192, width: int = 32, pam_blocks: int = 4,
                 morphology: bool = True, band: bool = False) -> None:
        super().__init__()
        check_common_args("pasmnet", max_disp, width, min_width=2)
        if pam_blocks < 1:
            raise ValueError(f"pasmnet: pam_blocks must be >= 1, got {pam_blocks}")
        self.max_disp = float(max_disp)
        self.width = width
        self.morphology = morphology
        self.band = band
        w = width
        self.hourglass = Hourglass((w, 2 * w, 3 * w, 4 * w, 5 * w))
        self.cas_pam = CascadedPAM((4 * w, 3 * w, 2 * w), pam_blocks)
        self.refine = Refinement((2 * w, 3 * w, 4 * w, 5 * w, 5 * w, 4 * w, 3 * w, 2 * w, w,
                                  max(1, w // 2)))
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, left: Tensor, right: Tensor) -> dict:
        """``left``, ``right`` ``[B, 3, H, W]`` in [0, 1] -> the contract dict plus
        ``"valid_mask"`` (and ``"pam"`` in training mode)."""
        height, width = check_pair(left, right, "pasmnet")
        feats_left, guide = self.hourglass((left - self.mean) / self.std)
        feats_right, _ = self.hourglass((right - self.mean) / self.std)
        costs = self.cas_pam(feats_left, feats_right)  # 1/16, 1/8, 1/4
        outs = [output_module(cost, int(self.max_disp) // stride if self.band else None,
                              self.training, self.morphology)
                for cost, stride in zip(costs, (16, 8, 4), strict=True)]
        disp = self.refine(guide, outs[-1]["disp"])  # >= 0, unclamped above
        valid = F.interpolate(outs[-1]["valid_left"], size=(height, width), mode="nearest")
        extra: dict = {"valid_mask": valid}
        if self.training:
            extra["pam"] = {key: [o[key] for o in outs] for key in ("att", "att_cycle", "valid")}
        scales = [disp] + [o["disp"] for o in outs[::-1]]
        return disp_output(disp, scales, **extra)
