"""View generation for the reproduction: chunked generator tasks for the process pool (the
worker :func:`generate_chunk`), merging their results, and writing them as view shards."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dms_ray.data.shards import StereoSample
from dms_ray.reproduce.config import ReproduceConfig


def generate_chunk(task: dict[str, Any]) -> list[dict[str, np.ndarray]]:
    """Worker: load the generator and make ``task["views"]`` for ``task["pairs"]``
    (``(sample_id, left, right)``); per-item seeds make the result independent of chunking."""
    from dms_ray.generator.model import load
    from dms_ray.generator.sampler import DMSGenerator, StereoInput
    from dms_ray.views import STANDARD

    gen = DMSGenerator(load(task["model"]), max_batch=task["batch"])
    inputs = [StereoInput(left, right, sid) for sid, left, right in task["pairs"]]
    return gen.generate_batch(inputs, [STANDARD[v] for v in task["views"]], steps=task["steps"],
                              seed=task["seed"], scheduler=task["scheduler"])


def generation_tasks(cfg: ReproduceConfig, samples: Sequence[StereoSample],
                     views: Sequence[str]) -> list[dict[str, Any]]:
    """One task per worker (the model loads once per task)."""
    n = max(1, min(cfg.workers, len(samples)))
    chunks = [list(samples[i::n]) for i in range(n)]
    return [{"model": cfg.model, "batch": cfg.gen_batch, "views": list(views),
             "steps": cfg.gen_steps, "seed": cfg.gen_seed, "scheduler": cfg.gen_scheduler,
             "pairs": [(s.sample_id, s.left, s.right) for s in chunk]} for chunk in chunks]


def merge_chunks(tasks: Sequence[dict[str, Any]], outs: Sequence[list[dict[str, np.ndarray]]]
                 ) -> dict[str, dict[str, np.ndarray]]:
    """sample_id -> {view: image} from the chunked results."""
    merged: dict[str, dict[str, np.ndarray]] = {}
    for task, out in zip(tasks, outs, strict=True):
        for (sid, _, _), views in zip(task["pairs"], out, strict=True):
            merged[sid] = views
    return merged


def write_view_shards(folder: Path, generated: dict[str, dict[str, np.ndarray]],
                      cfg: ReproduceConfig) -> Path:
    """Generated views as view shards (the generated-view schema) that stage 2 reads like any other."""
    from dms_ray.data.codec import encode_png
    from dms_ray.data.shards import view_row
    from dms_ray.generate.outputs import write_part
    from dms_ray.generate.plan import generator_id, params_key
    from dms_ray.views import STANDARD

    gid = generator_id(cfg.model)
    rows = []
    for sid, views in generated.items():
        for name, img in views.items():
            spec = STANDARD[name]
            key = params_key(gid, spec, cfg.gen_steps, cfg.gen_scheduler, cfg.gen_seed)
            rows.append(view_row(sid, name, spec.position, encode_png(img), img.shape[0], img.shape[1],
                                 gid, cfg.gen_steps, cfg.gen_scheduler, cfg.gen_seed, key))
    write_part(folder, rows)
    return folder
