"""Sampling novel views from a DMS generator (plain torch; no Ray).

A view (``dms_ray.views.ViewSpec``) is generated from its source image (left or right) with its
direction prompt; for ``rescale`` X != 1 the source is resized by X, sampled at that size and the
result resized back (the paper's centre view is X = 2, Sec. 3.2). How images are padded, resized
and turned into uint8 follows the model's conventions (:mod:`dms_ray.generator.conventions`):

- ``authors`` (Magicboomliu/DMS, ``pipeline/*/inference/Simple_UNet_UpscaleX.py``): zeros at
  the bottom / right up to ``pad_to`` (the dataset's fixed size) or the next latent multiple;
  the padded image in [-1, 1] is resized by X (bilinear, ``align_corners=False``), sampled,
  decoded, taken to [0, 1], resized back to the padded size (OpenCV linear), cropped and
  floored to uint8;
- ``dms-ray``: the uint8 source resized by X (linear up, area down), edge-replicated to the
  latent multiple, cropped after decoding, resized back (area / linear) and rounded.

Determinism: every item (sample, view) draws its initial noise and every DDPM noise from its own
``torch.Generator`` seeded by a stable hash of ``(sample_id, view name, seed)``, so an image does
not depend on which items share its batch or which worker ran it (beyond float rounding).
Items of one shape go through the UNet together, across samples, in chunks of ``max_batch``.

GPU fast path: :class:`~dms_ray.generator.fast.SamplerOptions` (bf16 / fp16 UNet and VAE with
fp32 latents and scheduler step, channels-last, ``torch.compile``, tiled VAE); the defaults are
the reference path.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from dms_ray.data.padding import pad_to_multiple
from dms_ray.generator import conventions as conv
from dms_ray.generator.fast import SamplerOptions, compiled, prepare_module, torch_dtype
from dms_ray.generator.model import DMSModel
from dms_ray.generator.schedulers import SCHEDULER_KINDS
from dms_ray.generator.tiling import tiled_decode, tiled_encode
from dms_ray.views import ViewSpec


class SamplerInputError(ValueError):
    """Images or views the sampler cannot work on."""


def item_seed(sample_id: str, view_name: str, seed: int) -> int:
    """A stable 63-bit seed from ``(sample_id, view, seed)`` (sha256, not Python's ``hash``)."""
    digest = hashlib.sha256(f"{sample_id}\x1f{view_name}\x1f{int(seed)}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & 0x7FFF_FFFF_FFFF_FFFF


def as_uint8_image(image: Any, what: str) -> np.ndarray:
    """uint8 ``(H, W, 3)`` from a uint8 array or a ``[3, H, W]`` tensor/array (uint8 or [0, 1])."""
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    arr = np.asarray(image)
    if arr.ndim == 3 and arr.shape[0] == 3 and arr.shape[2] != 3:
        arr = arr.transpose(1, 2, 0)  # [3, H, W] -> (H, W, 3)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise SamplerInputError(f"{what}: expected an (H, W, 3) or [3, H, W] image, "
                                f"got shape {arr.shape}")
    if arr.dtype != np.uint8:
        if not np.issubdtype(arr.dtype, np.floating):
            raise SamplerInputError(f"{what}: expected uint8 or float in [0, 1], got {arr.dtype}")
        arr = (np.clip(arr, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return np.ascontiguousarray(arr)


def resize_uint8(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize to ``(H, W)``: bilinear when enlarging, area when shrinking."""
    h, w = hw
    if image.shape[:2] == (h, w):
        return image
    interp = cv2.INTER_AREA if h * w < image.shape[0] * image.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(image, (w, h), interpolation=interp)


def scaled_size(hw: tuple[int, int], rescale: float) -> tuple[int, int]:
    return max(1, int(round(hw[0] * rescale))), max(1, int(round(hw[1] * rescale)))


@dataclass(frozen=True)
class _Restore:
    """How an ``authors`` item goes back from the sampled image to the input's size."""

    crop_hw: tuple[int, int]  # the rescaled padded image (before any padding to the VAE factor)
    back_hw: tuple[int, int] | None  # the padded size to resize back to (None: X = 1)


@dataclass(frozen=True)
class _Item:
    sample: int  # index into the batch of samples
    view: ViewSpec
    # uint8 (h, w, 3) already rescaled by view.rescale (dms-ray: padded in _sample_chunk), or
    # float32 (h', w', 3) in [-1, 1] already padded and rescaled (authors)
    source: np.ndarray
    out_hw: tuple[int, int]  # the input resolution to return
    seed: int
    restore: _Restore | None = None  # authors' items only


def authors_source(src: np.ndarray, rescale: float, pad_hw: tuple[int, int], vae_factor: int
                   ) -> tuple[np.ndarray, _Restore]:
    """The authors' input (Magicboomliu/DMS, ``Simple_UNet_UpscaleX.__call__``): zero padding
    at the bottom / right to ``pad_hw`` (their ``_image_pad``), /255 then (x - 0.5) x 2 in
    float32, resized by X with bilinear ``align_corners=False`` (for X < 1, where they have no
    code, antialiased), then zeros to a multiple of the VAE factor if X left it off one.
    Returns float32 ``(h', w', 3)`` in [-1, 1] and how to undo it."""
    h, w = src.shape[:2]
    ph, pw = pad_hw
    padded = np.zeros((ph, pw, 3), np.uint8)
    padded[:h, :w] = src
    x = torch.from_numpy((padded.transpose(2, 0, 1) / 255.0).astype(np.float32))[None]
    x = (x - 0.5) * 2.0  # [1, 3, ph, pw]
    back = None
    if rescale != 1.0:
        x = F.interpolate(x, scale_factor=rescale, mode="bilinear", align_corners=False,
                          antialias=rescale < 1.0)
        back = (ph, pw)
    hs, ws = int(x.shape[-2]), int(x.shape[-1])
    fh, fw = -hs % vae_factor, -ws % vae_factor
    if fh or fw:
        x = F.pad(x, (0, fw, 0, fh))  # zeros, as the padding before
    return x[0].permute(1, 2, 0).numpy(), _Restore((hs, ws), back)


def authors_uint8(img: np.ndarray, restore: _Restore, out_hw: tuple[int, int]) -> np.ndarray:
    """float (h', w', 3) in [-1, 1] -> uint8 (H, W, 3) the authors' way: crop the VAE-factor
    padding, clip to [-1, 1], (x + 1) / 2, ``cv2.resize`` (linear) back to the padded size when
    rescaled, crop to the input, clip to [0, 1], x 255, truncate (``astype(np.uint8)``)."""
    hs, ws = restore.crop_hw
    x = ((np.clip(img[:hs, :ws], -1.0, 1.0) + 1.0) / 2.0).astype(np.float32)
    if restore.back_hw is not None:
        x = cv2.resize(x, (restore.back_hw[1], restore.back_hw[0]))  # INTER_LINEAR
    return conv.floor_uint8(x[: out_hw[0], : out_hw[1]])


@dataclass(frozen=True)
class StereoInput:
    """One stereo pair to generate views for. Images uint8 ``(H, W, 3)`` RGB."""

    left: np.ndarray
    right: np.ndarray
    sample_id: str = ""


class DMSGenerator:
    """Generate views from stereo pairs with a :class:`DMSModel` (loaded once, reused).

    ``options`` (:class:`~dms_ray.generator.fast.SamplerOptions`) selects the fast path: a
    reduced ``precision`` or ``channels_last`` casts the model's UNet and VAE **in place** (the
    generator owns the model from then on); the latents and the scheduler step stay fp32. The
    default options are the reference path (fp32, no compile, untiled VAE).
    """

    def __init__(self, model: DMSModel, max_batch: int = 16,
                 dtype: torch.dtype | None = None,
                 options: SamplerOptions | None = None,
                 conventions: conv.Conventions | str | None = None,
                 pad_to: Sequence[int] | None = None) -> None:
        if max_batch < 1:
            raise ValueError("max_batch must be >= 1")
        self.model = model
        if conventions is not None:  # the prompts follow them too: set on the model
            model.conventions = conventions
        self.pad_to = conv.check_pad_to(pad_to)
        self.max_batch = max_batch
        self.options = opts = options or SamplerOptions()
        if opts.reduced_precision:
            if dtype is not None and dtype != torch_dtype(opts.precision):
                raise ValueError(f"dtype {dtype} contradicts precision {opts.precision!r}")
            self.dtype = torch_dtype(opts.precision)  # UNet / VAE weights and activations
            self.state_dtype = torch.float32  # latents between scheduler steps
        else:
            self.dtype = dtype or model.dtype
            self.state_dtype = self.dtype
        if opts.reduced_precision or opts.channels_last:
            prepare_module(model.unet, opts)
            prepare_module(model.vae, opts)
        self._compiled = compiled(model.unet, opts) if opts.compile else None

    @property
    def conventions(self) -> conv.Conventions:
        """The model's conventions (:mod:`dms_ray.generator.conventions`)."""
        return self.model.conventions

    @property
    def unet(self) -> torch.nn.Module:
        """The UNet the sampler calls: ``torch.compile(model.unet)`` with ``compile``, else the
        model's UNet as it is now."""
        return self._compiled if self._compiled is not None else self.model.unet

    # ------------------------------------------------------------------------------------

    def generate(self, left: Any, right: Any, views: Sequence[ViewSpec], steps: int = 20,
                 seed: int = 0, scheduler: str = "ddim", sample_id: str = "",
                 unet: torch.nn.Module | None = None) -> dict[str, np.ndarray]:
        """Views of one pair: ``{view name: uint8 (H, W, 3)}`` at the input resolution."""
        return self.generate_batch([StereoInput(left, right, sample_id)], views, steps, seed,
                                   scheduler, unet)[0]

    @torch.no_grad()
    def generate_batch(self, samples: Sequence[StereoInput | Mapping[str, Any]],
                       views: Sequence[ViewSpec], steps: int = 20, seed: int = 0,
                       scheduler: str = "ddim", unet: torch.nn.Module | None = None
                       ) -> list[dict[str, np.ndarray]]:
        """Views of many pairs, all items of one shape batched together across samples.

        ``samples``: :class:`StereoInput` or mappings with ``left``, ``right`` and optionally
        ``sample_id``. ``unet`` overrides the model's UNet (e.g. EMA weights in validation).
        """
        # 1. check inputs
        if scheduler not in SCHEDULER_KINDS:
            raise SamplerInputError(f"scheduler {scheduler!r}: use one of {SCHEDULER_KINDS}")
        if steps < 1:
            raise SamplerInputError(f"steps must be >= 1, got {steps}")
        views = list(views)
        if not views:
            raise SamplerInputError("no views requested")
        pairs = [_as_input(s, i) for i, s in enumerate(samples)]

        # 2. real views are copies; generated views become work items (source resized by X)
        results: list[dict[str, np.ndarray]] = [{} for _ in pairs]
        items: list[_Item] = []
        authors = self.conventions.rescale == "pad_then_bilinear"
        m, f = self.model.latent_multiple, self.model.vae_factor
        for i, p in enumerate(pairs):
            hw = p.left.shape[:2]
            pad_hw = conv.padded_size(hw, self.pad_to, m, f) if authors else None
            for v in views:
                src = p.left if v.source == "left" else p.right
                if not v.is_generated:
                    results[i][v.name] = src.copy()
                    continue
                s_id = item_seed(p.sample_id, v.name, seed)
                if pad_hw is not None:
                    src_x, restore = authors_source(src, v.rescale, pad_hw, f)
                    items.append(_Item(i, v, src_x, hw, s_id, restore))
                else:
                    src_x = resize_uint8(src, scaled_size(hw, v.rescale))
                    items.append(_Item(i, v, src_x, hw, s_id))

        # 3. group by shape (and by prompt length: unpadded prompts may differ, conventions.py),
        # so views of one shape share UNet batches across samples
        groups: dict[tuple[int, ...], list[_Item]] = {}
        lengths = {p: len(self.model.prompt_ids(p)) for p in {it.view.prompt for it in items}}
        for it in items:
            groups.setdefault((*it.source.shape[:2], lengths[it.view.prompt]), []).append(it)

        # 4. denoise each chunk, then crop, resize back and convert to uint8
        net = unet if unet is not None else self.unet
        for group in groups.values():
            for k in range(0, len(group), self.max_batch):
                chunk = group[k:k + self.max_batch]
                images = self._sample_chunk(chunk, steps, scheduler, net)  # float32 [-1, 1]
                for it, img in zip(chunk, images, strict=True):
                    results[it.sample][it.view.name] = (
                        _to_uint8(img, it.out_hw) if it.restore is None
                        else authors_uint8(img, it.restore, it.out_hw))
        return results

    # ------------------------------------------------------------------------------------

    def _sample_chunk(self, chunk: Sequence[_Item], steps: int, kind: str,
                      unet: torch.nn.Module) -> list[np.ndarray]:
        model = self.model
        device = model.device
        m = model.latent_multiple
        # 4a. encode the (padded) sources
        src = torch.from_numpy(np.stack([it.source for it in chunk], 0))  # [N, h, w, 3]
        if src.dtype == torch.uint8:  # dms-ray: edge-replicate to the latent multiple here
            src = src.permute(0, 3, 1, 2).float().div(127.5).sub(1.0)  # [N, 3, h, w]
            src, pad = pad_to_multiple(src, m)  # [N, 3, H', W'], replicated bottom / right
            h, w = pad.height, pad.width
        else:  # authors: already padded and in [-1, 1] (authors_source); cropped afterwards
            src = src.permute(0, 3, 1, 2).contiguous()
            h, w = src.shape[-2:]
        compute = self._compute_dtype(unet)
        z_ref = self.encode(src.to(device)).to(compute)  # [N, C, H'/f, W'/f]
        emb, mask = model.prompt_condition([it.view.prompt for it in chunk])  # [N, L, D]
        emb = emb.to(compute)
        cond: dict[str, Any] = {"encoder_hidden_states": emb}
        if mask is not None:  # unpadded prompts of different lengths (conventions.py)
            cond["encoder_attention_mask"] = mask.to(device)

        # 4b. per-item generators -> initial noise independent of the batch
        gens = [torch.Generator("cpu").manual_seed(it.seed) for it in chunk]
        shape = tuple(z_ref.shape[1:])
        latents = torch.stack([torch.randn(shape, generator=g) for g in gens], 0)
        sched = model.make_scheduler(kind)  # trailing spacing but for DDPM (schedulers.py)
        sched.set_timesteps(steps)
        latents = (latents * sched.init_noise_sigma).to(device, self.state_dtype)  # [N, C, h', w']
        channels_last = self.options.channels_last

        # 4c. denoise
        was_training = unet.training
        unet.eval()
        for t in sched.timesteps:
            x_t = sched.scale_model_input(latents, t).to(compute)
            x_in = torch.cat([z_ref, x_t], 1)  # [N, 2C, h', w']
            if channels_last:
                x_in = x_in.contiguous(memory_format=torch.channels_last)
            t_batch = torch.full((len(chunk),), int(t), device=device, dtype=torch.long)
            pred = unet(x_in, t_batch, **cond).sample
            step_kwargs: dict[str, Any] = {}
            if kind == "ddpm":
                step_kwargs["generator"] = gens  # randn_tensor takes one generator per item
            latents = sched.step(pred.float(), t, latents.float(), **step_kwargs).prev_sample
            latents = latents.to(self.state_dtype)  # the UNet's output is back in fp32 above
        unet.train(was_training)

        # 4d. decode and crop the padding away exactly (authors: after, in authors_uint8)
        out = self.decode(latents.float())[:, :, :h, :w].float().clamp(-1, 1)  # [N, 3, h, w]
        return [x.permute(1, 2, 0).cpu().numpy() for x in out]

    # -- the VAE and UNet call paths (whole images, or tiles with the options' vae_tile) ----

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Images ``[N, 3, H, W]`` in [-1, 1] -> scaled latents (tiled when ``vae_tile``)."""
        o = self.options
        if not o.vae_tile:
            return self.model.encode(images)
        return tiled_encode(self.model.encode, images, o.vae_tile, o.vae_tile_overlap,
                            self.model.vae_factor)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Scaled latents -> images in [-1, 1], not clamped (tiled when ``vae_tile``)."""
        o = self.options
        if not o.vae_tile:
            return self.model.decode(latents)
        return tiled_decode(self.model.decode, latents, o.vae_tile, o.vae_tile_overlap,
                            self.model.vae_factor)

    def _compute_dtype(self, unet: torch.nn.Module) -> torch.dtype:
        """The UNet's input dtype: the generator's, or on the reduced-precision path that of
        the UNet given (an override such as EMA weights runs in its own dtype)."""
        if not self.options.reduced_precision:
            return self.dtype
        return next(unet.parameters()).dtype


def _as_input(s: StereoInput | Mapping[str, Any], i: int) -> StereoInput:
    if isinstance(s, StereoInput):
        left, right, sid = s.left, s.right, s.sample_id
    elif isinstance(s, Mapping):
        left, right, sid = s["left"], s["right"], str(s.get("sample_id", ""))
    else:
        raise SamplerInputError(f"sample {i}: expected StereoInput or a mapping, got "
                                f"{type(s).__name__}")
    name = sid or f"#{i}"
    left = as_uint8_image(left, f"sample {name} left")
    right = as_uint8_image(right, f"sample {name} right")
    if left.shape != right.shape:
        raise SamplerInputError(f"sample {name}: left {left.shape[:2]} and right "
                                f"{right.shape[:2]} differ in size")
    return StereoInput(left, right, sid)


def _to_uint8(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """float (h, w, 3) in [-1, 1] -> uint8 (H, W, 3), resized back to ``hw``."""
    x = ((img + 1.0) * 127.5).astype(np.float32)
    if x.shape[:2] != tuple(hw):
        interp = cv2.INTER_AREA if x.shape[0] * x.shape[1] > hw[0] * hw[1] else cv2.INTER_LINEAR
        x = cv2.resize(x, (hw[1], hw[0]), interpolation=interp)
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def load_generator(model: str = "tiny", device: str | None = None, max_batch: int = 16,
                   options: SamplerOptions | None = None, unet: str | None = None,
                   conventions: str = "auto", pad_to: Sequence[int] | None = None
                   ) -> DMSGenerator:
    """A :class:`DMSGenerator` over a loaded model: ``"tiny"`` (bundled), a DMS folder, or a
    Stable Diffusion folder with a DMS ``unet`` folder (the authors' released weights);
    ``conventions`` ``auto`` = the model's (module docstring); ``pad_to`` the authors' fixed
    padded size ([384, 1248] for KITTI); ``device`` ``None`` = CUDA when there is one, else CPU."""
    from dms_ray.generator.model import load

    m = load(model, unet=unet, conventions=conventions)
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if dev != "cpu":
        m.to(dev)
    return DMSGenerator(m, max_batch=max_batch, options=options, pad_to=pad_to)


def generate_views(generator: DMSGenerator, pairs: Sequence[tuple[Any, Any]],
                   views: Sequence[str | ViewSpec] = ("ll", "rr", "c"), steps: int = 28,
                   scheduler: str = "unipc", seed: int = 0,
                   sample_ids: Sequence[str] | None = None) -> list[dict[str, np.ndarray]]:
    """Views of in-memory stereo pairs: ``[{view name: uint8 (H, W, 3)}]``, one dict per pair.

    ``pairs``: ``(left, right)`` uint8 ``(H, W, 3)`` arrays (or ``[3, H, W]`` tensors in
    [0, 1]); ``views``: names, positions or recipes (``"ll"``, ``"p0.75"``, ``"l+x2"``) or
    :class:`ViewSpec` s. Each (sample id, view, seed) draws its own noise (module docstring), so
    the default ids (``#0``, ``#1``, …) make a pair's views depend on its place in the list.
    """
    from dms_ray.views import parse_views

    specs = [v if isinstance(v, ViewSpec) else parse_views([v])[0] for v in views]
    ids = list(sample_ids) if sample_ids is not None else [f"#{i}" for i in range(len(pairs))]
    if len(ids) != len(pairs):
        raise SamplerInputError(f"{len(ids)} sample ids for {len(pairs)} pairs")
    inputs = [{"left": left, "right": right, "sample_id": sid} for (left, right), sid in zip(pairs, ids)]
    return generator.generate_batch(inputs, specs, steps=steps, seed=seed, scheduler=scheduler)
