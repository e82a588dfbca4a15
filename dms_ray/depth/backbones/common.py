"""Shared pieces of the depth backbones: errors, input checks, the output dictionary, layers.

Everything here is plain torch. The output contract itself is defined in the package docstring
(:mod:`dms_ray.depth.backbones`); :func:`disp_output` builds it and :func:`validate_output`
checks it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: Height and width of every input must be a multiple of this (the deepest net, the
#: Monodepth2 encoder, reaches 1/32; the others reach 1/4 .. 1/16).
SIZE_MULTIPLE = 32

#: Keys every backbone returns.
OUTPUT_KEYS = ("disp", "disp_scales", "disp_iters")


class BackboneError(ValueError):
    """A backbone cannot be built, or is used or answers against the contract."""


class InputSizeError(BackboneError):
    """Input images of the wrong rank, channel count, or a size that is not a multiple of 32."""


class BackboneOutputError(BackboneError):
    """A network's output does not follow the disparity dictionary contract."""


# ---------------------------------------------------------------------------------------------
# inputs and outputs
# ---------------------------------------------------------------------------------------------


def check_image(image: Tensor, net: str, what: str = "left",
                multiple: int = SIZE_MULTIPLE) -> tuple[int, int]:
    """Check one ``[B, 3, H, W]`` image batch; return ``(H, W)``.

    Raises :class:`InputSizeError` naming the network, the tensor and the problem.
    """
    if image.ndim != 4 or image.shape[1] != 3:
        raise InputSizeError(f"{net}: {what} must be [B, 3, H, W], got {tuple(image.shape)}")
    height, width = int(image.shape[2]), int(image.shape[3])
    if height % multiple or width % multiple:
        raise InputSizeError(
            f"{net}: {what} is {height}x{width}; height and width must be multiples of "
            f"{multiple} (pad the images, e.g. 375x1242 -> 384x1248)"
        )
    return height, width


def check_pair(left: Tensor, right: Tensor, net: str,
               multiple: int = SIZE_MULTIPLE) -> tuple[int, int]:
    """Check a stereo pair of ``[B, 3, H, W]`` batches of the same shape; return ``(H, W)``."""
    size = check_image(left, net, "left", multiple)
    check_image(right, net, "right", multiple)
    if left.shape != right.shape:
        raise InputSizeError(
            f"{net}: left {tuple(left.shape)} and right {tuple(right.shape)} differ in shape"
        )
    return size


def upsample_disp(disp_px: Tensor, size: tuple[int, int]) -> Tensor:
    """Resize a disparity map ``[B, 1, h, w]`` to ``size = (H, W)``, rescaling its values.

    Disparity is measured in pixels of its own grid, so values are multiplied by ``W / w``
    (bilinear, ``align_corners=False``: pixel centres stay aligned).
    """
    if disp_px.ndim != 4 or disp_px.shape[1] != 1:
        raise BackboneError(f"upsample_disp wants [B, 1, h, w], got {tuple(disp_px.shape)}")
    width = int(disp_px.shape[3])
    if tuple(disp_px.shape[2:]) == tuple(size):
        return disp_px
    scale = size[1] / width
    return F.interpolate(disp_px, size=size, mode="bilinear", align_corners=False) * scale


def clamp_disp(disp_px: Tensor, max_disp_px: float) -> Tensor:
    """Clamp to ``[0, max_disp_px]`` in value, straight-through in gradient.

    A plain clamp (or the ReLU of StereoNet) gives zero gradient where a prediction leaves the
    range, so pixels that start out of range never recover; here the gradient of the clamped
    value passes to the unclamped one unchanged.
    """
    clamped = disp_px.clamp(0.0, max_disp_px)
    return disp_px + (clamped - disp_px).detach()


def clamp_output(out: dict, max_disp_px: float) -> dict:
    """A copy of a contract dict with ``disp``, every ``disp_scales[i]`` (at ``max_disp_px``
    scaled by ``w_i / W``) and every ``disp_iters[i]`` passed through :func:`clamp_disp`.

    The networks return their published, unclamped output; this is the training-time option
    (``loss.clamp_disp``) that keeps predictions inside ``[0, max_disp]`` for the warping loss.
    """
    width = out["disp"].shape[-1]
    disp = clamp_disp(out["disp"], max_disp_px)
    scales = [disp] + [clamp_disp(d, max_disp_px * d.shape[-1] / width)
                       for d in out["disp_scales"][1:]]
    iters = [clamp_disp(d, max_disp_px) for d in out["disp_iters"][:-1]] + [disp]
    return {**out, "disp": disp, "disp_scales": scales, "disp_iters": iters}


