"""The generation job as it fails on a cluster: processes killed mid-run on real local Ray
clusters (one or two nodes), the driver run as ``jobs/generate.py``. Done means every
(sample, view) is on disk exactly once and ``summary.json`` says what the folder holds."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest
from local_cluster import LocalCluster, wait_for

from dms_ray.data.shards import part_files, read_table
from dms_ray.data.synthetic_set import write_synthetic_shards

pytestmark = [pytest.mark.faults, pytest.mark.ray]

VIEWS = ("ll", "rr")
N = 16


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("faults") / "shards"
    write_synthetic_shards(folder, N, 48, 96, seed=3)
    return folder


def _args(shards: Path, out: Path, *extra: str) -> list[str]:
    return ["jobs/generate.py", "--input", str(shards), "--output", str(out), "--views", ",".join(VIEWS),
            "--steps", "6", "batch_size=2", "pictures=0", "tracking.enabled=no", *extra]


def _parts(out: Path) -> int:
    views = out / "views"
    return len(part_files(views)) if views.is_dir() else 0


def assert_exactly_once(out: Path) -> dict:
    """Every (sample, view) once, nothing left half-written, and the summary equals the folder."""
    table = read_table(out / "views", columns=["sample_id", "view"])
    pairs = list(zip(table.column("sample_id").to_pylist(), table.column("view").to_pylist()))
    assert len(pairs) == len(set(pairs)), f"duplicate rows: {len(pairs) - len(set(pairs))}"
    assert len(set(pairs)) == N * len(VIEWS)
    assert not list(out.rglob("*.tmp")), "temporary files left behind"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed"] == 0 and summary["aborted"] == ""
    assert summary["written"] + summary["skipped"] == summary["inputs"] == N
    assert summary["duplicates_removed"] == 0  # no unit was written twice
    return summary


def kill_while_work_remains(out: Path, job, kill) -> int:
    """Wait for the first part, check the job still has units to write, then ``kill()``;
    the number of parts on disk at the kill (fewer than the job's units: work remained)."""
    wait_for(lambda: _parts(out) >= 1, 300, "the first part", job)
    done = _parts(out)
    assert job.poll() is None and done < N // 2, f"nothing left to kill: {done} parts"
    kill()
    return done


@pytest.fixture(scope="module")
def one_node():
    cluster = LocalCluster([2]).start()
    yield cluster
    cluster.stop()


def test_killed_actor_is_replaced_and_its_unit_written_once(one_node, shards, tmp_path):
    out = tmp_path / "out"
    job = one_node.run_job(_args(shards, out, "actors=1"))
    killed = []  # SIGKILL the generating actor while units remain
    kill_while_work_remains(out, job, lambda: killed.append(one_node.kill("MapBatches(ViewWriter)")))
    assert killed[0] >= 1
    log, _ = job.communicate(timeout=600)
    assert job.returncode == 0, log
    summary = assert_exactly_once(out)
    assert summary["views"] == N * len(VIEWS) and summary["written"] == N
    assert len(summary["workers"]) >= 2, summary["workers"]  # a replacement actor wrote units


def test_killed_driver_then_rerun_completes_without_duplicates(one_node, shards, tmp_path):
    out = tmp_path / "out"
    job = one_node.run_job(_args(shards, out, "actors=1"))
    kill_while_work_remains(out, job, lambda: job.send_signal(signal.SIGKILL))
    assert job.wait(timeout=60) == -signal.SIGKILL  # killed, not finished
    done_before = _parts(out)
    assert not (out / "summary.json").exists()
    again = one_node.run_job(_args(shards, out, "actors=1"))
    log, _ = again.communicate(timeout=600)
    assert again.returncode == 0, log
    summary = assert_exactly_once(out)
    assert summary["skipped"] >= 2 * done_before - 2  # what the killed run wrote is kept
    assert summary["written"] == N - summary["skipped"]


@pytest.fixture(scope="module")
def two_nodes():
    cluster = LocalCluster([1, 1]).start()
    yield cluster
    cluster.stop()


def test_two_nodes_two_actors_both_generate(two_nodes, shards, tmp_path):
    out = tmp_path / "out"
    job = two_nodes.run_job(_args(shards, out, "actors=2", "cpus_per_actor=0.5"))
    log, _ = job.communicate(timeout=600)
    assert job.returncode == 0, log
    summary = assert_exactly_once(out)
    assert len(summary["workers"]) == 2, summary["workers"]
    assert all(n >= 2 for n in summary["workers"].values()), summary["workers"]  # a real share each


def test_actors_that_leave_no_room_for_decoding_are_refused_not_hung(two_nodes, shards, tmp_path):
    job = two_nodes.run_job(_args(shards, tmp_path / "out", "actors=2", "cpus_per_actor=1"))
    log, _ = job.communicate(timeout=300)
    assert job.returncode != 0
    assert "would wait forever" in log and "What fits: actors=1" in log, log


def test_lost_node_costs_only_a_rerun_of_its_units(two_nodes, shards, tmp_path):
    out = tmp_path / "out"
    job = two_nodes.run_job(_args(shards, out, "actors=2", "cpus_per_actor=0.5"))
    killed = []  # the second node's raylet, while units remain
    kill_while_work_remains(out, job, lambda: killed.append(two_nodes.kill_node(1)))
    assert killed == [1]
    log, _ = job.communicate(timeout=600)
    assert job.returncode == 0, log
    summary = assert_exactly_once(out)
    assert summary["written"] == N


def test_a_second_job_on_the_same_folder_is_refused_and_the_first_finishes(one_node, shards,
                                                                          tmp_path):
    import time

    out = tmp_path / "out"
    first = one_node.run_job(_args(shards, out, "actors=1"))
    wait_for(lambda: (out / ".dms-ray-lease.json").is_file(), 300, "the first job's lease", first)
    t0 = time.monotonic()
    second = one_node.run_job(_args(shards, out, "actors=1"))
    log2, _ = second.communicate(timeout=120)
    refused_after = time.monotonic() - t0
    assert second.returncode == 2, log2
    assert "another job is writing this output folder" in log2 and "pid" in log2, log2
    assert refused_after < 60, refused_after  # seconds (most of it Python imports), not a run
    assert first.poll() is None  # the refusal did not disturb the first job
    log1, _ = first.communicate(timeout=600)
    assert first.returncode == 0, log1
    summary = assert_exactly_once(out)
    assert summary["written"] == N
    assert not (out / ".dms-ray-lease.json").exists()  # released at the end


def test_an_aborted_pipeline_is_accounted_for_and_fails_the_job(one_node, shards, tmp_path):
    """Every actor fails to load the model (a truncated text-encoder file the driver's checks
    do not read): Ray Data stops the pipeline; the job still writes its summary and error rows, ends
    its MLflow run FAILED with the reason, and exits 1."""
    import shutil

    import mlflow

    from dms_ray.generate.plan import model_folder

    model = tmp_path / "broken_tiny"
    shutil.copytree(model_folder("tiny"), model)
    weights = model / "text_encoder" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:200])
    out, uri = tmp_path / "out", f"sqlite:///{tmp_path / 'mlflow.db'}"
    args = [a for a in _args(shards, out, "actors=1") if a != "tracking.enabled=no"]
    job = one_node.run_job([*args, "--model", str(model), "--tracking-uri", uri])
    log, _ = job.communicate(timeout=600)
    assert job.returncode == 1, log
    summary = json.loads((out / "summary.json").read_text())
    assert summary["aborted"] and summary["written"] == 0 and summary["failed"] == N
    errors = (out / "errors" / "errors.csv").read_text().splitlines()
    assert len(errors) == N + 1 and all(",lost," in line for line in errors[1:])
    (run,) = mlflow.MlflowClient(uri).search_runs(
        [mlflow.MlflowClient(uri).get_experiment_by_name("dms-generate").experiment_id])
    assert run.info.status == "FAILED" and run.data.tags["aborted"]
