"""Both training jobs as they fail: ``jobs/train_generator.py`` (``backend=local``) and
``jobs/train_depth.py`` (``--in-process``) run as subprocesses, killed mid-run after their first
checkpoint. SIGKILL: re-running the same command resumes at the last checkpoint (the step
counter continues from it, the MLflow run too) and no staging or temp folder is left, in the
output or in the job's temp dir. SIGTERM: the job stops cleanly and its MLflow run ends KILLED.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from local_cluster import REPO, wait_for

from dms_ray.data.synthetic_set import write_synthetic_shards

pytestmark = [pytest.mark.faults]


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("faults_train") / "shards"
    write_synthetic_shards(folder, 10, 64, 128, seed=3, val_fraction=0.2)
    return folder


class Job:
    """A job script as a subprocess with its own temp dir (``TMPDIR``) and a log file."""

    def __init__(self, tmp: Path, args: list[str], uri: str) -> None:
        self.tmp = tmp / "systmp"
        self.tmp.mkdir(exist_ok=True)
        self.args, self.uri, self.runs = args, uri, 0
        self.env = {**os.environ, "TMPDIR": str(self.tmp), "OMP_NUM_THREADS": "1",
                    "PYTHONPATH": str(REPO), "MLFLOW_TRACKING_URI": uri}
        self.log_dir = tmp

    def start(self) -> subprocess.Popen:
        self.runs += 1
        self.log = self.log_dir / f"job{self.runs}.log"
        out = open(self.log, "w")  # the child keeps its own copy of the descriptor
        proc = subprocess.Popen([sys.executable, *self.args], cwd=REPO, env=self.env,
                                stdout=out, stderr=subprocess.STDOUT, text=True)
        out.close()
        return proc

    def output(self) -> str:
        return self.log.read_text()

    def leftover_temp(self) -> list[str]:
        """What the job left in its temp dir that looks like ours (checkpoint-sized folders)."""
        return sorted(p.name for p in self.tmp.iterdir()
                      if p.name.startswith("dms_") or any(p.rglob("*.pt")))


def checkpoint_steps(root: Path, state_file: str) -> list[int]:
    return sorted(int(json.loads((p / state_file).read_text())["global_step"])
                  for p in root.glob("checkpoint_*") if (p / state_file).is_file())


def staging(out: Path) -> list[Path]:
    return sorted([*out.rglob(".staging-*"), *out.rglob(".checkpoint_*.tmp")])


def kill_after_first_checkpoint(proc: subprocess.Popen, root: Path, out: Path, sig: int,
                                job: Job, mid_write_s: float = 4.0) -> bool:
    """Wait for the first checkpoint, then for a checkpoint being written (a staging folder) for
    up to ``mid_write_s``; send ``sig``. True if it hit a write in progress."""
    wait_for(lambda: any(root.glob("checkpoint_*")), 300, "the first checkpoint", proc)
    t0, mid_write = time.monotonic(), False
    while time.monotonic() - t0 < mid_write_s and proc.poll() is None:
        if staging(out):
            mid_write = True
            break
        time.sleep(0.01)
    assert proc.poll() is None, f"the job ended before it was killed:\n{job.output()}"
    proc.send_signal(sig)
    proc.wait(timeout=120)
    return mid_write


def mlflow_runs(uri: str) -> list:
    import mlflow

    client = mlflow.MlflowClient(uri)
    ids = [e.experiment_id for e in client.search_experiments()]
    return client.search_runs(ids) if ids else []


def _generator_args(shards: Path, out: Path, uri: str, steps: int) -> list[str]:
    return ["jobs/train_generator.py", "--config", "conf/generator/tiny.yaml", "--data", str(shards),
            "--output", str(out), "--max-steps", str(steps), "--backend", "local",
            "--tracking-uri", uri, "train.batch_size=2", "train.effective_batch=2",
            "data.crop=[32, 64]", "checkpoint.every_steps=1", "checkpoint.keep=3",
            "val.every_steps=0", "train.log_every=1", "train.warmup_steps=1", "train.num_threads=1"]


def _depth_args(shards: Path, out: Path, uri: str, steps: int) -> list[str]:
    return ["jobs/train_depth.py", "--config", "conf/depth/debug.yaml", "--data", str(shards),
            "--output", str(out), "--in-process", "--max-steps", str(steps), "--tracking-uri", uri,
            "train.checkpoint_every=1", "train.eval_every=0", "train.keep_last=3",
            "train.num_threads=1", "augment.prob=0.0"]


def test_sigkilled_generator_job_resumes_at_its_last_checkpoint(shards, tmp_path):
    out, uri, steps = (tmp_path / "out").resolve(), f"sqlite:///{tmp_path / 'mlflow.db'}", 5
    job = Job(tmp_path, _generator_args(shards, out, uri, steps), uri)
    root = out / "local" / "tiny"
    mid_write = kill_after_first_checkpoint(job.start(), root, out, signal.SIGKILL, job)
    kept = checkpoint_steps(root, "trainer_state.json")
    left = staging(out)
    last = max(kept)
    run_id = json.loads((root / f"checkpoint_{last:08d}" / "trainer_state.json").read_text())[
        "mlflow_run_id"]
    print(f"\ngenerator SIGKILL: mid-write {mid_write}; checkpoints {kept}; staging left "
          f"{[p.name for p in left]}; MLflow {[r.info.status for r in mlflow_runs(uri)]}")
    assert 1 <= last < steps
    assert [r.info.status for r in mlflow_runs(uri)] == ["RUNNING"]  # a SIGKILL: no handler ran

    again = job.start()
    assert again.wait(timeout=600) == 0, job.output()
    log = job.output()
    assert f"resumed from {root / f'checkpoint_{last:08d}'} at global_step {last}" in log, log
    assert f"start step {last} / {steps}" in log
    assert re.search(rf"step {last + 1} loss", log) and not re.search(r"\bstep 1 loss", log)
    assert f"done: global_step {steps}" in log
    if left:
        assert "a checkpoint folder a killed run left half-written" in log
    assert checkpoint_steps(root, "trainer_state.json") == [steps - 2, steps - 1, steps]
    assert staging(out) == [] and job.leftover_temp() == []
    runs = mlflow_runs(uri)  # the same run, RUNNING again, then FINISHED
    assert [(r.info.run_id, r.info.status) for r in runs] == [(run_id, "FINISHED")]
    print(f"generator rerun: checkpoints {checkpoint_steps(root, 'trainer_state.json')}; "
          f"staging left {staging(out)}; temp {job.leftover_temp()}")


def test_sigkilled_depth_job_resumes_at_its_last_checkpoint(shards, tmp_path):
    out, uri, steps = (tmp_path / "out").resolve(), f"sqlite:///{tmp_path / 'mlflow.db'}", 10
    job = Job(tmp_path, _depth_args(shards, out, uri, steps), uri)
    root = out / "checkpoints"
    mid_write = kill_after_first_checkpoint(job.start(), root, out, signal.SIGKILL, job,
                                            mid_write_s=2.0)
    kept = checkpoint_steps(root, "meta.json")
    left = staging(out)
    last = max(kept)
    run_id = json.loads((root / f"checkpoint_{last:08d}" / "meta.json").read_text())["mlflow_run_id"]
    print(f"\ndepth SIGKILL: mid-write {mid_write}; checkpoints {kept}; staging left "
          f"{[p.name for p in left]}; MLflow {[r.info.status for r in mlflow_runs(uri)]}")
    assert 1 <= last < steps
    assert [r.info.status for r in mlflow_runs(uri)] == ["RUNNING"]

    again = job.start()
    assert again.wait(timeout=600) == 0, job.output()
    log = job.output()
    assert f"resumed from {root / f'checkpoint_{last:08d}'} at global_step {last}" in log, log
    assert re.search(rf"step {last + 1}/{steps} loss", log) and f"step 1/{steps} loss" not in log
    assert f"train_depth: step {steps}," in log
    result = json.loads((out / "result.json").read_text())
    assert result["start_step"] == last and result["global_step"] == steps
    if left:
        assert "a checkpoint folder a killed run left half-written" in log
    assert checkpoint_steps(root, "meta.json") == [steps - 2, steps - 1, steps]
    assert staging(out) == [] and job.leftover_temp() == []
    assert not list(out.glob(".*.tmp"))  # result.json's temp file
    runs = mlflow_runs(uri)
    assert [(r.info.run_id, r.info.status) for r in runs] == [(run_id, "FINISHED")]
    print(f"depth rerun: checkpoints {checkpoint_steps(root, 'meta.json')}; staging left "
          f"{staging(out)}; temp {job.leftover_temp()}")


def test_sigterm_stops_the_depth_job_and_ends_its_run_killed(shards, tmp_path):
    out, uri = tmp_path / "out", f"sqlite:///{tmp_path / 'mlflow.db'}"
    job = Job(tmp_path, _depth_args(shards, out, uri, 500), uri)
    proc = job.start()
    kill_after_first_checkpoint(proc, out / "checkpoints", out, signal.SIGTERM, job,
                                mid_write_s=1.0)
    log = job.output()
    assert proc.returncode == 128 + signal.SIGTERM, log
    assert "train_depth: error: stopped by SIGTERM" in log
    runs = mlflow_runs(uri)
    assert [r.info.status for r in runs] == ["KILLED"], log
    assert runs[0].info.end_time is not None
    assert staging(out) == [] and job.leftover_temp() == []  # unwound: staging removed
    kept = checkpoint_steps(out / "checkpoints", "meta.json")
    assert kept and max(kept) < 500
    print(f"\ndepth SIGTERM: rc {proc.returncode}; checkpoints {kept}; staging left {staging(out)}")


def _train_worker_pids() -> set[int]:
    """Processes of Ray Train workers on this machine (their title names the actor class)."""
    import psutil

    pids = set()
    for p in psutil.process_iter(["cmdline"]):
        if any("RayTrainWorker" in part for part in (p.info["cmdline"] or [])):
            pids.add(p.pid)
    return pids


def registered(root: Path) -> list[int]:
    """Steps of the checkpoints Ray Train's controller has registered for the run in ``root``."""
    try:
        snap = json.loads((root / "checkpoint_manager_snapshot.json").read_text())
    except (OSError, ValueError):
        return []
    return sorted(int(c["metrics"]["global_step"]) for c in snap.get("checkpoint_results", []))


