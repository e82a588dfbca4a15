"""The generator job's model and step settings, built the same way on every worker: the model
from ``model.pretrained``, the step settings from ``train``, and the driver's early check of
``train.init_from`` (:func:`check_init_from`)."""

from __future__ import annotations

import torch

from dms_ray.data import storage
from dms_ray.generator.checkpoints import check_init_arch, init_source, init_unet
from dms_ray.generator.config import NEW_TINY, GeneratorJobConfig
from dms_ray.generator.model import DMSModel, inspect_model_folder, load, load_sd
from dms_ray.generator.tiny import build_tiny
from dms_ray.generator.training import StepSettings


def pretrained_folder(pretrained: str) -> str:
    """``model.pretrained`` as a local folder: a URI (``s3://…/sd2``) is read from its local
    copy (:func:`dms_ray.data.storage.local_copy`: fetched once per machine, again only when the
    store's listing changes); the presets and local paths as given."""
    if pretrained in (NEW_TINY, "tiny") or not storage.is_uri(pretrained):
        return pretrained
    return str(storage.local_copy(pretrained))


def check_model_source(pretrained: str) -> None:
    """Fail fast on a model folder that is missing a component or has a non-DMS UNet."""
    if pretrained in (NEW_TINY, "tiny"):
        return
    inspect_model_folder(pretrained_folder(pretrained))


def build_model(cfg: GeneratorJobConfig) -> DMSModel:
    m = cfg.model
    if m.pretrained == NEW_TINY:
        model = build_tiny(seed=m.tiny_seed, prediction_type=m.prediction_type or "sample")
    elif m.pretrained == "tiny":
        model = load("tiny", m.prediction_type)
    else:
        model = load_sd(pretrained_folder(m.pretrained), m.prediction_type, m.widen_mode)
    if m.conventions != "auto":  # training tokenises as the model will be sampled
        model.conventions = m.conventions
    if m.gradient_checkpointing:
        model.unet.enable_gradient_checkpointing()
    return model


def check_init_from(cfg: GeneratorJobConfig) -> None:
    """Before training: ``train.init_from`` exists and fits the UNet. The tiny presets are
    built and loaded for real (cheap); for a Stable Diffusion folder the UNet configs are
    compared (no weights read) and the key / shape check happens on the workers."""
    if cfg.model.pretrained in (NEW_TINY, "tiny"):
        init_unet(build_model(cfg).unet, cfg)
    else:
        check_init_arch(init_source(cfg.train.init_from)[0], pretrained_folder(cfg.model.pretrained))


def resolve_mixed_precision(mode: str, device: torch.device) -> str:
    if mode != "auto":
        return mode
    if device.type != "cuda":
        return "no"
    return "bf16" if torch.cuda.is_bf16_supported() else "fp16"


def step_settings(cfg: GeneratorJobConfig, device: torch.device) -> StepSettings:
    t = cfg.train
    return StepSettings(lr=t.lr, warmup_steps=t.warmup_steps, grad_accum=t.grad_accum,
                        decay_start=t.lr_decay_start, decay_end=t.max_steps,
                        lr_final=t.lr_final,
                        mixed_precision=resolve_mixed_precision(t.mixed_precision, device),
                        max_grad_norm=t.max_grad_norm, ema_decay=t.ema_decay)


__all__ = ["build_model", "check_init_from", "check_model_source", "resolve_mixed_precision",
           "step_settings"]
