"""The sweep driver: :func:`run_sweep` (the plan in :mod:`dms_ray.sweep`), the trial outcomes
(:func:`collect_outcomes`, :class:`FailureLog`), :class:`SweepResult` and the compare table.

The sweep's ``output`` is a local folder or an object-store URI (``s3://bucket/sweeps``): the
run folder ``OUTPUT/NAME_STAMP`` (``sweep.yaml``, the parent run id, ``summary.json``, the
failure log, Tune's experiment under ``tune/``, the trials' folders under ``trials/``, the
compare table) is read and written through :mod:`dms_ray.data.storage`, and Tune is given the
bucket's pyarrow filesystem (:func:`dms_ray.sweep.outputs.tune_storage`)."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ray.tune import Callback

from dms_ray.config import replace, to_dict
from dms_ray.data import storage
from dms_ray.data.storage import Location
from dms_ray.data.views_io import MissingViewError
from dms_ray.sweep.config import GENERATED, ORACLE, SweepConfig, SweepError, Variant, base_depth_config
from dms_ray.sweep.outputs import (
    append_line,
    check_output,
    experiment_path,
    local_files,
    read_text,
    tune_storage,
    write_text,
    written_locally,
)
from dms_ray.sweep.resources import asha_scheduler, max_concurrent, trial_footprint, trial_use_gpu
from dms_ray.sweep.space import check_params, param_space, trial_label, variants, varying_keys
from dms_ray.sweep.trial import (
    FAILED_METRIC,
    completed_training,
    log_outputs,
    mlflow_client,
    sweep_trial,
)
from dms_ray.sweep.views import (
    check_views,
    generate_missing_views,
    generator_by_view,
    missing_view_message,
    needed_views,
    prepare_data,
    train_sample_ids,
)

log = logging.getLogger(__name__)


@dataclass
class TrialOutcome:
    trial_id: str
    backbone: str
    label: str
    status: str  # finished, failed, early_stopped
    retries: int = 0
    error: str = ""
    run_id: str | None = None
    metrics: dict[str, float] = field(default_factory=dict)


@dataclass
class SweepResult:
    name: str
    experiment: str
    tracking_uri: str
    parent_run_id: str
    output: str
    trials: list[TrialOutcome]
    wall_s: float
    compare_markdown: str = ""

    @property
    def failures(self) -> list[TrialOutcome]:
        return [t for t in self.trials if t.status == "failed"]

    @property
    def finished(self) -> list[TrialOutcome]:
        return [t for t in self.trials if t.status == "finished"]

    def commands(self) -> list[str]:
        """The commands that read this sweep back."""
        cmds = [f"python jobs/compare.py --experiment {self.experiment} "
                f"--tracking-uri {self.tracking_uri} --parent {self.parent_run_id} "
                f"--output {self.output}/compare"]
        if self.tracking_uri.startswith(("http://", "https://")):
            cmds.append(f"open {self.tracking_uri} (experiment {self.experiment})")
        else:
            cmds.append(f"mlflow ui --backend-store-uri {self.tracking_uri}")
        return cmds

    def report(self) -> str:
        lines = [f"sweep {self.name}: {len(self.finished)} finished, {len(self.failures)} failed, "
                 f"{len(self.trials) - len(self.finished) - len(self.failures)} stopped early "
                 f"of {len(self.trials)} trials in {self.wall_s:.0f} s -> {self.output}"]
        for t in self.trials:
            m = t.metrics
            score = (f"EPE {m['epe_all']:.3f} px, >3px {m.get('px3_all', math.nan):.2f} %"
                     if "epe_all" in m else "")
            lines.append(f"  {t.status:>13}  {t.backbone:<14} {t.label:<22} {score}"
                         f"{f'  retries {t.retries}' if t.retries else ''}")
        if self.failures:
            lines.append("failed trials:")
            lines += [f"  {t.trial_id} {t.backbone} {t.label}: {t.error}" for t in self.failures]
        lines.append(f"MLflow store: {self.tracking_uri} (experiment {self.experiment}, parent "
                     f"run {self.parent_run_id})")
        if self.tracking_uri.startswith("sqlite:///"):
            from dms_ray.tracking import artifact_root

            lines.append(f"MLflow artifacts: {artifact_root(self.tracking_uri) / self.experiment}")
        lines += [f"  {c}" for c in self.commands()]
        if self.compare_markdown:
            lines += ["", self.compare_markdown]
        return "\n".join(lines)


class FailureLog(Callback):
    """A Tune callback (``ray.tune.RunConfig(callbacks=...)``): retries and errors per trial,
    appended to ``path`` (JSON lines; a local file or an object) as they happen, so a restored
    sweep (whose Tuner brings back a pickled copy of this callback) still counts the retries
    of its first driver."""

    def __init__(self, path: Location) -> None:
        self.path = storage.location(path)

    def _events(self) -> list[dict[str, str]]:
        if not storage.is_file(self.path):
            return []
        return [json.loads(line) for line in read_text(self.path).splitlines() if line.strip()]

    def _append(self, event: dict[str, str]) -> None:
        append_line(self.path, json.dumps(event))

    @property
    def retries(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for e in self._events():
            if e["event"] == "recover":
                out[e["trial"]] = out.get(e["trial"], 0) + 1
        return out

    @property
    def errors(self) -> dict[str, str]:
        return {e["trial"]: e["error"] for e in self._events() if e["event"] == "error"}

    def on_trial_recover(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._append({"event": "recover", "trial": trial.trial_id})
        log.warning("trial %s failed, retrying (%d)", trial.trial_id,
                    self.retries[trial.trial_id])

    def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._append({"event": "error", "trial": trial.trial_id,
                      "error": _short_error(trial.get_error())})


#: Files of a sweep's run folder ``OUTPUT/NAME_STAMP``.
SWEEP_FILE, PARENT_FILE, SUMMARY_FILE, FAILURES_FILE = (
    "sweep.yaml", "parent_run_id", "summary.json", "failures.jsonl")


def unfinished_sweep(root: Location, cfg: SweepConfig) -> Location | None:
    """The run folder a killed driver of this same sweep left under ``root`` (a folder, or a
    URI whose prefix is listed): the newest ``NAME_*`` folder, if it has no ``summary.json``,
    the same ``sweep.yaml``, its parent run recorded and a restorable Tune experiment; else
    None (a new sweep starts)."""
    from ray import tune

    from dms_ray.config import dump_yaml

    if not cfg.resume:
        return None
    folders = [p for p in storage.find_dirs(root, f"{cfg.name}_*")
               if storage.is_file(storage.join(p, SWEEP_FILE))]
    if not folders:
        return None
    newest = folders[-1]
    if storage.exists(storage.join(newest, SUMMARY_FILE)) or \
            not storage.is_file(storage.join(newest, PARENT_FILE)):
        return None
    if read_text(storage.join(newest, SWEEP_FILE)) != dump_yaml(cfg):
        log.warning("sweep %s: %s was not finished but its sweep.yaml differs from this "
                    "config; starting a new sweep", cfg.name, newest)
        return None
    path, fs = experiment_path(newest, cfg.name)
    if not tune.Tuner.can_restore(path, storage_filesystem=fs):
        return None
    return newest


def _short_error(error: Any) -> str:
    """The last meaningful line of a (Ray-wrapped) exception."""
    if error is None:
        return ""
    lines = [ln.strip() for ln in str(error).splitlines() if ln.strip()]
    errs = [ln for ln in lines if re.match(r"^[\w.]+(Error|Exception)\b", ln)]
    return (errs[-1] if errs else lines[-1] if lines else repr(error))[:500]


def run_sweep(cfg: SweepConfig, *, generate_missing: bool = False,
              compare: bool | None = None) -> SweepResult:
    """Run the sweep (the plan: :mod:`dms_ray.sweep`); trial failures never raise (they are
    :attr:`SweepResult.failures`), a bad setup does. MLflow: ``cfg.tracking`` (``tracking_uri``
    None: ``$MLFLOW_TRACKING_URI``, else SQLite under ``./runs``)."""
    from dms_ray import tracking
    from dms_ray.config import dump_yaml

    t0 = time.perf_counter()
    # 1. resolve the config, data and space
    root = storage.absolute(cfg.output)  # a local one relative to the current folder
    check_output(root)
    base = base_depth_config(cfg)
    stereo, views = prepare_data(cfg, base, root)
    base = replace(base, **{"data.path": str(stereo), "data.views": views,
                            "tracking.enabled": False})
    rows = variants(cfg.space, base.data.use)
    backbones = list(cfg.space.backbone) or [base.model.backbone]
    check_params(base, cfg.space)
    uri = tracking.resolve_uri(cfg.tracking.tracking_uri)

    train_ids = train_sample_ids(stereo, base.data.train_split)
    if cfg.search == "grid" and cfg.num_samples > 1 and not cfg.space.seeds:
        log.warning("num_samples=%d repeats every grid point with the same seed (identical "
                    "runs); sweep space.seeds instead", cfg.num_samples)

    # 2. views: checked (and generated) before anything starts
    generators = _checked_views(cfg, base, stereo, views, rows, uri, generate_missing)
    view_source = ORACLE if views == ORACLE else GENERATED
    generator = ",".join(sorted({g for v in generators.values() for g in v.split(",")})) or "none"

    # 3. Ray, resources
    base, mode, request, concurrent = _trial_resources(cfg, base)
    scheduler = asha_scheduler(cfg.scheduler, base, len(train_ids)) if cfg.scheduler.asha else None
    space = param_space(cfg, rows, backbones)
    run_dir = unfinished_sweep(root, cfg)
    resumed = read_text(storage.join(run_dir, PARENT_FILE)).strip() if run_dir is not None \
        else None
    if run_dir is None:
        run_dir = storage.join(root, f"{cfg.name}_{time.strftime('%Y%m%d-%H%M%S')}")
        storage.make_dirs(run_dir)
        write_text(storage.join(run_dir, SWEEP_FILE), dump_yaml(cfg))
    else:
        log.info("sweep %s: resuming %s (its driver did not finish; parent run %s)",
                 cfg.name, run_dir, resumed)
    log.info("sweep %s: %d backbone(s) x %d row(s), %s trials, %d at once (%s per trial)",
             cfg.name, len(backbones), len(rows), mode, concurrent, request)

    # 4. parent run, Tuner
    git = tracking.git_revision()
    parent_params = {"sweep.role": "parent", **{f"sweep.{k}": v for k, v in
                                                 tracking.flat_params(cfg).items()},
                     "data": str(stereo), "view_source": view_source, "views_dir": views,
                     "generator": generator, "git_revision": git, "trial_mode": mode,
                     "max_concurrent": concurrent}
    with tracking.start_run(cfg.tracking.experiment, cfg.tracking.run_name or cfg.name,
                            tracking_uri=uri, params=None if resumed else parent_params,
                            tags={"sweep.role": "parent"}, run_id=resumed,
                            parent_run_id=None if resumed else cfg.tracking.parent_run_id
                            ) as parent:
        parent_id = parent.info.run_id
        write_text(storage.join(run_dir, PARENT_FILE), parent_id)
        constants = {
            "depth": to_dict(base), "trials_root": str(storage.join(run_dir, "trials")),
            "experiment": cfg.tracking.experiment, "tracking_uri": uri,
            "parent_run_id": parent_id, "mode": mode, "threads": cfg.resources.torch_threads,
            "metric": cfg.scheduler.metric, "metric_mode": cfg.scheduler.mode,
            "view_source": view_source, "generators": generators, "git_revision": git,
            "name": cfg.name, "varying": varying_keys(cfg.space),
            "variants": {r.label: {"use": list(r.use), "order": r.order} for r in rows},
        }
        failures = FailureLog(storage.join(run_dir, FAILURES_FILE))
        grid = _tuner(cfg, constants, request, space, scheduler, concurrent, run_dir,
                      failures, restore=resumed is not None).fit()

        # 5. close what a killed worker left open, list failures, compare
        result = _sweep_result(cfg, grid, failures, constants, run_dir, stereo, views,
                               cfg.compare if compare is None else compare)
    result.wall_s = time.perf_counter() - t0
    return result


def _checked_views(cfg: SweepConfig, base: Any, stereo: Location, views: str,
                   rows: Sequence[Variant],
                   uri: str, generate_missing: bool) -> dict[str, str]:
    """Check that every view the rows need is there (generating the missing ones if asked,
    else raising :class:`MissingViewError`); the generator id of each needed view."""
    needed = needed_views(rows)
    missing = check_views(stereo, views, needed, base.data.train_split)
    if missing and generate_missing:
        if views == ORACLE:
            raise SweepError(missing_view_message(stereo, views, missing, {}) +
                             "; oracle views cannot be generated")
        generate_missing_views(cfg, stereo, views, missing, uri)
        missing = check_views(stereo, views, needed, base.data.train_split)
    if missing:
        from dms_ray.data.views_io import available_positions

        have = available_positions(views) if views != ORACLE else {}
        raise MissingViewError(missing_view_message(stereo, views, missing, have))
    return generator_by_view(views, needed)


def _trial_resources(cfg: SweepConfig, base: Any) -> tuple[Any, str, dict[str, float], int]:
    """Start Ray (if not yet) and size the trials: the base config (``scaling.cpus_per_worker``
    resolved for ``train`` trials), the trial mode, its Tune resource request and how many
    trials run at once."""
    import ray

    if not ray.is_initialized():
        ray.init(log_to_driver=False)
    cluster = ray.cluster_resources()
    gpu = trial_use_gpu(base.scaling, cluster)
    mode = "inprocess" if base.scaling.workers == 1 and not gpu else "train"
    if mode == "train":  # the trial's TorchTrainer workers must fit the nodes (else: a hang)
        from dms_ray.distributed.cluster import worker_resources

        try:
            # the trial's own driver (resources.driver_cpus) sits beside its workers too
            _, per_worker = worker_resources(
                base.scaling.use_gpu, base.scaling.workers, base.scaling.cpus_per_worker,
                base.scaling.data_cpus, beside_cpus=cfg.resources.driver_cpus)
        except ValueError as exc:
            raise SweepError(f"scaling per trial: {exc}") from exc
        # every trial's trainer asks for what was checked here (auto resolved once)
        base = replace(base, **{"scaling.cpus_per_worker": per_worker["CPU"]})
    request, trial_cpus, trial_gpus = trial_footprint(mode, cfg.resources, base.scaling, gpu)
    concurrent = max_concurrent(cluster, trial_cpus, trial_gpus, cfg.resources.reserve_cpus,
                                cfg.resources.max_concurrent)
    return base, mode, request, concurrent


def _tuner(cfg: SweepConfig, constants: dict[str, Any], request: dict[str, float],
           space: dict[str, Any], scheduler: Any, concurrent: int, run_dir: Location,
           failures: FailureLog, restore: bool = False) -> Any:
    """The Tune ``Tuner`` of the sweep: :func:`sweep_trial` bound to ``constants``. With
    ``restore``, the experiment a killed driver left in ``run_dir`` (``Tuner.restore``):
    finished trials are kept as they are, unfinished and errored ones resume from their last
    checkpoint (each trial's own folder also keeps its MLflow run and best checkpoint)."""
    from ray import tune

    trainable = tune.with_resources(tune.with_parameters(sweep_trial, context=constants), request)
    if restore:
        path, fs = experiment_path(run_dir, cfg.name)
        return tune.Tuner.restore(path, trainable, resume_unfinished=True, resume_errored=True,
                                  param_space=space, storage_filesystem=fs)
    storage_path, storage_fs = tune_storage(run_dir)
    return tune.Tuner(
        trainable,
        param_space=space,
        tune_config=tune.TuneConfig(
            metric=cfg.scheduler.metric, mode=cfg.scheduler.mode,
            num_samples=cfg.num_samples,
            scheduler=scheduler,
            # the max_concurrent_trials limit: Tune ignores TuneConfig's when given a
            # search algorithm, so the (seeded) variant generator carries it
            search_alg=tune.search.BasicVariantGenerator(random_state=cfg.seed,
                                                         max_concurrent=concurrent),
            trial_name_creator=_trial_name, trial_dirname_creator=_trial_name,
        ),
        run_config=tune.RunConfig(
            name=cfg.name, storage_path=storage_path, storage_filesystem=storage_fs,
            callbacks=[failures],
            failure_config=tune.FailureConfig(max_failures=cfg.max_failures), verbose=1,
        ),
    )


def _sweep_result(cfg: SweepConfig, grid: Any, failures: FailureLog, constants: dict[str, Any],
                  run_dir: Location, stereo: Location, views: str, compare: bool) -> SweepResult:
    """The outcomes of a fitted sweep (``constants``: the trials' context), logged to the
    active parent run with ``summary.json``, ``sweep.yaml`` and, if ``compare``, the compare
    table."""
    from dms_ray import tracking

    uri, parent_id = constants["tracking_uri"], constants["parent_run_id"]
    trials = collect_outcomes(grid, failures, uri, cfg.tracking.experiment, parent_id,
                              constants["varying"], storage.join(run_dir, "trials"),
                              cfg.scheduler.metric)
    tracking.log_metrics({"trials": len(trials),
                          "trials_finished": sum(t.status == "finished" for t in trials),
                          "trials_failed": sum(t.status == "failed" for t in trials)})
    result = SweepResult(cfg.name, cfg.tracking.experiment, uri, parent_id, str(run_dir),
                         trials, 0.0)
    summary = {"parent_run_id": parent_id, "tracking_uri": uri, "data": str(stereo),
               "views": views, "trials": [dataclasses.asdict(t) for t in trials]}
    write_text(storage.join(run_dir, SUMMARY_FILE), json.dumps(summary, indent=2))
    with local_files(run_dir, [SUMMARY_FILE, SWEEP_FILE]) as local:  # MLflow logs local files
        tracking.log_artifact(local / SUMMARY_FILE)
        tracking.log_artifact(local / SWEEP_FILE)
    if compare and result.finished:
        result.compare_markdown = compare_sweep(cfg.tracking.experiment, uri, parent_id,
                                                storage.join(run_dir, "compare"))
    return result


def _trial_name(trial: Any) -> str:
    return str(trial.trial_id)


def collect_outcomes(grid: Any, failures: Any, tracking_uri: str, experiment: str,
                     parent_id: str, varying: Sequence[str], trials_root: Location,
                     metric: str) -> list[TrialOutcome]:
    """One outcome per trial from the ResultGrid and the nested MLflow runs, each run ended
    and tagged ``sweep.status``: ``finished`` (FINISHED; a trial Tune stopped right after its
    last evaluation gets its artifacts logged here), ``failed`` (FAILED, ``sweep.error``) or
    ``early_stopped`` (KILLED: ASHA stopped it before its last step). A trial that ended itself
    failed (a deterministic error, not retried: :mod:`dms_ray.sweep.trial`) is ``failed`` with
    the error its run was tagged with."""
    client = mlflow_client(tracking_uri)
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent_id}'",
                              max_results=10000)
    by_trial = {r.data.tags.get("sweep.trial_id"): r for r in runs}
    retries = failures.retries  # read the failure log once, not once per trial
    out = []
    for res in grid:
        config = res.config or {}
        trial_id = str((res.metrics or {}).get("trial_id") or Path(res.path).name)
        label = trial_label(config, varying) if "views" in config else "?"
        error = _short_error(res.error) if res.error is not None else ""
        run = by_trial.get(trial_id)
        tags = run.data.tags if run is not None else {}
        if not error and ((res.metrics or {}).get(FAILED_METRIC) or tags.get("sweep.status") == "failed"):
            error = tags.get("sweep.error") or "failed (see the trial's log)"
        if error:
            status = "failed"
        elif run is None:
            status = "early_stopped"
        elif run.data.tags.get("sweep.status") == "finished":
            status = "finished"
        elif completed_training(client, run.info.run_id, storage.join(trials_root, trial_id),
                                metric):
            log_outputs(client, run.info.run_id, storage.join(trials_root, trial_id), metric)
            status = "finished"
        else:
            status = "early_stopped"
        if run is not None:
            client.set_tag(run.info.run_id, "sweep.status", status)
            if error:
                client.set_tag(run.info.run_id, "sweep.error", error[:5000])
            final = {"finished": "FINISHED", "failed": "FAILED"}.get(status, "KILLED")
            if run.info.status != final:
                client.set_terminated(run.info.run_id, final)
            run = client.get_run(run.info.run_id)
        metrics = dict(run.data.metrics) if run is not None else {}
        out.append(TrialOutcome(trial_id, str(config.get("backbone", "?")), label, status,
                                retries.get(trial_id, 0), error,
                                run.info.run_id if run is not None else None, metrics))
    return out


def compare_sweep(experiment: str, tracking_uri: str, parent_id: str, folder: Location) -> str:
    """The ablation table of this sweep's finished trials (Markdown + CSV + bar chart in
    ``folder``, a local folder or a URI, also logged to the parent run under ``compare/``);
    returns the Markdown."""
    from dms_ray import tracking
    from dms_ray.data.shards import atomic_write_bytes
    from dms_ray.sweep import compare

    rows = compare.aggregate(compare.runs_table(experiment, tracking_uri, parent_run_id=parent_id))
    if not rows:
        return ""
    md = compare.to_markdown(rows, title=f"{experiment} ablation")
    with written_locally(folder) as local:  # a URI's files are made locally, then uploaded
        atomic_write_bytes(local / "ablation.md", md.encode())
        atomic_write_bytes(local / "ablation.csv", compare.to_csv(rows).encode())
        compare.bar_chart(rows, local / "ablation.png")
        tracking.log_artifact(local, "compare")
    return md
