"""Views/s of the DMS sampler alone and through the Ray Data pipeline, measured in one run.

    .venv/bin/python benchmarks/generate_throughput.py [--model tiny] [--samples 8] [--steps 20]

Both paths generate the same views of the same held-out synthetic scenes with the same model;
the ratio pipeline/sampler shows what the Ray wiring (decode tasks, actor, Parquet writes)
costs or gains on this machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from dms_ray.config import load_config
from dms_ray.data.sample import held_out_synthetic
from dms_ray.data.shards import SYNTHETIC_VIEW_COLUMNS, write_stereo_shards
from dms_ray.distributed.generate import run_generate
from dms_ray.generator.plan import GenerateConfig
from dms_ray.generator.model import load
from dms_ray.generator.sampler import DMSGenerator, StereoInput
from dms_ray.views import parse_views


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="tiny")
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--views", default="ll,rr,c")
    p.add_argument("--batch-size", type=int, default=4)
    args = p.parse_args()
    torch.set_num_threads(2)
    samples = held_out_synthetic(args.samples)
    views = parse_views(args.views)

    gen = DMSGenerator(load(args.model))
    t0 = time.perf_counter()
    for i in range(0, len(samples), args.batch_size):
        chunk = samples[i:i + args.batch_size]
        gen.generate_batch([StereoInput(s.left, s.right, s.sample_id) for s in chunk], views,
                           steps=args.steps)
    sampler_s = time.perf_counter() - t0
    n_views = len(samples) * len(views)

    with tempfile.TemporaryDirectory() as tmp:
        write_stereo_shards(samples, Path(tmp) / "in", extra_views=SYNTHETIC_VIEW_COLUMNS)
        cfg = load_config(GenerateConfig, None, [
            f"input={tmp}/in", f"output={tmp}/out", f"model={args.model}", f"views=[{args.views}]",
            f"steps={args.steps}", f"batch_size={args.batch_size}", "pictures=0", "tracking.enabled=false"])
        run_generate(cfg, progress=False)  # warm-up: starts Ray, loads the actor
        cfg = load_config(GenerateConfig, None, [
            f"input={tmp}/in", f"output={tmp}/out2", f"model={args.model}", f"views=[{args.views}]",
            f"steps={args.steps}", f"batch_size={args.batch_size}", "pictures=0", "tracking.enabled=false"])
        summary = run_generate(cfg, progress=False)
    pipeline_s = summary.seconds
    print(f"| path | views | seconds | views/s |\n|---|---|---|---|\n"
          f"| sampler alone | {n_views} | {sampler_s:.1f} | {n_views / sampler_s:.2f} |\n"
          f"| Ray Data pipeline | {summary.views} | {pipeline_s:.1f} | {summary.views_per_s:.2f} |\n"
          f"\npipeline / sampler throughput ratio: {summary.views_per_s / (n_views / sampler_s):.2f} "
          f"({args.samples} samples, {args.steps} steps, views {args.views}, torch threads 2)")


if __name__ == "__main__":
    main()
