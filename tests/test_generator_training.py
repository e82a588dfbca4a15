"""The DMS training step, augmentation, checkpoints/resume and the job's input checks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dms_ray.config import ConfigError, load_config
from dms_ray.data.synthetic_set import write_synthetic_shards
from dms_ray.generator.batches import augment_batch, mirror_swap, random_crop_pair
from dms_ray.generator.checkpoints import read_global_step
from dms_ray.generator.config import GeneratorJobConfig
from dms_ray.generator.data import TrainDataError, shard_files
from dms_ray.generator.loop import prepare, run_local
from dms_ray.generator.model import load
from dms_ray.generator.tiny import build_tiny
from dms_ray.generator.training import (
    EMA,
    StepSettings,
    both_directions,
    diffusion_target,
    make_train_state,
    train_step,
)


def shifted_pair(rng: np.random.Generator, h: int, w: int, d: int) -> tuple[np.ndarray, ...]:
    """A constant-disparity pair: right(u) = left(u + d), i.e. left x is seen at x - d."""
    base = (rng.random((h, w + d, 3)) * 255).astype(np.uint8)
    return base[:, :w], base[:, d:]


def test_both_directions_pairs_sources_with_targets_and_prompts():
    zl, zr = torch.zeros(2, 1, 1, 1), torch.ones(2, 1, 1, 1)
    ref, tgt, prompts = both_directions(zl, zr)
    assert prompts == ["to right", "to right", "to left", "to left"]
    assert ref[:2].eq(0).all() and tgt[:2].eq(1).all()  # left -> right
    assert ref[2:].eq(1).all() and tgt[2:].eq(0).all()  # right -> left


def test_diffusion_targets():
    from diffusers import DDPMScheduler

    s = DDPMScheduler(num_train_timesteps=1000)
    x0, eps, t = torch.randn(2, 3, 4, 4), torch.randn(2, 3, 4, 4), torch.tensor([0, 999])
    assert torch.equal(diffusion_target(s, x0, eps, t, "epsilon"), eps)
    assert torch.equal(diffusion_target(s, x0, eps, t, "sample"), x0)
    torch.testing.assert_close(diffusion_target(s, x0, eps, t, "v_prediction"),
                               s.get_velocity(x0, eps, t))


def test_mirror_swap_keeps_a_valid_stereo_pair():
    # left pixel x is seen in the right view at x - d: after flipping, the new left's pixel x'
    # is seen in the new right at x' - d again.
    rng = np.random.default_rng(0)
    left, right = shifted_pair(rng, 4, 20, 3)
    assert np.array_equal(left[:, 3:], right[:, :-3])
    nl, nr = mirror_swap(left, right)
    assert np.array_equal(nl[:, 3:], nr[:, :-3])


def test_random_crop_takes_the_same_window_and_pads_small_frames():
    rng = np.random.default_rng(0)
    left = np.arange(10 * 12 * 3, dtype=np.uint8).reshape(10, 12, 3)
    right = left + 1
    cl, cr = random_crop_pair(left, right, (4, 5), rng)
    assert cl.shape == (4, 5, 3) and np.array_equal(cr, cl + 1)
    pl, _ = random_crop_pair(left, right, (16, 12), rng)  # bigger than the frame: edge-padded
    assert pl.shape == (16, 12, 3) and np.array_equal(pl[:10], left)
    assert np.array_equal(pl[15], left[9])
    batch = augment_batch([(left, right)] * 3, (8, 8), rng)
    assert batch["left"].shape == (3, 3, 8, 8) and batch["left"].min() >= -1


def test_ema_follows_with_warmup():
    m = torch.nn.Linear(2, 1, bias=False)
    ema = EMA(m, decay=0.9)
    with torch.no_grad():
        m.weight.fill_(1.0)
    start = ema.shadow["weight"].clone()
    ema.update(m)  # warm-up decay (1 + 0) / (10 + 0) = 0.1
    torch.testing.assert_close(ema.shadow["weight"], 0.1 * start + 0.9)
    state = ema.state_dict()
    other = EMA(m, decay=0.5)
    other.load_state_dict(state)
    assert other.num_updates == 1 and other.decay == 0.9


def test_loss_falls_on_a_fixed_batch():
    torch.manual_seed(0)
    model = build_tiny(seed=0)
    s = StepSettings(lr=1e-3, warmup_steps=1, ema_decay=0.0)
    state = make_train_state(model.unet, s)
    sched = model.make_scheduler("ddpm")
    rng = np.random.default_rng(0)
    pairs = [shifted_pair(rng, 16, 32, 2) for _ in range(2)]
    batch = augment_batch(pairs, (16, 32), rng, mirror=False)
    losses = []
    for i in range(30):
        g = torch.Generator().manual_seed(i % 3)  # a fixed set of noises / timesteps
        losses.append(train_step(model, model.unet, sched, state, [batch], s, g)["loss"])
    assert state.global_step == 30
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])


def test_gradient_accumulation_needs_the_right_number_of_micro_batches():
    model = build_tiny(seed=0)
    s = StepSettings(grad_accum=2)
    state = make_train_state(model.unet, s)
    rng = np.random.default_rng(0)
    batch = augment_batch([shifted_pair(rng, 16, 32, 2)], (16, 32), rng)
    with pytest.raises(ValueError, match="grad_accum"):
        train_step(model, model.unet, model.make_scheduler(), state, [batch], s)
    out = train_step(model, model.unet, model.make_scheduler(), state, [batch, batch], s)
    assert state.global_step == 1 and np.isfinite(out["loss"])


# --------------------------------------------------------------------------------------------
# the job (local backend: the same loop Ray workers run)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards") / "syn"
    write_synthetic_shards(out, 6, 32, 64, seed=3, val_fraction=0.34)
    return out


def job_config(shards, output, **over) -> GeneratorJobConfig:
    items = [f"data.shards=[{shards}]", f"output={output}", "backend=local",
             "train.batch_size=2", "train.effective_batch=2", "train.max_steps=2",
             "train.warmup_steps=1", "data.crop=[32, 64]", "checkpoint.every_steps=2",
             "checkpoint.keep=2", "val.every_steps=2", "val.max_samples=1", "val.steps=1",
             "tracking.enabled=false", "train.log_every=1"]
    items += [f"{k}={v}" for k, v in over.items()]
    return load_config(GeneratorJobConfig, "conf/generator/tiny.yaml", items)


def test_resume_continues_global_step(shards, tmp_path):
    out = tmp_path / "run"
    first = run_local(job_config(shards, out))
    assert first["global_step"] == 2
    assert read_global_step(first["checkpoint"]) == 2
    assert "val/r_hat_psnr" in first and "val/c_psnr" in first
    second = run_local(job_config(shards, out, **{"train.max_steps": 4}))
    assert read_global_step(second["checkpoint"]) == 4
    state = json.loads((tmp_path / "run/local/tiny/checkpoint_00000004/trainer_state.json")
                       .read_text())
    assert state["global_step"] == 4
    kept = sorted(p.name for p in (out / "local" / "tiny").glob("checkpoint_*"))
    assert kept == ["checkpoint_00000002", "checkpoint_00000004"]
    # the checkpoint is a loadable DMS model folder (EMA weights in unet/)
    model = load(second["checkpoint"])
    assert model.unet.config.in_channels == 96
    assert model.info["global_step"] == 4


def test_no_shards_is_a_clear_error_before_training(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(TrainDataError, match="no .parquet"):
        shard_files([str(tmp_path / "empty")])
    with pytest.raises(TrainDataError, match="no such shard folder"):
        prepare(job_config(tmp_path / "missing", tmp_path / "o"))
    with pytest.raises(TrainDataError, match="--data"):
        shard_files([])


def test_a_validation_split_that_selects_nothing_is_an_error_naming_the_splits(shards, tmp_path):
    from dms_ray.generator.loop import LocalContext

    ctx = LocalContext(job_config(shards, tmp_path / "o", **{"data.val_split": "training"}))
    with pytest.raises(TrainDataError, match=r"data.val_split 'training' selects no row .*"
                                             r"its splits: train, val"):
        ctx.val_samples()
    assert len(LocalContext(job_config(shards, tmp_path / "o")).val_samples()) == 1


def test_bad_model_folder_is_refused_before_training(shards, tmp_path):
    from dms_ray.generator.model import ModelLoadError

    (tmp_path / "sd" / "unet").mkdir(parents=True)
    cfg = job_config(shards, tmp_path / "o", **{"model.pretrained": str(tmp_path / "sd")})
    with pytest.raises(ModelLoadError, match="vae"):
        prepare(cfg)


def test_effective_batch_is_checked():
    with pytest.raises(ConfigError, match="effective_batch"):
        load_config(GeneratorJobConfig, "conf/generator/tiny.yaml", ["train.grad_accum=2"])
    cfg = load_config(GeneratorJobConfig, "conf/generator/sd2_kitti.yaml")
    assert cfg.global_batch == 16 and cfg.train.lr == 2e-5 and cfg.data.crop == (384, 1248)
    for name, crop in (("sceneflow", (576, 960)), ("sintel", (440, 1024))):
        assert load_config(GeneratorJobConfig, f"conf/generator/sd2_{name}.yaml").data.crop == crop


def test_resume_picks_the_newest_checkpoint_of_either_backend(tmp_path):
    from dms_ray.generator.checkpoints import latest_of
    from dms_ray.generator.loop import LocalContext

    cfg = job_config(tmp_path / "s", tmp_path / "out")
    for sub, step in (("local/tiny/checkpoint_00000002", 2), ("ray/tiny/checkpoint_2026-x", 5),
                      ("local/tiny/checkpoint_00000004", 4)):
        d = tmp_path / "out" / sub
        d.mkdir(parents=True)
        (d / "trainer_state.json").write_text(json.dumps({"global_step": step}))
    assert LocalContext(cfg).latest_checkpoint().name == "checkpoint_2026-x"
    assert latest_of([]) is None


def test_lr_schedule_warmup_constant_and_linear_decay():
    from dms_ray.generator.training import lr_at

    s = StepSettings(lr=1.0, warmup_steps=10)
    assert lr_at(0, s) == pytest.approx(0.1) and lr_at(9, s) == 1.0 and lr_at(10**6, s) == 1.0
    d = StepSettings(lr=1.0, warmup_steps=0, decay_start=100, decay_end=200, lr_final=0.5)
    assert lr_at(99, d) == 1.0 and lr_at(150, d) == pytest.approx(0.75)
    assert lr_at(200, d) == 0.5 and lr_at(300, d) == 0.5
