"""The DMS generator: an SD-family UNet conditioned on a reference latent and a direction prompt.

DMS (ICCV 2025, Sec. 3.1) fine-tunes Stable Diffusion into an image-to-image model: the UNet's
``conv_in`` is widened from ``C`` to ``2C`` input channels and sees ``cat(z_ref, z_t)``; the
direction prompt ("to right" / "to left") goes through the frozen CLIP text encoder; the VAE stays
frozen. :class:`DMSModel` holds the five components and the few operations the training step and
the sampler need. Two ways in:

- :func:`load_sd` / :func:`load` — any local SD-family diffusers folder (SD 1.5, SD 2 / 2.1 at 512
  or 768: ``unet/ vae/ text_encoder/ tokenizer/ scheduler/``), with a separate DMS UNet folder
  (``unet=``: the authors' released weights), or a DMS checkpoint written by
  :meth:`DMSModel.save` (``dms.json`` beside the components, UNet already ``2C`` channels);
  the folder rules are in :mod:`dms_ray.generator.folders`, the conventions a model is
  tokenised and sampled with in :mod:`dms_ray.generator.conventions`.
- :func:`dms_ray.generator.tiny.build_tiny` — the offline tiny preset (same class, same code path).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn

from dms_ray.generator import conventions as conv
from dms_ray.generator.folders import (
    ASSETS,
    COMPONENTS,
    DMS_FILE,
    DMS_FORMAT,
    ModelLoadError,
    base_model_dir,
    inspect_model_folder,
    read_json,
)
from dms_ray.generator.schedulers import scheduler_from_config
from dms_ray.generator.tiny_vae import PixelUnshuffleVAE

PredictionType = Literal["epsilon", "v_prediction", "sample"]
PREDICTION_TYPES: tuple[str, ...] = ("epsilon", "v_prediction", "sample")
# version 2 records the conventions the model was trained with (``conventions`` in dms.json);
# a version 1 folder was trained with dms-ray's (conventions.recorded)
FORMAT_VERSION = 2
__all__ = ["COMPONENTS", "DMS_FILE", "DMS_FORMAT", "DMSModel", "ModelLoadError",
           "inspect_model_folder", "load", "load_sd", "widen_conv_in"]


# --------------------------------------------------------------------------------------------
# conv_in widening (Marigold, Ke et al. CVPR 2024, Sec. 3.2: duplicate and halve)
# --------------------------------------------------------------------------------------------


def widen_conv_in(
    unet: nn.Module, mode: Literal["copy_half", "zero_cond"] = "copy_half", factor: int = 2
) -> nn.Module:
    """Widen ``unet.conv_in`` from ``C`` to ``factor * C`` input channels in place.

    ``copy_half``: the weight is repeated ``factor`` times along the input channels and divided by
    ``factor`` (Marigold's init), bias kept, so ``conv_in(cat(z, z)) == old_conv_in(z)``.
    ``zero_cond``: the condition part (the first ``(factor - 1) * C`` channels, the input being
    ``cat(z_ref, z_t)``) is zero, the noisy-latent part keeps the old weight, so
    ``conv_in(cat(anything, z)) == old_conv_in(z)``.
    Updates ``unet.config.in_channels`` so ``save_pretrained``/``from_pretrained`` round-trip.
    """
    old: nn.Conv2d = unet.conv_in
    c_in = old.in_channels
    w = old.weight.detach()  # [O, C, k, k]
    if mode == "copy_half":
        new_w = w.repeat(1, factor, 1, 1) / factor  # [O, factor*C, k, k]
    elif mode == "zero_cond":
        new_w = torch.cat([torch.zeros_like(w).repeat(1, factor - 1, 1, 1), w], dim=1)
    else:
        raise ValueError(f"widen_conv_in: unknown mode {mode!r} (copy_half or zero_cond)")
    new = nn.Conv2d(
        c_in * factor, old.out_channels, old.kernel_size, old.stride, old.padding,
        old.dilation, old.groups, old.bias is not None, old.padding_mode,
        device=w.device, dtype=w.dtype,
    )
    with torch.no_grad():
        new.weight.copy_(new_w)
        if old.bias is not None:
            new.bias.copy_(old.bias.detach())
    unet.conv_in = new
    if hasattr(unet, "register_to_config"):
        unet.register_to_config(in_channels=c_in * factor)
    return unet


# --------------------------------------------------------------------------------------------
# schedulers
# --------------------------------------------------------------------------------------------

# --------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------


def vae_factor(vae: nn.Module) -> int:
    """Pixel downsampling factor of an ``AutoencoderKL`` or :class:`PixelUnshuffleVAE`."""
    cfg = vae.config
    if "factor" in cfg:
        return int(cfg["factor"])
    return 2 ** (len(cfg["block_out_channels"]) - 1)


def latent_channels(vae: nn.Module) -> int:
    return int(vae.config["latent_channels"])


class DMSModel:
    """UNet + frozen VAE + frozen text encoder + tokenizer + scheduler config.

    ``unet`` takes ``cat(z_ref, z_t)`` (``2C`` channels) and predicts ``prediction_type``.
    ``info`` is the provenance written to ``dms.json`` (base model, training steps, ...).
    """

    def __init__(
        self,
        unet: nn.Module,
        vae: nn.Module,
        text_encoder: nn.Module,
        tokenizer: Any,
        scheduler_config: dict[str, Any],
        prediction_type: str | None = None,
        info: dict[str, Any] | None = None,
        conventions: conv.Conventions | str | None = None,
    ) -> None:
        self.unet = unet
        self.vae = vae
        self.text_encoder = text_encoder
        self.tokenizer = tokenizer
        self.scheduler_config = dict(scheduler_config)
        pt = prediction_type or self.scheduler_config.get("prediction_type", "epsilon")
        if pt not in PREDICTION_TYPES:
            raise ModelLoadError(f"prediction_type {pt!r} is not one of {PREDICTION_TYPES}")
        self.scheduler_config["prediction_type"] = pt
        self.info = dict(info or {})
        c = latent_channels(vae)
        if unet.config["in_channels"] != 2 * c:
            raise ModelLoadError(
                f"UNet has {unet.config['in_channels']} input channels; a DMS UNet needs "
                f"2 x {c} latent channels = {2 * c} (cat(z_ref, z_t))"
            )
        self._prompt_cache: dict[tuple[str, str, str, torch.dtype], torch.Tensor] = {}
        # what the model was trained with (dms.json), else the authors' (conventions.py)
        if conventions is None:
            conventions = conv.resolve(conv.AUTO, self.info.get("conventions"))
        self.conventions = conventions
        self.freeze_frozen()

    @property
    def conventions(self) -> conv.Conventions:
        """The inference conventions (:mod:`dms_ray.generator.conventions`): how prompts are
        tokenised here (training and sampling alike) and how the sampler treats images."""
        return self._conventions

    @conventions.setter
    def conventions(self, value: conv.Conventions | str) -> None:
        if isinstance(value, str):
            value = conv.resolve(value, self.info.get("conventions"))
        self._conventions = value

    # -- properties -------------------------------------------------------------------------

    @property
    def prediction_type(self) -> str:
        return self.scheduler_config["prediction_type"]

    @property
    def latent_channels(self) -> int:
        return latent_channels(self.vae)

    @property
    def vae_factor(self) -> int:
        return vae_factor(self.vae)

    @property
    def latent_multiple(self) -> int:
        """Pixel multiple inputs must be padded to: VAE factor x 2^(UNet downsamples)."""
        downsamples = len(self.unet.config["block_out_channels"]) - 1
        return self.vae_factor * 2**downsamples

    @property
    def scaling_factor(self) -> float:
        return float(self.vae.config.get("scaling_factor", 1.0))

    @property
    def device(self) -> torch.device:
        return next(self.unet.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.unet.parameters()).dtype

    # -- housekeeping -----------------------------------------------------------------------

    def freeze_frozen(self) -> None:
        """VAE and text encoder: eval mode, no gradients (DMS keeps both frozen)."""
        for m in (self.vae, self.text_encoder):
            m.eval()
            m.requires_grad_(False)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None,
           frozen_dtype: torch.dtype | None = None) -> DMSModel:
        """Move all modules; ``frozen_dtype`` casts only the VAE/text encoder (e.g. fp16).

        Only the arguments given are passed on, and a cast goes through ``torch.nn.Module.to``:
        diffusers' ``ModelMixin.to`` warns that "modules should be kept in float32" on every
        ``dtype`` (its list of such modules defaults to ``[]``, never ``None``); its other
        checks are for group offloading and quantisation, which these models do not use.
        """
        fd = frozen_dtype or dtype
        for module, dt in ((self.unet, dtype), (self.vae, fd), (self.text_encoder, fd)):
            kwargs = {k: v for k, v in (("device", device), ("dtype", dt)) if v is not None}
            if "dtype" in kwargs:
                torch.nn.Module.to(module, **kwargs)
            elif kwargs:
                module.to(**kwargs)
        self._prompt_cache.clear()
        return self

    def make_scheduler(self, kind: str = "ddpm", **overrides: Any) -> Any:
        """A fresh diffusers scheduler of ``kind`` built from the model's scheduler config
        (:func:`scheduler_from_config`: same betas, prediction type and clipping)."""
        return scheduler_from_config(self.scheduler_config, kind, **overrides)

    # -- encoders ---------------------------------------------------------------------------

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Images in [-1, 1] ``[B, 3, H, W]`` -> latents ``[B, C, H/f, W/f]`` (posterior mean x s)."""
        dist = self.vae.encode(images.to(self.device, _module_dtype(self.vae))).latent_dist
        return dist.mean * self.scaling_factor

    @torch.no_grad()
    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Latents ``[B, C, h, w]`` -> images in [-1, 1] (not clamped) ``[B, 3, h*f, w*f]``."""
        z = latents.to(self.device, _module_dtype(self.vae)) / self.scaling_factor
        return self.vae.decode(z).sample

    def prompt_ids(self, text: str) -> list[int]:
        """The token ids of one prompt under the model's conventions (``authors``: no padding,
        so "to right" is BOS, to, right, EOS with the CLIP tokenizer)."""
        return conv.prompt_ids(self.tokenizer, text, self.conventions)

    @torch.no_grad()
    def _prompt_rows(self, prompts: Sequence[str]) -> list[torch.Tensor]:
        if isinstance(prompts, str):
            raise TypeError("prompt_embeds wants a list of prompts, got a single string")
        te_param = next(self.text_encoder.parameters())
        rows = []
        for text in prompts:
            key = (text, self.conventions.prompt_padding, str(te_param.device), te_param.dtype)
            if key not in self._prompt_cache:
                ids = torch.tensor([self.prompt_ids(text)], device=te_param.device)
                # the last hidden state, no attention mask (SD's and the authors' use)
                self._prompt_cache[key] = self.text_encoder(ids)[0][0]  # [L, D]
            rows.append(self._prompt_cache[key])
        return rows

    def prompt_embeds(self, prompts: Sequence[str]) -> torch.Tensor:
        """Prompts -> ``[B, L, D]`` text-encoder states, one row per prompt (any batch size).

        Each distinct text is encoded once per model/device/dtype and cached by its text (the
        reference code's cache returned the first prompt's embedding for every prompt). Unpadded
        prompts of different token lengths do not stack: :meth:`prompt_condition` masks them.
        """
        rows = self._prompt_rows(prompts)
        lengths = sorted({r.shape[0] for r in rows})
        if len(lengths) > 1:
            raise ValueError(f"prompts {sorted(set(prompts))} have {lengths} tokens (unpadded): "
                             f"use prompt_condition, which masks the shorter ones")
        return torch.stack(rows, 0)  # [B, L, D]

    def prompt_condition(self, prompts: Sequence[str]
                         ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(states [B, L, D], encoder_attention_mask [B, L] or None)`` for a UNet call.

        Prompts of one token length (always so when padded, and for "to left" / "to right"
        with the CLIP tokenizer) stack as they are, mask None. Otherwise the shorter rows are
        zero-filled to the longest and masked out of the cross-attention (diffusers adds
        -10000 to their logits: exactly zero weight), so each prompt acts as if alone. A UNet
        that also pools the text into its time embedding (``addition_embed_type="text"``)
        ignores masks and is refused.
        """
        rows = self._prompt_rows(prompts)
        n = max(r.shape[0] for r in rows)
        if all(r.shape[0] == n for r in rows):
            return torch.stack(rows, 0), None
        if self.unet.config.get("addition_embed_type") == "text":
            raise ValueError("prompts of different token lengths cannot be masked for a UNet "
                             "with addition_embed_type='text'; use padded prompts "
                             "(conventions dms-ray) for this model")
        emb = rows[0].new_zeros((len(rows), n, rows[0].shape[1]))
        mask = torch.zeros((len(rows), n), device=emb.device)
        for i, r in enumerate(rows):
            emb[i, : r.shape[0]] = r
            mask[i, : r.shape[0]] = 1.0
        return emb, mask

    # -- save / load ------------------------------------------------------------------------

    def save(self, folder: str | Path, components: Iterable[str] = COMPONENTS,
             info: dict[str, Any] | None = None, fp16: bool = False) -> Path:
        """Write a diffusers-style folder (safetensors) plus ``dms.json`` with provenance.

        ``components`` may omit the frozen ``vae``/``text_encoder`` (large for SD2): ``dms.json``
        then names ``info["base_model"]`` and :func:`load` takes them from there.
        ``fp16=True`` stores the UNet in half precision (loaded back as fp32).
        """
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        comps = list(components)
        unknown = sorted(set(comps) - set(COMPONENTS))
        if unknown:
            raise ValueError(f"unknown components {unknown}; known: {COMPONENTS}")
        meta = {**self.info, **(info or {})}
        missing = [c for c in ("vae", "text_encoder") if c not in comps]
        if missing and not meta.get("base_model"):
            raise ValueError(f"cannot omit {missing} without info['base_model'] to load them from")
        if "unet" in comps:
            if fp16:
                _save_half(self.unet, folder / "unet")
            else:
                self.unet.save_pretrained(folder / "unet", safe_serialization=True)
        if "vae" in comps:
            self.vae.save_pretrained(folder / "vae", safe_serialization=True)
        if "text_encoder" in comps:
            self.text_encoder.save_pretrained(folder / "text_encoder", safe_serialization=True)
        if "tokenizer" in comps:
            self.tokenizer.save_pretrained(str(folder / "tokenizer"))
        if "scheduler" in comps:
            (folder / "scheduler").mkdir(exist_ok=True)
            cfg = {k: v for k, v in self.scheduler_config.items() if not k.startswith("_")}
            cfg["_class_name"] = self.scheduler_config.get("_class_name", "DDPMScheduler")
            (folder / "scheduler" / "scheduler_config.json").write_text(
                json.dumps(cfg, indent=2, sort_keys=True)
            )
        record = {
            "format": DMS_FORMAT,
            "version": FORMAT_VERSION,
            "prediction_type": self.prediction_type,
            "latent_channels": self.latent_channels,
            "latent_multiple": self.latent_multiple,
            "components": comps,
            "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
            **meta,
            "conventions": self.conventions.name,  # what it was trained / is sampled with
        }
        (folder / DMS_FILE).write_text(json.dumps(record, indent=2, sort_keys=True, default=str))
        return folder

    @classmethod
    def load(cls, folder: str | Path, prediction_type: str | None = None,
             unet: str | Path | None = None) -> DMSModel:
        return load_sd(folder, prediction_type=prediction_type, unet=unet)


