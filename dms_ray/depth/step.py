"""One stage-2 training step in plain torch: the padded network call, the loss, AMP, the schedule.

Every function reads the batch dictionary of :mod:`dms_ray.depth.batch`. Monocular mode: a
backbone with ``is_stereo = False`` (Monodepth2) sees only the left image; the loss is the same
(stereo supervision, Monodepth2's "S" protocol).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from dms_ray.data.padding import pad_to_multiple
from dms_ray.depth.backbones import (
    SIZE_MULTIPLE,
    as_disp_dict,
    clamp_output,
    is_stereo,
    run_backbone,
)
from dms_ray.depth.batch import Batch
from dms_ray.depth.config import LossConfig
from dms_ray.depth.data import TrainingInputError
from dms_ray.depth.losses import multiscale_loss, upsample_disparity
from dms_ray.torch_utils import unwrap

# --------------------------------------------------------------------------------------------
# the network call, padded to the backbone's multiple
# --------------------------------------------------------------------------------------------


def _crop_scale(d: torch.Tensor, height: int, width: int, padded: tuple[int, int]) -> torch.Tensor:
    """Crop a ``[B, 1, h_i, w_i]`` output of a bottom-right padded input back to the image."""
    hi = math.ceil(height * d.shape[-2] / padded[0])
    wi = math.ceil(width * d.shape[-1] / padded[1])
    return d[..., :hi, :wi]


def _call(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor) -> dict:
    """``run_backbone`` that also sees through a DDP wrapper (``.module``) for the net's kind."""
    core = unwrap(model)
    if is_stereo(core):
        return run_backbone(model, left, right)
    return as_disp_dict(model(left), type(core).__name__)


def predict(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor,
            multiple: int = SIZE_MULTIPLE) -> dict:
    """Run a stereo or monocular backbone on ``[B, 3, H, W]`` images of any size.

    The images are replicate-padded at the bottom and right up to ``multiple`` (coordinates and
    disparities are unchanged there) and every output is cropped back: ``disp`` and
    ``disp_iters`` exactly, each ``disp_scales[i]`` to ``ceil(H·h_i/H_pad) x ceil(W·w_i/W_pad)``.
    """
    height, width = int(left.shape[-2]), int(left.shape[-1])
    if height % multiple == 0 and width % multiple == 0:
        return _call(model, left, right)
    left_p, pad = pad_to_multiple(left, multiple)
    right_p, _ = pad_to_multiple(right, multiple)
    out = _call(model, left_p, right_p)
    padded = (pad.padded_height, pad.padded_width)
    cropped = dict(out)
    cropped["disp"] = pad.crop(out["disp"])
    cropped["disp_iters"] = [pad.crop(d) for d in out["disp_iters"]]
    cropped["disp_scales"] = [_crop_scale(d, height, width, padded) for d in out["disp_scales"]]
    cropped["disp_scales"][0] = cropped["disp"]
    return cropped


# --------------------------------------------------------------------------------------------
# loss and step
# --------------------------------------------------------------------------------------------


