"""The MLflow run of a training job, the same for both jobs: rank 0 starts a new run (its
flattened config as params, nested under ``tracking.parent_run_id`` when a sweep asks) or, given
the run id a checkpoint recorded, continues that run (params and parent are already set); other
ranks, and ``tracking.enabled: false``, get a no-op. A driver that was stopped ends the run
KILLED (:func:`end_killed_run`); a SIGKILLed one leaves it RUNNING until the re-run continues it.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import Any

from dms_ray import tracking
from dms_ray.data import storage
from dms_ray.tracking import TrackingConfig

MetricLogger = Callable[[Mapping[str, float], int], None]


def training_run(t: TrackingConfig, name: str, rank: int, run_id: str | None,
                 params: Mapping[str, Any], tracking_uri: str | None
                 ) -> AbstractContextManager[Any]:
    """Rank 0's MLflow run (continued when ``run_id`` is known); a no-op elsewhere."""
    if rank != 0 or not t.enabled:
        return nullcontext(None)
    return tracking.start_run(t.experiment, t.run_name or name, tracking_uri=tracking_uri,
                              params=None if run_id else params,
                              parent_run_id=None if run_id else t.parent_run_id, run_id=run_id)


def metric_logger(run: Any) -> MetricLogger:
    """``log(metrics, step)`` into ``run``; a no-op without one (other ranks, tracking off)."""
    if run is None:
        return lambda metrics, step: None
    return lambda metrics, step: tracking.log_metrics(metrics, step=step)


def end_killed_run(t: TrackingConfig, checkpoint: Path | str | None, record: str,
                   tracking_uri: str | None) -> bool:
    """After the driver was stopped while workers trained: end KILLED the run whose id the
    newest ``checkpoint`` recorded (its ``record`` JSON file, key ``mlflow_run_id``) if it is
    still RUNNING. False when tracking is off or no checkpoint recorded a run (a run stopped
    before its first checkpoint stays RUNNING)."""
    if not t.enabled or checkpoint is None:
        return False
    run_id = json.loads(storage.read_bytes(storage.join(checkpoint, record))).get("mlflow_run_id")
    return tracking.end_run_if_running(run_id, "KILLED", tracking_uri)