def _module_dtype(m: nn.Module) -> torch.dtype:
    for t in (*m.parameters(), *m.buffers()):
        if t.is_floating_point():
            return t.dtype
    return torch.float32


def _save_half(unet: nn.Module, path: Path) -> None:
    """``save_pretrained`` with fp16 tensors without touching the live module's dtype."""
    from safetensors.torch import save_file

    unet.save_config(path)
    state = {k: v.detach().to(torch.float16).contiguous() for k, v in unet.state_dict().items()}
    save_file(state, str(path / "diffusion_pytorch_model.safetensors"), metadata={"format": "pt"})


# --------------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------------


def _load_vae(path: Path) -> nn.Module:
    cfg = read_json(path / "config.json")
    name = cfg.get("_class_name", "AutoencoderKL")
    if name == "PixelUnshuffleVAE":
        return PixelUnshuffleVAE.from_pretrained(path, **safetensors_only(path))
    from diffusers import AutoencoderKL

    if name != "AutoencoderKL":
        raise ModelLoadError(f"{path}: unsupported VAE class {name!r}")
    return AutoencoderKL.from_pretrained(path, **safetensors_only(path))


def safetensors_only(folder: Path) -> dict[str, bool]:
    """``use_safetensors=True`` for a component folder that holds ``.safetensors`` weights: a
    pickled ``.bin`` beside them (which can run code when unpickled) is then never read."""
    return {"use_safetensors": True} if any(Path(folder).glob("*.safetensors")) else {}