def disp_output(disp: Tensor, disp_scales: Sequence[Tensor] | None = None,
                disp_iters: Sequence[Tensor] | None = None, **extra: Tensor) -> dict:
    """Build the output dictionary; ``disp_scales`` / ``disp_iters`` default to ``[disp]``."""
    out = {
        "disp": disp,
        "disp_scales": list(disp_scales) if disp_scales is not None else [disp],
        "disp_iters": list(disp_iters) if disp_iters is not None else [disp],
    }
    out.update(extra)
    return out


def validate_output(out: object, height: int, width: int, max_disp: float | None = None,
                    net: str = "backbone", check_range: bool = True) -> dict:
    """Check ``out`` against the contract; return it. Raises :class:`BackboneOutputError`.

    Shapes: ``disp`` ``[B, 1, H, W]``; every ``disp_scales[i]`` ``[B, 1, h_i, w_i]`` with
    ``disp_scales[0]`` at full resolution; every ``disp_iters[i]`` ``[B, 1, H, W]``.
    With ``check_range`` (a device sync), values must be finite, and, where ``max_disp`` is
    given (for outputs passed through :func:`clamp_output`), in ``[0, max_disp]`` (scaled by
    ``w_i / W`` for the coarser scales). The networks' own outputs are unclamped, as
    published: check them with ``max_disp=None``.
    """
    if not isinstance(out, dict):
        raise BackboneOutputError(f"{net}: output must be a dict, got {type(out).__name__}")
    missing = [k for k in OUTPUT_KEYS if k not in out]
    if missing:
        raise BackboneOutputError(f"{net}: output lacks keys {missing} (has {sorted(out)})")
    disp = out["disp"]
    if not isinstance(disp, Tensor) or disp.ndim != 4 or tuple(disp.shape[1:]) != (1, height,
                                                                                  width):
        got = tuple(disp.shape) if isinstance(disp, Tensor) else type(disp).__name__
        raise BackboneOutputError(f"{net}: disp must be [B, 1, {height}, {width}], got {got}")
    batch = disp.shape[0]
    scales, iters = out["disp_scales"], out["disp_iters"]
    if not scales or not iters:
        raise BackboneOutputError(f"{net}: disp_scales and disp_iters must be non-empty lists")
    if tuple(scales[0].shape) != tuple(disp.shape):
        raise BackboneOutputError(f"{net}: disp_scales[0] must be full resolution like disp")
    checks: list[tuple[str, Tensor, float]] = []
    for i, d in enumerate(scales):
        if d.ndim != 4 or d.shape[0] != batch or d.shape[1] != 1:
            raise BackboneOutputError(f"{net}: disp_scales[{i}] must be [B, 1, h, w], "
                                      f"got {tuple(d.shape)}")
        checks.append((f"disp_scales[{i}]", d, d.shape[3] / width))
    for i, d in enumerate(iters):
        if tuple(d.shape) != tuple(disp.shape):
            raise BackboneOutputError(f"{net}: disp_iters[{i}] must be [B, 1, {height}, "
                                      f"{width}], got {tuple(d.shape)}")
        checks.append((f"disp_iters[{i}]", d, 1.0))
    if check_range:
        for what, d, scale in [("disp", disp, 1.0), *checks]:
            if not torch.isfinite(d).all():
                raise BackboneOutputError(f"{net}: {what} has non-finite values")
            if max_disp is None:
                continue
            lo, hi = float(d.detach().min()), float(d.detach().max())
            limit = max_disp * scale * (1 + 1e-5) + 1e-4
            if lo < 0 or hi > limit:
                raise BackboneOutputError(
                    f"{net}: {what} spans [{lo:.3f}, {hi:.3f}] px, outside [0, {limit:.3f}]"
                )
    return out


# ---------------------------------------------------------------------------------------------
# cost volumes and regression
# ---------------------------------------------------------------------------------------------


def build_volume(left: Tensor, right: Tensor, num_disp: int,
                 pair_fn: Callable[[Tensor, Tensor], Tensor]) -> Tensor:
    """Plane-sweep volume ``[B, K, D, h, w]`` over disparities ``0 .. num_disp - 1``.

    ``left``, ``right``: features ``[B, C, h, w]``. Plane ``d`` holds
    ``pair_fn(left[..., x], right[..., x - d])`` (``[B, K, h, w - d]``) at ``x >= d`` and zeros
    where ``x - d`` falls outside the right image, following the convention that left pixel
    ``x`` is seen in the right view at ``x - d``.
    """
    width = left.shape[-1]
    planes = []
    for d in range(num_disp):
        if d >= width:  # the whole plane is out of frame
            planes.append(torch.zeros_like(planes[0]))
            continue
        term = pair_fn(left[..., d:], right[..., : width - d])  # [B, K, h, w - d]
        planes.append(F.pad(term, (d, 0)))
    return torch.stack(planes, dim=2)  # [B, K, D, h, w]


