"""Seconds per training step of the generator (default: the tiny preset) on this machine.

    python benchmarks/generator_step_time.py [--threads 1 2] [--steps 5] [KEY=VALUE ...]

One step = one optimiser step over train.batch_size pairs, both directions (2 x batch UNet
samples), synthetic inputs (no data loading).
"""

from __future__ import annotations

import argparse

from dms_ray.config import load_config
from dms_ray.generator.config import GeneratorJobConfig
from dms_ray.generator.loop import seconds_per_step


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="conf/generator/tiny.yaml")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("overrides", nargs="*")
    a = p.parse_args()
    for n in a.threads:
        cfg = load_config(GeneratorJobConfig, a.config, [*a.overrides, f"train.num_threads={n}"])
        s = seconds_per_step(cfg, a.steps)
        print(f"{cfg.model.pretrained} batch {cfg.train.batch_size} crop {cfg.data.crop} "
              f"threads {n}: {s:.3f} s/step")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