@pytest.mark.ray
def test_a_sigkilled_ray_train_worker_restarts_the_group_from_the_last_checkpoint(
        shards, tmp_path, ray_cluster, mlflow_uri):
    """``scaling.max_failures`` (Ray Train's ``FailureConfig``): one worker of a real 2-worker
    ``TorchTrainer`` is SIGKILLed after the first checkpoint; the group restarts on new worker
    processes, resumes from that checkpoint and finishes, in the same MLflow run."""
    import threading

    import mlflow

    from dms_ray.config import load_config
    from dms_ray.depth.config import DepthConfig
    from dms_ray.distributed.train_depth import train_depth

    steps = 40
    out = (tmp_path / "out").resolve()
    cfg = load_config(DepthConfig, REPO / "conf" / "depth" / "debug.yaml", [
        f"data.path={shards}", f"output={out}", f"tracking.tracking_uri={mlflow_uri}",
        "scaling.workers=2", "scaling.max_failures=1", f"train.max_steps={steps}",
        "train.batch_size=1", "train.checkpoint_every=2", "train.eval_every=0",
        "train.keep_last=20", "train.num_threads=1", "augment.prob=0.0"])
    root = out / "ray" / cfg.name
    before = _train_worker_pids()
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(train_depth(cfg)), daemon=True)
    thread.start()
    # Ray Train restarts from the last checkpoint its controller has registered (listed in
    # checkpoint_manager_snapshot.json); one still being reported when its worker dies is lost
    wait_for(lambda: registered(root), 300, "a registered Ray Train checkpoint")
    first = _train_worker_pids() - before
    killed_at = registered(root)
    assert len(first) == 2 and max(killed_at) < steps  # work remained
    victim = max(first)
    os.kill(victim, signal.SIGKILL)
    replacements: set[int] = set()

    def replaced() -> bool:
        replacements.update(_train_worker_pids() - before - first)
        return len(replacements) >= 2 or not thread.is_alive()

    wait_for(replaced, 300, "replacement Ray Train workers")
    thread.join(timeout=600)
    assert not thread.is_alive() and result, "training did not finish after the restart"
    assert len(replacements) == 2 and not replacements & first  # a new group ran
    assert result["global_step"] == steps
    assert min(killed_at) <= result["start_step"] <= max(killed_at)  # resumed, not from step 0
    client = mlflow.MlflowClient(mlflow_uri)
    runs = mlflow_runs(mlflow_uri)
    assert [(r.info.run_id, r.info.status) for r in runs] == [(result["mlflow_run_id"], "FINISHED")]
    logged = [m.step for m in client.get_metric_history(result["mlflow_run_id"], "loss")]
    assert max(logged) == steps and min(logged) <= min(killed_at)  # both attempts, one run
    print(f"\nkilled worker {victim} at checkpoints {killed_at}; replacements {sorted(replacements)}; "
          f"resumed at step {result['start_step']}; finished at {result['global_step']}")