def group_correlation(left: Tensor, right: Tensor, num_groups: int) -> Tensor:
    """Group-wise correlation (GwcNet): ``[B, C, h, w]`` pair -> ``[B, G, h, w]`` means."""
    b, c, h, w = left.shape
    prod = (left * right).view(b, num_groups, c // num_groups, h, w)
    return prod.mean(dim=2)


def soft_argmin(score: Tensor, dim: int = 1) -> Tensor:
    """Expected index under ``softmax(score)`` along ``dim`` (Kendall et al. 2017, GC-Net).

    ``score`` ``[B, D, h, w]`` (higher = more likely) -> ``[B, 1, h, w]`` in ``[0, D - 1]``.
    Pass a negated matching cost to get the classic soft-argmin.
    """
    prob = torch.softmax(score, dim=dim)
    shape = [1] * score.ndim
    shape[dim] = score.shape[dim]
    index = torch.arange(score.shape[dim], device=score.device, dtype=score.dtype).view(shape)
    return (prob * index).sum(dim=dim, keepdim=True)


def num_candidates(max_disp: float, stride: int, multiple: int = 1) -> int:
    """Disparity candidates at ``1 / stride`` covering ``[0, max_disp)``, rounded up."""
    n = max(1, math.ceil(max_disp / stride))
    return multiple * math.ceil(n / multiple)


def check_common_args(net: str, max_disp: float, width: int, min_width: int = 1) -> None:
    """Clear errors for a non-positive ``max_disp`` or a too small ``width``."""
    if not max_disp > 0:
        raise BackboneError(f"{net}: max_disp must be > 0 px, got {max_disp}")
    if int(width) != width or width < min_width:
        raise BackboneError(f"{net}: width must be an integer >= {min_width}, got {width}")


# ---------------------------------------------------------------------------------------------
# layers
# ---------------------------------------------------------------------------------------------


def activation(kind: str | None) -> nn.Module:
    """``"relu"``, ``"leaky"`` (slope 0.2, StereoNet), ``"elu"`` or ``None`` (identity)."""
    if kind is None:
        return nn.Identity()
    table: dict[str, Callable[[], nn.Module]] = {
        "relu": lambda: nn.ReLU(inplace=True),
        "leaky": lambda: nn.LeakyReLU(0.2, inplace=True),
        "elu": lambda: nn.ELU(inplace=True),
    }
    if kind not in table:
        raise BackboneError(f"unknown activation {kind!r}; choose from {sorted(table)}")
    return table[kind]()


def norm_layer(kind: str | None, channels: int, dims: int = 2) -> nn.Module:
    """``"batch"``, ``"instance"``, ``"group"`` (<= 8 groups) or ``None``, 2D or 3D."""
    if kind is None:
        return nn.Identity()
    if kind == "batch":
        return nn.BatchNorm2d(channels) if dims == 2 else nn.BatchNorm3d(channels)
    if kind == "instance":
        return nn.InstanceNorm2d(channels) if dims == 2 else nn.InstanceNorm3d(channels)
    if kind == "group":
        return nn.GroupNorm(math.gcd(channels, 8), channels)
    raise BackboneError(f"unknown norm {kind!r}; choose from batch, instance, group, None")


def conv_norm_act(in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, dilation: int = 1,
                  dims: int = 2, norm: str | None = "batch", act: str | None = "relu"
                  ) -> nn.Sequential:
    """Conv (same padding), optional norm, optional activation; 2D or 3D."""
    conv_cls = nn.Conv2d if dims == 2 else nn.Conv3d
    pad = dilation * (kernel - 1) // 2
    conv = conv_cls(in_ch, out_ch, kernel, stride=stride, padding=pad, dilation=dilation,
                    bias=norm is None)
    return nn.Sequential(conv, norm_layer(norm, out_ch, dims), activation(act))


class ResBlock(nn.Module):
    """2D basic residual block (He et al. 2016): two 3x3 convs, a projection skip if needed."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1, dilation: int = 1,
                 norm: str | None = "batch", act: str = "relu") -> None:
        super().__init__()
        self.conv1 = conv_norm_act(in_ch, out_ch, 3, stride, dilation, norm=norm, act=act)
        self.conv2 = conv_norm_act(out_ch, out_ch, 3, 1, dilation, norm=norm, act=None)
        self.skip: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.skip = conv_norm_act(in_ch, out_ch, 1, stride, norm=norm, act=None)
        self.act = activation(act)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.conv2(self.conv1(x)) + self.skip(x))
