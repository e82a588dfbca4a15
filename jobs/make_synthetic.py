"""Render seeded synthetic multi-baseline scenes (7 GT views + GT disparities) as stereo shards.

    python jobs/make_synthetic.py --output data/synthetic --num 2000 --height 64 --width 128 \
        --seed 0 --preview preview.png scene.haze_strength=0.5   # scene.*: SceneConfig fields
"""

from __future__ import annotations

import sys
import time

import cv2
from tqdm import tqdm

from dms_ray.cli import config_from_args, fail, job_parser
from dms_ray.data.synthetic import render_scene
from dms_ray.data.synthetic_set import FLAGS, SyntheticSetConfig, contact_sheet, write_synthetic_shards


def main(argv: list[str] | None = None) -> int:
    cfg = config_from_args(SyntheticSetConfig, job_parser(__doc__, FLAGS).parse_args(argv), FLAGS)
    s, t0 = cfg.scene, time.perf_counter()
    try:
        with tqdm(total=cfg.num, desc="scenes", unit="scene") as bar:
            writer = write_synthetic_shards(cfg.output, cfg.num, s.height, s.width, cfg.seed,
                                            cfg.rows_per_file, cfg.overwrite, cfg.val_fraction, s,
                                            on_sample=lambda _: bar.update(1))
    except ValueError as exc:  # ShardError / SceneConfigError: a user mistake, not a crash
        return fail("make_synthetic", exc)
    print(f"wrote {writer.num_rows} scenes ({s.height}x{s.width}, seed {cfg.seed}) "
          f"to {len(writer.files)} file(s) in {cfg.output} in {time.perf_counter() - t0:.1f} s")
    if cfg.preview:
        if not cv2.imwrite(cfg.preview, contact_sheet(render_scene(cfg.seed, s, 0))[:, :, ::-1]):
            return fail("make_synthetic", OSError(f"{cfg.preview}: could not write the preview image"))
        print(f"preview: {cfg.preview}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
