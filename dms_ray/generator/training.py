"""The DMS training step as plain torch (no Ray): usable and testable on its own.

DMS (ICCV 2025, Sec. 3.1): both directions in every batch — (left, "to right") -> right and
(right, "to left") -> left; the frozen VAE encodes both views; the UNet sees
``cat(z_ref, z_t)`` and is trained with MSE on the scheduler's target (epsilon, v or x0) at
uniformly drawn timesteps.

A batch is a dict ``{"left": [B, 3, H, W], "right": [B, 3, H, W]}`` of float images in [-1, 1]
(:mod:`dms_ray.generator.batches` makes them from uint8 stereo pairs).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from dms_ray.generator.model import DMSModel
from dms_ray.torch_utils import unwrap

PROMPT_TO_RIGHT = "to right"
PROMPT_TO_LEFT = "to left"


# --------------------------------------------------------------------------------------------
# EMA of the UNet weights
# --------------------------------------------------------------------------------------------


class EMA:
    """Exponential moving average of a module's floating-point parameters.

    The effective decay warms up as ``min(decay, (1 + n) / (10 + n))`` (diffusers' EMAModel) so
    the average does not remember the random init for long.
    """

    def __init__(self, module: nn.Module, decay: float = 0.995) -> None:
        self.decay = float(decay)
        self.num_updates = 0
        self.shadow = {k: p.detach().clone().float() for k, p in module.named_parameters()}

    def current_decay(self) -> float:
        n = self.num_updates
        return min(self.decay, (1 + n) / (10 + n))

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        d = self.current_decay()
        for k, p in module.named_parameters():
            self.shadow[k].mul_(d).add_(p.detach().float(), alpha=1.0 - d)
        self.num_updates += 1

    @torch.no_grad()
    def copy_to(self, module: nn.Module) -> None:
        for k, p in module.named_parameters():
            p.copy_(self.shadow[k].to(p.dtype))

    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay, "num_updates": self.num_updates, "shadow": self.shadow}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.decay = float(state["decay"])
        self.num_updates = int(state["num_updates"])
        self.shadow = {k: v.clone().float() for k, v in state["shadow"].items()}


# --------------------------------------------------------------------------------------------
# settings and state
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepSettings:
    """What one optimisation step needs to know (a subset of the job config)."""

    lr: float = 4e-4
    warmup_steps: int = 50
    decay_start: int | None = None  # linear decay from here to ``decay_end`` (None: constant)
    decay_end: int = 0
    lr_final: float = 0.0
    grad_accum: int = 1
    mixed_precision: str = "no"  # "no" | "bf16" | "fp16"
    max_grad_norm: float = 1.0
    ema_decay: float = 0.995  # 0 disables EMA
    weight_decay: float = 0.0


@dataclass
class TrainState:
    """Everything a resumed run needs: the optimiser, EMA, grad scaler and the step count."""

    optimizer: torch.optim.Optimizer
    ema: EMA | None = None
    scaler: Any = None
    global_step: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def state_dict(self) -> dict[str, Any]:
        return {
            "optimizer": self.optimizer.state_dict(),
            "ema": None if self.ema is None else self.ema.state_dict(),
            "scaler": None if self.scaler is None else self.scaler.state_dict(),
            "global_step": self.global_step,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        if self.ema is not None and state.get("ema") is not None:
            self.ema.load_state_dict(state["ema"])
        if self.scaler is not None and state.get("scaler") is not None:
            self.scaler.load_state_dict(state["scaler"])
        self.global_step = int(state["global_step"])


def make_train_state(unet: nn.Module, s: StepSettings) -> TrainState:
    """Adam over the UNet's trainable parameters (the paper: Adam), EMA, fp16 grad scaler."""
    params = [p for p in unet.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=s.lr, weight_decay=s.weight_decay)
    ema = EMA(unwrap(unet), s.ema_decay) if s.ema_decay > 0 else None
    scaler = None
    if s.mixed_precision == "fp16":
        scaler = torch.amp.GradScaler("cuda" if torch.cuda.is_available() else "cpu")
    return TrainState(opt, ema, scaler)


def lr_at(step: int, s: StepSettings) -> float:
    """Linear warm-up over ``warmup_steps``, then constant (the paper's lr is constant), or,
    with ``decay_start`` set, linear from ``lr`` at ``decay_start`` to ``lr_final`` at
    ``decay_end`` (and ``lr_final`` after)."""
    lr = s.lr
    if s.decay_start is not None and step >= s.decay_start:
        span = max(1, s.decay_end - s.decay_start)
        frac = min(1.0, (step - s.decay_start) / span)
        lr = s.lr + (s.lr_final - s.lr) * frac
    if s.warmup_steps <= 0:
        return lr
    return lr * min(1.0, (step + 1) / s.warmup_steps)


def autocast(mode: str, device: torch.device) -> contextlib.AbstractContextManager:
    if mode == "no":
        return contextlib.nullcontext()
    if mode not in ("bf16", "fp16"):
        raise ValueError(f"mixed_precision must be no, bf16 or fp16, got {mode!r}")
    dtype = torch.bfloat16 if mode == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)


