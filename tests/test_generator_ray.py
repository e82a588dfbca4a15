"""A 2-worker CPU TorchTrainer run of the generator job on a local Ray cluster (DDP, resume)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dms_ray.config import load_config
from dms_ray.data.synthetic_set import write_synthetic_shards
from dms_ray.distributed.train_generator import run_ray
from dms_ray.generator.checkpoints import read_global_step
from dms_ray.generator.config import GeneratorJobConfig


@pytest.mark.ray
def test_two_worker_torch_trainer_trains_checkpoints_and_resumes(ray_cluster, tmp_path):
    """2 workers on the 2-CPU test cluster with the default ``cpus_per_worker=auto``: they get
    0.5 CPU each and leave a whole CPU for the Parquet reads (at 1 CPU each the reads never ran
    and the job waited forever)."""
    shards = tmp_path / "shards"
    write_synthetic_shards(shards, 10, 32, 64, seed=5, val_fraction=0.2)
    items = [f"data.shards=[{shards}]", f"output={tmp_path / 'out'}",
             "scaling.workers=2",
             "train.batch_size=2", "train.effective_batch=4", "train.max_steps=2",
             "train.warmup_steps=1", "train.num_threads=1", "data.crop=[32, 64]",
             "checkpoint.every_steps=2", "val.every_steps=2", "val.max_samples=1",
             "val.steps=1", "val.views=[r_hat, l_hat]", "tracking.enabled=false"]
    cfg = load_config(GeneratorJobConfig, "conf/generator/tiny.yaml", items)
    assert cfg.global_batch == 4
    result = run_ray(cfg)
    assert result["global_step"] == 2 and "val/r_hat_psnr" in result
    ckpt = Path(result["checkpoint"])
    assert read_global_step(ckpt) == 2 and (ckpt / "unet" / "config.json").is_file()
    assert str(ckpt).startswith(str(tmp_path / "out" / "ray" / "tiny"))
    # the same command with a higher step limit resumes and continues the step count
    again = run_ray(load_config(GeneratorJobConfig, "conf/generator/tiny.yaml",
                                [*items, "train.max_steps=3", "checkpoint.every_steps=1"]))
    assert read_global_step(again["checkpoint"]) == 3
    # checkpoints were staged inside the output and their staging folders removed after Ray copied them
    assert not list((tmp_path / "out").rglob(".staging-*"))


@pytest.mark.ray
def test_workers_that_would_starve_the_data_reads_are_refused_in_seconds(ray_cluster, tmp_path):
    import time

    from dms_ray.distributed.cluster import ResourceError

    shards = tmp_path / "shards"
    write_synthetic_shards(shards, 4, 32, 64, seed=5, val_fraction=0.25)
    cfg = load_config(GeneratorJobConfig, "conf/generator/debug.yaml", [
        f"data.shards=[{shards}]", f"output={tmp_path / 'out'}", "scaling.workers=2",
        "train.effective_batch=4", "scaling.cpus_per_worker=1", "tracking.enabled=false"])
    t0 = time.perf_counter()
    with pytest.raises(ResourceError, match=r"2 Ray Train worker\(s\) x 1 CPU do not leave 1 CPU "
                                            r"free .* What fits: cpus_per_worker=0.5 or 1 worker"):
        run_ray(cfg)
    assert time.perf_counter() - t0 < 30
    assert not list((tmp_path / "out").rglob("checkpoint_*"))  # refused before any training