def load_sd(
    folder: str | Path,
    prediction_type: str | None = None,
    widen_mode: Literal["copy_half", "zero_cond"] = "copy_half",
    unet: str | Path | None = None,
    widen: bool = True,
    conventions: str = conv.AUTO,
) -> DMSModel:
    """Load an SD-family diffusers folder (widening ``conv_in``) or a DMS checkpoint.

    A DMS checkpoint (``dms.json`` present) must hold a UNet with ``2C`` input channels; an SD
    folder's UNet has ``C`` and is widened with ``widen_mode`` (the start of a fine-tuning;
    ``widen=False`` refuses it instead). ``unet``: a separate DMS UNet folder (the authors'
    released weights: ``unet/`` or ``unet/unet/`` inside is found) taken with the folder's
    other components. The prediction type comes from the scheduler config (``epsilon`` for
    SD 1.5 / SD 2 base, ``v_prediction`` for SD 2 768) unless given. ``conventions``: ``auto``
    = what the model records (:func:`dms_ray.generator.conventions.resolve`). VAE and text
    encoder are returned frozen (eval, ``requires_grad=False``).
    """
    from diffusers import UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    folder = Path(folder).expanduser()
    info, paths, c, c_in = inspect_model_folder(folder, unet)
    if c_in == c and not widen:
        raise ModelLoadError(
            f"{folder}: a plain Stable Diffusion folder (its UNet has {c} input channels, a DMS "
            f"UNet {2 * c}): give the DMS UNet with --unet PATH (e.g. the authors' released "
            f"weights), or ask for an untrained widened UNet with --widen")
    is_dms = bool(info)
    recorded = conv.recorded(info)
    vae = _load_vae(paths["vae"])
    unet_model = UNet2DConditionModel.from_pretrained(paths["unet"], torch_dtype=torch.float32,
                                                      **safetensors_only(paths["unet"]))
    if c_in == c:
        widen_conv_in(unet_model, widen_mode)
    text_encoder = CLIPTextModel.from_pretrained(paths["text_encoder"],
                                                 **safetensors_only(paths["text_encoder"]))
    tokenizer = CLIPTokenizer.from_pretrained(str(paths["tokenizer"]))
    sched = read_json(paths["scheduler"] / "scheduler_config.json")
    keep = {k: v for k, v in info.items() if k not in ("format", "version", "components",
                                                        "saved_at", "latent_channels",
                                                        "latent_multiple", "prediction_type",
                                                        "conventions")}
    if recorded:
        keep["conventions"] = recorded
    if not is_dms:
        keep["base_model"] = str(folder.resolve())
    elif not unet and info.get("base_model"):  # a relative base_model kept as an absolute one
        base = base_model_dir(info, folder)
        keep["base_model"] = str(base.resolve()) if base else info["base_model"]
    if unet:
        keep["unet"] = str(paths["unet"].resolve())
    pt = prediction_type or (info.get("prediction_type") if is_dms else None)
    return DMSModel(unet_model, vae, text_encoder, tokenizer, sched, pt, keep,
                    conv.resolve(conventions, recorded))


def load(name_or_path: str | Path = "tiny", prediction_type: str | None = None,
         unet: str | Path | None = None, widen: bool = False,
         conventions: str = conv.AUTO) -> DMSModel:
    """``"tiny"`` -> the bundled tiny DMS model; any other value -> :func:`load_sd` of that path
    (with ``unet``: that DMS UNet over the folder's other components). For sampling: a plain
    SD folder is refused unless ``widen``. Either may be an object-store URI (``s3://…``): it
    is read from its local copy (:func:`dms_ray.data.storage.local_copy`, fetched once)."""
    from dms_ray.data import storage

    if unet is not None and storage.is_uri(str(unet)):
        unet = storage.local_copy(str(unet))
    if str(name_or_path) != "tiny" and storage.is_uri(str(name_or_path)):
        name_or_path = storage.local_copy(str(name_or_path))
    if str(name_or_path) == "tiny":
        path = ASSETS / "tiny"
        if not (path / DMS_FILE).is_file():
            raise ModelLoadError(f"{path}: the bundled tiny model is missing")
        return load_sd(path, prediction_type, unet=unet, widen=widen, conventions=conventions)
    return load_sd(name_or_path, prediction_type, unet=unet, widen=widen,
                   conventions=conventions)
