"""The trial (runs in a Tune worker process): :func:`sweep_trial`, the function trainable (a
top-level function so that Tune pickles it by reference to this module), its MLflow logging
(:class:`MlflowTrainCallback` for TorchTrainer trials) and :class:`BestCheckpoint`.

A trial that fails the same way on every attempt (:data:`DETERMINISTIC`: a plug-in backbone
that cannot be imported, a config error, missing views or training data) is not handed to
Tune's retries (``FailureConfig(max_failures)``, meant for lost workers and nodes): the trial
tags its MLflow run ``sweep.status = failed`` and ``sweep.error``, ends it FAILED and returns;
its one Tune result is ``{metric: NaN, sweep_failed: 1}`` and the driver lists it as failed.
Each attempt adds one line to ``TRIAL_DIR/attempts``.

The trial folder (``RUN/trials/TRIAL_ID``: the stage-2 output, ``attempts``, the MLflow run id,
the best checkpoint) is a local folder or an object-store URI, as the sweep's output is; it is
read and written through :mod:`dms_ray.data.storage` (:mod:`dms_ray.sweep.outputs`), and what
MLflow logs from a URI is copied to a temporary folder first."""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from ray.train import UserCallback

from dms_ray.config import ConfigError
from dms_ray.data import storage
from dms_ray.data.storage import Location
from dms_ray.data.views_io import MissingViewError
from dms_ray.depth.backbones.common import BackboneError
from dms_ray.depth.data import DepthDataError, TrainingInputError
from dms_ray.sweep.config import SweepError
from dms_ray.sweep.outputs import append_line, fetch_folder, local_files, read_text, write_text
from dms_ray.sweep.space import TrialSettings, trial_settings

log = logging.getLogger(__name__)

#: Failures a retry repeats exactly (same config, same data, same environment): never retried.
DETERMINISTIC: tuple[type[BaseException], ...] = (
    ImportError, ConfigError, BackboneError, MissingViewError, SweepError, DepthDataError,
    TrainingInputError)
RUN_ID_FILE = "mlflow_run_id"
ATTEMPTS_FILE = "attempts"
FAILED_METRIC = "sweep_failed"  # 1 in the one Tune result of a trial that failed deterministically
BEST_DIR = "best_checkpoint"
SKIP_METRIC_PREFIXES = ("n_",)
SKIP_METRICS = ("global_step", "training_iteration")


def numeric_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    """The loggable metrics of a report: finite numbers, without counts and step counters."""
    out = {}
    for k, v in metrics.items():
        if k in SKIP_METRICS or k.startswith(SKIP_METRIC_PREFIXES) or isinstance(v, bool):
            continue
        if isinstance(v, (int, float)) and math.isfinite(float(v)):
            out[k] = float(v)
    return out


def log_step(tracking_uri: str, run_id: str, metrics: Mapping[str, float], step: int) -> None:
    """Log one evaluation's metrics at ``step`` to a run by id (any process)."""
    import mlflow
    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    batch = [Metric(k, float(v), now, int(step)) for k, v in metrics.items()]
    if batch:
        mlflow.MlflowClient(tracking_uri).log_batch(run_id, metrics=batch)


