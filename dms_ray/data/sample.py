"""Small bundled datasets that need no download: the Middlebury motorcycle pair, synthetic scenes.

``skimage.data.stereo_motorcycle()`` ships the Middlebury 2014 "Motorcycle" pair (Scharstein et
al., GCPR 2014) at 500x741 inside the scikit-image wheel (``skimage/data/motorcycle_*.png`` and
``motorcycle_disp.npz``), so it loads offline. Its left disparity marks "no ground truth" with
``+inf`` (the docstring says NaN; both are handled) and pairs ``L(x)`` with ``R(x - d)``, the
the docs/DESIGN.md convention. scikit-image is a dev extra, imported only when the pair is asked for.
"""

from __future__ import annotations

import cv2
import numpy as np

from dms_ray.data.shards import StereoSample
from dms_ray.data.synthetic import SceneConfig, render_scene
from dms_ray.data.synthetic_set import split_for_index, to_stereo_sample

MOTORCYCLE_ID = "middlebury2014/motorcycle"
SAMPLE_DATASETS = ("default", "motorcycle", "synthetic")
# Held-out scenes of the default synthetic set (seed 0, val_fraction 0.1): indices 9, 19, ...
DEFAULT_SYNTHETIC_SEED = 0


class SampleDataError(ValueError):
    """An unknown bundled dataset or a bad option."""


def _load_skimage_motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    try:
        from skimage import data as skdata
    except ImportError as exc:  # dev extra
        raise ModuleNotFoundError(
            "the bundled Middlebury pair needs scikit-image: pip install 'dms-ray[dev]' "
            "(or pip install scikit-image)"
        ) from exc
    left, right, disp = skdata.stereo_motorcycle()
    return left, right, disp


def resize_disparity(disp_px: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """Area-resize a disparity map with NaN holes and rescale its values to the new width.

    disp_px: float32 (H, W), NaN = no GT. Returns float32 (h, w): the mean of the valid source
    pixels under each output pixel times ``w / W``; NaN where under half of them are valid.
    """
    h_src, w_src = disp_px.shape
    w, h = size_wh
    valid = np.isfinite(disp_px)
    filled = np.where(valid, disp_px, 0.0).astype(np.float32)
    num = cv2.resize(filled, (w, h), interpolation=cv2.INTER_AREA)
    den = cv2.resize(valid.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    out = np.full((h, w), np.nan, np.float32)
    ok = den >= 0.5
    out[ok] = num[ok] / den[ok] * (w / w_src)
    return out


def middlebury_motorcycle(scale: float = 1.0, split: str = "test") -> StereoSample:
    """The Middlebury 2014 Motorcycle pair (500x741 at ``scale=1``) with left GT disparity.

    scale: resize factor in (0, 1] (e.g. 0.5 = half resolution): images with INTER_AREA,
    disparity NaN-aware and multiplied by the width ratio. ``disp_right`` is None (not shipped).
    """
    if not 0.0 < scale <= 1.0:
        raise SampleDataError(f"middlebury_motorcycle: scale {scale} must be in (0, 1]")
    left, right, disp = _load_skimage_motorcycle()
    disp = np.asarray(disp, np.float32).copy()
    disp[~np.isfinite(disp)] = np.nan  # +inf (and NaN) = no ground truth
    if scale != 1.0:
        h, w = disp.shape
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        left = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
        right = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
        disp = resize_disparity(disp, size)
    return StereoSample(
        sample_id=MOTORCYCLE_ID if scale == 1.0 else f"{MOTORCYCLE_ID}@{scale:g}",
        left=np.ascontiguousarray(left, np.uint8),
        right=np.ascontiguousarray(right, np.uint8),
        disp_left=disp,
        dataset="middlebury2014",
        split=split,
    )


def held_out_synthetic(num: int = 4, height: int = 64, width: int = 128,
                       seed: int = DEFAULT_SYNTHETIC_SEED,
                       val_fraction: float = 0.1) -> list[StereoSample]:
    """The first ``num`` "val" scenes of the synthetic set ``write_synthetic_shards`` makes with
    the same seed and val_fraction, so a model trained on its "train" rows never saw them."""
    cfg = SceneConfig(height=height, width=width)
    out: list[StereoSample] = []
    index = 0
    while len(out) < num:
        if split_for_index(index, val_fraction) == "val":
            out.append(to_stereo_sample(render_scene(seed, cfg, index=index), split="val"))
        index += 1
        if index > 1000 * max(num, 1):
            raise SampleDataError(f"val_fraction {val_fraction} yields no held-out scenes")
    return out


def sample_dataset(name: str, scale: float | None = None) -> list[StereoSample]:
    """A few StereoSamples for the README's default run.

    ``motorcycle`` (alias ``middlebury``): the Middlebury pair at ``scale`` (default 0.5).
    ``synthetic``: four held-out synthetic scenes at 64x128 (``scale`` multiplies the size).
    ``default``: both (the README's main job).
    """
    key = name.strip().lower()
    if key == "default":
        return sample_dataset("synthetic", scale) + sample_dataset("motorcycle", None)
    if key in ("motorcycle", "middlebury"):
        return [middlebury_motorcycle(0.5 if scale is None else scale)]
    if key == "synthetic":
        f = 1.0 if scale is None else float(scale)
        if f <= 0:
            raise SampleDataError(f"sample_dataset: scale {scale} must be > 0")
        return held_out_synthetic(4, max(8, round(64 * f)), max(8, round(128 * f)))
    raise SampleDataError(f"unknown sample dataset {name!r}: choose from {SAMPLE_DATASETS}")