def depth_loss(model_out: Mapping[str, Any], batch: Batch, cfg: LossConfig
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """Self-supervised loss of one batch: min reprojection over ``batch["views"]`` + smoothness.

    The first ``cfg.scales`` entries of ``model_out["disp_scales"]`` (px of their own
    resolution) go through :func:`losses.multiscale_loss` (upsampled to full resolution, scales
    weighted as ``cfg.scale_weighting`` says, smoothness ``cfg.smoothness / 2**i``). Earlier
    iterates of iterative networks add ``cfg.sequence_gamma**(N-1-i)`` times their
    full-resolution minimum reprojection loss. ``cfg.kind == "pasmnet"`` uses PASMnet's own
    losses on the real right view instead (plus the minimum over all views when there are more).
    Everything is computed in float32 (outside autocast).

    Returns:
        loss: scalar; logs: ``loss``, ``photometric`` (full-scale min reprojection of the final
        output), ``smoothness`` (its smoothness term), floats.
    """
    left = batch["left"].float()
    views = {float(s): v.float() for s, v in batch["views"].items()}
    if not views:
        raise TrainingInputError("depth_loss: the batch has no views to warp")
    if cfg.kind == "pasmnet":
        return _pasmnet_loss(model_out, left, views, cfg)
    scales = [d.float() for d in model_out["disp_scales"][: cfg.scales]]
    iters = list(model_out.get("disp_iters") or [])
    sequence: list[tuple[torch.Tensor, float]] = []
    if cfg.sequence_gamma > 0 and len(iters) > 1:
        n = len(iters)
        size = (left.shape[-2], left.shape[-1])
        sequence = [(upsample_disparity(d.float(), size), cfg.sequence_gamma ** (n - 1 - i))
                    for i, d in enumerate(iters[:-1])]
    # scales and earlier iterates share one stacked warp and SSIM over every view
    total, extras = multiscale_loss(left, views, scales, smoothness_weight=cfg.smoothness,
                                    automask=cfg.automask, alpha=cfg.alpha,
                                    scale_weighting=cfg.scale_weighting, iterates=sequence)
    photometric = extras["photometric"]
    smooth = extras["smoothness"]
    logs = {"loss": float(total.detach()), "photometric": float(photometric[0]),
            "smoothness": float(smooth[0])}
    return total, logs


def _pasmnet_loss(model_out: Mapping[str, Any], left: torch.Tensor, views: dict[float, torch.Tensor],
                  cfg: LossConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """PASMnet's published objective (Wang et al., TPAMI 2020): photometric ``L_P`` with the
    valid mask + 0.1 smoothness + the attention photometric, cycle and smoothness terms. With
    views beyond ``r``, the DMS per-pixel minimum over every view (``r`` on its valid-mask
    pixels, in ``L_P``'s error form) *replaces* ``L_P``; it is not added to it, so ``r`` counts
    once (:func:`~dms_ray.depth.backbones.pasmnet_losses.pasmnet_loss`). ``loss.automask`` and
    ``loss.alpha`` do not apply (PASMnet's own weights: 0.15 L1 + 0.85 (1 - SSIM) / 2)."""
    from dms_ray.depth.backbones.pasmnet_losses import pasmnet_loss

    if 1.0 not in views:
        raise TrainingInputError("loss.kind=pasmnet needs the real right view r in data.use")
    if "pam" not in model_out:
        raise TrainingInputError("loss.kind=pasmnet needs the pasmnet backbone (its attention maps)")
    return pasmnet_loss(model_out, left, views[1.0].float(),
                        views={s: v.float() for s, v in views.items()})


@dataclass
class StepState:
    """What a training step carries between calls (saved in checkpoints)."""

    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None
    scaler: torch.amp.GradScaler | None = None
    global_step: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def autocast_dtype(amp: str, device: torch.device) -> torch.dtype | None:
    """``amp``: ``"auto"`` (fp16 on CUDA, off on CPU), ``"fp16"``, ``"bf16"``, ``"no"``.
    fp16 on CPU is not offered (torch's CPU autocast is bf16)."""
    if amp == "no":
        return None
    if amp == "auto":
        return torch.float16 if device.type == "cuda" else None
    if amp == "bf16":
        return torch.bfloat16
    if amp == "fp16":
        if device.type != "cuda":
            raise ValueError("amp=fp16 needs a CUDA device; use bf16 (or no) on CPU")
        return torch.float16
    raise ValueError(f"amp must be auto, fp16, bf16 or no, got {amp!r}")


def make_scaler(amp_dtype: torch.dtype | None, device: torch.device) -> torch.amp.GradScaler | None:
    """A GradScaler for fp16 on CUDA (bf16 and fp32 need none)."""
    if amp_dtype == torch.float16 and device.type == "cuda":
        return torch.amp.GradScaler("cuda")
    return None


def train_step(model: torch.nn.Module, batch: Batch, state: StepState, loss_cfg: LossConfig,
               amp_dtype: torch.dtype | None = None, grad_clip: float = 0.0,
               max_disp: float | None = None) -> dict[str, float]:
    """One optimisation step on ``batch`` (already on the model's device).

    Forward under autocast (``amp_dtype``; fp16 with ``state.scaler``), with
    ``loss_cfg.clamp_disp`` and a ``max_disp`` (px) the outputs clamped to ``[0, max_disp]``
    (straight-through, :func:`~dms_ray.depth.backbones.clamp_output`), loss in float32,
    backward, optional gradient clipping by global norm (after unscaling), optimizer and
    scheduler step, ``state.global_step += 1``.

    Returns ``loss``, ``photometric``, ``smoothness``, ``grad_norm``, ``lr``.
    """
    model.train()
    device = batch["left"].device
    net_left = batch.get("net_left", batch["left"])
    net_right = batch.get("net_right", batch["right"])
    state.optimizer.zero_grad(set_to_none=True)
    with torch.autocast(device.type, dtype=amp_dtype or torch.float32,
                        enabled=amp_dtype is not None):
        out = predict(model, net_left, net_right)
    if loss_cfg.clamp_disp and max_disp is not None:
        out = clamp_output(out, max_disp)
    loss, logs = depth_loss(out, batch, loss_cfg)
    if not torch.isfinite(loss):
        raise FloatingPointError(f"step {state.global_step}: non-finite loss {float(loss)}")
    scaler = state.scaler
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.unscale_(state.optimizer)
    else:
        loss.backward()
    params = [p for p in model.parameters() if p.grad is not None]
    if grad_clip > 0:
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, grad_clip))
    else:
        grad_norm = float(torch.linalg.vector_norm(
            torch.stack([p.grad.detach().norm() for p in params]))) if params else 0.0
    if scaler is not None:
        scaler.step(state.optimizer)
        scaler.update()
    else:
        state.optimizer.step()
    lr = float(state.optimizer.param_groups[0]["lr"])
    if state.scheduler is not None:
        state.scheduler.step()
    state.global_step += 1
    return {**logs, "grad_norm": grad_norm, "lr": lr}


def cosine_schedule(optimizer: torch.optim.Optimizer, total_steps: int, min_lr_ratio: float = 0.0,
                    warmup_steps: int = 0) -> torch.optim.lr_scheduler.LambdaLR:
    """Cosine decay from the optimizer's lr to ``min_lr_ratio·lr`` over ``total_steps``
    (the paper's stage-2 schedule), after an optional linear warm-up."""
    total = max(1, int(total_steps))

    def factor(step: int) -> float:
        if warmup_steps > 0 and step < warmup_steps:
            return (step + 1) / warmup_steps
        t = min(1.0, (step - warmup_steps) / max(1, total - warmup_steps))
        return min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


__all__ = [
    "StepState", "autocast_dtype", "cosine_schedule", "depth_loss", "make_scaler", "predict",
    "train_step",
]
