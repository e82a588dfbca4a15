"""The generator job's training loop, run the same way in one process or on every Ray worker.

:func:`train_loop` builds the model, resumes from the context's latest checkpoint and trains to
``train.max_steps``, validating and checkpointing on rank 0. A :class:`GeneratorContext` hides where
batches come from and where checkpoints go: :class:`LocalContext` (``backend: local``, this
process, checkpoints in ``OUTPUT/local/NAME/checkpoint_NNNNNNNN``) here, the Ray Train worker's
context in :mod:`dms_ray.distributed.train_generator`. Either backend resumes from the newest
checkpoint of the run (same ``name`` and ``--output``), whichever backend wrote it, and continues
``global_step``; that wins over ``train.init_from`` (UNet weights only, for a fresh start, then
a validation at step 0 of what it loaded). Checkpoint layout:
:mod:`dms_ray.generator.checkpoints`; checkpoints are written in a staging folder inside the
output (``ctx.staging_root``, never the system temp dir unless the output is on an object
store, below) and renamed into place or reported to Ray, and removed if that fails
(:mod:`dms_ray.train.staging`).

``data.shards``, ``output`` and ``train.init_from`` may be object-store URIs (``s3://…``):
they go through :mod:`dms_ray.data.storage` (local paths are made absolute, URIs kept as
given). The shards are listed and read there; an ``output`` URI receives the checkpoints as
whole objects, staged in a local folder first (an object store has no rename), and a re-run
resumes from the newest one in the bucket. MLflow's default store is then not a SQLite file
under the output but the one stage 2 uses (``MLFLOW_TRACKING_URI``, else the local runs
folder; :func:`tracking_uri`).
"""

from __future__ import annotations

import copy
import logging
import shutil
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from dms_ray import tracking
from dms_ray.config import to_dict
from dms_ray.data import storage
from dms_ray.data.codec import decode_png
from dms_ray.data.shards import StereoSample, decode_sample, iter_rows
from dms_ray.data.storage import Location
from dms_ray.generator.batches import augment_batch, fill_indices
from dms_ray.generator.build import build_model, check_init_from, check_model_source, step_settings
from dms_ray.generator.checkpoints import (
    TRAINER_STATE,
    init_unet,
    latest_of,
    local_store,
    ray_checkpoints,
    restore_checkpoint,
    sweep_leftovers,
    write_checkpoint,
)
from dms_ray.generator.config import GeneratorJobConfig
from dms_ray.generator.data import TrainDataError, check_output, shard_files
from dms_ray.generator.evaluation import comparison_picture, evaluate_views
from dms_ray.generator.model import DMSModel
from dms_ray.generator.sampler import DMSGenerator
from dms_ray.generator.training import make_train_state, train_step
from dms_ray.train import runs
from dms_ray.train.context import LocalContext as BaseLocalContext
from dms_ray.train.context import TrainContext
from dms_ray.train.staging import is_staging, staging_folder

log = logging.getLogger(__name__)

Pair = tuple[np.ndarray, np.ndarray]  # uint8 (H, W, 3) left and right views


class GeneratorContext(TrainContext, Protocol):
    """Where :func:`train_loop` runs (:class:`~dms_ray.train.context.TrainContext`), plus its
    data and the checkpoint to resume from."""

    def latest_checkpoint(self) -> Location | None:
        """The checkpoint folder (or URI) to resume from (None: start fresh)."""
        ...

    def train_pairs(self, rng: np.random.Generator) -> Iterator[list[Pair]]:
        """Endless batches of ``train.batch_size`` training pairs for this worker."""
        ...

    def val_samples(self) -> list[StereoSample]:
        """Up to ``val.max_samples`` validation samples."""
        ...


# --------------------------------------------------------------------------------------------
# the local context
# --------------------------------------------------------------------------------------------