class BestCheckpoint:
    """Keeps a copy of the checkpoint with the best ``metric`` in ``folder`` (``best.json``
    names its step and value); checkpoint stores prune old ones, this copy stays. ``folder``
    may be a URI: the copy is then made locally and uploaded, ``best.json`` last."""

    def __init__(self, folder: Location, metric: str, mode: str) -> None:
        self.folder = storage.location(folder)
        self.metric = metric
        self.sign = 1.0 if mode == "min" else -1.0
        self.value: float | None = None
        meta = storage.join(self.folder, "best.json")
        if storage.is_file(meta):  # a retried trial continues with what it kept
            self.value = float(json.loads(storage.read_bytes(meta))["value"])

    def update(self, metrics: Mapping[str, Any], write: Callable[[Path], None] | None) -> bool:
        """``write(dest)`` materialises the checkpoint in ``dest``; True if it became the best."""
        v = metrics.get(self.metric)
        if write is None or v is None or not math.isfinite(float(v)):
            return False
        if self.value is not None and self.sign * float(v) >= self.sign * self.value:
            return False
        meta = json.dumps({"metric": self.metric, "value": float(v),
                           "step": metrics.get("global_step")})
        if isinstance(self.folder, Path):
            self._replace_local(self.folder, write, meta)
        else:
            self._replace_remote(self.folder, write, meta)
        self.value = float(v)
        return True

    @staticmethod
    def _replace_local(folder: Path, write: Callable[[Path], None], meta: str) -> None:
        """The new copy written beside ``folder``, then renamed into its place."""
        tmp = folder.with_name(f".{folder.name}.tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        write(tmp)
        (tmp / "best.json").write_text(meta)
        shutil.rmtree(folder, ignore_errors=True)
        tmp.rename(folder)

    @staticmethod
    def _replace_remote(folder: str, write: Callable[[Path], None], meta: str) -> None:
        """The new copy written in a temporary folder, the old objects removed, the new ones
        uploaded with ``best.json`` last (an object store has no rename: a reader that finds
        ``best.json`` finds the rest complete)."""
        with tempfile.TemporaryDirectory(prefix="dms-best-") as tmp:
            local = Path(tmp) / "best"
            write(local)
            (local / "best.json").write_text(meta)
            storage.delete_tree(folder)
            storage.put_folder(local, folder, last="best.json")


class MlflowTrainCallback(UserCallback):
    """Ray Train callback (runs in the Train controller of a TorchTrainer trial): logs rank 0's
    reported metrics to the trial's MLflow run and keeps the best checkpoint."""

    def __init__(self, tracking_uri: str, run_id: str, best_dir: Location, metric: str,
                 mode: str) -> None:
        self.tracking_uri = tracking_uri
        self.run_id = run_id
        self.best = BestCheckpoint(best_dir, metric, mode)

    def after_report(self, run_context: Any, metrics: list[dict[str, Any]],
                     checkpoint: Any) -> None:
        m = metrics[0] if metrics else {}
        log_step(self.tracking_uri, self.run_id, numeric_metrics(m), int(m.get("global_step", 0)))
        self.best.update(m, None if checkpoint is None else checkpoint.to_directory)


def _copy_tree(src: Location) -> Callable[[Path], None]:
    """``write(dest)`` for :meth:`BestCheckpoint.update`: a committed checkpoint folder (a
    URI when the trial's output is on an object store) copied into the local ``dest``."""
    def write(dest: Path) -> None:
        if storage.is_uri(src):
            storage.get_folder(src, dest)
        else:
            shutil.copytree(src, dest)

    return write


def sweep_trial(config: dict[str, Any], context: dict[str, Any]) -> None:
    """The Tune function trainable: one stage-2 run, one nested MLflow run.

    ``config`` (searched): ``backbone``, ``views`` (a row label), optional ``lr``, ``seed``,
    ``params`` (dotted DepthConfig keys). ``context`` (the sweep's constants, bound with
    ``tune.with_parameters``: they travel with the trial through the object store, no driver
    globals): ``depth`` (base DepthConfig dict, absolute paths), ``variants`` (label -> ``use``,
    ``order``), ``varying``, ``trials_root``, ``experiment``, ``tracking_uri``,
    ``parent_run_id``, ``mode`` (``inprocess`` / ``train``), ``threads``, ``metric``,
    ``metric_mode``, ``view_source``, ``generators`` (view -> id), ``git_revision``, ``name``.
    A retry of the same trial continues its checkpoints and its MLflow run; a
    :data:`DETERMINISTIC` failure ends the trial failed without a retry (module docstring).
    """
    import dms_ray.depth.loop  # noqa: F401  the trainers, imported before the trial's run:
    import dms_ray.distributed.train_depth  # noqa: F401  an import error goes to Tune's retries
    from dms_ray import tracking

    ctx = context
    trial_id, trial_dir = _start_attempt(ctx)
    setup_error: BaseException | None = None
    try:
        settings = trial_settings(config, ctx, trial_dir)
    except DETERMINISTIC as exc:  # recorded in the trial's run below
        settings, setup_error = None, exc
    run_file = storage.join(trial_dir, RUN_ID_FILE)
    resume_id = read_text(run_file).strip() if storage.is_file(run_file) else None
    uri, metric = ctx["tracking_uri"], ctx["metric"]
    best = BestCheckpoint(storage.join(trial_dir, BEST_DIR), metric, ctx["metric_mode"])
    # the resolved depth config flattened (``train.lr``, …), then the flat sweep params
    params = None if resume_id or settings is None else {**tracking.flat_params(settings.cfg),
                                                          **settings.params}
    label = settings.label if settings is not None else str(config.get("views", "?"))
    tags = {"sweep.trial_id": trial_id, "sweep.role": "trial", "sweep.label": label}
    with tracking.start_run(ctx["experiment"], f"{config.get('backbone', '?')} {label}",
                            tracking_uri=uri, params=params, tags=tags,
                            parent_run_id=ctx["parent_run_id"], run_id=resume_id) as run:
        run_id = run.info.run_id
        write_text(run_file, run_id)
        try:
            if setup_error is not None:
                raise setup_error
            result = _train(settings, ctx, run_id, best)
        except SystemExit:  # Tune stopped the trial (ASHA, or max_t at its last result)
            import mlflow

            mlflow.set_tag("sweep.status", "stopped")
            mlflow.end_run("KILLED")  # the driver decides: completed or stopped early
            raise
        except DETERMINISTIC as exc:  # a retry would fail the same way: end failed, no retry
            _end_failed(trial_id, exc, metric)
            return
        log_outputs(mlflow_client(uri), run_id, trial_dir, metric)
        if result.get("global_step") is not None:
            log.info("trial %s done at step %s", trial_id, result["global_step"])


def _start_attempt(ctx: Mapping[str, Any]) -> tuple[str, Location]:
    """Set up this attempt's process (torch threads of an ``inprocess`` trial) and its trial
    folder (local or a URI), one more line in its ``attempts``; the trial id and folder."""
    import torch
    from ray import tune

    if ctx["mode"] == "inprocess":
        torch.set_num_threads(int(ctx["threads"]))
    trial_id = tune.get_context().get_trial_id()
    trial_dir = storage.join(storage.location(ctx["trials_root"]), trial_id)
    storage.make_dirs(trial_dir)
    append_line(storage.join(trial_dir, ATTEMPTS_FILE), f"{time.time():.3f} pid {os.getpid()}")
    return trial_id, trial_dir


def _train(settings: TrialSettings, ctx: Mapping[str, Any], run_id: str,
           best: BestCheckpoint) -> dict[str, Any]:
    """Train the trial (``settings``: :func:`trial_settings`) in its mode, its metrics logged
    to the run ``run_id`` and its best checkpoint kept in ``best``; the training's result."""
    from ray import tune

    from dms_ray.depth.loop import train_depth_inprocess
    from dms_ray.distributed.train_depth import train_depth

    uri, metric = ctx["tracking_uri"], ctx["metric"]
    if ":" in settings.backbone:  # a plug-in: import it here, before any worker starts
        from dms_ray.depth.backbones.registry import resolve_plugin

        resolve_plugin(settings.backbone)
    if ctx["mode"] == "inprocess":
        def report(metrics: dict[str, float], ckpt: Location | None) -> None:
            step = int(metrics.get("global_step", 0))
            log_step(uri, run_id, numeric_metrics(metrics), step)
            best.update(metrics, None if ckpt is None else _copy_tree(ckpt))
            if metric in metrics:  # one Tune result per evaluation
                tune.report({**numeric_metrics(metrics), "global_step": step})

        return train_depth_inprocess(settings.cfg, report=report)
    from ray.tune.integration.ray_train import TuneReportCallback

    callback = MlflowTrainCallback(uri, run_id, best.folder, metric, ctx["metric_mode"])
    return train_depth(settings.cfg, callbacks=[TuneReportCallback(), callback])


def _end_failed(trial_id: str, exc: BaseException, metric: str) -> None:
    """End the active (trial) run failed by ``exc``, tagged with its error, and give Tune the
    trial's one result: ``metric`` NaN and :data:`FAILED_METRIC`."""
    import mlflow
    from ray import tune

    error = f"{type(exc).__name__}: {exc}"
    log.error("trial %s failed (not retried): %s", trial_id, error)
    mlflow.set_tags({"sweep.status": "failed", "sweep.error": error[:5000]})
    mlflow.end_run("FAILED")
    # Tune wants the metric in every result: NaN, which ASHA's cutoffs ignore
    tune.report({metric: math.nan, FAILED_METRIC: 1.0})


def mlflow_client(tracking_uri: str) -> Any:
    import mlflow

    return mlflow.MlflowClient(tracking_uri)


#: The files of a trial folder that :func:`log_outputs` logs (besides checkpoints, pictures).
OUTPUT_FILES = ("config.yaml", "result.json")


def log_outputs(client: Any, run_id: str, trial_dir: Location, metric: str) -> None:
    """A trial's outputs as its run's artifacts and tag ``sweep.status = finished``: the best
    checkpoint (else the last one), the pictures, the resolved config and ``result.json``.
    Called by the trial, or by the driver for a trial whose worker Tune stopped at the end.
    A trial folder on an object store is copied (those parts only) to a temporary folder
    first: MLflow logs local files."""
    if not storage.is_uri(trial_dir):
        _log_local_outputs(client, run_id, Path(storage.location(trial_dir)), metric)
        return
    with tempfile.TemporaryDirectory(prefix="dms-trial-") as tmp:
        _log_local_outputs(client, run_id, _fetch_outputs(str(trial_dir), Path(tmp)), metric)


def _fetch_outputs(trial_dir: str, local: Path) -> Path:
    """What :func:`log_outputs` logs of the trial folder URI ``trial_dir``, copied into
    ``local`` in the same layout: the best checkpoint (else the newest one), the pictures and
    :data:`OUTPUT_FILES`."""
    if fetch_folder(storage.join(trial_dir, BEST_DIR), local / BEST_DIR) is None:
        last = storage.find_dirs(storage.join(trial_dir, "checkpoints"), "checkpoint_*")
        if last:
            fetch_folder(last[-1], local / "checkpoints" / storage.name(last[-1]))
    fetch_folder(storage.join(trial_dir, "pictures"), local / "pictures")
    with local_files(trial_dir, OUTPUT_FILES) as files:
        for name in OUTPUT_FILES:
            if (files / name).is_file():
                shutil.copy2(files / name, local / name)
    return local


def _log_local_outputs(client: Any, run_id: str, trial_dir: Path, metric: str) -> None:
    """:func:`log_outputs` of a local trial folder."""
    best = trial_dir / BEST_DIR
    if (best / "best.json").is_file():
        value = json.loads((best / "best.json").read_text())["value"]
        client.log_metric(run_id, f"best_{metric}", float(value))
        client.log_artifacts(run_id, str(best), "checkpoint")
    else:  # no evaluation metric: the last checkpoint
        last = sorted((trial_dir / "checkpoints").glob("checkpoint_*"))
        if last:
            client.log_artifacts(run_id, str(last[-1]), "checkpoint")
    pictures = trial_dir / "pictures"
    if pictures.is_dir() and any(pictures.iterdir()):
        client.log_artifacts(run_id, str(pictures), "pictures")
    for name in OUTPUT_FILES:
        if (trial_dir / name).is_file():
            client.log_artifact(run_id, str(trial_dir / name))
    client.set_tag(run_id, "sweep.status", "finished")


def completed_training(client: Any, run_id: str, trial_dir: Location, metric: str) -> bool:
    """Whether a stopped trial had already evaluated its last step (``train.max_steps`` of its
    resolved ``config.yaml``): Tune stops a trial at ``max_t`` after its final result."""
    import yaml

    cfg_file = storage.join(trial_dir, "config.yaml")
    if not storage.is_file(cfg_file):
        return False
    max_steps = int((yaml.safe_load(read_text(cfg_file)) or {}).get("train", {})
                    .get("max_steps", 0))
    steps = [m.step for m in client.get_metric_history(run_id, metric)]
    return bool(steps) and max_steps > 0 and max(steps) >= max_steps
