"""A sweep whose driver is SIGKILLed mid-sweep, re-run with the same command: the finished trial
is not run again, the unfinished one resumes from its checkpoint in its own MLflow run, and the
parent MLflow run continues (one parent, one nested run per trial)."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest
from local_cluster import LocalCluster, wait_for

pytestmark = [pytest.mark.ray, pytest.mark.faults]


@pytest.fixture(scope="module")
def cluster():
    c = LocalCluster([2]).start()
    yield c
    c.stop()


def _args(out: Path, uri: str) -> list[str]:
    return ["jobs/sweep.py", "--config", "conf/sweep/debug.yaml", "--output", str(out),
            "--tracking-uri", uri, "--no-compare", "space.backbone=[stereonet]",
            "data.synthetic.num=6", "depth.train.max_steps=60", "depth.train.eval_every=20",
            "depth.train.checkpoint_every=20", "depth.train.log_every=20"]


def _trials(out: Path) -> list[Path]:
    return sorted(out.glob("debug_*/trials/*"), key=lambda p: p.stat().st_mtime)


def _tune_finished(out: Path) -> int:
    """Trials Tune's saved experiment state records as TERMINATED: Tune saves it every few
    seconds, so a trial that just ended may still read RUNNING there (a driver killed then
    rightly runs it again on resume: the state it restores is the saved one)."""
    files = sorted(out.glob("debug_*/tune/debug/experiment_state-*.json"))
    try:
        trials = json.loads(files[-1].read_text())["trial_data"] if files else []
        return sum(json.loads(t[0])["status"] == "TERMINATED" for t in trials)
    except (OSError, ValueError, KeyError, IndexError):  # being written: read again later
        return 0


def _attempts(trial: Path) -> int:
    return len((trial / "attempts").read_text().splitlines())


def test_killed_sweep_driver_resumes_without_rerunning_finished_trials(cluster, tmp_path):
    import mlflow

    out, uri = tmp_path / "out", f"sqlite:///{tmp_path / 'mlflow.db'}"
    job = cluster.run_job(_args(out, uri))
    # the trials run one at a time: the second trial has a checkpoint -> the first finished,
    # and Tune's saved state says so
    wait_for(lambda: len(_trials(out)) == 2 and any(
        (_trials(out)[1] / "checkpoints").glob("checkpoint_*")) and _tune_finished(out) == 1,
        600, "trial 2's checkpoint with trial 1 recorded as finished", job)
    job.send_signal(signal.SIGKILL)
    job.wait(timeout=60)
    run_dirs = list(out.glob("debug_*"))
    assert len(run_dirs) == 1 and not (run_dirs[0] / "summary.json").exists()
    parent_id = (run_dirs[0] / "parent_run_id").read_text().strip()
    client = mlflow.MlflowClient(uri)
    first, second = _trials(out)
    second_run = (second / "mlflow_run_id").read_text().strip()
    assert client.get_run(second_run).info.status == "RUNNING"  # killed while work remained
    assert not (second / "result.json").exists()

    again = cluster.run_job(_args(out, uri))
    log, _ = again.communicate(timeout=900)
    assert again.returncode == 0, log
    assert "resuming" in log
    assert list(out.glob("debug_*")) == run_dirs  # the same sweep folder, no new sweep
    summary = json.loads((run_dirs[0] / "summary.json").read_text())
    assert summary["parent_run_id"] == parent_id
    assert sorted(t["status"] for t in summary["trials"]) == ["finished", "finished"]
    assert _attempts(first) == 1  # finished before the kill: not run again
    assert _attempts(second) == 2  # a replacement ran ...
    result = json.loads((second / "result.json").read_text())
    assert result["global_step"] == 60  # ... and finished the trial
    exp = client.get_experiment_by_name("dms-sweep-debug")
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("sweep.role") == "parent"]
    assert [r.info.run_id for r in parents] == [parent_id]
    assert parents[0].info.status == "FINISHED"
    nested = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent_id]
    assert len(nested) == 2 and {r.info.status for r in nested} == {"FINISHED"}
    assert second_run in {r.info.run_id for r in nested}  # the resumed trial kept its run
