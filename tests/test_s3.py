"""Object storage (issue 27): the storage layer, the lease and the generation job against a real
S3-compatible server started on loopback (moto's server mode), the job run as
``jobs/generate.py --input s3://… --output s3://…`` on a local Ray cluster, with an actor
killed mid-run. Done means every (sample, view) is in the bucket exactly once and
``summary.json`` (an object) says what the prefix holds."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from local_cluster import LocalCluster, wait_for
from s3_server import BUCKET, all_keys, upload

from dms_ray.data import storage
from dms_ray.data.shards import read_table
from dms_ray.data.synthetic_set import write_synthetic_shards
from dms_ray.generate import lease as lease_mod

pytest.importorskip("moto.server")

VIEWS = ("ll", "rr")
N = 8


def test_storage_round_trip_through_s3(s3_env):
    base = f"s3://{BUCKET}/roundtrip"
    storage.write_bytes(storage.join(base, "a", "one.parquet"), b"1")
    storage.write_bytes(storage.join(base, "a", "two.parquet"), b"22")
    storage.write_bytes(storage.join(base, "a", ".hidden.parquet"), b"h")
    storage.write_bytes(storage.join(base, "a", "sub", "deep.parquet"), b"d")
    assert storage.read_bytes(f"{base}/a/two.parquet") == b"22"
    storage.write_bytes(f"{base}/a/two.parquet", b"333")  # one PUT replaces the object
    assert storage.read_bytes(f"{base}/a/two.parquet") == b"333"
    assert storage.list_files(f"{base}/a/") == [f"{base}/a/one.parquet", f"{base}/a/two.parquet"]
    assert storage.list_files(f"{base}/nothing") == []
    assert storage.is_dir(f"{base}/a") and storage.is_file(f"{base}/a/one.parquet")
    assert not storage.exists(f"{base}/a/three.parquet")
    with pytest.raises(FileNotFoundError):
        storage.read_bytes(f"{base}/a/three.parquet")
    storage.move(f"{base}/a/one.parquet", f"{base}/b/one.parquet")
    assert storage.read_bytes(f"{base}/b/one.parquet") == b"1"
    assert not storage.exists(f"{base}/a/one.parquet")
    storage.delete(f"{base}/b/one.parquet")
    storage.delete(f"{base}/b/one.parquet")  # missing_ok
    storage.delete_tree(f"{base}/a")
    assert all_keys(base) == []


def test_lease_on_an_object_store(s3_env, monkeypatch):
    out = f"s3://{BUCKET}/leased"
    monkeypatch.setattr(lease_mod, "SETTLE", 0.05)
    first = lease_mod.acquire(out, heartbeat=False)
    path = storage.join(out, lease_mod.LEASE_FILE)
    assert lease_mod.read_holder(path).job_id == first.job_id
    with pytest.raises(lease_mod.LeaseHeldError, match="another job is writing"):
        lease_mod.acquire(out, heartbeat=False)
    first.heartbeat()
    first.release()
    assert not storage.exists(path)
    # a holder on another host whose heartbeat is older than stale_after is dead: taken over
    dead = lease_mod.Holder("deadbeef0000", "other-host", 1, "python jobs/generate.py",
                            time.time() - 500, time.time() - 500)
    storage.write_bytes(path, json.dumps(dead.__dict__).encode())
    second = lease_mod.acquire(out, heartbeat=False, stale_after=60)
    assert lease_mod.read_holder(path).job_id == second.job_id
    with pytest.raises(lease_mod.LeaseLostError):  # overwritten by someone: found at the heartbeat
        storage.write_bytes(path, json.dumps(dead.__dict__).encode())
        second.heartbeat()
    second.release()
    assert storage.exists(path)  # not ours any more: left alone


@pytest.fixture(scope="module")
def shards(s3_env, tmp_path_factory) -> str:
    local = tmp_path_factory.mktemp("s3") / "shards"
    write_synthetic_shards(local, N, 48, 96, seed=3, rows_per_file=3)
    uri = f"s3://{BUCKET}/shards"
    for f in sorted(local.glob("*.parquet")):
        storage.write_bytes(storage.join(uri, f.name), f.read_bytes())
    return uri


@pytest.fixture(scope="module")
def model_uri(s3_env) -> str:
    from dms_ray.generator.folders import ASSETS

    return upload(ASSETS / "tiny", f"s3://{BUCKET}/models/tiny-copy")


@pytest.fixture(scope="module")
def cluster(s3_env, tmp_path_factory):
    c = LocalCluster([2])
    c.env.update(s3_env)  # the driver, the actors and the tasks reach the server
    c.env[storage.CACHE_ENV] = str(tmp_path_factory.mktemp("model-cache"))  # --model s3:// copies
    c.start()
    yield c
    c.stop()


def _args(shards: str, out: str, *extra: str) -> list[str]:
    return ["jobs/generate.py", "--input", shards, "--output", out, "--views", ",".join(VIEWS),
            "--steps", "4", "batch_size=2", "pictures=1", "tracking.enabled=no", "actors=1",
            *extra]


def assert_exactly_once(out: str) -> dict:
    table = read_table(storage.join(out, "views"), columns=["sample_id", "view"])
    pairs = list(zip(table.column("sample_id").to_pylist(), table.column("view").to_pylist()))
    assert len(pairs) == len(set(pairs)) == N * len(VIEWS), f"{len(pairs)} rows"
    assert not [k for k in all_keys(out) if k.endswith(".tmp")]
    summary = json.loads(storage.read_bytes(storage.join(out, "summary.json")))
    assert summary["failed"] == 0 and summary["aborted"] == "", summary
    assert summary["written"] + summary["skipped"] == summary["inputs"] == N
    assert summary["duplicates_removed"] == 0
    return summary


@pytest.mark.ray
def test_generate_from_s3_to_s3_then_rerun_skips_everything(cluster, shards, model_uri):
    out = f"s3://{BUCKET}/views-a"
    job = cluster.run_job(_args(shards, out, "--model", model_uri))  # the model from the bucket too
    log, _ = job.communicate(timeout=600)
    assert job.returncode == 0, log
    summary = assert_exactly_once(out)
    assert summary["written"] == N and summary["views"] == N * len(VIEWS)
    manifest = json.loads(storage.read_bytes(storage.join(out, "manifest.json")))
    assert manifest["generator"].startswith("tiny-copy-") and manifest["model"] == model_uri
    for name in ("manifest.json", "config.yaml", "errors/errors.csv"):
        assert storage.is_file(storage.join(out, name)), name
    assert storage.list_files(storage.join(out, "pictures"), ".png")  # written as objects
    assert not storage.exists(storage.join(out, lease_mod.LEASE_FILE))  # released
    again = cluster.run_job(_args(shards, out, "--model", model_uri))
    log, _ = again.communicate(timeout=600)
    assert again.returncode == 0, log
    summary = assert_exactly_once(out)
    assert summary["skipped"] == N and summary["views"] == 0


@pytest.mark.ray
@pytest.mark.faults
def test_killed_actor_writing_to_s3_then_rerun_each_view_once(cluster, shards):
    out = f"s3://{BUCKET}/views-b"
    views = storage.join(out, "views")
    job = cluster.run_job(_args(shards, out, "pictures=0"))
    wait_for(lambda: len(storage.list_files(views)) >= 1, 300, "the first part", job)
    done = len(storage.list_files(views))
    assert job.poll() is None and done < N // 2, f"nothing left to kill: {done} parts"
    assert cluster.kill("MapBatches(ViewWriter)") >= 1
    log, _ = job.communicate(timeout=600)
    assert job.returncode == 0, log
    summary = assert_exactly_once(out)
    assert summary["written"] == N
    again = cluster.run_job(_args(shards, out, "pictures=0"))
    log, _ = again.communicate(timeout=600)
    assert again.returncode == 0, log
    summary = assert_exactly_once(out)
    assert summary["skipped"] == N and summary["views"] == 0


def test_a_layout_from_a_uri_is_refused(s3_env):
    from dms_ray.generate.inputs import detect_dataset

    with pytest.raises(FileNotFoundError):
        detect_dataset(f"s3://{BUCKET}/no-such-prefix")
    storage.write_bytes(f"s3://{BUCKET}/layout/left/0.png", b"x")
    with pytest.raises(ValueError, match="URI input must hold stereo shards"):
        detect_dataset(f"s3://{BUCKET}/layout")


def test_uri_helpers_keep_local_paths_local(tmp_path: Path):
    assert storage.location(str(tmp_path)) == tmp_path
    assert storage.location(f"file://{tmp_path}") == tmp_path
    assert storage.join(tmp_path, "a", "b") == tmp_path / "a" / "b"
    assert storage.join("s3://b/p/", "views", "x.parquet") == "s3://b/p/views/x.parquet"
    assert storage.join("s3://b/p?scheme=http", "v") == "s3://b/p/v?scheme=http"
    assert storage.parent("s3://b/p/v") == "s3://b/p" and storage.name("s3://b/p/v.json") == "v.json"
    assert not storage.is_uri("C:/data") and storage.is_uri("gs://bucket/x")
