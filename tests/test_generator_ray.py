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
    shards = tmp_path / "shards"
    write_synthetic_shards(shards, 10, 32, 64, seed=5, val_fraction=0.2)
    items = [f"data.shards=[{shards}]", f"output={tmp_path / 'out'}",
             "scaling.num_workers=2", "scaling.cpus_per_worker=0.5",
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
