"""The tiny preset's autoencoder: an exact pixel-unshuffle behind the ``AutoencoderKL`` interface.

Lives apart from the preset builder (:mod:`dms_ray.generator.tiny`) so the model loader
(:mod:`dms_ray.generator.model`) can load a saved tiny VAE without importing the builder.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from diffusers.configuration_utils import ConfigMixin, register_to_config
from diffusers.models.autoencoders.vae import DecoderOutput, DiagonalGaussianDistribution
from diffusers.models.modeling_outputs import AutoencoderKLOutput
from diffusers.models.modeling_utils import ModelMixin


class PixelUnshuffleVAE(ModelMixin, ConfigMixin):
    """Exact, parameter-free autoencoder: ``[B, 3, H, W] <-> [B, 3*f*f, H/f, W/f]``.

    Same interface as ``AutoencoderKL`` where the project uses it: ``encode(x).latent_dist``
    (``.mean``, ``.mode()``, ``.sample()``), ``decode(z).sample``, ``config.scaling_factor``,
    ``config.latent_channels``, ``save_pretrained`` / ``from_pretrained``.
    """

    config_name = "config.json"

    @register_to_config
    def __init__(self, factor: int = 4, in_channels: int = 3, scaling_factor: float = 1.0,
                 latent_channels: int | None = None) -> None:
        super().__init__()
        expected = in_channels * factor * factor
        if latent_channels is not None and latent_channels != expected:
            raise ValueError(f"latent_channels must be {expected} for factor {factor}")
        self.register_to_config(latent_channels=expected)
        # a buffer so dtype/device follow .to() and the state dict is not empty
        self.register_buffer("_anchor", torch.zeros(1), persistent=True)

    def encode(self, x: torch.Tensor, return_dict: bool = True) -> AutoencoderKLOutput:
        f = self.config.factor
        if x.shape[-2] % f or x.shape[-1] % f:
            raise ValueError(f"PixelUnshuffleVAE: image size {tuple(x.shape[-2:])} is not a "
                             f"multiple of {f}")
        z = F.pixel_unshuffle(x, f)  # [B, 3*f*f, H/f, W/f]
        dist = DiagonalGaussianDistribution(torch.cat([z, torch.zeros_like(z)], 1),
                                            deterministic=True)
        return AutoencoderKLOutput(latent_dist=dist) if return_dict else (dist,)

    def decode(self, z: torch.Tensor, return_dict: bool = True) -> DecoderOutput:
        x = F.pixel_shuffle(z, self.config.factor)  # [B, 3, h*f, w*f]
        return DecoderOutput(sample=x) if return_dict else (x,)
