from __future__ import annotations

from dataclasses import dataclass, field

import mlflow
import numpy as np

from dms_ray import tracking


@dataclass(frozen=True)
class Inner:
    lr: float = 0.1


@dataclass(frozen=True)
class Cfg:
    views: tuple[str, ...] = ("r", "ll")
    train: Inner = field(default_factory=Inner)


def test_run_with_flat_params_metrics_and_image(mlflow_uri, tmp_path):
    img = np.zeros((8, 12, 3), np.uint8)
    img[:, :6, 0] = 255
    with tracking.start_run("exp-a", "run-1", params=Cfg()) as run:
        tracking.log_metrics({"loss": 0.5, "bad": "x"}, step=3)
        tracking.log_image(img, "pictures/sheet.png")
    got = mlflow.get_run(run.info.run_id)
    assert got.data.params == {"views": "r,ll", "train.lr": "0.1"}
    assert got.data.metrics == {"loss": 0.5}
    assert "git_revision" in got.data.tags
    # artifacts land under the store's folder, not a temporary working directory
    art = tmp_path / "mlartifacts" / "exp-a"
    files = list(art.rglob("sheet.png"))
    assert len(files) == 1 and files[0].stat().st_size > 0


def test_nested_runs_share_experiment(mlflow_uri):
    with tracking.start_run("exp-b", "parent") as parent:
        with tracking.start_run("exp-b", "child", nested=True) as child:
            pass
    c = mlflow.get_run(child.info.run_id)
    assert c.data.tags["mlflow.parentRunId"] == parent.info.run_id
    assert c.info.experiment_id == parent.info.experiment_id


def test_default_uri_is_absolute_sqlite(tmp_path, monkeypatch):
    monkeypatch.setenv("DMS_RUNS_DIR", str(tmp_path / "r"))
    uri = tracking.default_tracking_uri()
    assert uri == f"sqlite:///{tmp_path / 'r' / 'mlflow.db'}" and uri.startswith("sqlite:////")


def test_a_killed_training_driver_ends_the_run_its_checkpoint_recorded(tmp_path, mlflow_uri):
    """``dms_ray.train.runs.end_killed_run`` (both training jobs' driver on SIGTERM)."""
    import json

    import mlflow

    from dms_ray.tracking import TrackingConfig
    from dms_ray.train.runs import end_killed_run

    client = mlflow.MlflowClient(mlflow_uri)
    run = client.create_run(client.create_experiment("killed"))  # RUNNING, as a SIGKILL leaves it
    ckpt = tmp_path / "checkpoint_00000004"
    ckpt.mkdir()
    (ckpt / "meta.json").write_text(json.dumps({"global_step": 4, "mlflow_run_id": run.info.run_id}))
    on, off = TrackingConfig(experiment="killed"), TrackingConfig(experiment="killed", enabled=False)
    assert not end_killed_run(off, ckpt, "meta.json", mlflow_uri)
    assert not end_killed_run(on, None, "meta.json", mlflow_uri)
    assert client.get_run(run.info.run_id).info.status == "RUNNING"
    assert end_killed_run(on, ckpt, "meta.json", mlflow_uri)
    assert client.get_run(run.info.run_id).info.status == "KILLED"
    assert not end_killed_run(on, ckpt, "meta.json", mlflow_uri)  # already ended
