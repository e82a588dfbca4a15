"""MLflow in one place: where runs are stored, how they are named, flat params, pictures.

Embedded default: a SQLite store at an absolute path under the run folder (``./runs`` or
``$DMS_RUNS_DIR``) with an explicit artifact location beside it. MLflow 3 refuses the plain file
store, and without an explicit artifact location a Ray job's artifacts land in Ray's temporary
working directory and vanish (docs/DESIGN.md, "Environment facts").

How a run ends: FINISHED, FAILED on an exception (``mlflow.start_run``'s own ``__exit__``),
KILLED on SIGINT, or on SIGTERM where the job's entry point turned it into an exception with
:func:`stop_signals`. A SIGKILL cannot be handled: the run stays RUNNING until the job is re-run
and resumes it (same run id, RUNNING again, then FINISHED).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import tempfile
import threading
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dms_ray.config import flatten

log = logging.getLogger(__name__)

MAX_PARAM_CHARS = 6000  # MLflow's limit for a param value


@dataclass(frozen=True)
class TrackingConfig:
    """The ``tracking:`` section of every job's config (each job sets its own ``experiment``
    default with ``field(default_factory=lambda: TrackingConfig(experiment=...))``)."""

    enabled: bool = True
    experiment: str = "dms"
    tracking_uri: str | None = None  # None: $MLFLOW_TRACKING_URI or sqlite under ./runs
    run_name: str | None = None  # None: the job picks one (output folder or config name)
    parent_run_id: str | None = None  # nest this run under another (one nested run per trial)
    image_every: int = 1  # log pictures at every n-th validation


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGINT, raised in the main thread by :func:`stop_signals`' handler."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # what a shell reports for a process killed by the signal


@contextmanager
def stop_signals(signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGINT)) -> Iterator[None]:
    """For the block, the first SIGTERM/SIGINT raises :class:`Interrupted` in the main thread,
    so every ``with`` unwinds: an MLflow run of :func:`start_run` ends KILLED, a checkpoint
    staging folder is removed. Later signals are ignored while that happens (SIGKILL still
    works). The previous handlers come back at the end. A no-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    stopping: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        if stopping:
            log.warning("%s again: already stopping (SIGKILL to force)", signal.Signals(signum).name)
            return
        stopping.append(signum)
        log.warning("%s: stopping (the MLflow run ends KILLED)", signal.Signals(signum).name)
        raise Interrupted(signum)

    previous = {s: signal.signal(s, handler) for s in signals}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def end_run_if_running(run_id: str | None, status: str = "KILLED",
                       tracking_uri: str | None = None) -> bool:
    """Set the status of run ``run_id`` if it is still RUNNING (a driver whose rank-0 worker,
    which held the run, was killed with it); True if it was changed."""
    if not run_id:
        return False
    import mlflow

    try:
        client = mlflow.MlflowClient(resolve_uri(tracking_uri))
        if client.get_run(run_id).info.status != "RUNNING":
            return False
        client.set_terminated(run_id, status=status)
        return True
    except Exception as exc:  # best effort, on the way out
        log.warning("could not end MLflow run %s as %s: %s", run_id, status, exc)
        return False


def runs_dir() -> Path:
    return Path(os.environ.get("DMS_RUNS_DIR", "runs")).expanduser().resolve()


def default_tracking_uri(root: str | Path | None = None) -> str:
    """``sqlite:////ABS/runs/mlflow.db`` (four slashes: an absolute path)."""
    root = Path(root).resolve() if root is not None else runs_dir()
    root.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{root / 'mlflow.db'}"


def artifact_root(tracking_uri: str) -> Path:
    """Artifacts of a SQLite store live beside the database file."""
    if tracking_uri.startswith("sqlite:///"):
        return Path(tracking_uri[len("sqlite:///"):]).resolve().parent / "mlartifacts"
    return runs_dir() / "mlartifacts"


