"""``train.init_from`` of both training jobs (weights only, step 0, resume wins) and the
paper-faithful configs that use it."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
import torch

from dms_ray.config import load_config
from dms_ray.data.synthetic_set import write_synthetic_shards

ROOT = Path(__file__).resolve().parent.parent
CONF = ROOT / "conf"
UNET = "unet/diffusion_pytorch_model.safetensors"
METRICS = ("epe_all", "epe_occ", "epe_oof", "px3_all", "px3_oof", "d1_all")


@pytest.fixture(scope="module")
def depth_shards(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("init_depth") / "shards"
    write_synthetic_shards(path, 6, 64, 128, seed=5, val_fraction=0.34)
    return path


@pytest.fixture(scope="module")
def pretrained_depth(depth_shards, tmp_path_factory) -> Path:
    """A finished 2-step stage-2 run (the 'SceneFlow pretrain' of the recipe)."""
    from jobs.train_depth import main

    out = tmp_path_factory.mktemp("init_depth") / "pretrain"
    assert main(["--config", str(CONF / "depth/debug.yaml"), "--data", str(depth_shards),
                 "--output", str(out), "--max-steps", "2", "--in-process",
                 "train.num_threads=1", "augment.prob=0", "tracking.enabled=false"]) == 0
    return out


def depth_args(shards: Path, out: Path, *flags: str) -> list[str]:
    return ["--config", str(CONF / "depth/debug.yaml"), "--data", str(shards), "--output",
            str(out), "--in-process", *flags, "train.num_threads=1", "augment.prob=0",
            "tracking.enabled=false"]


def test_depth_init_from_starts_at_step_0_with_the_checkpoints_weights(
        pretrained_depth, depth_shards, tmp_path, mlflow_uri):
    import mlflow

    from dms_ray.depth.config import DepthConfig
    from dms_ray.depth.loop import train_depth_inprocess

    source = json.loads((pretrained_depth / "result.json").read_text())
    ckpt = Path(source["checkpoint"])
    assert ckpt.name == "checkpoint_00000002"
    out = tmp_path / "finetune"
    reports = []
    cfg = load_config(DepthConfig, CONF / "depth/debug.yaml", [
        f"data.path={depth_shards}", f"output={out}", "train.max_steps=1", "train.num_threads=1",
        "augment.prob=0", f"train.init_from={ckpt}", f"tracking.tracking_uri={mlflow_uri}"])
    result = train_depth_inprocess(cfg, report=lambda m, c: reports.append(m))
    assert result["start_step"] == 0 and result["global_step"] == 1
    assert [int(m["global_step"]) for m in reports] == [0, 1]
    first = reports[0]  # validated before any step: the checkpoint's weights
    for key in METRICS:
        assert first[key] == pytest.approx(source[key], rel=1e-6, abs=1e-7), key
    # a fresh optimiser: Adam has taken this run's one step, not 2 + 1
    blob = torch.load(Path(result["checkpoint"]) / "state.pt", weights_only=True)
    assert {int(s["step"]) for s in blob["optimizer"]["state"].values()} == {1}
    run = mlflow.get_run(result["mlflow_run_id"])
    assert run.data.params["train.init_from"] == str(ckpt)
    assert run.data.params["init_from.step"] == "2"
    assert run.data.params["init_from.file"] == str(ckpt / "state.pt")
    history = mlflow.MlflowClient().get_metric_history(run.info.run_id, "epe_all")
    assert sorted(m.step for m in history) == [0, 1]


def test_depth_rerun_resumes_and_ignores_init_from(pretrained_depth, depth_shards, tmp_path,
                                                   caplog, capsys):
    from jobs.train_depth import main

    out = tmp_path / "ft"
    args = ("--init-from", str(pretrained_depth))  # a run's folder: its newest checkpoint
    assert main(depth_args(depth_shards, out, *args, "--max-steps", "2")) == 0
    assert json.loads((out / "result.json").read_text())["start_step"] == 0
    with caplog.at_level(logging.WARNING, logger="dms_ray.depth.loop"):
        assert main(depth_args(depth_shards, out, *args, "--max-steps", "3")) == 0
    again = json.loads((out / "result.json").read_text())
    assert again["start_step"] == 2 and again["global_step"] == 3
    assert "train.init_from" in caplog.text and "ignored" in caplog.text
    # a re-run resumes even when the init_from source is gone
    assert main(depth_args(depth_shards, out, "--max-steps", "4",
                           "--init-from", str(tmp_path / "gone"))) == 0
    capsys.readouterr()


def test_depth_init_from_bad_path_or_other_network_names_the_file(
        pretrained_depth, depth_shards, tmp_path, capsys):
    from jobs.train_depth import main

    missing = tmp_path / "nope" / "checkpoint_00000009"
    assert main(depth_args(depth_shards, tmp_path / "a", "--init-from", str(missing))) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "no such file or folder" in err
    ckpt = pretrained_depth / "checkpoints" / "checkpoint_00000002"
    assert main(depth_args(depth_shards, tmp_path / "b", "--init-from", str(ckpt),
                           "--backbone", "monodepth2")) == 2
    err = capsys.readouterr().err
    assert "stereonet" in err and "monodepth2" in err and str(ckpt) in err
    # a bare weights file of another network: the first foreign key, named with the file
    torch.save({"model": {"bad": torch.zeros(1)}}, tmp_path / "w.pt")
    assert main(depth_args(depth_shards, tmp_path / "c", "--init-from",
                           str(tmp_path / "w.pt"))) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "w.pt") in err and "does not fit model.backbone=stereonet" in err
    assert not (tmp_path / "a" / "checkpoints").exists()  # refused before training


# --------------------------------------------------------------------------------------------
# the generator (local backend: the loop Ray Train workers run)
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def gen_shards(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("init_gen") / "syn"
    write_synthetic_shards(out, 6, 32, 64, seed=3, val_fraction=0.34)
    return out


def gen_config(shards: Path, output: Path, *items: str):
    from dms_ray.generator.config import GeneratorJobConfig

    return load_config(GeneratorJobConfig, CONF / "generator/tiny.yaml", [
        f"data.shards=[{shards}]", f"output={output}", "backend=local", "train.batch_size=2",
        "train.effective_batch=2", "train.max_steps=2", "train.warmup_steps=1",
        "data.crop=[32, 64]", "checkpoint.every_steps=2", "val.every_steps=2",
        "val.max_samples=1", "val.steps=1", "val.views=[r_hat, l_hat]", "tracking.enabled=false",
        "train.num_threads=1", *items])


def recording_context(cfg):
    """The generator's local context, keeping every report (imported here: diffusers is slow
    to import)."""
    from dms_ray.generator.loop import LocalContext

    class Recording(LocalContext):
        def __init__(self) -> None:
            super().__init__(cfg)
            self.reports: list[dict] = []

        def report(self, metrics, checkpoint_dir) -> None:
            self.reports.append(dict(metrics))
            super().report(metrics, checkpoint_dir)

    return Recording()


@pytest.fixture(scope="module")
def pretrained_generator(gen_shards, tmp_path_factory) -> dict:
    from dms_ray.generator.loop import run_local

    return run_local(gen_config(gen_shards, tmp_path_factory.mktemp("init_gen") / "a"))


def test_generator_init_from_loads_the_unet_and_starts_at_step_0(
        pretrained_generator, gen_shards, tmp_path, caplog):
    from safetensors.torch import load_file

    from dms_ray.generator.build import build_model
    from dms_ray.generator.checkpoints import init_unet, read_global_step
    from dms_ray.generator.loop import prepare, run_local, train_loop

    ckpt = Path(pretrained_generator["checkpoint"])
    assert read_global_step(ckpt) == 2
    cfg = prepare(gen_config(gen_shards, tmp_path / "b", f"train.init_from={ckpt}",
                             "train.max_steps=1", "checkpoint.every_steps=1"))
    model = build_model(cfg)
    saved = load_file(ckpt / UNET)
    assert not all(torch.equal(model.unet.state_dict()[k], v) for k, v in saved.items())
    info = init_unet(model.unet, cfg)
    assert info["init_from.step"] == 2
    assert all(torch.equal(model.unet.state_dict()[k], v) for k, v in saved.items())
    # the job: step 0 validates the loaded weights, then trains from step 0 to max_steps
    ctx = recording_context(cfg)
    last = train_loop(cfg, ctx)
    first = ctx.reports[0]
    assert first["global_step"] == 0 and last["global_step"] == 1
    for key in ("val/r_hat_psnr", "val/r_hat_ssim", "val/l_hat_psnr"):
        assert first[key] == pytest.approx(pretrained_generator[key], rel=1e-6), key
    final = ctx.latest_checkpoint()
    assert read_global_step(final) == 1
    blob = torch.load(final / "train_state.pt", weights_only=True)
    assert {int(s["step"]) for s in blob["optimizer"]["state"].values()} == {1}  # fresh Adam
    record = json.loads((final / "trainer_state.json").read_text())
    assert record["config"]["train"]["init_from"] == str(ckpt) and record["init_from.step"] == 2
    # re-running resumes (init_from ignored, logged); the source may even be gone
    with caplog.at_level(logging.WARNING, logger="dms_ray.generator.loop"):
        again = run_local(gen_config(gen_shards, tmp_path / "b", "checkpoint.every_steps=1",
                                     f"train.init_from={tmp_path / 'gone'}"))
    assert again["global_step"] == 2 and "ignored" in caplog.text


def test_generator_init_from_bad_sources_name_the_file(pretrained_generator, gen_shards,
                                                       tmp_path, capsys):
    from dms_ray.generator.loop import prepare
    from dms_ray.train.init_from import InitFromError
    from jobs.train_generator import main

    missing = tmp_path / "missing"
    args = ["--config", str(CONF / "generator/tiny.yaml"), "--data", str(gen_shards),
            "--output", str(tmp_path / "o"), "--init-from", str(missing), "backend=local",
            "tracking.enabled=false"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "no such file or folder" in err
    (tmp_path / "sd" / "unet").mkdir(parents=True)  # an SD folder belongs in model.pretrained
    with pytest.raises(InitFromError, match="model.pretrained"):
        prepare(gen_config(gen_shards, tmp_path / "p", f"train.init_from={tmp_path / 'sd'}"))
    # another architecture (conv_in of 4 input channels): the tensor that does not fit
    from safetensors.torch import load_file, save_file

    state = load_file(Path(pretrained_generator["checkpoint"]) / UNET)
    state["conv_in.weight"] = state["conv_in.weight"][:, :4].contiguous()
    save_file(state, str(tmp_path / "unet.safetensors"))
    with pytest.raises(InitFromError, match="'conv_in.weight' has shape") as err:
        prepare(gen_config(gen_shards, tmp_path / "q",
                           f"train.init_from={tmp_path / 'unet.safetensors'}"))
    assert str(tmp_path / "unet.safetensors") in str(err.value)
    assert not (tmp_path / "q" / "local").exists()


@pytest.mark.ray
def test_depth_init_from_on_ray_train_workers(pretrained_depth, depth_shards, tmp_path,
                                              ray_cluster):
    from dms_ray.depth.config import DepthConfig
    from dms_ray.distributed.train_depth import train_depth

    cfg = load_config(DepthConfig, CONF / "depth/debug.yaml", [
        f"data.path={depth_shards}", f"output={tmp_path / 'depth'}", "scaling.workers=2",
        "train.batch_size=1", "train.max_steps=1", "train.num_threads=1", "augment.prob=0",
        f"train.init_from={pretrained_depth}", "tracking.enabled=false"])
    result = train_depth(cfg)  # both workers load the weights and pass the step-0 report
    assert (result["start_step"], result["global_step"]) == (0, 1)
    meta = json.loads((Path(result["checkpoint"]) / "meta.json").read_text())
    assert meta["init_from.step"] == 2 and meta["global_step"] == 1

# --------------------------------------------------------------------------------------------
# the paper-faithful configs
# --------------------------------------------------------------------------------------------


def test_paper_configs_load_with_the_published_settings():
    from dms_ray.depth.config import DepthConfig
    from dms_ray.generate.plan import GenerateConfig
    from dms_ray.generator.config import GeneratorJobConfig

    for path in sorted((CONF / "generate").glob("*.yaml")):
        load_config(GenerateConfig, path)
    sampling = {name: load_config(GenerateConfig, CONF / f"generate/{name}.yaml")
                for name in ("kitti", "sceneflow", "sintel")}
    assert {n: (c.scheduler, c.steps) for n, c in sampling.items()} == {
        "kitti": ("ddpm", 32), "sceneflow": ("ddpm", 50), "sintel": ("ddpm", 50)}
    assert sampling["sintel"].dataset == "sintel"
    steps = {n: load_config(GeneratorJobConfig, CONF / f"generator/sd2_{n}.yaml").train.max_steps
             for n in ("kitti", "sceneflow", "sintel")}
    assert steps == {"kitti": 27000, "sceneflow": 25000, "sintel": 3000}
    for name in ("pasmnet", "raft", "gwcnet", "stereonet"):
        cfg = load_config(DepthConfig, CONF / f"depth/kitti_{name}.yaml")
        assert (cfg.train.epochs, cfg.train.max_steps, cfg.train.init_from) == (600, 0, "")
    pre = load_config(DepthConfig, CONF / "depth/sceneflow_pasmnet.yaml")
    assert pre.train.max_steps == 100000
    fine = load_config(DepthConfig, CONF / "depth/kitti_pasmnet_finetune.yaml")
    assert fine.train.init_from == pre.output and fine.output != pre.output
    assert (fine.model, fine.train.epochs) == (pre.model, 600)  # the same network: weights fit
    over = load_config(DepthConfig, CONF / "depth/kitti_pasmnet_finetune.yaml",
                       ["train.init_from=/runs/sf/checkpoints/checkpoint_00100000"])
    assert over.train.init_from.endswith("checkpoint_00100000")