# --------------------------------------------------------------------------------------------
# the loss
# --------------------------------------------------------------------------------------------


def diffusion_target(scheduler: Any, x0: torch.Tensor, noise: torch.Tensor,
                     t: torch.Tensor, prediction_type: str) -> torch.Tensor:
    if prediction_type == "epsilon":
        return noise
    if prediction_type == "v_prediction":
        return scheduler.get_velocity(x0, noise, t)
    if prediction_type == "sample":
        return x0
    raise ValueError(f"unknown prediction_type {prediction_type!r}")


def both_directions(z_left: torch.Tensor, z_right: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
    """(left -> right, "to right") and (right -> left, "to left") stacked: ``[2B, C, h, w]``."""
    b = z_left.shape[0]
    ref = torch.cat([z_left, z_right], 0)
    tgt = torch.cat([z_right, z_left], 0)
    return ref, tgt, [PROMPT_TO_RIGHT] * b + [PROMPT_TO_LEFT] * b


def dms_loss(model: DMSModel, unet: nn.Module, scheduler: Any, batch: dict[str, torch.Tensor],
             generator: torch.Generator | None = None, mixed_precision: str = "no"
             ) -> torch.Tensor:
    """Diffusion MSE of one micro-batch, both directions. ``unet`` may be DDP-wrapped."""
    left, right = batch["left"], batch["right"]
    if left.shape != right.shape or left.ndim != 4 or left.shape[1] != 3:
        raise ValueError(f"batch wants left/right [B, 3, H, W] of one shape, got "
                         f"{tuple(left.shape)} and {tuple(right.shape)}")
    device = model.device
    z_l = model.encode(left.to(device))  # [B, C, h, w]
    z_r = model.encode(right.to(device))  # [B, C, h, w]
    ref, tgt, prompts = both_directions(z_l.float(), z_r.float())  # [2B, C, h, w]
    # tokenised as the sampler does (the model's conventions: the authors' unpadded prompts
    # unless the model records otherwise); a mask only for prompts of different lengths
    emb, mask = model.prompt_condition(prompts)  # [2B, L, D]
    cond: dict[str, Any] = {"encoder_hidden_states": emb}
    if mask is not None:
        cond["encoder_attention_mask"] = mask
    n = tgt.shape[0]
    gen_device = generator.device if generator is not None else torch.device("cpu")
    t = torch.randint(0, scheduler.config.num_train_timesteps, (n,), generator=generator,
                      device=gen_device).to(device)
    noise = torch.randn(tgt.shape, generator=generator, device=gen_device).to(device)
    noisy = scheduler.add_noise(tgt, noise, t)  # [2B, C, h, w]
    target = diffusion_target(scheduler, tgt, noise, t, model.prediction_type)
    with autocast(mixed_precision, device):
        pred = unet(torch.cat([ref, noisy], 1), t, **cond).sample
    return F.mse_loss(pred.float(), target.float())


def train_step(model: DMSModel, unet: nn.Module, scheduler: Any, state: TrainState,
               micro_batches: Sequence[dict[str, torch.Tensor]], s: StepSettings,
               generator: torch.Generator | None = None) -> dict[str, float]:
    """One optimiser step over ``len(micro_batches)`` accumulated micro-batches.

    Returns ``{"loss": mean micro-batch loss, "lr": lr used, "grad_norm": ...}`` and advances
    ``state.global_step``; updates the EMA after the step.
    """
    if len(micro_batches) != s.grad_accum:
        raise ValueError(f"train_step got {len(micro_batches)} micro-batches, "
                         f"grad_accum is {s.grad_accum}")
    unet.train()
    lr = lr_at(state.global_step, s)
    for g in state.optimizer.param_groups:
        g["lr"] = lr
    state.optimizer.zero_grad(set_to_none=True)
    total = 0.0
    for i, mb in enumerate(micro_batches):
        no_sync = (getattr(unet, "no_sync", None) if i < len(micro_batches) - 1 else None)
        with no_sync() if no_sync is not None else contextlib.nullcontext():
            loss = dms_loss(model, unet, scheduler, mb, generator, s.mixed_precision)
            scaled = loss / len(micro_batches)
            if state.scaler is not None:
                state.scaler.scale(scaled).backward()
            else:
                scaled.backward()
        total += float(loss.detach())
    params = [p for p in unet.parameters() if p.requires_grad]
    if state.scaler is not None:
        state.scaler.unscale_(state.optimizer)
    grad_norm = float(torch.nn.utils.clip_grad_norm_(
        params, s.max_grad_norm if s.max_grad_norm > 0 else math.inf))
    if state.scaler is not None:
        state.scaler.step(state.optimizer)
        state.scaler.update()
    else:
        state.optimizer.step()
    if state.ema is not None:
        state.ema.update(unwrap(unet))
    state.global_step += 1
    return {"loss": total / len(micro_batches), "lr": lr, "grad_norm": grad_norm}
