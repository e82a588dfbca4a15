"""Inference conventions: how prompts are tokenised and images prepared and returned.

Two named sets (docs/DESIGN.md, "Generator conventions"):

- ``authors`` — what the DMS authors' published inference does (Magicboomliu/DMS, commit
  3aa40e8, ``pipeline/*/inference/Simple_UNet*.py``), so their released UNets reproduce their
  views: prompts tokenised without padding (``"to right"`` is BOS, ``to``, ``right``, EOS with
  the CLIP tokenizer), the image zero-padded at the bottom and right to a fixed size per dataset
  (KITTI 384x1248, SceneFlow 576x960, Sintel 440x1024; otherwise the next multiple of the
  model's latent multiple), rescale X applied to the padded float image (bilinear,
  ``align_corners=False``) and undone with OpenCV's linear resize back to the padded size before
  the crop, and floats floored to uint8 (clip to [0, 1], x 255, truncate).
- ``dms-ray`` — what dms-ray did before it followed the authors, kept for the models trained
  with it (the bundled tiny model): prompts padded to the tokenizer's maximum length with its pad
  token, the (uint8) source resized by X first (linear up, area down), then edge-replicated to
  the latent multiple; cropped, resized back (area / linear), rounded to uint8.

Which set a model gets (:func:`resolve`): the one asked for; with ``auto``, the one the model
records in ``dms.json`` (``conventions``: what it was trained with); a dms-ray checkpoint of
format version 1 records none and was trained with ``dms-ray``'s; anything else (a Stable
Diffusion folder with a released UNet) gets ``authors``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

AUTHORS = "authors"
DMS_RAY = "dms-ray"
AUTO = "auto"
ConventionsName = Literal["auto", "authors", "dms-ray"]


@dataclass(frozen=True)
class Conventions:
    """One named set of conventions (see the module docstring)."""

    name: str
    prompt_padding: Literal["none", "max_length"]  # tokenizer padding of the direction prompt
    pad_mode: Literal["zeros", "replicate"]  # how the image is padded (bottom / right)
    rescale: Literal["pad_then_bilinear", "resize_then_pad"]  # order of rescale X and padding
    quantise: Literal["floor", "round"]  # float -> uint8

    def describe(self, pad_to: Sequence[int] | None = None) -> dict[str, Any]:
        """What ``summary.json`` / ``manifest.json`` record about the run's conventions."""
        record: dict[str, Any] = {"name": self.name, "prompt_padding": self.prompt_padding,
                                  "pad_mode": self.pad_mode, "rescale": self.rescale,
                                  "quantise": self.quantise}
        if self.name == AUTHORS:
            record["pad_to"] = list(pad_to) if pad_to else "next multiple of the latent multiple"
        return record


PRESETS: dict[str, Conventions] = {
    AUTHORS: Conventions(AUTHORS, "none", "zeros", "pad_then_bilinear", "floor"),
    DMS_RAY: Conventions(DMS_RAY, "max_length", "replicate", "resize_then_pad", "round"),
}
NAMES = (AUTO, *PRESETS)


def check_name(name: str, what: str = "conventions") -> str:
    if name not in NAMES:
        raise ValueError(f"{what} {name!r}: use one of {', '.join(NAMES)}")
    return name


def recorded(dms_json: Mapping[str, Any] | None) -> str | None:
    """The conventions a model folder's ``dms.json`` says it was trained with (None: none)."""
    if not dms_json:
        return None
    name = dms_json.get("conventions")
    if name:
        if name not in PRESETS:
            raise ValueError(f"dms.json records unknown conventions {name!r} "
                             f"(known: {', '.join(PRESETS)})")
        return str(name)
    if dms_json.get("format") == "dms-ray-generator":
        return DMS_RAY  # written before conventions were recorded: trained with padded prompts
    return None


def resolve(requested: str, recorded_name: str | None) -> Conventions:
    """``requested`` (auto / authors / dms-ray) against what the model records."""
    check_name(requested)
    if requested != AUTO:
        return PRESETS[requested]
    return PRESETS[recorded_name or AUTHORS]


# -- tokenisation ---------------------------------------------------------------------------


def prompt_ids(tokenizer: Any, text: str, conv: Conventions) -> list[int]:
    """Token ids of one prompt. ``authors``: ``padding="do_not_pad"`` (as in their
    ``__encode_contents_text``), truncated at the tokenizer's maximum length."""
    if conv.prompt_padding == "none":
        out = tokenizer([text], padding="do_not_pad", max_length=tokenizer.model_max_length,
                        truncation=True)
    else:
        out = tokenizer([text], padding="max_length", max_length=tokenizer.model_max_length,
                        truncation=True)
    return [int(i) for i in out["input_ids"][0]]


# -- padding sizes --------------------------------------------------------------------------


def next_multiple(n: int, multiple: int) -> int:
    return int(math.ceil(n / multiple) * multiple)


def padded_size(hw: tuple[int, int], pad_to: Sequence[int] | None, multiple: int,
                vae_factor: int) -> tuple[int, int]:
    """The size an ``hw`` image is zero-padded to under ``authors``: ``pad_to`` when given
    (it must hold the image and be a multiple of the VAE factor), else the next multiple of
    ``multiple`` (the model's latent multiple: 64 for Stable Diffusion 2)."""
    h, w = hw
    if not pad_to:
        return next_multiple(h, multiple), next_multiple(w, multiple)
    ph, pw = int(pad_to[0]), int(pad_to[1])
    if ph < h or pw < w:
        raise ValueError(f"image {h}x{w} is larger than pad_to {ph}x{pw}")
    if ph % vae_factor or pw % vae_factor:
        raise ValueError(f"pad_to {ph}x{pw} is not a multiple of the VAE factor {vae_factor}")
    return ph, pw


def check_pad_to(pad_to: Sequence[int] | None) -> tuple[int, int] | None:
    if pad_to is None or len(pad_to) == 0:
        return None
    if len(pad_to) != 2 or any(int(v) < 1 for v in pad_to):
        raise ValueError(f"pad_to must be [H, W] (positive) or empty, got {list(pad_to)}")
    return int(pad_to[0]), int(pad_to[1])


# -- float -> uint8 -------------------------------------------------------------------------


def floor_uint8(unit: np.ndarray) -> np.ndarray:
    """Images in [0, 1] (float) -> uint8 the authors' way: clip, x 255, truncate."""
    return (np.clip(unit, 0.0, 1.0) * 255).astype(np.uint8)


def round_uint8(unit: np.ndarray) -> np.ndarray:
    """Images in [0, 1] (float) -> uint8 rounded half up (dms-ray's)."""
    return np.clip(unit * 255.0 + 0.5, 0, 255).astype(np.uint8)
