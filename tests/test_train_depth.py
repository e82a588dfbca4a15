"""Stage-2 training: examples and batches, loss going down, view plumbing, Ray Train, resume, MLflow."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from known_models import ConstantDisparity

from dms_ray.config import load_config, replace
from dms_ray.data.shards import read_table
from dms_ray.data.synthetic_set import write_synthetic_shards
from dms_ray.data.views_io import MissingViewError, write_oracle_views
from dms_ray.depth.backbones import build_backbone, tiny_kwargs
from dms_ray.depth.batch import Jitter, apply_jitter, collate, random_crop
from dms_ray.depth.config import AugmentConfig, DepthConfig, LossConfig
from dms_ray.depth.data import decode_example, load_tables
from dms_ray.depth.evaluation import evaluate
from dms_ray.depth.loop import build_model, train_depth_inprocess
from dms_ray.depth.step import StepState, predict, train_step
from dms_ray.distributed.train_depth import train_depth

CONF = Path(__file__).resolve().parent.parent / "conf" / "depth"
USE = ("r", "ll", "rr", "c")


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    """8 synthetic scenes at 64x128: 6 train, 2 val (exact GT, rendered ll/c/rr columns)."""
    path = tmp_path_factory.mktemp("depth") / "shards"
    write_synthetic_shards(path, 8, 64, 128, seed=3, val_fraction=0.25)
    return path


def tiny_cfg(shards: Path, output: Path, **changes) -> DepthConfig:
    cfg = load_config(DepthConfig, CONF / "debug.yaml", [
        f"data.path={shards}", f"output={output}", "tracking.enabled=false",
        "train.num_threads=1", "augment.prob=0.0"])
    return replace(cfg, **changes) if changes else cfg


def fixed_batch(shards: Path, n: int = 2) -> dict:
    cols = {"right": 1.0, "ll": -1.0, "rr": 2.0, "c": 0.5}
    rows = read_table(shards).to_pylist()[:n]
    return collate([decode_example(r, cols) for r in rows])


# --------------------------------------------------------------------------------------------
# examples, batches, augmentation
# --------------------------------------------------------------------------------------------


def test_decode_crop_and_collate_keep_views_aligned(shards):
    rows = read_table(shards).to_pylist()
    cols = {"right": 1.0, "ll": -1.0, "c": 0.5}
    ex = decode_example(rows[0], cols, with_gt=True)
    assert ex["views"][1.0] is ex["right"]
    assert set(ex["views"]) == {1.0, -1.0, 0.5}
    crop = random_crop(ex, (32, 64), np.random.default_rng(7))
    # Find the window from the left image, then every other image must be cut at the same place.
    h, w = 32, 64
    found = [(y, x) for y in range(33) for x in range(65)
             if np.array_equal(ex["left"][y:y + h, x:x + w], crop["left"])]
    assert found
    y, x = found[0]
    for s in (-1.0, 0.5):
        np.testing.assert_array_equal(crop["views"][s], ex["views"][s][y:y + h, x:x + w])
    np.testing.assert_array_equal(crop["disp_left"], ex["disp_left"][y:y + h, x:x + w])
    batch = collate([crop, random_crop(ex, (32, 64), np.random.default_rng(8))])
    assert batch["left"].shape == (2, 3, 32, 64) and batch["left"].dtype == torch.float32
    assert batch["views"][1.0] is batch["right"]
    assert float(batch["left"].max()) <= 1.0 and float(batch["left"].min()) >= 0.0
    from dms_ray.data.masks import occlusion_mask, out_of_frame_mask

    gt = collate([ex], masks=True)  # validation batch: GT disparity and its masks
    np.testing.assert_array_equal(gt["oof"][0, 0].numpy(), out_of_frame_mask(ex["disp_left"]))
    np.testing.assert_array_equal(gt["occ"][0, 0].numpy(),
                                  occlusion_mask(ex["disp_left"], ex["disp_right"]))
    assert gt["occ"].any() and gt["oof"].any()
    assert "occ" not in collate([{**ex, "disp_right": None}], masks=True)  # unknown occlusion
    with pytest.raises(ValueError, match="larger than the image"):
        random_crop(ex, (128, 64), np.random.default_rng(0))


def test_colour_jitter_is_identical_for_all_images_of_a_sample(shards):
    ex = decode_example(read_table(shards).to_pylist()[0], {"right": 1.0, "ll": -1.0})
    same = {**ex, "right": ex["left"], "views": {1.0: ex["left"], -1.0: ex["left"]}}
    aug = AugmentConfig(prob=1.0, target="all")
    b = collate([same, same], np.random.default_rng(1), aug)
    for img in (b["right"], b["views"][-1.0]):
        torch.testing.assert_close(img, b["left"])
    plain = collate([same])["left"][0]
    assert (b["left"][0] - plain).abs().max() > 0.01  # a jitter was applied
    assert not torch.equal(b["left"][0], b["left"][1])  # drawn per sample
    # Monodepth2 protocol: the network sees jittered images, the loss the originals.
    net = collate([ex], np.random.default_rng(1), AugmentConfig(prob=1.0))
    torch.testing.assert_close(net["left"], collate([ex])["left"])
    assert "net_left" in net and not torch.equal(net["net_left"], net["left"])
    # identity jitter and a pure brightness factor
    x = torch.rand(3, 8, 8)
    torch.testing.assert_close(apply_jitter(x, Jitter()), x)
    torch.testing.assert_close(apply_jitter(x * 0.5, Jitter(brightness=1.5)), x * 0.75)


# --------------------------------------------------------------------------------------------
# loss, step, evaluation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backbone", ["stereonet", "monodepth2"])
def test_a_few_steps_lower_the_loss_on_a_fixed_batch(shards, backbone):
    torch.manual_seed(0)
    model = build_backbone(backbone, **{**tiny_kwargs(backbone), "max_disp": 16})
    batch = fixed_batch(shards)
    state = StepState(torch.optim.Adam(model.parameters(), lr=2e-3))
    losses = [train_step(model, batch, state, LossConfig(), None, 1.0)["loss"] for _ in range(8)]
    assert state.global_step == 8
    assert np.mean(losses[-2:]) < losses[0] * 0.95, losses


def test_pasmnet_trains_with_its_published_losses(shards):
    torch.manual_seed(0)
    model = build_backbone("pasmnet", **{**tiny_kwargs("pasmnet"), "max_disp": 16})
    batch = fixed_batch(shards)
    state = StepState(torch.optim.Adam(model.parameters(), lr=2e-3))
    cfg = LossConfig(kind="pasmnet")
    logs = [train_step(model, batch, state, cfg, None, 1.0) for _ in range(6)]
    assert all(np.isfinite(x["loss"]) for x in logs)
    assert {"pam_cycle", "pam_photometric", "pam_smoothness"} <= set(logs[0])
    assert ("dms_min" in logs[0]) == (len(batch["views"]) > 1)
    assert np.mean([x["loss"] for x in logs[-2:]]) < logs[0]["loss"], [x["loss"] for x in logs]
    with pytest.raises(Exception, match="pasmnet backbone"):
        train_step(build_backbone("stereonet", **tiny_kwargs("stereonet")), batch,
                   StepState(torch.optim.Adam(model.parameters())), cfg, None, 1.0)


def test_scales_are_averaged_equally_by_default_as_in_monodepth2():
    from dms_ray.depth.losses import multiscale_loss

    left = torch.rand(1, 3, 16, 32)
    views = {1.0: torch.rand(1, 3, 16, 32)}
    disps = [torch.full((1, 1, 16 // 2**i, 32 // 2**i), 2.0 / 2**i) for i in range(3)]
    equal, ex = multiscale_loss(left, views, disps, smoothness_weight=0.0)
    halving, _ = multiscale_loss(left, views, disps, smoothness_weight=0.0, scale_weighting="halving")
    pe = torch.stack([torch.as_tensor(x).detach() for x in ex["photometric"]])
    assert torch.isclose(equal, pe.mean(), atol=1e-5)
    assert torch.isclose(halving, (pe * torch.tensor([1.0, 0.5, 0.25])).sum(), atol=1e-5)
    assert LossConfig().scale_weighting == "equal"


def test_evaluate_known_answer_masks_and_padding(shards):
    rows = read_table(shards).to_pylist()
    exs = [decode_example(r, {}, with_gt=True) for r in rows[:2]]
    exs[1]["disp_left"] = exs[1]["disp_left"].copy()
    exs[1]["disp_left"][:4] = np.nan  # no ground truth there
    model = ConstantDisparity(5.0)
    m = evaluate(model, exs, max_disp=16)
    gt = np.concatenate([e["disp_left"].ravel() for e in exs])
    valid = np.isfinite(gt) & (gt < 16)
    assert m["epe_all"] == pytest.approx(np.abs(5.0 - gt[valid]).mean(), rel=1e-6)
    assert m["n_all"] == valid.sum()
    assert {"epe_occ", "epe_noc", "epe_oof"} <= set(m)  # synthetic rows carry disp_right
    assert m["n_occ"] > 0 and m["n_noc"] + m["n_occ"] == m["n_all"]
    # monocular protocol: depth = focal_baseline / disparity, AbsRel = mean |1 - d_gt / d_pred|
    md = evaluate(model, exs, max_disp=16, depth={"focal_baseline": 100.0, "eigen_crop": False,
                                                  "max_depth": 1000.0})
    per_image = [np.abs(1 - e["disp_left"][np.isfinite(e["disp_left"])] / 5.0).mean() for e in exs]
    assert md["depth_abs_rel"] == pytest.approx(np.mean(per_image), rel=1e-6)
    # without right ground truth occlusion is not available: n = 0, metrics None
    no_right = [{**e, "disp_right": None} for e in exs]
    m2 = evaluate(model, no_right, max_disp=16)
    assert m2["epe_occ"] is None and m2["n_occ"] == 0 and m2["epe_all"] == pytest.approx(m["epe_all"])
    assert m2["epe_oof"] == pytest.approx(m["epe_oof"])
    # a frame that is no multiple of 32 is padded for the network and cropped back
    odd = torch.rand(1, 3, 60, 120)
    net = build_backbone("stereonet", **{**tiny_kwargs("stereonet"), "max_disp": 16}).eval()
    out = predict(net, odd, odd)
    assert out["disp"].shape == (1, 1, 60, 120)
    assert [tuple(d.shape[-2:]) for d in out["disp_scales"]][:2] == [(60, 120), (30, 60)]
    # a DDP-style wrapper (``.module``) of a monocular net is still called with the left only
    mono = build_backbone("monodepth2", **{**tiny_kwargs("monodepth2"), "max_disp": 16})
    wrapped = Wrapped(mono).eval()
    assert predict(wrapped, odd, odd)["disp"].shape == (1, 1, 60, 120)


class Wrapped(torch.nn.Module):
    """Forwards like ``DistributedDataParallel`` (which hides the net's ``is_stereo``)."""

    def __init__(self, module: torch.nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, *args):
        return self.module(*args)


# --------------------------------------------------------------------------------------------
# views: oracle vs generated, missing views
# --------------------------------------------------------------------------------------------


def test_generated_views_equal_oracle_views(shards, tmp_path):
    gen = write_oracle_views(shards, tmp_path / "views", ("ll", "rr", "c"))
    base = tiny_cfg(shards, tmp_path / "out", **{"data.use": list(USE)})
    t_oracle, _, cols = load_tables(base)
    t_gen, val, cols_gen = load_tables(replace(base, **{"data.views": str(gen)}))
    assert cols == cols_gen == {"right": 1.0, "ll": -1.0, "rr": 2.0, "c": 0.5}
    assert t_gen.num_rows == t_oracle.num_rows == 6 and val.num_rows == 2
    by_id = {r["sample_id"]: r for r in t_gen.to_pylist()}
    for row in t_oracle.to_pylist():
        a = decode_example(row, cols)
        b = decode_example(by_id[row["sample_id"]], cols)
        for s in cols.values():
            np.testing.assert_array_equal(a["views"][s], b["views"][s])
    rows_o = sorted(t_oracle.to_pylist(), key=lambda r: r["sample_id"])[:2]
    rows_g = [by_id[r["sample_id"]] for r in rows_o]
    aug = AugmentConfig(prob=1.0)
    bo = collate([decode_example(r, cols) for r in rows_o], np.random.default_rng(5), aug)
    bg = collate([decode_example(r, cols) for r in rows_g], np.random.default_rng(5), aug)
    for s in cols.values():
        torch.testing.assert_close(bo["views"][s], bg["views"][s], rtol=0, atol=0)
    torch.testing.assert_close(bo["net_left"], bg["net_left"], rtol=0, atol=0)


def test_missing_view_is_reported_before_training(shards, tmp_path):
    gen = write_oracle_views(shards, tmp_path / "views", ("ll", "rr"))
    cfg = tiny_cfg(shards, tmp_path / "out", **{"data.use": list(USE), "data.views": str(gen)})
    with pytest.raises(MissingViewError, match=r"views missing: c \(s=0\.5\)") as err:
        train_depth_inprocess(cfg)
    assert str(gen) in str(err.value)
    assert not (tmp_path / "out").exists()  # nothing started
    oracle = tiny_cfg(shards, tmp_path / "out", **{"data.use": ["r", "0.75"]})
    with pytest.raises(MissingViewError, match="p0.7500"):
        train_depth_inprocess(oracle)
    with pytest.raises(MissingViewError, match="not found"):
        train_depth_inprocess(replace(cfg, **{"data.views": str(tmp_path / "nope")}))


# --------------------------------------------------------------------------------------------
# the job: in process (CLI, resume, MLflow) and on Ray Train
# --------------------------------------------------------------------------------------------


def test_cli_resume_and_mlflow(shards, tmp_path, mlflow_uri, capsys):
    import mlflow

    from jobs.train_depth import main

    out = tmp_path / "out"
    args = ["--config", str(CONF / "debug.yaml"), "--data", str(shards), "--use", "r,ll,rr,c",
            "--output", str(out), "--max-steps", "2", "--tracking-uri", mlflow_uri,
            "--in-process", "train.num_threads=1", "train.eval_every=1"]
    assert main(args) == 0
    line = capsys.readouterr().out
    assert "train_depth: step 2, EPE all" in line and "checkpoint_00000002" in line
    first = json.loads((out / "result.json").read_text())
    assert first["global_step"] == 2 and first["start_step"] == 0
    # re-running with more steps continues from the last checkpoint and the same MLflow run
    reports = []
    cfg = load_config(DepthConfig, CONF / "debug.yaml", [
        f"data.path={shards}", "data.use=[r, ll, rr, c]", f"output={out}", "train.max_steps=4",
        f"tracking.tracking_uri={mlflow_uri}", "train.num_threads=1", "train.eval_every=1",
        "train.keep_last=1"])
    result = train_depth_inprocess(cfg, report=lambda m, ckpt: reports.append((m, ckpt)))
    assert result["start_step"] == 2 and result["global_step"] == 4
    assert [int(m["global_step"]) for m, _ in reports] == [3, 4]
    assert reports[0][1] is None  # step 3: evaluation only (checkpoint_every 2)
    assert reports[1][1] is not None and reports[1][1].name == "checkpoint_00000004"
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == ["checkpoint_00000004"]  # keep_last 1
    mlflow.set_tracking_uri(mlflow_uri)
    runs = mlflow.search_runs(experiment_names=["dms-depth"], output_format="list")
    assert len(runs) == 1 and runs[0].info.run_id == result["mlflow_run_id"]
    params = runs[0].data.params
    assert params["model.backbone"] == "stereonet" and params["data.use"] == "r,ll,rr,c"
    assert params["data.positions"] == "-1,0.5,1,2" and params["train.max_steps"] == "2"
    client = mlflow.MlflowClient()
    epe = client.get_metric_history(runs[0].info.run_id, "epe_all")
    assert [m.step for m in epe] == [1, 2, 3, 4]
    assert {"epe_occ", "epe_oof", "px3_all", "d1_oof", "loss", "lr"} <= set(runs[0].data.metrics)
    pictures = [a.path for a in client.list_artifacts(runs[0].info.run_id, "pictures")]
    assert "pictures/step_00000004_0.png" in pictures
    assert (out / "pictures" / "step_00000004_0.png").is_file()


@pytest.mark.ray
def test_ray_train_two_workers_and_resume(shards, tmp_path, ray_cluster, mlflow_uri):
    out = tmp_path / "ray_out"
    cfg = tiny_cfg(shards, out, **{"scaling.workers": 2, "train.batch_size": 1,
                                   "train.max_steps": 2, "train.eval_every": 0,
                                   "train.checkpoint_every": 1, "tracking.enabled": True})
    result = train_depth(cfg)
    assert result["global_step"] == 2 and result["start_step"] == 0
    assert Path(result["checkpoint"]).name == "checkpoint_00000002"
    assert (Path(result["checkpoint"]) / "state.pt").is_file()
    assert np.isfinite(result["epe_all"])
    assert str(Path(result["checkpoint"])).startswith(str(out / "ray"))
    # the same command with a larger budget resumes from step 2
    again = train_depth(replace(cfg, **{"train.max_steps": 3}))
    assert again["start_step"] == 2 and again["global_step"] == 3
    assert result["mlflow_run_id"] and again["mlflow_run_id"] == result["mlflow_run_id"]
    assert not list(out.rglob(".staging-*"))  # staged in the output, removed once Ray copied them


@pytest.mark.ray
def test_two_workers_that_take_every_cpu_are_refused_with_what_fits(shards, tmp_path, ray_cluster):
    from dms_ray.distributed.cluster import ResourceError

    cfg = tiny_cfg(shards, tmp_path / "out", **{"scaling.workers": 2, "scaling.cpus_per_worker": 1.0})
    with pytest.raises(ResourceError, match=r"What fits: cpus_per_worker=0.5 or 1 worker"):
        train_depth(cfg)


def test_every_shipped_config_loads():
    names = sorted(p.name for p in CONF.glob("*.yaml"))
    assert {"base.yaml", "debug.yaml", "synthetic_tiny.yaml", "kitti_pasmnet.yaml",
            "kitti_monodepth2.yaml", "sceneflow_pasmnet.yaml"} <= set(names)
    for name in names:
        cfg = load_config(DepthConfig, CONF / name)
        assert cfg.train.lr > 0 and cfg.model.max_disp > 0
    kitti = load_config(DepthConfig, CONF / "kitti_pasmnet.yaml")
    assert (kitti.data.crop, kitti.train.batch_size, kitti.train.lr, kitti.model.max_disp) == (
        (320, 960), 8, 1e-4, 192.0)
    tiny = load_config(DepthConfig, CONF / "synthetic_tiny.yaml")
    assert not hasattr(build_model(tiny), "module") and tiny.model.tiny


def test_model_init_weights_starts_from_a_local_state_dict(shards, tmp_path):
    cfg = tiny_cfg(shards, tmp_path / "out")
    donor = build_model(cfg)
    with torch.no_grad():
        for p in donor.parameters():
            p.fill_(0.125)
    torch.save(donor.state_dict(), tmp_path / "w.pt")
    model = build_model(replace(cfg, **{"model.init_weights": str(tmp_path / "w.pt")}))
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), donor.state_dict().values()))
    with pytest.raises(Exception, match="missing.pt"):
        build_model(replace(cfg, **{"model.init_weights": str(tmp_path / "missing.pt")}))