class LocalContext(BaseLocalContext):
    """Single process, checkpoints in ``OUTPUT/local/NAME`` (the last ``checkpoint.keep``);
    data read into memory."""

    def __init__(self, cfg: GeneratorJobConfig) -> None:
        self.cfg = cfg
        super().__init__(local_store(cfg), torch.device("cuda" if torch.cuda.is_available()
                                                        and cfg.scaling.use_gpu != "no" else "cpu"))

    def latest_checkpoint(self) -> Location | None:
        """The newest local checkpoint, or a newer one the Ray backend wrote for this run."""
        return latest_of(self.store.all() + ray_checkpoints(self.cfg))

    def train_pairs(self, rng: np.random.Generator) -> Iterator[list[Pair]]:
        files = shard_files(self.cfg.data.shards)
        pairs = []
        for f in files:
            for row in iter_rows(f, columns=["left", "right", "split"]):
                if row["split"] == self.cfg.data.train_split:
                    pairs.append((decode_png(row["left"]), decode_png(row["right"])))
        b = self.cfg.train.batch_size
        if not pairs:
            raise TrainDataError(f"no training pairs (split {self.cfg.data.train_split!r}) in "
                                 f"{', '.join(self.cfg.data.shards)}")
        if len(pairs) < b:
            log.warning("the training set holds %d pairs, fewer than a batch of %d: every batch "
                        "repeats pairs (drawn with replacement) to fill it", len(pairs), b)
            while True:
                yield [pairs[j] for j in fill_indices(len(pairs), b, rng)]
        while True:
            order = rng.permutation(len(pairs))
            for i in range(0, len(order) - b + 1, b):
                yield [pairs[j] for j in order[i:i + b]]

    def val_samples(self) -> list[StereoSample]:
        """Up to ``val.max_samples`` samples of ``data.val_split``; a split that selects no row
        is a :class:`TrainDataError` naming it and the splits the shards have."""
        out: list[StereoSample] = []
        if self.cfg.val.max_samples <= 0:
            return out
        seen: set[str] = set()
        for f in shard_files(self.cfg.data.shards):
            for row in iter_rows(f):
                seen.add(str(row.get("split")))
                if row.get("split") == self.cfg.data.val_split:
                    out.append(decode_sample(row))
                    if len(out) >= self.cfg.val.max_samples:
                        return out
        if not out:
            raise TrainDataError(f"data.val_split {self.cfg.data.val_split!r} selects no row of "
                                 f"{', '.join(self.cfg.data.shards)}; its splits: "
                                 f"{', '.join(sorted(seen)) or 'none'}")
        return out


# --------------------------------------------------------------------------------------------
# tracking and validation
# --------------------------------------------------------------------------------------------


def tracking_uri(cfg: GeneratorJobConfig) -> str:
    """The run's MLflow store: ``tracking.tracking_uri``, else SQLite under a local output. An
    output on an object store cannot hold a SQLite file: its default is stage 2's
    (``MLFLOW_TRACKING_URI``, else the local runs folder), fixed by :func:`prepare` on the
    driver so every worker uses the same one."""
    if cfg.tracking.tracking_uri:
        return cfg.tracking.tracking_uri
    if storage.is_uri(cfg.output):
        return tracking.resolve_uri(None)
    return tracking.default_tracking_uri(Path(cfg.output).expanduser().resolve())


def end_killed_run(cfg: GeneratorJobConfig) -> bool:
    """After the driver was stopped (SIGTERM/SIGINT) while Ray workers trained: end the run's
    MLflow run KILLED if it is still RUNNING. Its id is read from the newest checkpoint; a run
    stopped before its first checkpoint is not known here (it stays RUNNING)."""
    return runs.end_killed_run(cfg.tracking, LocalContext(cfg).latest_checkpoint(), TRAINER_STATE,
                               tracking_uri(cfg))


def validate(model: DMSModel, eval_unet: torch.nn.Module, samples: list[StereoSample],
             cfg: GeneratorJobConfig) -> tuple[dict[str, float], np.ndarray | None]:
    """Bounded validation: ``val.max_samples`` pairs, ``val.steps`` sampler steps."""
    if not samples:
        return {}, None
    t0 = time.time()
    has_views = all(s.views for s in samples)
    names = [v for v in cfg.val.views if v in ("r_hat", "l_hat") or has_views]
    gen = DMSGenerator(model, max_batch=32)
    metrics, outs = evaluate_views(gen, samples, names, cfg.val.steps, cfg.val.seed,
                                   cfg.val.scheduler, unet=eval_unet)
    picture = comparison_picture(samples[0], outs[0], names)
    metrics = {f"val/{k}": v for k, v in metrics.items()}
    metrics["val/seconds"] = time.time() - t0
    return metrics, picture


# --------------------------------------------------------------------------------------------
# the loop (every worker)
# --------------------------------------------------------------------------------------------


def _micro_batches(cfg: GeneratorJobConfig, pairs: Iterator[list[Pair]],
                   rng: np.random.Generator) -> list[dict[str, torch.Tensor]]:
    """``train.grad_accum`` augmented micro-batches for one optimiser step."""
    crop = cfg.data.crop
    mbs = []
    for _ in range(cfg.train.grad_accum):
        raw = next(pairs)
        if cfg.data.full_frame:  # whole frames, edge-padded to data.crop (the paper's)
            too_big = [p[0].shape[:2] for p in raw
                       if p[0].shape[0] > crop[0] or p[0].shape[1] > crop[1]]
            if too_big:
                raise TrainDataError(f"data.full_frame: a frame of {too_big[0]} is larger "
                                     f"than data.crop {tuple(crop)}")
        mbs.append(augment_batch(raw, crop, rng, cfg.data.mirror_swap))
    return mbs


