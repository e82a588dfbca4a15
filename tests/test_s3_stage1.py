"""Object storage for stage 1, the generator's training job: stereo shards (``--data``) read from
``s3://`` and the run's checkpoints (``--output``) kept in the bucket as whole objects, on the
local backend and on Ray Train; re-running resumes from the bucket and continues
``global_step``; ``--export`` fetches the checkpoint from it. Against moto's S3 server on
loopback (``tests/s3_server.py``). The tiny generator, 32x64 crops, a batch of 2, a step or two
each (a checkpoint is 114 MB, ~3 s to upload to moto); the Ray Train job is most of the file's
minute on 2 cores (cluster, workers and Ray Data starting)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from s3_server import BUCKET, all_keys, upload

from dms_ray.config import load_config
from dms_ray.data.synthetic_set import write_synthetic_shards
from dms_ray.generator.checkpoints import init_source, read_global_step
from dms_ray.generator.config import GeneratorJobConfig
from dms_ray.generator.data import TrainDataError, parquet_source, shard_files
from dms_ray.generator.loop import LocalContext, prepare, run_local
from dms_ray.train.staging import STAGING_PREFIX, staging_root

pytest.importorskip("moto.server")

S3 = f"s3://{BUCKET}"
ROOT = Path(__file__).resolve().parent.parent
FAST = ["train.batch_size=2", "train.effective_batch=2", "train.warmup_steps=1",
        "train.num_threads=1", "data.crop=[32, 64]", "checkpoint.every_steps=1",
        "checkpoint.keep=1", "val.every_steps=2", "val.max_samples=1", "val.steps=1",
        "val.views=[r_hat]", "tracking.enabled=false", "train.log_every=1"]


@pytest.fixture(scope="module")
def shards(s3_env, tmp_path_factory) -> dict[str, str]:
    """6 synthetic pairs (4 train, 2 val) in 3 parts, locally and the same bytes in the bucket."""
    root = tmp_path_factory.mktemp("s3_stage1")
    write_synthetic_shards(root / "shards", 6, 32, 64, seed=3, val_fraction=0.34, rows_per_file=2)
    return {"local": str(root / "shards"), "s3": upload(root / "shards", f"{S3}/shards")}


def job_config(data: str, output: str, steps: int) -> GeneratorJobConfig:
    return load_config(GeneratorJobConfig, ROOT / "conf" / "generator" / "tiny.yaml", [
        f"data.shards=[{data}]", f"output={output}", "backend=local",
        f"train.max_steps={steps}", *FAST])


def keys(prefix: str) -> set[str]:
    """The objects under ``prefix``, relative to it."""
    return {k.removeprefix(f"{prefix.removeprefix('s3://')}/") for k in all_keys(prefix)}


class Lines(logging.Handler):
    """The messages a logger gives while attached (INFO and up)."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


@pytest.fixture(scope="module")
def runs(shards) -> dict:
    """The local backend from the bucket's shards into ``s3://…/runs/a``: 1 step, then the
    same command with 2 steps (a resume); their results and the loop's log lines."""
    out = f"{S3}/runs/a"
    logger, lines = logging.getLogger("dms_ray.generator.loop"), Lines()
    level = logger.level
    logger.addHandler(lines)
    logger.setLevel(logging.INFO)
    try:
        first = run_local(job_config(shards["s3"], out, 1))
        keys_after_first = keys(out)
        again = run_local(job_config(shards["s3"], out, 2))
    finally:
        logger.removeHandler(lines)
        logger.setLevel(level)
    return {"out": out, "first": first, "keys_after_first": keys_after_first, "again": again,
            "log": lines.lines}


