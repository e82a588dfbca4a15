"""Ray Train wiring of the generator job: the same :func:`~dms_ray.generator.loop.train_loop`
on every worker of a Ray Train v2 ``TorchTrainer``.

- ``ScalingConfig(num_workers=scaling.workers, use_gpu)``, GPUs only when the cluster has them
  (:func:`dms_ray.distributed.cluster.use_gpus`); DDP through ``ray.train.torch.prepare_model``.
- A Ray Dataset over the shards, split across workers and read with
  ``get_dataset_shard("train")``; rank 0 validates on the unsplit ``"val"`` dataset.
- Checkpoints reported as Ray ``Checkpoint`` s under ``OUTPUT/ray/NAME`` (the last
  ``checkpoint.keep`` kept), written by rank 0 in ``OUTPUT/ray/NAME/.staging-<uuid>`` first
  (Ray Train copies it; the staging folder is then removed). Re-running the same command
  (same ``name`` and ``--output``) resumes from the latest checkpoint, or a newer one the local
  backend wrote, and continues ``global_step``.
- Object storage (``s3://…``, :mod:`dms_ray.data.storage`), as in stage 2
  (:mod:`dms_ray.distributed.train_depth`): shard folders on a store are read by Ray Data
  through the store's pyarrow filesystem (``read_parquet(filesystem=…)``); an ``output`` URI
  is Ray Train's storage (``RunConfig(storage_path, storage_filesystem)``,
  :func:`~dms_ray.distributed.train_storage.ray_storage`), rank 0 stages checkpoints in a
  local folder (:func:`dms_ray.train.staging.staging_root`: a store has no rename) and Ray
  uploads them one object per file; a re-run downloads the latest one to resume. Every node
  needs the S3 settings in its environment (workers list the bucket for the local backend's
  checkpoints).

Ray is imported inside the functions, so :func:`run` with ``backend: local`` never loads it.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.fs as pafs
import torch

from dms_ray.config import from_dict, to_dict
from dms_ray.data.codec import decode_png
from dms_ray.data.shards import StereoSample, decode_sample
from dms_ray.data.storage import Location
from dms_ray.distributed.cluster import ResourceError, worker_resources
from dms_ray.distributed.train_storage import checkpoint_location, ray_storage
from dms_ray.generator.batches import fill_indices
from dms_ray.generator.checkpoints import checkpoint_roots, latest_of, local_store
from dms_ray.generator.config import GeneratorJobConfig
from dms_ray.generator.data import TrainDataError, parquet_source, shard_files
from dms_ray.generator.loop import Pair, end_killed_run, prepare, run_local, train_loop
from dms_ray.train.staging import new_staging_folder, staging_root

log = logging.getLogger(__name__)


class RayContext:
    """The :class:`~dms_ray.generator.loop.GeneratorContext` inside a Ray Train v2 worker."""

    def __init__(self, cfg: GeneratorJobConfig) -> None:
        import ray.data
        import ray.train
        import ray.train.torch

        ray.data.DataContext.get_current().enable_progress_bars = False
        self.cfg = cfg
        ctx = ray.train.get_context()
        self.rank = ctx.get_world_rank()
        self.world_size = ctx.get_world_size()
        self.device = ray.train.torch.get_device()
        # OUTPUT/ray/NAME (the output's filesystem), or a local folder for a URI
        self.staging_root = staging_root(checkpoint_roots(cfg)[1])
        self._told_small = False

    def prepare_model(self, unet: torch.nn.Module) -> torch.nn.Module:
        import ray.train.torch

        return ray.train.torch.prepare_model(unet)

    def latest_checkpoint(self) -> Location | None:
        import ray.train

        ckpt = ray.train.get_checkpoint()
        # a newer checkpoint of the same run written by the local backend (backends switched)
        local = latest_of(local_store(self.cfg).all())
        if ckpt is None:
            return local
        # local storage: the checkpoint is a folder on this machine; otherwise (another node's
        # disk, an object store) download it into a staging folder: train_loop removes it
        # after the restore
        path = Path(ckpt.path)
        if not (isinstance(ckpt.filesystem, pafs.LocalFileSystem) and path.is_dir()):
            path = Path(ckpt.to_directory(str(new_staging_folder(self.staging_root))))
        return latest_of([path] + ([local] if local else []))

    def report(self, metrics: dict[str, float], checkpoint_dir: Path | None) -> None:
        import ray.train

        # Ray Train copies the folder into OUTPUT/ray/NAME; train_loop then removes the original
        ckpt = ray.train.Checkpoint.from_directory(str(checkpoint_dir)) if checkpoint_dir else None
        ray.train.report(metrics, checkpoint=ckpt)

    def train_pairs(self, rng: np.random.Generator) -> Iterator[list[Pair]]:
        import ray.train

        shard = ray.train.get_dataset_shard("train")
        b = self.cfg.train.batch_size
        while True:
            n = 0
            for batch in shard.iter_batches(
                batch_size=b, batch_format="numpy", drop_last=False,
                local_shuffle_buffer_size=self.cfg.data.shuffle_buffer or None,
                local_shuffle_seed=int(rng.integers(2**31)),
            ):
                pairs = [(decode_png(lb), decode_png(rb))
                         for lb, rb in zip(batch["left"], batch["right"], strict=True)]
                if len(pairs) == b:
                    n += 1
                    yield pairs
                elif n == 0 and pairs:  # the whole shard is smaller than one batch: fill it
                    if not self._told_small:
                        log.warning("worker %d: its data shard holds %d training pairs, fewer "
                                    "than a batch of %d: every batch repeats pairs (drawn with "
                                    "replacement) to fill it", self.rank, len(pairs), b)
                        self._told_small = True
                    n += 1
                    yield [pairs[j] for j in fill_indices(len(pairs), b, rng)]
                # else: the last partial batch of an epoch, dropped
            if n == 0:
                raise TrainDataError(f"worker {self.rank}: its data shard holds no training "
                                     f"pairs")

    def val_samples(self) -> list[StereoSample]:
        import ray.train

        shard = ray.train.get_dataset_shard("val")
        out: list[StereoSample] = []
        if shard is None:
            return out
        for row in shard.iter_rows():
            out.append(decode_sample(row))
            if len(out) >= self.cfg.val.max_samples:
                break
        return out


def ray_worker_loop(config: dict[str, Any]) -> None:
    """``train_loop_per_worker``: the config travels as a plain dict (no driver globals)."""
    cfg = from_dict(GeneratorJobConfig, config["cfg"])
    train_loop(cfg, RayContext(cfg))


def run_ray(cfg: GeneratorJobConfig) -> dict[str, Any]:
    """Train with a ``TorchTrainer`` (``backend: ray``); returns the last metrics + ``checkpoint``."""
    import ray
    import ray.data
    from ray.data.expressions import col
    from ray.train import CheckpointConfig, DataConfig, FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    cfg = prepare(cfg)
    if not ray.is_initialized():
        ray.init()
    ray.data.DataContext.get_current().enable_progress_bars = False
    # the resource rule (dms_ray.distributed.cluster): the workers leave data_cpus whole CPUs
    # free on one node for the read tasks (1 CPU each, Ray Data's default)
    gpu, resources = worker_resources(cfg.scaling.use_gpu, cfg.scaling.workers,
                                      cfg.scaling.cpus_per_worker, cfg.scaling.data_cpus)
    # local paths, or the paths within the shards' object store and its filesystem
    files, fs = parquet_source(shard_files(cfg.data.shards))
    split_col = "split"
    train_ds = (ray.data.read_parquet(files, filesystem=fs)
                .select_columns(["left", "right", split_col])
                .filter(expr=col(split_col) == cfg.data.train_split))
    val_ds = (ray.data.read_parquet(files, filesystem=fs)
              .filter(expr=col(split_col) == cfg.data.val_split))
    scaling = ScalingConfig(num_workers=cfg.scaling.workers, use_gpu=gpu,
                            resources_per_worker=resources)
    storage_path, storage_fs = ray_storage(cfg.output)
    run_config = RunConfig(
        name=cfg.name,
        storage_path=storage_path,  # absolute (Ray Train needs it), or a bucket path
        storage_filesystem=storage_fs,
        checkpoint_config=CheckpointConfig(num_to_keep=cfg.checkpoint.keep),
        failure_config=FailureConfig(max_failures=cfg.scaling.max_failures),
    )
    log.info("TorchTrainer: %d worker(s) x %s, %g CPU kept for the data reads, global batch "
             "%d, up to %d restart(s) from the last checkpoint", cfg.scaling.workers,
             resources, cfg.scaling.data_cpus, cfg.global_batch, cfg.scaling.max_failures)
    trainer = TorchTrainer(
        ray_worker_loop,
        train_loop_config={"cfg": to_dict(cfg)},
        scaling_config=scaling,
        run_config=run_config,
        datasets={"train": train_ds, "val": val_ds},
        dataset_config=DataConfig(datasets_to_split=["train"]),
    )
    try:
        result = trainer.fit()
    except KeyboardInterrupt:  # SIGINT, or SIGTERM via tracking.stop_signals: workers go too
        end_killed_run(cfg)
        raise
    out: dict[str, Any] = dict(result.metrics or {})
    out["checkpoint"] = ray_checkpoint(cfg, result.checkpoint)
    return out


def ray_checkpoint(cfg: GeneratorJobConfig, checkpoint: Any) -> str | None:
    """Where a Ray Train checkpoint is, as this job names locations: its folder for a local
    output (``Checkpoint.path``), a URI for an object store (``Checkpoint.path`` is then the
    path within the bucket)."""
    if checkpoint is None:
        return None
    if isinstance(checkpoint.filesystem, pafs.LocalFileSystem):
        return checkpoint.path
    return str(checkpoint_location(checkpoint_roots(cfg)[1], checkpoint))


def run(cfg: GeneratorJobConfig) -> dict[str, Any]:
    """Train with ``cfg.backend``: ``ray`` (TorchTrainer) or ``local`` (this process)."""
    return run_local(cfg) if cfg.backend == "local" else run_ray(cfg)


__all__ = ["RayContext", "ResourceError", "TrainDataError", "ray_checkpoint", "ray_worker_loop",
           "run", "run_ray"]
