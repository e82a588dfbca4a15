"""The stage-2 training loop (plain torch) and the in-process runner.

:func:`fit` trains on one worker from an endless iterator of row batches and hands its results
through a :class:`TrainContext`: its rank, world size and device, how the model is wrapped
(DDP) and where ``report(metrics, checkpoint_dir)`` goes. It knows nothing of Ray:
:func:`train_depth_inprocess` runs it in this process (:class:`LocalContext`: one worker,
checkpoints under ``OUTPUT/checkpoints``; the sweep's CPU trials use it and forward each report
to Tune), and :mod:`dms_ray.distributed.train_depth` runs it on every Ray Train worker.

Both runners first check the inputs (:func:`dms_ray.depth.data.load_tables`: a missing view is
a ``MissingViewError`` before anything starts), resolve the config (:func:`prepare`) and write
``OUTPUT/config.yaml``; re-running the same command resumes from the last checkpoint
(``global_step`` and the MLflow run continue). Rank 0 evaluates the val split, logs to MLflow
(flat params, ``loss``/``lr``, ``epe_*``/``px3_*``/``d1_*``, pictures) and writes
``OUTPUT/result.json``.

Every location may be an object-store URI (``s3://…``): ``data.path``, ``data.views``,
``data.val_path``, ``output`` and ``train.init_from`` go through :mod:`dms_ray.data.storage`
(local paths are made absolute, URIs kept as given); an ``output`` URI receives its
``config.yaml``, ``result.json``, pictures and checkpoints as whole objects.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from dms_ray import tracking
from dms_ray.config import dump_yaml, to_dict
from dms_ray.data import storage
from dms_ray.data.storage import Location
from dms_ray.depth.backbones import build_backbone, is_stereo, tiny_kwargs
from dms_ray.depth.batch import collate, move_batch, random_crop
from dms_ray.depth.checkpoints import (
    checkpoint_step,
    has_checkpoint,
    init_from,
    local_store,
    read_checkpoint,
    sweep_leftovers,
    write_checkpoint,
)
from dms_ray.depth.config import ORACLE, DepthConfig
from dms_ray.depth.data import (
    DepthDataError,
    Example,
    Rows,
    decode_example,
    decode_val,
    load_tables,
    table_batches,
    view_columns,
)
from dms_ray.depth.evaluation import eval_and_pictures
from dms_ray.depth.step import StepState, autocast_dtype, cosine_schedule, make_scaler, train_step
from dms_ray.train import runs
from dms_ray.train.context import LocalContext, ReportFn, TrainContext
from dms_ray.train.staging import staging_folder

log = logging.getLogger(__name__)

RESULT_FILE = "result.json"


def build_model(cfg: DepthConfig) -> torch.nn.Module:
    """The backbone: tiny preset (optional) + ``model.kwargs``; registered builders also get
    ``max_disp``. A plug-in (``module:callable``) gets only ``model.kwargs``."""
    name = cfg.model.backbone
    init = cfg.model.init_weights or None
    if ":" in name:
        return build_backbone(name, init_weights=init, **cfg.model.kwargs)
    kwargs = tiny_kwargs(name) if cfg.model.tiny else {}
    kwargs.update(cfg.model.kwargs)
    kwargs["max_disp"] = cfg.model.max_disp
    return build_backbone(name, init_weights=init, **kwargs)


# --------------------------------------------------------------------------------------------
# the per-worker loop
# --------------------------------------------------------------------------------------------


def _initial_eval(net: torch.nn.Module, cfg: DepthConfig, val_examples: list[Example],
                  ctx: TrainContext, run: Any, log_fn: Callable[[dict[str, float], int], None]
                  ) -> dict[str, Any]:
    """Step 0 of a run started with ``train.init_from``: validate the loaded weights (rank 0)
    and report on every rank (the reports are the workers' barrier on Ray Train)."""
    metrics: dict[str, Any] = {"global_step": 0.0}
    if ctx.rank == 0 and val_examples:
        vm = eval_and_pictures(net, cfg, val_examples, ctx.device, 0, log_images=run is not None)
        metrics.update(vm)
        log_fn({k: v for k, v in vm.items() if not k.startswith("n_")}, 0)
        log.info("step 0 validation (train.init_from weights): EPE %.3f px, >3px %.2f %%",
                 vm.get("epe_all", math.nan), vm.get("px3_all", math.nan))
    ctx.report(metrics, None)
    return metrics


def _build_training(cfg: DepthConfig, ctx: TrainContext
                    ) -> tuple[torch.nn.Module, torch.nn.Module, StepState, torch.dtype | None]:
    """(the network, as trained by ``ctx``, the step state: optimiser, cosine schedule, AMP
    scaler; the autocast dtype). The same seeded initial weights on every worker."""
    if cfg.train.num_threads:
        torch.set_num_threads(cfg.train.num_threads)
    with torch.random.fork_rng(devices=[]):  # seeded init, the global RNG left untouched
        torch.manual_seed(cfg.train.seed)  # the same initial weights on every worker
        core = build_model(cfg).to(ctx.device)
    net = ctx.prepare_model(core)
    opt_cls = torch.optim.AdamW if cfg.train.weight_decay else torch.optim.Adam
    optimizer = opt_cls(core.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    scheduler = cosine_schedule(optimizer, cfg.train.max_steps, cfg.train.min_lr_ratio,
                                cfg.train.warmup_steps)
    amp_dtype = autocast_dtype(cfg.train.amp, ctx.device)
    return core, net, StepState(optimizer, scheduler, make_scaler(amp_dtype, ctx.device)), amp_dtype


def _resume_or_init(cfg: DepthConfig, core: torch.nn.Module, state: StepState,
                    resume: Location | None, rank: int) -> dict[str, Any]:
    """Continue from ``resume``, else load ``train.init_from`` (weights only: the optimiser and
    step stay fresh); returns the init_from params (empty when resuming or starting fresh)."""
    if resume is not None:
        read_checkpoint(resume, core, state)
        log.info("rank %d: resumed from %s at global_step %d", rank, resume, state.global_step)
        if cfg.train.init_from and rank == 0:
            log.warning("train.init_from=%s ignored: the output already holds a checkpoint of "
                        "this run, which resumes (remove %s to start over)", cfg.train.init_from,
                        cfg.output)
        return {}
    if not cfg.train.init_from:
        return {}
    init_info = init_from(core, cfg)
    state.extra.update(init_info)  # the source, in every checkpoint's meta.json
    log.info("rank %d: weights from %s (its step %s), starting at step 0 with a fresh "
             "optimiser", rank, init_info["init_from.file"], init_info["init_from.step"])
    return init_info


def _report(cfg: DepthConfig, ctx: TrainContext, net: torch.nn.Module, state: StepState,
            val_examples: list[Example], run: Any, log_fn: runs.MetricLogger,
            train_metrics: dict[str, float], do_eval: bool, do_ckpt: bool) -> dict[str, Any]:
    """An evaluation / checkpoint step: rank 0 validates (``do_eval``) and writes a checkpoint
    (``do_ckpt``); every rank reports (on Ray Train the reports are the workers' barrier)."""
    step = state.global_step
    metrics: dict[str, Any] = {"global_step": float(step), **train_metrics}
    if do_eval and ctx.rank == 0 and val_examples:
        vm = eval_and_pictures(net, cfg, val_examples, ctx.device, step, log_images=run is not None)
        metrics.update(vm)
        if train_metrics:
            log_fn({k: v for k, v in vm.items() if not k.startswith("n_")}, step)
            log.info("step %d validation: EPE %.3f px, >3px %.2f %%", step,
                     vm.get("epe_all", math.nan), vm.get("px3_all", math.nan))
    if do_ckpt and ctx.rank == 0:
        # written in the context's staging root (inside a local output), removed if the write
        # or the hand-over fails
        with staging_folder(ctx.staging_root) as ckpt_dir:
            ctx.report(metrics, write_checkpoint(ckpt_dir, net, state, cfg))
    else:
        ctx.report(metrics, None)
    return metrics


def fit(cfg: DepthConfig, data_iter: Iterator[Rows], val_examples: list[Example],
        ctx: TrainContext, resume: Location | None = None) -> dict[str, Any]:
    """Train ``cfg.model`` until ``cfg.train.max_steps`` on one worker (plain torch).

    Args:
        data_iter: endless iterator of row batches (lists of shard-row dicts holding ``left``,
            ``right`` and the view columns of :func:`view_columns`), ``train.batch_size`` each.
        val_examples: decoded validation frames (rank 0; others pass ``[]``).
        ctx: rank, world size, device, model wrapping, reports (:class:`TrainContext`).
        resume: a checkpoint folder (or URI) to continue from (``global_step`` and the MLflow run too);
            it wins over ``train.init_from``, which only applies to a fresh start (weights only,
            then a validation at step 0 of the weights it loaded).
    Returns:
        the last reported metrics plus ``global_step``, ``start_step``, ``mlflow_run_id``.
    """
    rank, device = ctx.rank, ctx.device
    # 1. model, optimiser, schedule, AMP; 2. resume, else train.init_from
    core, net, state, amp_dtype = _build_training(cfg, ctx)
    init_info = _resume_or_init(cfg, core, state, resume, rank)
    start_step = state.global_step
    cols = view_columns(cfg.view_specs)
    rng = np.random.default_rng([cfg.train.seed, rank, start_step])
    max_steps = cfg.train.max_steps
    positions = sorted(cols.values())
    extra = {"data.positions": ",".join(f"{p:g}" for p in positions), "world_size": ctx.world_size,
             "global_batch": cfg.train.batch_size * ctx.world_size, "stereo": is_stereo(core),
             **init_info}
    last: dict[str, Any] = {"global_step": state.global_step}
    with runs.training_run(cfg.tracking, cfg.name, rank, state.extra.get("mlflow_run_id"),
                           {**to_dict(cfg), **extra}, cfg.tracking.tracking_uri) as run:
        if run is not None:
            state.extra["mlflow_run_id"] = run.info.run_id
        log_fn = runs.metric_logger(run)
        window: list[dict[str, float]] = []
        t_window = time.perf_counter()
        if state.global_step >= max_steps:  # nothing left: report the evaluation only
            last = _report(cfg, ctx, net, state, val_examples, run, log_fn, {}, True, False)
        elif init_info:  # the starting point of a fine-tune: its weights on this val split
            last = _initial_eval(net, cfg, val_examples, ctx, run, log_fn)
        # 3. the loop
        while state.global_step < max_steps:
            rows = next(data_iter)
            examples = [random_crop(decode_example(r, cols), cfg.data.crop, rng) for r in rows]
            batch = move_batch(collate(examples, rng, cfg.augment), device)
            out = train_step(net, batch, state, cfg.loss, amp_dtype, cfg.train.grad_clip,
                             max_disp=cfg.model.max_disp)
            window.append(out)
            step = state.global_step
            final = step == max_steps
            if step % max(1, cfg.train.log_every) == 0 or final:
                dt = (time.perf_counter() - t_window) / len(window)
                m = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
                m["sec_per_step"] = dt
                if rank == 0:
                    log.info("step %d/%d loss %.4f lr %.2e %.3f s/step", step, max_steps,
                             m["loss"], m["lr"], dt)
                log_fn(m, step)
                window, t_window = [], time.perf_counter()
            do_eval = final or (cfg.train.eval_every > 0 and step % cfg.train.eval_every == 0)
            do_ckpt = final or (cfg.train.checkpoint_every > 0
                                and step % cfg.train.checkpoint_every == 0)
            if do_eval or do_ckpt:
                last = _report(cfg, ctx, net, state, val_examples, run, log_fn,
                               {"loss": out["loss"], "lr": out["lr"]}, do_eval, do_ckpt)
    last = {**last, "global_step": state.global_step, "start_step": start_step,
            "mlflow_run_id": state.extra.get("mlflow_run_id")}
    if rank == 0:
        write_result(cfg, last)
    return last


# --------------------------------------------------------------------------------------------
# the job around it: config, in-process runner, result
# --------------------------------------------------------------------------------------------


def prepare(cfg: DepthConfig, num_train: int, workers: int) -> DepthConfig:
    """Absolute paths (URIs as given), the resolved MLflow URI and ``train.max_steps`` (from
    epochs)."""
    if not cfg.output:
        raise DepthDataError("no output folder: pass --output DIR")
    output = _absolute(cfg.output)
    data = dataclasses.replace(
        cfg.data, path=_absolute(cfg.data.path),
        views=cfg.data.views if cfg.data.views == ORACLE else _absolute(cfg.data.views),
        val_path=_absolute(cfg.data.val_path) if cfg.data.val_path else "")
    train = cfg.train
    if train.init_from:  # workers run elsewhere: an absolute path
        train = dataclasses.replace(train, init_from=_absolute(train.init_from))
    max_steps = cfg.train.max_steps
    if max_steps == 0:
        # a set smaller than one global batch: an epoch is one step (batches are filled)
        per_epoch = max(1, num_train // (cfg.train.batch_size * workers)) if num_train else 0
        if cfg.train.epochs == 0 or per_epoch == 0:
            raise DepthDataError(
                f"train.max_steps is 0 and train.epochs={cfg.train.epochs} gives no steps "
                f"({num_train} training rows, batch {cfg.train.batch_size} x {workers} workers)")
        max_steps = cfg.train.epochs * per_epoch
    track = cfg.tracking
    if track.enabled:
        track = dataclasses.replace(track, tracking_uri=tracking.resolve_uri(track.tracking_uri))
    return dataclasses.replace(cfg, output=output, data=data, tracking=track,
                               train=dataclasses.replace(train, max_steps=max_steps))


def _absolute(loc: str) -> str:
    """A config's location for processes elsewhere: a local path absolute, a URI as given."""
    return str(storage.absolute(loc))


def check_init_from(cfg: DepthConfig) -> None:
    """Fail before training on a ``train.init_from`` that is missing or does not fit the
    network (naming the file), unless the run already has a checkpoint (it resumes)."""
    if not cfg.train.init_from:
        return
    if not has_checkpoint(cfg):
        init_from(build_model(cfg), cfg)


def start_job(cfg: DepthConfig, workers: int) -> tuple[DepthConfig, pa.Table, pa.Table]:
    """Check the inputs (views first, before anything starts), :func:`prepare` the config and
    write ``OUTPUT/config.yaml``. Returns the prepared config, the train and the val table."""
    train, val, _ = load_tables(cfg)
    cfg = prepare(cfg, train.num_rows, workers)
    check_init_from(cfg)
    storage.make_dirs(cfg.output)
    sweep_leftovers(cfg)  # what a killed run left half-written
    storage.write_bytes(storage.join(cfg.output, "config.yaml"), dump_yaml(cfg).encode())
    log.info("%d training rows, %d validation frames, views %s, %d steps", train.num_rows,
             val.num_rows, ",".join(s.name for s in cfg.view_specs), cfg.train.max_steps)
    return cfg, train, val


def train_depth_inprocess(cfg: DepthConfig, report: ReportFn | None = None) -> dict[str, Any]:
    """Run :func:`fit` in this process (one worker, no Ray); resume from ``OUTPUT/checkpoints``.

    ``report(metrics, checkpoint_path)`` (optional) is called after each evaluation/checkpoint
    with the committed checkpoint folder (or None), e.g. to forward to Ray Tune.
    """
    cfg, train, val = start_job(cfg, 1)
    store = local_store(cfg)
    resume = store.latest()
    start = checkpoint_step(resume) if resume is not None else 0
    device = torch.device("cuda" if torch.cuda.is_available() and cfg.scaling.use_gpu != "no"
                          else "cpu")
    data = table_batches(train, cfg.train.batch_size, cfg.train.seed, start_epoch=start)
    result = fit(cfg, data, decode_val(val), LocalContext(store, device, report), resume=resume)
    return finish(cfg, result, store.latest())


def read_result(cfg: DepthConfig) -> dict[str, Any]:
    """``OUTPUT/result.json`` as written by rank 0 (empty when there is none)."""
    path = storage.join(cfg.output, RESULT_FILE)
    return json.loads(storage.read_bytes(path)) if storage.is_file(path) else {}


def write_result(cfg: DepthConfig, result: dict[str, Any]) -> None:
    """``OUTPUT/result.json``, written whole (a local rename or one object)."""
    storage.write_bytes(storage.join(cfg.output, RESULT_FILE),
                        json.dumps(result, indent=2, default=str).encode())


def finish(cfg: DepthConfig, result: dict[str, Any], checkpoint: Location | None
           ) -> dict[str, Any]:
    """``result`` over ``OUTPUT/result.json`` plus the checkpoint, pictures and output paths,
    written back to ``result.json`` and returned."""
    out = {**read_result(cfg), **result}
    out["checkpoint"] = str(checkpoint) if checkpoint is not None else None
    out["pictures"] = str(storage.join(cfg.output, "pictures"))
    out["output"] = cfg.output
    write_result(cfg, out)
    return out


def summary_line(result: dict[str, Any]) -> str:
    """``train_depth: step N, EPE all/occ/oof …, >3px …, D1 … -> checkpoint …, pictures …``."""
    def f(key: str, fmt: str = "{:.3f}") -> str:
        v = result.get(key)
        return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v)

    depth = (f"depth AbsRel {f('depth_abs_rel')}, RMSE {f('depth_rmse')} m, "
             f"d<1.25 {f('depth_delta1')} " if "depth_abs_rel" in result else "")
    return (f"train_depth: step {int(result.get('global_step', 0))}, "
            f"EPE all {f('epe_all')} / occ {f('epe_occ')} / oof {f('epe_oof')} px, "
            f">3px all {f('px3_all', '{:.2f}')} %, D1 all {f('d1_all', '{:.2f}')} % {depth}"
            f"-> checkpoint {result.get('checkpoint')}, pictures {result.get('pictures')}")


__all__ = [
    "LocalContext", "ReportFn", "TrainContext", "build_model", "check_init_from", "finish", "fit",
    "prepare", "read_result", "start_job", "summary_line", "train_depth_inprocess", "write_result",
]