def test_local_backend_trains_from_the_bucket_into_it_and_resumes_from_it(shards, runs):
    # the shards are listed on the store (URIs) and read as the local copy reads
    parts = shard_files([shards["s3"]])
    assert parts == [f"{shards['s3']}/part-{i:05d}.parquet" for i in range(3)]
    s3_cfg, local_cfg = (job_config(shards[k], f"{S3}/runs/x", 1) for k in ("s3", "local"))
    got = next(LocalContext(s3_cfg).train_pairs(np.random.default_rng(0)))
    want = next(LocalContext(local_cfg).train_pairs(np.random.default_rng(0)))
    assert all(np.array_equal(a, b) for pa, pb in zip(got, want) for a, b in zip(pa, pb))
    # step 1: a checkpoint of whole objects in the bucket
    out, first, again = runs["out"], runs["first"], runs["again"]
    ckpt1, ckpt2 = (f"{out}/local/tiny/checkpoint_{n:08d}" for n in (1, 2))
    assert (first["global_step"], first["checkpoint"]) == (1, ckpt1)
    assert {f"local/tiny/checkpoint_00000001/{f}" for f in (
        "trainer_state.json", "train_state.pt", "dms.json",
        "unet/diffusion_pytorch_model.safetensors")} <= runs["keys_after_first"]
    # the same command with one more step resumed from the bucket's checkpoint
    assert f"resumed from {ckpt1} at global_step 1" in runs["log"]
    assert any("start step 1 / 2" in line for line in runs["log"])
    assert (again["global_step"], again["checkpoint"]) == (2, ckpt2)
    assert "val/r_hat_psnr" in again  # validated on the bucket's val split
    assert read_global_step(ckpt2) == 2
    found = keys(out)
    assert not [k for k in found if "checkpoint_00000001" in k]  # checkpoint.keep 1
    assert not [k for k in found if STAGING_PREFIX in k]
    assert not list(staging_root(f"{out}/local/tiny").glob(f"{STAGING_PREFIX}*"))
    assert not Path("s3:").exists()  # no URI was taken for a relative local path
    # train.init_from may name the run's output URI: its newest checkpoint's UNet
    assert init_source(out) == (f"{ckpt2}/unet/diffusion_pytorch_model.safetensors", 2)


def test_bad_locations_are_errors_naming_them(shards):
    with pytest.raises(TrainDataError, match=rf"{S3}/nothing: no such shard folder$"):
        shard_files([f"{S3}/nothing"])
    with pytest.raises(TrainDataError, match=r"s3://no-such-bucket/x: no such shard folder "
                                             r"\(bucket s3://no-such-bucket not found\)"):
        shard_files(["s3://no-such-bucket/x"])
    with pytest.raises(TrainDataError, match=r"shard folder nope://x/y: cannot be reached"):
        shard_files(["nope://x/y"])
    with pytest.raises(TrainDataError, match=r"--output s3://no-such-bucket/run: bucket "
                                             r"s3://no-such-bucket not found"):
        prepare(job_config(shards["s3"], "s3://no-such-bucket/run", 1))
    with pytest.raises(TrainDataError, match="different stores"):
        parquet_source(shard_files([shards["local"], shards["s3"]]))


@pytest.mark.ray
def test_ray_train_keeps_its_checkpoint_in_the_bucket_and_exports_from_it(
        shards, runs, s3_env, tmp_path):
    """``jobs/train_generator.py --backend ray`` (1 worker) on a local Ray cluster whose node
    has the S3 settings, on the output of :func:`runs`: Ray Data reads the bucket's shards,
    Ray Train's storage is the output's bucket, and the run resumes from the newest
    checkpoint there (the local backend's, step 2) to step 3; with ``checkpoint.keep=2`` Ray
    then holds one checkpoint, step 3's (a fresh start would have kept steps 2 and 3).
    ``--export`` fetches Ray's checkpoint from the bucket."""
    from local_cluster import LocalCluster

    out, export = runs["out"], tmp_path / "exported"
    cluster = LocalCluster([2])
    cluster.env.update(s3_env)
    cluster.start()
    try:
        job = cluster.run_job([
            "jobs/train_generator.py", "--config", "conf/generator/tiny.yaml", "--data",
            shards["s3"], "--output", out, "--backend", "ray", "--max-steps", "3",
            "--export", str(export), "scaling.workers=1", *FAST, "checkpoint.keep=2",
            "val.every_steps=0"])  # no val split to read: seconds of Ray Data on 2 cores
        log, _ = job.communicate(timeout=300)
    finally:
        cluster.stop()
    assert job.returncode == 0, log
    found = keys(out)
    ray_ckpts = sorted(k.removesuffix("/trainer_state.json") for k in found
                       if k.startswith("ray/tiny/checkpoint_") and k.endswith("/trainer_state.json"))
    assert len(ray_ckpts) == 1, sorted(found)
    ckpt = f"{out}/{ray_ckpts[0]}"
    assert read_global_step(ckpt) == 3
    assert f"{ray_ckpts[0]}/train_state.pt" in found
    assert f"done: global_step 3, checkpoint {ckpt}" in log
    assert read_global_step(runs["again"]["checkpoint"]) == 2  # the local backend's, untouched
    assert not [k for k in found if STAGING_PREFIX in k]
    info = json.loads((export / "dms.json").read_text())
    assert (info["global_step"], info["exported_from"]) == (3, ckpt)
    assert (export / "unet" / "diffusion_pytorch_model.safetensors").is_file()
