"""Training data of the bundled tiny model: synthetic multi-baseline scenes + Middlebury crops.

- ``synthetic/``: ``write_synthetic_shards(seed=0, val_fraction=0.1)`` at 64x128, so the
  held-out scenes of ``dms_ray.data.sample.held_out_synthetic`` (same seed and fraction) are the
  "val" rows and never trained on.
- ``middlebury/``: crops of the bundled Middlebury 2014 Motorcycle pair at a few scales. Train
  crops come from the left ``1 - holdout_frac`` of the frame, "val" crops from the right
  ``holdout_frac`` (the same columns in both views; the right view's crop near the boundary shows
  a few pixels of the held-out columns, a disparity's worth).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dms_ray.data.shards import StereoSample, write_stereo_shards
from dms_ray.data.synthetic_set import write_synthetic_shards


def middlebury_crops(num_train: int = 256, crop_hw: tuple[int, int] = (64, 128),
                     scales: tuple[float, ...] = (0.25, 0.3, 0.35), holdout_frac: float = 0.3,
                     val_scale: float = 0.3, seed: int = 0) -> list[StereoSample]:
    """Random train crops (left part of the frame) + fixed val crops (right part)."""
    from dms_ray.data.sample import middlebury_motorcycle

    rng = np.random.default_rng(seed)
    ch, cw = crop_hw
    out: list[StereoSample] = []
    frames = {s: middlebury_motorcycle(s) for s in (*scales, val_scale)}
    for i in range(num_train):
        s = scales[i % len(scales)]
        f = frames[s]
        h, w = f.left.shape[:2]
        x_max = int(w * (1 - holdout_frac)) - cw
        if x_max < 0 or h < ch:
            raise ValueError(f"Middlebury at scale {s} ({h}x{w}) is too small for {crop_hw}")
        y = int(rng.integers(0, h - ch + 1))
        x = int(rng.integers(0, x_max + 1))
        out.append(StereoSample(f"middlebury/train/{i:05d}", f.left[y:y + ch, x:x + cw].copy(),
                                f.right[y:y + ch, x:x + cw].copy(), dataset="middlebury2014",
                                split="train"))
    f = frames[val_scale]
    h, w = f.left.shape[:2]
    x0 = int(np.ceil(w * (1 - holdout_frac)))
    vw = (w - x0) // 16 * 16  # a width the tiny model takes without padding
    for j, y in enumerate(range(0, h - ch + 1, ch)):
        out.append(StereoSample(f"middlebury/val/{j:02d}", f.left[y:y + ch, x0:x0 + vw].copy(),
                                f.right[y:y + ch, x0:x0 + vw].copy(), dataset="middlebury2014",
                                split="val"))
    return out


def write_tiny_training_data(output: str | Path, num_synthetic: int = 6000, seed: int = 0,
                             num_middlebury: int = 512, overwrite: bool = False) -> list[Path]:
    """Write ``OUTPUT/synthetic`` and ``OUTPUT/middlebury`` stereo shards; returns both paths."""
    output = Path(output)
    syn = output / "synthetic"
    mid = output / "middlebury"
    write_synthetic_shards(syn, num_synthetic, 64, 128, seed=seed, rows_per_file=256,
                           overwrite=overwrite, val_fraction=0.1)
    write_stereo_shards(middlebury_crops(num_middlebury, seed=seed), mid, rows_per_file=256,
                        overwrite=overwrite)
    return [syn, mid]


def tiny_training_shards(folder: str | Path) -> str:
    """The ``data.shards=[…]`` override for the tiny model's training set in ``folder``, written
    there first when it is missing."""
    root = Path(folder)
    if not (root / "synthetic").is_dir():
        write_tiny_training_data(root)
    return f"data.shards=[{root / 'synthetic'}, {root / 'middlebury'}]"
