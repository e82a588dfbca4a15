"""The synthetic set: scenes as stereo shard rows, the train/val split, shards, a contact sheet.

Scene ``(seed, i)`` of :mod:`dms_ray.data.synthetic` becomes row ``i`` (left/right plus the
extra rendered views as columns); ``FLAGS`` and :class:`SyntheticSetConfig` are the settings of
``jobs/make_synthetic.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dms_ray.cli import OUTPUT, Flag
from dms_ray.data.shards import (
    SYNTHETIC_VIEW_COLUMNS,
    ShardWriter,
    StereoSample,
    encode_sample,
    stereo_schema,
)
from dms_ray.data.synthetic import (
    DATASET_NAME,
    VIEW_POSITIONS,
    SceneConfig,
    SceneConfigError,
    SyntheticScene,
    render_scene,
)


def to_stereo_sample(scene: SyntheticScene, sample_id: str | None = None,
                     split: str = "train") -> StereoSample:
    """A shard row: left/right plus the extra GT views (``SYNTHETIC_VIEW_COLUMNS``)."""
    missing = [k for k in ("left", "right", *SYNTHETIC_VIEW_COLUMNS) if k not in scene.views]
    if missing:
        raise ValueError(f"scene {scene.sample_id}: views {missing} were not rendered")
    return StereoSample(
        sample_id=sample_id or scene.sample_id,
        left=scene.views["left"],
        right=scene.views["right"],
        disp_left=scene.disp_left,
        disp_right=scene.disp_right,
        dataset=DATASET_NAME,
        split=split,
        views={k: scene.views[k] for k in SYNTHETIC_VIEW_COLUMNS},
    )


def split_for_index(index: int, val_fraction: float) -> str:
    """"val" for an evenly spread, prefix-stable ``val_fraction`` of indices, else "train"."""
    if val_fraction <= 0:
        return "train"
    return "val" if math.floor((index + 1) * val_fraction) > math.floor(index * val_fraction) \
        else "train"


@dataclass(frozen=True)
class SyntheticSetConfig:
    """``jobs/make_synthetic.py`` settings: how many scenes, where, and how they are drawn."""

    output: str = ""
    num: int = 0
    seed: int = 0
    rows_per_file: int = 256
    val_fraction: float = 0.1
    overwrite: bool = False
    preview: str = ""  # write a contact sheet of scene 0 to this PNG
    scene: SceneConfig = field(default_factory=lambda: SceneConfig())


def write_synthetic_shards(
    output: str | Path,
    num: int,
    height: int = 64,
    width: int = 128,
    seed: int = 0,
    rows_per_file: int = 64,
    overwrite: bool = False,
    val_fraction: float = 0.1,
    cfg: SceneConfig | None = None,
    on_sample: Callable[[StereoSample], None] | None = None,
) -> ShardWriter:
    """Render ``num`` scenes ``(seed, 0..num-1)`` into stereo shards under ``output``.

    ``cfg`` (optional) supplies every other scene setting; its size is replaced by
    ``height``/``width``. Split is deterministic by index (``split_for_index``). Returns the
    closed writer (``.num_rows``, ``.files``). ``on_sample`` is called after each row (progress).
    """
    if num < 1:
        raise SceneConfigError(f"num must be >= 1, got {num}")
    if not 0.0 <= val_fraction < 1.0:
        raise SceneConfigError(f"val_fraction {val_fraction}: need [0, 1)")
    cfg = replace(cfg or SceneConfig(), height=height, width=width)
    writer = ShardWriter(output, stereo_schema(SYNTHETIC_VIEW_COLUMNS), rows_per_file, overwrite)
    for i in range(num):
        scene = render_scene(seed, cfg, index=i)
        sample = to_stereo_sample(scene, split=split_for_index(i, val_fraction))
        writer.write(encode_sample(sample))
        if on_sample is not None:
            on_sample(sample)
    writer.close()
    return writer


def contact_sheet(scene: SyntheticScene, names: Sequence[str] | None = None) -> np.ndarray:
    """The views stacked vertically with labels, then the left disparity as a colour map.

    uint8 (H', W, 3) RGB.
    """
    import cv2

    names = list(names or [n for n in VIEW_POSITIONS if n in scene.views])
    scale = max(1, 256 // scene.params.width)
    tiles = []
    for name in names:
        img = scene.views[name]
        tile = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        label = f"{name} s={VIEW_POSITIONS.get(name, float('nan')):.3g}"
        cv2.putText(tile, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3,
                    cv2.LINE_AA)
        cv2.putText(tile, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
        tiles.append(tile)
    d = scene.disp_left
    d8 = np.clip(d / max(float(d.max()), 1e-6) * 255.0, 0, 255).astype(np.uint8)
    cmap = cv2.applyColorMap(d8, cv2.COLORMAP_TURBO)[:, :, ::-1]
    cmap = cv2.resize(cmap, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    label = f"disp_left {float(d.min()):.1f}-{float(d.max()):.1f} px"
    cv2.putText(cmap, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                cv2.LINE_AA)
    tiles.append(np.ascontiguousarray(cmap))
    return np.concatenate(tiles, axis=0)


# Command-line flags of the job, each next to the config key it sets (dms_ray.cli).
FLAGS = (OUTPUT, Flag("num", "number of scenes"), Flag("scene.height", "image height (px)"),
         Flag("scene.width", "image width (px)"), Flag("seed", "scene seed"),
         Flag("rows_per_file", "rows per file"),
         Flag("val_fraction", "share of val rows"), Flag("overwrite", "replace existing shards", switch=True),
         Flag("preview", "write a contact sheet of scene 0 to this PNG"))