def resolve_uri(tracking_uri: str | None) -> str:
    uri = tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") or default_tracking_uri()
    if uri.startswith("sqlite:///"):
        Path(uri[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
    return uri


def set_experiment(experiment: str, tracking_uri: str | None = None) -> str:
    """Point MLflow at ``tracking_uri`` and return the id of ``experiment``, creating it with an
    explicit artifact location for local stores."""
    import mlflow

    uri = resolve_uri(tracking_uri)
    mlflow.set_tracking_uri(uri)
    exp = mlflow.get_experiment_by_name(experiment)
    if exp is not None:
        mlflow.set_experiment(experiment_id=exp.experiment_id)
        return exp.experiment_id
    location = None
    if not uri.startswith(("http://", "https://", "databricks")):
        location = (artifact_root(uri) / experiment).as_uri()
    exp_id = mlflow.create_experiment(experiment, artifact_location=location)
    mlflow.set_experiment(experiment_id=exp_id)
    return exp_id


def git_revision(cwd: str | Path | None = None) -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=cwd or Path(__file__).parent,
            capture_output=True, text=True, timeout=5,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def flat_params(params: Mapping[str, Any] | Any) -> dict[str, str]:
    """Nested config or dataclass -> flat ``{"a.b": "value"}`` with MLflow-safe values."""
    flat = flatten(params)
    return {k: str(v)[:MAX_PARAM_CHARS] for k, v in flat.items()}


@contextmanager
def start_run(
    experiment: str,
    run_name: str | None = None,
    tracking_uri: str | None = None,
    params: Mapping[str, Any] | Any | None = None,
    nested: bool = False,
    tags: Mapping[str, str] | None = None,
    parent_run_id: str | None = None,
    run_id: str | None = None,
) -> Iterator[Any]:
    """An MLflow run with flat params and the git revision as a tag; yields the active run."""
    import mlflow

    exp_id = set_experiment(experiment, tracking_uri)
    all_tags = {"git_revision": git_revision(), **(tags or {})}
    if parent_run_id:
        all_tags["mlflow.parentRunId"] = parent_run_id
    with mlflow.start_run(
        run_id=run_id, experiment_id=exp_id, run_name=None if run_id else run_name,
        nested=nested, tags=all_tags,
    ) as run:
        if params:
            log_params(params)
        try:
            yield run
        except KeyboardInterrupt:  # SIGINT, or SIGTERM through stop_signals: not a failure
            mlflow.end_run("KILLED")  # mlflow's own __exit__ would say FAILED
            raise


def log_params(params: Mapping[str, Any] | Any) -> None:
    import mlflow

    items = list(flat_params(params).items())
    for i in range(0, len(items), 100):
        mlflow.log_params(dict(items[i : i + 100]))


def log_metrics(metrics: Mapping[str, float], step: int | None = None) -> None:
    import mlflow

    clean = {}
    for k, v in metrics.items():
        try:
            clean[k] = float(v)
        except (TypeError, ValueError):
            continue
    if clean:
        mlflow.log_metrics(clean, step=step)


def log_image(image: np.ndarray, name: str) -> None:
    """Log a uint8 (H, W, 3) RGB array as ``name`` (e.g. ``"views/sample_0.png"``)."""
    import mlflow

    from dms_ray.data.codec import encode_png

    path = Path(name)
    with tempfile.TemporaryDirectory() as tmp:
        file = Path(tmp) / path.name
        file.write_bytes(encode_png(np.ascontiguousarray(image)))
        mlflow.log_artifact(str(file), artifact_path=str(path.parent) if path.parent.parts else None)


def log_artifact(path: str | Path, artifact_path: str | None = None) -> None:
    import mlflow

    p = Path(path)
    if p.is_dir():
        mlflow.log_artifacts(str(p), artifact_path=artifact_path)
    else:
        mlflow.log_artifact(str(p), artifact_path=artifact_path)