def _init_weights(cfg: GeneratorJobConfig, ctx: GeneratorContext, model: DMSModel,
                  latest: Location | None) -> dict[str, Any]:
    """``train.init_from`` on a fresh start (before the EMA copies the weights): the loaded
    source's params; a run with a checkpoint resumes and ignores it (``{}``)."""
    if latest is None and cfg.train.init_from:
        init_info = init_unet(model.unet, cfg)
        log.info("rank %d: UNet weights from %s (its step %s), step 0, fresh optimiser",
                 ctx.rank, init_info["init_from.file"], init_info["init_from.step"])
        return init_info
    if latest is not None and cfg.train.init_from and ctx.rank == 0:
        log.warning("train.init_from=%s ignored: the output already holds a checkpoint of "
                    "this run, which resumes (remove it to start over)", cfg.train.init_from)
    return {}


def train_loop(cfg: GeneratorJobConfig, ctx: GeneratorContext) -> dict[str, Any]:
    """Train until ``train.max_steps`` (resuming from the context's latest checkpoint)."""
    torch.set_num_threads(max(1, cfg.train.num_threads))
    device = ctx.device
    model = build_model(cfg)
    latest = ctx.latest_checkpoint()
    init_info = _init_weights(cfg, ctx, model, latest)
    settings = step_settings(cfg, device)
    frozen_dtype = None
    if device.type == "cuda" and settings.mixed_precision != "no":
        frozen_dtype = torch.bfloat16 if settings.mixed_precision == "bf16" else torch.float16
    model.to(device, torch.float32, frozen_dtype)
    unet = ctx.prepare_model(model.unet)
    state = make_train_state(model.unet, settings)
    trainer_state: dict[str, Any] = {}
    if latest is not None:
        trainer_state = restore_checkpoint(latest, model.unet, state)
        log.info("resumed from %s at global_step %d", latest, state.global_step)
        if not storage.is_uri(latest) and is_staging(latest):  # downloaded for the restore
            shutil.rmtree(latest, ignore_errors=True)
    trainer_state.update(init_info)  # the source, in every checkpoint's trainer_state.json
    start_step = state.global_step
    scheduler = model.make_scheduler("ddpm")
    rng = np.random.default_rng([cfg.train.seed, ctx.rank, start_step])
    gen = torch.Generator("cpu").manual_seed(int(rng.integers(2**62)))
    eval_unet = copy.deepcopy(model.unet).eval().requires_grad_(False)
    val_set = ctx.val_samples() if (ctx.rank == 0 and cfg.val.every_steps > 0) else []
    pairs = ctx.train_pairs(rng)
    if ctx.rank == 0:
        log.info("global batch %d = %d workers x %d x %d accumulation; start step %d / %d",
                 cfg.global_batch, ctx.world_size, cfg.train.batch_size, cfg.train.grad_accum,
                 start_step, cfg.train.max_steps)
    window: list[float] = []
    t_window = time.time()
    last: dict[str, Any] = {"global_step": state.global_step}
    params = {**to_dict(cfg), "global_batch": cfg.global_batch, **init_info}
    with runs.training_run(cfg.tracking, cfg.name, ctx.rank, trainer_state.get("mlflow_run_id"),
                           params, tracking_uri(cfg)) as run:
        log_metrics = runs.metric_logger(run)
        if run is not None:
            trainer_state["mlflow_run_id"] = run.info.run_id
        if init_info and cfg.val.every_steps > 0:  # the fine-tune's starting point
            vm = validate(model, eval_unet, val_set, cfg)[0] if ctx.rank == 0 else {}
            log_metrics(vm, 0)
            last = {"global_step": 0.0, **vm}
            ctx.report(last, None)  # every rank: Ray Train's reports are a barrier
        while state.global_step < cfg.train.max_steps:
            out = train_step(model, unet, scheduler, state, _micro_batches(cfg, pairs, rng),
                             settings, gen)
            window.append(out["loss"])
            step = state.global_step
            if step % cfg.train.log_every == 0 or step == cfg.train.max_steps:
                dt = (time.time() - t_window) / max(1, len(window))
                m = {"train/loss": float(np.mean(window)), "train/lr": out["lr"],
                     "train/grad_norm": out["grad_norm"], "train/sec_per_step": dt,
                     "train/pairs_per_sec": cfg.global_batch / max(dt, 1e-9)}
                if ctx.rank == 0:
                    log.info("step %d loss %.4f lr %.2e %.3f s/step", step, m["train/loss"],
                             out["lr"], dt)
                log_metrics(m, step)
                window, t_window = [], time.time()
            final = step == cfg.train.max_steps
            do_val = cfg.val.every_steps > 0 and (step % cfg.val.every_steps == 0 or final)
            do_ckpt = step % cfg.checkpoint.every_steps == 0 or final
            if do_val or do_ckpt:
                last = _report(cfg, ctx, model, eval_unet, state, val_set, trainer_state, run,
                               log_metrics, do_val, do_ckpt)
    return last


