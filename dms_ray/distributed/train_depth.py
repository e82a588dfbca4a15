"""Ray Train wiring of the stage-2 (depth) job: the same :func:`~dms_ray.depth.loop.fit` on
every worker of a Ray Train v2 ``TorchTrainer``.

1. the driver checks the inputs and resolves the config (:func:`dms_ray.depth.loop.start_job`:
   a missing view fails before any worker starts);
2. ``ray.data.from_arrow`` of the train split -> ``TorchTrainer(datasets={"train": ...})`` with
   ``ScalingConfig(num_workers=scaling.workers, use_gpu)`` (GPUs only when the cluster has one
   per worker, :func:`dms_ray.distributed.cluster.use_gpus`) and ``RunConfig(name, storage_path=OUTPUT/ray,
   CheckpointConfig(num_to_keep))``;
3. every worker runs ``fit`` on its ``get_dataset_shard("train")`` (:func:`ray_batches`), DDP
   via ``prepare_model``, checkpoints through ``ray.train.report`` (rank 0 writes them in
   ``OUTPUT/ray/NAME/.staging-<uuid>``, Ray Train copies them, the staging folder is removed);
   rank 0 reads the val split itself (a shared filesystem, like the output);
4. re-running the same command resumes: Ray Train hands the last checkpoint to the workers and
   ``global_step`` continues (so does the MLflow run).

An ``output`` on an object store (``s3://bucket/run``) is Ray Train's storage too
(:func:`~dms_ray.distributed.train_storage.ray_storage`, shared with the generator job):
``RunConfig(storage_path="bucket/run/ray", storage_filesystem=…)`` with the filesystem of
:func:`dms_ray.data.storage.resolve` (the same S3 settings as every other read and write).
What this relies on in Ray 2.x: Train uploads a reported checkpoint folder
through that pyarrow filesystem (``pyarrow.fs.copy_files``: one object per file, under
``checkpoint_NNNNNNNN``, the name given here), keeps its own run state beside them, and on a
re-run downloads the latest one (``Checkpoint.as_directory``); rank 0 then stages checkpoints
in a local folder (:func:`dms_ray.train.staging.staging_root`). Every node needs the S3
settings in its environment (the workers read the val split and write pictures there).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dms_ray.config import from_dict, to_dict
from dms_ray.data.storage import Location
from dms_ray.depth.checkpoints import META_FILE, checkpoint_roots, checkpoint_step
from dms_ray.depth.config import DepthConfig
from dms_ray.depth.data import Example, Rows, endless_batches, fill_rows, val_examples, warn_small
from dms_ray.depth.loop import finish, fit, read_result, start_job
from dms_ray.distributed.cluster import ResourceError, worker_resources
from dms_ray.distributed.train_storage import checkpoint_location, ray_storage
from dms_ray.train import runs
from dms_ray.train.checkpoints import checkpoint_folders, newest
from dms_ray.train.staging import staging_root

log = logging.getLogger(__name__)


def ray_batches(shard: Any, batch_size: int, seed: int, shuffle_buffer: int, rank: int
                ) -> Iterator[Rows]:
    """A worker's Ray Data shard as endless epochs of row batches (the last partial batch of an
    epoch dropped). A shard smaller than one batch gives one filled batch per epoch."""
    told = []

    def epoch(e: int) -> Iterator[Rows]:
        full = 0
        for batch in shard.iter_batches(
            batch_size=batch_size, batch_format="pyarrow", drop_last=False,
            local_shuffle_buffer_size=shuffle_buffer or None,
            local_shuffle_seed=seed + 1000 * e + rank,
        ):
            rows = batch.to_pylist()
            if len(rows) == batch_size:
                full += 1
                yield rows
            elif full == 0 and rows:  # the whole shard is smaller than one batch: fill it
                if not told:
                    warn_small(f"worker {rank}: its data shard", len(rows), batch_size)
                    told.append(True)
                yield fill_rows(rows, batch_size, np.random.default_rng([seed, e, rank]))

    return endless_batches(epoch, empty=f"worker {rank}: its data shard holds no rows")


class RayContext:
    """The :class:`~dms_ray.train.context.TrainContext` inside a Ray Train v2 worker."""

    def __init__(self, staging_root: Path) -> None:
        import ray.train
        import ray.train.torch

        self.staging_root = staging_root  # OUTPUT/ray/NAME, or a local folder for a URI
        ctx = ray.train.get_context()
        self.rank = ctx.get_world_rank()
        self.world_size = ctx.get_world_size()
        self.device = ray.train.torch.get_device()

    def prepare_model(self, model: torch.nn.Module) -> torch.nn.Module:
        import ray.train.torch

        # Some outputs may stay out of the loss (loss.scales < the net's scales): let DDP cope.
        return ray.train.torch.prepare_model(
            model, parallel_strategy_kwargs={"find_unused_parameters": True})

    def report(self, metrics: dict[str, float], checkpoint_dir: Path | None) -> None:
        import ray.train

        checkpoint = None
        name = None
        if checkpoint_dir is not None:
            checkpoint = ray.train.Checkpoint.from_directory(str(checkpoint_dir))
            name = f"checkpoint_{int(metrics['global_step']):08d}"
        # Ray Train copies (uploads) the folder into OUTPUT/ray/NAME; fit then removes the original
        ray.train.report(metrics, checkpoint=checkpoint, checkpoint_dir_name=name)


def ray_worker_loop(config: dict[str, Any]) -> None:
    """``train_loop_per_worker``: the config travels as a plain dict (no driver globals)."""
    import ray.train

    cfg = from_dict(DepthConfig, config["cfg"])
    ctx = RayContext(staging_root(checkpoint_roots(cfg)[1]))
    shard = ray.train.get_dataset_shard("train")
    data = ray_batches(shard, cfg.train.batch_size, cfg.train.seed, cfg.data.shuffle_buffer,
                       ctx.rank)
    val: list[Example] = val_examples(cfg) if ctx.rank == 0 else []
    latest = ray.train.get_checkpoint()
    if latest is None:
        fit(cfg, data, val, ctx)
        return
    with latest.as_directory() as folder:
        fit(cfg, data, val, ctx, resume=Path(folder))


def end_killed_run(cfg: DepthConfig) -> bool:
    """After the driver was stopped (SIGTERM/SIGINT) while Ray workers trained: end the run's
    MLflow run KILLED if it is still RUNNING. Its id is read from the newest Ray checkpoint; a
    run stopped before its first checkpoint is not known here (it stays RUNNING)."""
    latest = newest(checkpoint_folders(checkpoint_roots(cfg)[1], META_FILE), checkpoint_step)
    return runs.end_killed_run(cfg.tracking, latest, META_FILE, cfg.tracking.tracking_uri)


def ray_checkpoint(cfg: DepthConfig, checkpoint: Any) -> Location | None:
    """Where a Ray Train checkpoint is, as this job names locations (a URI for an object
    store: ``Checkpoint.path`` is the path within its filesystem)."""
    return checkpoint_location(checkpoint_roots(cfg)[1], checkpoint)


def train_depth(cfg: DepthConfig, callbacks: list[Any] | None = None) -> dict[str, Any]:
    """Train with Ray Train v2 (``TorchTrainer``); re-running the same command resumes.

    ``callbacks``: Ray Train ``RunConfig`` callbacks, e.g. Tune's ``TuneReportCallback``
    (``ray.tune.integration.ray_train``) when a sweep trial runs this trainer.
    """
    import ray
    import ray.data
    from ray.train import CheckpointConfig, FailureConfig, RunConfig
    from ray.train import ScalingConfig as RayScaling
    from ray.train.torch import TorchTrainer

    cfg, train, _ = start_job(cfg, cfg.scaling.workers)
    if not ray.is_initialized():
        ray.init()
    storage_path, storage_fs = ray_storage(cfg.output)
    # the resource rule (dms_ray.distributed.cluster): the workers leave data_cpus free for
    # the Ray Data tasks that feed them
    gpu, resources = worker_resources(cfg.scaling.use_gpu, cfg.scaling.workers,
                                      cfg.scaling.cpus_per_worker, cfg.scaling.data_cpus)
    trainer = TorchTrainer(
        ray_worker_loop,
        train_loop_config={"cfg": to_dict(cfg)},
        scaling_config=RayScaling(num_workers=cfg.scaling.workers, use_gpu=gpu,
                                  resources_per_worker=resources),
        run_config=RunConfig(
            name=cfg.name,
            storage_path=storage_path,  # absolute (Ray Train needs it), or a bucket path
            storage_filesystem=storage_fs,
            checkpoint_config=CheckpointConfig(num_to_keep=cfg.train.keep_last),
            failure_config=FailureConfig(max_failures=cfg.scaling.max_failures),
            callbacks=callbacks,
        ),
        datasets={"train": ray.data.from_arrow(train)},
    )
    log.info("TorchTrainer: %d worker(s) x %s, %g CPU kept for Ray Data, global batch %d, up "
             "to %d restart(s) from the last checkpoint", cfg.scaling.workers, resources,
             cfg.scaling.data_cpus, cfg.train.batch_size * cfg.scaling.workers,
             cfg.scaling.max_failures)
    try:
        result = trainer.fit()
    except KeyboardInterrupt:  # SIGINT, or SIGTERM via tracking.stop_signals: workers go too
        end_killed_run(cfg)
        raise
    merged = read_result(cfg)
    merged.update(result.metrics or {})
    return finish(cfg, merged, ray_checkpoint(cfg, result.checkpoint))


__all__ = ["RayContext", "ResourceError", "end_killed_run", "ray_batches", "ray_checkpoint",
           "ray_storage", "ray_worker_loop", "train_depth"]
