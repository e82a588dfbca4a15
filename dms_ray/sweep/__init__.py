"""Ray Tune sweeps of stage 2 over backbones, view subsets, rescale factors X and hyperparameters.

The plan, built on the driver (:func:`run_sweep`):

1. resolve: the base depth config (``depth_config`` + ``depth`` overrides), the data (a small
   synthetic set is rendered into ``OUTPUT/data`` when none is given), the view source
   (``oracle`` = the synthetic set's rendered views, or a generated-view folder), the table rows
   (:func:`variants`: view subsets and X rows) and the Tune search space (:func:`param_space`);
2. check views: every position any trial needs must be in the view source for every training
   sample, **before** any trial starts (:func:`check_views`); with ``generate_missing`` the
   generation pipeline (:func:`dms_ray.distributed.generate.run_generate`) first runs once for the missing
   views (one pass shared by all trials);
3. resources: each trial's request (in-process CPU trial: ``resources.cpus_per_trial``; a
   ``TorchTrainer`` trial: a small driver share, its workers ask for their own) and
   ``max_concurrent_trials`` from the cluster's resources (:func:`max_concurrent`), keeping
   ``resources.reserve_cpus`` free for Ray Data stages (docs/DESIGN.md: trials that hold every CPU
   stall them);
4. MLflow: one parent run (param ``sweep.role = parent``, the sweep config flattened), then
   ``Tuner.fit()``; every trial (:func:`sweep_trial`, a function trainable in its own worker
   process) opens one nested run (tag ``mlflow.parentRunId``) with flat params (``backbone``,
   ``label``, ``order``, ``views``, ``positions``, ``X``, ``lr``, ``data``, ``view_source``,
   ``generator``, ``git_revision``, the resolved depth config), logs every evaluation's metrics
   with their step and, at the end, the best checkpoint and the pictures. The depth job's own
   MLflow logging is switched off in the trial so there is exactly one run per trial;
5. finish: trial runs left RUNNING by a killed worker are closed (FAILED / KILLED), failures
   (with retries) are listed, ``compare`` (:mod:`dms_ray.sweep.compare`) writes the ablation table to
   ``OUTPUT/<stamp>/compare`` and the parent run, and :meth:`SweepResult.report` prints where
   the store is and the exact ``jobs/compare.py`` / ``mlflow ui`` commands. Tune retries
   (``max_failures``) are for lost workers and nodes only: a deterministic failure (a plug-in
   that cannot be imported, a config error, missing views) ends its trial failed on the first
   attempt (:data:`DETERMINISTIC`), and ``jobs/sweep.py`` exits 1 when any trial failed.

Trials that are one worker on CPU run :func:`dms_ray.depth.loop.train_depth_inprocess` in the
trial process and report each evaluation with ``ray.tune.report``; others (several workers, or
GPUs) build the ``TorchTrainer`` inside the trial
(:func:`dms_ray.distributed.train_depth.train_depth`) with
``TuneReportCallback`` (``ray.tune.integration.ray_train``) and :class:`MlflowTrainCallback`.
Everything a trial needs travels in its Tune config (absolute paths, the tracking URI, the
parent run id), never in driver globals.
"""

from __future__ import annotations

from dms_ray.sweep.config import (
    GENERATED,
    ORACLE,
    ResourcesConfig,
    SchedulerConfig,
    SpaceConfig,
    SweepConfig,
    SweepDataConfig,
    SweepError,
    SyntheticConfig,
    Variant,
    base_depth_config,
    dotted,
    resolve_location,
    resolve_path,
)
from dms_ray.sweep.driver import (
    FailureLog,
    SweepResult,
    TrialOutcome,
    collect_outcomes,
    compare_sweep,
    run_sweep,
)
from dms_ray.sweep.resources import (
    asha_scheduler,
    evaluations_per_trial,
    max_concurrent,
    trial_footprint,
    trial_use_gpu,
)
from dms_ray.sweep.space import (
    TrialSettings,
    check_params,
    param_space,
    trial_label,
    trial_settings,
    variant_label,
    variants,
    varying_keys,
)
from dms_ray.sweep.trial import (
    ATTEMPTS_FILE,
    BEST_DIR,
    DETERMINISTIC,
    RUN_ID_FILE,
    SKIP_METRIC_PREFIXES,
    SKIP_METRICS,
    BestCheckpoint,
    MlflowTrainCallback,
    completed_training,
    log_outputs,
    log_step,
    mlflow_client,
    numeric_metrics,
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
    trial_generator,
)

__all__ = [
    "ATTEMPTS_FILE", "BEST_DIR", "BestCheckpoint", "DETERMINISTIC", "FailureLog", "GENERATED",
    "MlflowTrainCallback", "ORACLE",
    "RUN_ID_FILE", "ResourcesConfig", "SKIP_METRICS", "SKIP_METRIC_PREFIXES", "SchedulerConfig",
    "SpaceConfig", "SweepConfig", "SweepDataConfig", "SweepError", "SweepResult",
    "SyntheticConfig", "TrialOutcome", "TrialSettings", "Variant",
    "asha_scheduler", "base_depth_config", "check_params", "check_views", "collect_outcomes",
    "compare_sweep", "completed_training", "dotted", "evaluations_per_trial",
    "generate_missing_views", "generator_by_view", "log_outputs", "log_step", "max_concurrent",
    "missing_view_message", "mlflow_client", "needed_views", "numeric_metrics", "param_space",
    "prepare_data", "resolve_location", "resolve_path", "run_sweep", "sweep_trial", "train_sample_ids",
    "trial_footprint", "trial_generator", "trial_label", "trial_settings", "trial_use_gpu",
    "variant_label", "variants", "varying_keys",
]
