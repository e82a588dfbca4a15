"""The sampler's fast path for GPUs: reduced precision, channels-last, ``torch.compile``, tiled VAE.

Every part is a switch in :class:`SamplerOptions`; the defaults are the reference path (fp32,
contiguous, eager, whole-image VAE), whose output the sampler keeps byte-identical.

- ``precision="bf16"`` / ``"fp16"``: UNet and VAE weights and activations in that dtype; the
  latents and the scheduler step stay fp32 (the UNet output is cast back before the step), as
  diffusers' pipelines do for ``torch_dtype=torch.float16`` with an fp32 scheduler.
- Attention: diffusers gives every ``Attention`` module ``AttnProcessor2_0`` (PyTorch's
  ``F.scaled_dot_product_attention``, flash / memory-efficient kernels on GPU) whenever torch
  has it, so nothing is swapped here; :func:`attention_processors` reports what a module uses.
- ``channels_last``: the UNet and VAE in ``torch.channels_last`` memory format (NHWC
  convolutions; the layout cuDNN's tensor-core kernels prefer, PyTorch's channels-last tutorial).
- ``compile``: ``torch.compile`` of the UNet (one graph per input shape; the first call of a
  shape compiles).
- ``vae_tile``: VAE encode / decode in overlapping tiles of that many pixels, blended linearly
  in the overlaps (:mod:`dms_ray.generator.tiling`), so the ×2 centre view of a KITTI frame
  (768×2496) fits a small GPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    import torch
    from torch import nn

Precision = Literal["fp32", "bf16", "fp16"]
PRECISIONS: tuple[str, ...] = ("fp32", "bf16", "fp16")
COMPILE_MODES: tuple[str, ...] = ("default", "reduce-overhead", "max-autotune",
                                  "max-autotune-no-cudagraphs")


@dataclass(frozen=True)
class SamplerOptions:
    """How the sampler runs the UNet and the VAE (``sampler:`` in the generation config)."""

    precision: Precision = "fp32"  # UNet + VAE dtype; latents and scheduler step stay fp32
    channels_last: bool = False  # UNet + VAE in channels-last memory format
    compile: bool = False  # torch.compile the UNet
    compile_mode: str = "default"  # torch.compile mode
    vae_tile: int = 0  # VAE tile size in pixels (0 = whole images)
    vae_tile_overlap: int = 64  # pixels shared by neighbouring tiles, blended linearly

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision {self.precision!r}: use one of {PRECISIONS}")
        if self.compile_mode not in COMPILE_MODES:
            raise ValueError(f"compile_mode {self.compile_mode!r}: use one of {COMPILE_MODES}")
        if self.vae_tile < 0 or self.vae_tile_overlap < 0:
            raise ValueError("vae_tile and vae_tile_overlap must be >= 0")
        if self.vae_tile and self.vae_tile_overlap >= self.vae_tile:
            raise ValueError(f"vae_tile_overlap ({self.vae_tile_overlap}) must be smaller than "
                             f"vae_tile ({self.vae_tile})")

    @property
    def reduced_precision(self) -> bool:
        return self.precision != "fp32"

    def describe(self) -> str:
        """A short name for tables: ``bf16 + channels-last + compile + tiled VAE 512/64``."""
        parts = [self.precision]
        if self.channels_last:
            parts.append("channels-last")
        if self.compile:
            parts.append("compile" + ("" if self.compile_mode == "default" else f"({self.compile_mode})"))
        if self.vae_tile:
            parts.append(f"tiled VAE {self.vae_tile}/{self.vae_tile_overlap}")
        return " + ".join(parts)

    def pixel_key(self) -> str:
        """The options that change a view's pixels beyond float rounding (reduced precision,
        tiled VAE), for :func:`dms_ray.generate.plan.params_key`; "" for fp32 whole images,
        so the keys of views written before these options existed stay valid. Channels-last
        and ``torch.compile`` only reorder float operations and are left out."""
        parts = [] if self.precision == "fp32" else [self.precision]
        if self.vae_tile:
            parts.append(f"vae_tile={self.vae_tile}/{self.vae_tile_overlap}")
        return ",".join(parts)


def torch_dtype(precision: str) -> torch.dtype:
    """``"fp32"`` / ``"bf16"`` / ``"fp16"`` -> the torch dtype."""
    import torch

    table = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
    if precision not in table:
        raise ValueError(f"precision {precision!r}: use one of {PRECISIONS}")
    return table[precision]


def attention_processors(module: nn.Module) -> dict[str, str]:
    """Attention module name -> its processor's class name (``AttnProcessor2_0`` = SDPA)."""
    from diffusers.models.attention_processor import Attention

    return {name: type(m.processor).__name__ for name, m in module.named_modules()
            if isinstance(m, Attention)}


def uses_sdpa(module: nn.Module) -> bool:
    """Whether every attention of ``module`` runs through ``F.scaled_dot_product_attention``."""
    procs = attention_processors(module)
    return bool(procs) and all(p == "AttnProcessor2_0" for p in procs.values())


def prepare_module(module: nn.Module, options: SamplerOptions) -> nn.Module:
    """Cast ``module`` (in place) to the options' dtype and memory format; returns it.

    Submodules a diffusers model names in ``_keep_in_fp32_modules`` stay fp32 (as
    ``from_pretrained(torch_dtype=...)`` keeps them); the cast goes through ``nn.Module.to``
    because diffusers' ``ModelMixin.to`` warns on every dtype cast, even with nothing to keep.
    """
    import torch
    from torch import nn

    if options.reduced_precision:
        nn.Module.to(module, dtype=torch_dtype(options.precision))
        keep = tuple(getattr(module, "_keep_in_fp32_modules", None) or ())
        for name, sub in module.named_modules():
            if keep and any(k in name.split(".") for k in keep):
                nn.Module.to(sub, dtype=torch.float32)
    if options.channels_last:
        module.to(memory_format=torch.channels_last)
    return module


def compiled(unet: nn.Module, options: SamplerOptions) -> Any:
    """``torch.compile(unet)`` when ``options.compile`` (compiles lazily, per input shape)."""
    if not options.compile:
        return unet
    import torch

    return torch.compile(unet, mode=options.compile_mode, dynamic=False)
