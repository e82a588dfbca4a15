from __future__ import annotations

import mlflow

from dms_ray import tracking
from dms_ray.sweep.compare import aggregate, runs_table, to_csv, to_markdown


def _log(label, backbone, epe_all, seed, experiment="abl"):
    with tracking.start_run(experiment, f"{backbone}-{label}-{seed}", nested=True,
                            params={"backbone": backbone, "label": label, "seed": seed}):
        tracking.log_metrics({"epe_all": epe_all, "epe_occ": 2 * epe_all, "epe_oof": 3 * epe_all,
                              "px3_all": 10 * epe_all, "px3_occ": 20.0, "px3_oof": 30.0})


def test_table_from_real_store(mlflow_uri, tmp_path):
    with tracking.start_run("abl", "sweep", params={"sweep.role": "parent"}) as parent:
        _log("r", "pasmnet", 2.0, 0)
        _log("r", "pasmnet", 1.0, 1)  # a repeat: averaged
        _log("r+ll+rr", "pasmnet", 1.2, 0)
        _log("r", "stereonet", 3.0, 0)
    with tracking.start_run("abl", "unrelated"):  # no backbone/label params: ignored
        tracking.log_metrics({"epe_all": 0.1})
    runs = runs_table("abl", mlflow_uri, parent_run_id=parent.info.run_id)
    assert len(runs) == 4
    rows = aggregate(runs)
    assert [(r.backbone, r.label, r.n) for r in rows] == [
        ("pasmnet", "r", 2), ("pasmnet", "r+ll+rr", 1), ("stereonet", "r", 1)]
    assert rows[0].values["epe_all"] == 1.5
    md = to_markdown(rows)
    assert "| r+ll+rr | 1 | **1.200** | **2.400** | **3.600** | **12.00** |" in md
    assert "| r | 2 | 1.500 |" in md
    assert to_csv(rows).splitlines()[0] == "backbone,views,n,epe_all,epe_occ,epe_oof,px3_all,px3_occ,px3_oof"


def test_compare_job_writes_files_and_logs_to_parent(mlflow_uri, tmp_path):
    from jobs.compare import main

    with tracking.start_run("abl2", "sweep", params={"sweep.role": "parent"}) as parent:
        _log("r", "gwcnet", 2.0, 0, "abl2")
        _log("r+c", "gwcnet", 1.0, 0, "abl2")
    assert main(["--experiment", "abl2", "--tracking-uri", mlflow_uri, "--output", str(tmp_path / "c")]) == 0
    for f in ("ablation.md", "ablation.csv", "ablation.png"):
        assert (tmp_path / "c" / f).stat().st_size > 0
    arts = [a.path for a in mlflow.MlflowClient(mlflow_uri).list_artifacts(parent.info.run_id, "compare")]
    assert sorted(arts) == ["compare/ablation.csv", "compare/ablation.md", "compare/ablation.png"]