def _report(cfg: GeneratorJobConfig, ctx: GeneratorContext, model: DMSModel,
            eval_unet: torch.nn.Module, state: Any, val_set: list[StereoSample],
            trainer_state: dict[str, Any], run: Any, log_metrics: runs.MetricLogger,
            do_val: bool, do_ckpt: bool) -> dict[str, float]:
    """A validation / checkpoint step: the EMA (or live) weights into ``eval_unet``; rank 0
    validates (``do_val``) and writes a checkpoint (``do_ckpt``); every rank reports (on Ray
    Train the reports are the workers' barrier)."""
    step = state.global_step
    metrics: dict[str, float] = {"global_step": float(step)}
    if state.ema is not None:
        state.ema.copy_to(eval_unet)
    else:
        eval_unet.load_state_dict(model.unet.state_dict())
    if do_val and ctx.rank == 0:
        vm, picture = validate(model, eval_unet, val_set, cfg)
        metrics.update(vm)
        log_metrics(vm, step)
        if vm:
            log.info("step %d validation: %s", step, ", ".join(
                f"{k[4:]} {v:.3f}" for k, v in vm.items() if k.endswith(("psnr", "ssim"))))
        if run is not None and picture is not None:
            tracking.log_image(picture, f"val/step_{step:08d}.png")
    if do_ckpt and ctx.rank == 0:
        # written in the context's staging root (inside a local output), removed if the
        # write or the hand-over fails
        with staging_folder(ctx.staging_root) as ckpt_dir:
            write_checkpoint(ckpt_dir, model, eval_unet, state, cfg, trainer_state)
            ctx.report(metrics, ckpt_dir)
    else:
        ctx.report(metrics, None)
    return metrics


# --------------------------------------------------------------------------------------------
# drivers without Ray
# --------------------------------------------------------------------------------------------


def prepare(cfg: GeneratorJobConfig) -> GeneratorJobConfig:
    """Checks before any training: data shards, model folder, output; absolute paths (URIs as
    given); for an output URI the MLflow store the workers use (:func:`tracking_uri`)."""
    if not cfg.output:
        raise TrainDataError("no output folder: pass --output DIR")
    files = shard_files(cfg.data.shards)
    check_model_source(cfg.model.pretrained)
    shards = tuple(_absolute(s) for s in cfg.data.shards)
    out = _absolute(cfg.output)
    check_output(out)
    cfg = replace(cfg, output=out)
    if storage.is_uri(out) and cfg.tracking.enabled and not cfg.tracking.tracking_uri:
        cfg = replace(cfg, tracking=replace(cfg.tracking, tracking_uri=tracking_uri(cfg)))
    sweep_leftovers(cfg)  # what a killed run left half-written
    if cfg.train.init_from:  # checked unless the run resumes (then it is ignored)
        init = _absolute(cfg.train.init_from)
        cfg = replace(cfg, train=replace(cfg.train, init_from=init))
        if LocalContext(cfg).latest_checkpoint() is None:
            check_init_from(cfg)
    log.info("%d shard files in %d folder(s); global batch %d", len(files), len(shards),
             cfg.global_batch)
    return replace(cfg, data=replace(cfg.data, shards=shards))


def _absolute(loc: str) -> str:
    """A config's location for processes elsewhere: a local path absolute, a URI as given."""
    return str(storage.absolute(loc))


def run_local(cfg: GeneratorJobConfig) -> dict[str, Any]:
    """Train in this process (``backend: local``); returns the last metrics + ``checkpoint``."""
    cfg = prepare(cfg)
    ctx = LocalContext(cfg)
    result = train_loop(cfg, ctx)
    result["checkpoint"] = str(ctx.latest_checkpoint())
    return result


def seconds_per_step(cfg: GeneratorJobConfig, steps: int = 5) -> float:
    """Measure the training step alone (no data loading), for the notes."""
    torch.set_num_threads(max(1, cfg.train.num_threads))
    model = build_model(cfg)
    s = replace(step_settings(cfg, torch.device("cpu")), grad_accum=1)
    state = make_train_state(model.unet, s)
    sched = model.make_scheduler("ddpm")
    g = torch.Generator().manual_seed(0)
    h, w = cfg.data.crop
    batch = {"left": torch.rand(cfg.train.batch_size, 3, h, w, generator=g) * 2 - 1,
             "right": torch.rand(cfg.train.batch_size, 3, h, w, generator=g) * 2 - 1}
    train_step(model, model.unet, sched, state, [batch], s, g)  # warm-up
    t0 = time.time()
    for _ in range(steps):
        train_step(model, model.unet, sched, state, [batch], s, g)
    return (time.time() - t0) / steps
