"""Eigen-split monocular evaluation: Table 7 metrics, depth from disparity, and one validation
pass of the monodepth2 job on shards that carry Velodyne-style depth ground truth."""

from __future__ import annotations

import json
import math
from dataclasses import replace as dc_replace
from pathlib import Path

import numpy as np
import pytest
import torch

from dms_ray.data.shards import read_stereo_shards, read_table, write_stereo_shards
from dms_ray.data.synthetic_set import write_synthetic_shards
from dms_ray.depth.backbones import disp_output
from dms_ray.depth.config import EvalConfig
from dms_ray.depth.data import decode_val
from dms_ray.depth.evaluation import evaluate
from dms_ray.depth.mono_metrics import DEPTH_KEYS, depth_from_disparity, depth_metrics
from jobs import train_depth as job

CONF = Path(__file__).resolve().parent.parent / "conf" / "depth"


def test_twice_the_ground_truth_known_answers():
    rng = np.random.default_rng(0)
    gt = rng.uniform(2.0, 30.0, (2, 37, 124))
    gt[:, :5] = np.nan  # no LiDAR return
    gt[0, 30, 60] = 95.0  # beyond the 80 m cap: not counted
    m = depth_metrics(2 * gt, gt, eigen_crop=True)
    assert m["abs_rel"] == pytest.approx(1.0) and m["n_images"] == 2
    assert m["rmse_log"] == pytest.approx(math.log(2.0))
    assert (m["delta1"], m["delta2"], m["delta3"]) == (0.0, 0.0, 0.0)  # ratio 2 > 1.25³
    scaled = depth_metrics(2 * gt, gt, eigen_crop=True, median_scaling=True)
    assert scaled["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert scaled["median_ratio"] == pytest.approx(0.5) and scaled["delta1"] == 1.0
    # the prediction is clipped to 80 m before scoring: 1000 m against 40 m is AbsRel 1
    assert depth_metrics(np.full((1, 4), 1000.0), np.full((1, 4), 40.0), eigen_crop=False)["abs_rel"] == \
        pytest.approx(1.0)


def test_depth_from_disparity_and_zero_disparity():
    d = depth_from_disparity(np.array([[2.0, 54.0, 0.0]]), 54.0)
    assert d[0, :2].tolist() == [27.0, 1.0] and d[0, 2] == pytest.approx(54e3)


class ConstantDisparity(torch.nn.Module):
    is_stereo = False  # a monocular 'network': called with the left image only

    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = torch.nn.Parameter(torch.tensor(float(value)))

    def forward(self, left, right=None):
        return disp_output(self.value.expand(left.shape[0], 1, *left.shape[-2:]))


def test_evaluate_uses_each_frames_focal_baseline_and_options():
    left = np.zeros((16, 32, 3), np.uint8)
    depth = np.full((16, 32), np.nan, np.float32)
    depth[8:, :16], depth[8:, 16:] = 27.0, 13.5  # pred 54 / 2 = 27 m: exact, then 2x the GT
    ex = {"sample_id": "a", "left": left, "right": left, "disp_left": None, "depth_gt": depth,
          "focal_baseline": 54.0}
    m = evaluate(ConstantDisparity(2.0), [ex], max_disp=64,
                 depth={"focal_baseline": 999.0, "eigen_crop": False})
    assert m["depth_abs_rel"] == pytest.approx(0.5) and m["depth_n_images"] == 1
    assert m["eval_depth_gt"] == "depth_gt" and "epe_all" not in m and m["num_images"] == 1
    med = evaluate(ConstantDisparity(2.0), [ex], max_disp=64,
                   depth={"eigen_crop": False, "median_scaling": True})
    assert med["depth_median_ratio"] == pytest.approx(0.75)  # median(27, 13.5) / 27
    with pytest.raises(ValueError, match="no focal_baseline"):
        evaluate(ConstantDisparity(2.0), [{**ex, "focal_baseline": None}], max_disp=64)


def test_eval_config_checks_its_ranges():
    with pytest.raises(ValueError, match="eval.min_depth"):
        EvalConfig(min_depth=90.0)
    assert EvalConfig().median_scaling is False and EvalConfig().eigen_crop is True


@pytest.fixture(scope="module")
def eigen_shards(tmp_path_factory) -> tuple[Path, Path]:
    """Synthetic 32x64 scenes: training shards as rendered, and validation shards as the
    ``kitti_eigen`` layout writes the Eigen test split (split ``test_files``) — no disparity
    GT, sparse depth GT (every 3rd column) and the frame's own f·B."""
    tmp = tmp_path_factory.mktemp("eigen")
    write_synthetic_shards(tmp / "train", 4, 32, 64, seed=3, val_fraction=0.5)
    test = []
    for s in read_stereo_shards(tmp / "train"):
        if s.split == "val":
            depth = np.full(s.disp_left.shape, np.nan, np.float32)
            depth[:, ::3] = 50.0 / s.disp_left[:, ::3]
            test.append(dc_replace(s, disp_left=None, disp_right=None, depth_gt=depth,
                                   focal_baseline=50.0, split="test_files", views=None))
    write_stereo_shards(test, tmp / "test")
    return tmp / "train", tmp / "test"


def test_shard_round_trip_of_depth_gt(eigen_shards):
    exs = decode_val(read_table(eigen_shards[1]))
    assert exs and all(ex["disp_left"] is None and ex["focal_baseline"] == 50.0 for ex in exs)
    assert np.isfinite(exs[0]["depth_gt"]).sum() == 32 * len(range(0, 64, 3))


def _job_args(train: Path, test: Path, out: Path, *more: str) -> list[str]:
    return ["--config", str(CONF / "debug.yaml"), "--in-process", "--data", str(train),
            "--val-data", str(test), "--output", str(out), "--eval-crop", "false",
            "tracking.enabled=false", "model.backbone=monodepth2", "data.use=[r]",
            "train.max_steps=1", "train.num_threads=1", "train.eval_every=1",
            "train.checkpoint_every=0", "augment.prob=0.0", "data.crop=[32,64]",
            "train.batch_size=1", *more]


def test_train_depth_job_validates_monodepth2_with_table7_metrics(eigen_shards, tmp_path, capsys):
    train, test = eigen_shards
    rc = job.main(_job_args(train, test, tmp_path / "run", "data.val_split=test_files"))
    printed = capsys.readouterr()
    assert rc == 0, printed.err
    assert "depth AbsRel" in printed.out and "occ n/a" in printed.out
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    for key in DEPTH_KEYS:
        assert math.isfinite(result[f"depth_{key}"]), key
    assert result["depth_n_images"] == result["num_images"] == 2
    assert 0.0 <= result["depth_delta1"] <= result["depth_delta2"] <= result["depth_delta3"] <= 1
    assert result["eval_depth_gt"] == "depth_gt" and "epe_all" not in result
    # a validation folder without the split asked for is an error naming it
    rc = job.main(_job_args(train, test, tmp_path / "bad"))  # data.val_split stays "val"
    assert rc == 2 and "no rows in split 'val'" in capsys.readouterr().err
