"""The DMS generator: an SD-family UNet conditioned on a reference latent and a direction prompt.

DMS (ICCV 2025, Sec. 3.1) fine-tunes Stable Diffusion into an image-to-image model: the UNet's
``conv_in`` is widened from ``C`` to ``2C`` input channels and sees ``cat(z_ref, z_t)``; the
direction prompt ("to right" / "to left") goes through the frozen CLIP text encoder; the VAE stays
frozen. :class:`DMSModel` holds the five components and the few operations the training step and
the sampler need. Two ways in:

- :func:`load_sd` / :func:`load` — any local SD-family diffusers folder (SD 1.5, SD 2 / 2.1 at 512
  or 768: ``unet/ vae/ text_encoder/ tokenizer/ scheduler/``), or a DMS checkpoint written by
  :meth:`DMSModel.save` (``dms.json`` beside the components, UNet already ``2C`` channels).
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

from dms_ray.generator.schedulers import scheduler_from_config
from dms_ray.generator.tiny_vae import PixelUnshuffleVAE

PredictionType = Literal["epsilon", "v_prediction", "sample"]
PREDICTION_TYPES: tuple[str, ...] = ("epsilon", "v_prediction", "sample")
COMPONENTS: tuple[str, ...] = ("unet", "vae", "text_encoder", "tokenizer", "scheduler")
DMS_FILE = "dms.json"
DMS_FORMAT = "dms-ray-generator"
FORMAT_VERSION = 1


class ModelLoadError(ValueError):
    """A model folder that cannot be loaded as an SD-family or DMS generator."""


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
        self._prompt_cache: dict[tuple[str, str, torch.dtype], torch.Tensor] = {}
        self.freeze_frozen()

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

    @torch.no_grad()
    def prompt_embeds(self, prompts: Sequence[str]) -> torch.Tensor:
        """Prompts -> ``[B, L, D]`` text-encoder states, one row per prompt (any batch size).

        Each distinct text is encoded once per model/device/dtype and cached by its text (the
        reference code's cache returned the first prompt's embedding for every prompt).
        """
        if isinstance(prompts, str):
            raise TypeError("prompt_embeds wants a list of prompts, got a single string")
        te_param = next(self.text_encoder.parameters())
        rows = []
        for text in prompts:
            key = (text, str(te_param.device), te_param.dtype)
            if key not in self._prompt_cache:
                ids = self.tokenizer(
                    [text], padding="max_length", max_length=self.tokenizer.model_max_length,
                    truncation=True, return_tensors="pt",
                ).input_ids.to(te_param.device)
                self._prompt_cache[key] = self.text_encoder(ids)[0][0]  # [L, D]
            rows.append(self._prompt_cache[key])
        return torch.stack(rows, 0)  # [B, L, D]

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
        }
        (folder / DMS_FILE).write_text(json.dumps(record, indent=2, sort_keys=True, default=str))
        return folder

    @classmethod
    def load(cls, folder: str | Path, prediction_type: str | None = None) -> DMSModel:
        return load_sd(folder, prediction_type=prediction_type)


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


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelLoadError(f"{path}: unreadable JSON: {exc}") from exc


def _component_dir(folder: Path, name: str, base: Path | None) -> Path:
    """``folder/name`` or, for a DMS checkpoint that omits it, ``base/name``."""
    marker = "tokenizer_config.json" if name == "tokenizer" else (
        "scheduler_config.json" if name == "scheduler" else "config.json")
    for root in (folder, base):
        if root is not None and (root / name / marker).is_file():
            return root / name
    where = f"{folder}" + (f" (nor its base model {base})" if base else "")
    raise ModelLoadError(
        f"{where}: missing model component {name!r} (expected {name}/{marker}); an SD-family "
        f"folder needs {', '.join(COMPONENTS)}"
    )


def _load_vae(path: Path) -> nn.Module:
    cfg = _read_json(path / "config.json")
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


def inspect_model_folder(folder: str | Path) -> tuple[dict[str, Any], dict[str, Path], int, int]:
    """Check a model folder from its config files only (cheap: no weights are read).

    Returns ``(dms.json content or {}, component paths, latent channels, UNet in_channels)``;
    raises :class:`ModelLoadError` naming a missing component or a wrong channel count.
    """
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise ModelLoadError(f"{folder}: no such model folder")
    dms_path = folder / DMS_FILE
    info = _read_json(dms_path) if dms_path.is_file() else {}
    base = Path(info["base_model"]).expanduser() if info.get("base_model") else None
    if base is not None and not base.is_dir():
        base = None
    paths = {name: _component_dir(folder, name, base) for name in COMPONENTS}
    vae_cfg = _read_json(paths["vae"] / "config.json")
    if vae_cfg.get("_class_name") == "PixelUnshuffleVAE":
        c = int(vae_cfg.get("in_channels", 3)) * int(vae_cfg.get("factor", 4)) ** 2
    else:
        c = int(vae_cfg.get("latent_channels", 4))
    c_in = int(_read_json(paths["unet"] / "config.json").get("in_channels", -1))
    if info and c_in != 2 * c:
        raise ModelLoadError(
            f"{paths['unet']}: DMS checkpoint UNet has {c_in} input channels, expected "
            f"{2 * c} (2 x {c} latent channels: cat(z_ref, z_t))"
        )
    if not info and c_in not in (c, 2 * c):
        raise ModelLoadError(
            f"{paths['unet']}: UNet has {c_in} input channels; an SD-family UNet has {c} "
            f"(the VAE's latent channels), a DMS UNet {2 * c}"
        )
    return info, paths, c, c_in


def load_sd(
    folder: str | Path,
    prediction_type: str | None = None,
    widen_mode: Literal["copy_half", "zero_cond"] = "copy_half",
) -> DMSModel:
    """Load an SD-family diffusers folder (widening ``conv_in``) or a DMS checkpoint.

    A DMS checkpoint (``dms.json`` present) must hold a UNet with ``2C`` input channels; an SD
    folder's UNet has ``C`` and is widened with ``widen_mode``. The prediction type comes from the
    scheduler config (``epsilon`` for SD 1.5 / SD 2 base, ``v_prediction`` for SD 2 768) unless
    given. VAE and text encoder are returned frozen (eval, ``requires_grad=False``).
    """
    from diffusers import UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    folder = Path(folder).expanduser()
    info, paths, c, c_in = inspect_model_folder(folder)
    is_dms = bool(info)
    vae = _load_vae(paths["vae"])
    unet = UNet2DConditionModel.from_pretrained(paths["unet"], torch_dtype=torch.float32,
                                                **safetensors_only(paths["unet"]))
    if c_in == c:
        widen_conv_in(unet, widen_mode)
    text_encoder = CLIPTextModel.from_pretrained(paths["text_encoder"],
                                                 **safetensors_only(paths["text_encoder"]))
    tokenizer = CLIPTokenizer.from_pretrained(str(paths["tokenizer"]))
    sched = _read_json(paths["scheduler"] / "scheduler_config.json")
    keep = {k: v for k, v in info.items() if k not in ("format", "version", "components",
                                                        "saved_at", "latent_channels",
                                                        "latent_multiple", "prediction_type")}
    if not is_dms:
        keep["base_model"] = str(folder.resolve())
    pt = prediction_type or (info.get("prediction_type") if is_dms else None)
    return DMSModel(unet, vae, text_encoder, tokenizer, sched, pt, keep)


ASSETS = Path(__file__).resolve().parent.parent / "assets"


def load(name_or_path: str | Path = "tiny", prediction_type: str | None = None) -> DMSModel:
    """``"tiny"`` -> the bundled tiny DMS model; any other value -> :func:`load_sd` of that path."""
    if str(name_or_path) == "tiny":
        path = ASSETS / "tiny"
        if not (path / DMS_FILE).is_file():
            raise ModelLoadError(f"{path}: the bundled tiny model is missing")
        return load_sd(path, prediction_type)
    return load_sd(name_or_path, prediction_type)
