"""Stereo and depth metrics against hand-computed values, with NaN ground truth and masks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dms_ray.depth.metrics import MetricInputError, disp_to_depth, stereo_metrics, unavailable_region
from dms_ray.depth.mono_metrics import depth_metrics, eigen_crop_mask

NAN = float("nan")
# errors on GT pixels: 0, .5, 2, 4 / (no GT), 4, 0, .2
GT = np.array([[1.0, 2.0, 3.0, 100.0], [NAN, 6.0, 7.0, 8.0]], dtype=np.float32)
PRED = np.array([[1.0, 2.5, 5.0, 104.0], [0.0, 10.0, 7.0, 8.2]], dtype=np.float32)
OCC = np.array([[0, 0, 1, 1], [1, 0, 0, 0]], dtype=bool)
OOF = np.array([[0, 0, 0, 0], [1, 0, 0, 0]], dtype=bool)  # only the pixel without GT


def test_stereo_metrics_hand_values() -> None:
    m = stereo_metrics(PRED, GT, occ=OCC, oof=OOF)
    assert m["n_all"] == 7 and m["n_noc"] == 5 and m["n_occ"] == 2 and m["n_oof"] == 0
    assert m["epe_all"] == pytest.approx(10.7 / 7, rel=1e-6)
    assert m["px1_all"] == pytest.approx(300 / 7)
    assert m["px3_all"] == pytest.approx(200 / 7)
    # D1: the 4 px error on GT 100 is within 5 %, the 4 px error on GT 6 is not
    assert m["d1_all"] == pytest.approx(100 / 7)
    assert m["epe_noc"] == pytest.approx(4.7 / 5, rel=1e-6)
    assert (m["px1_noc"], m["px3_noc"], m["d1_noc"]) == pytest.approx((20.0, 20.0, 20.0))
    assert (m["epe_occ"], m["px1_occ"], m["px3_occ"], m["d1_occ"]) == pytest.approx(
        (3.0, 100.0, 50.0, 0.0))
    for key in ("epe_oof", "px1_oof", "px3_oof", "d1_oof"):
        assert math.isnan(m[key])


def test_stereo_metrics_keys_follow_masks_and_torch_batches_pool_pixels() -> None:
    assert set(stereo_metrics(PRED, GT)) == {"epe_all", "px1_all", "px3_all", "d1_all", "n_all"}
    batch = stereo_metrics(torch.from_numpy(np.stack([PRED, GT])), torch.from_numpy(np.stack([GT, GT])),
                           occ=torch.from_numpy(np.stack([OCC, OCC])))
    assert batch["n_all"] == 14 and batch["epe_all"] == pytest.approx(10.7 / 14, rel=1e-6)
    assert batch["epe_occ"] == pytest.approx(6.0 / 4, rel=1e-6)


def test_invalid_predictions() -> None:
    pred = PRED.copy()
    pred[0, 1] = NAN  # at a GT pixel
    pred[1, 0] = NAN  # at a pixel without GT: irrelevant
    with pytest.raises(MetricInputError, match="non-finite predictions"):
        stereo_metrics(pred, GT)
    m = stereo_metrics(pred, GT, invalid_pred="exclude")
    assert m["n_all"] == 6 and m["density"] == pytest.approx(600 / 7)
    assert m["epe_all"] == pytest.approx(10.2 / 6, rel=1e-6)
    with pytest.raises(MetricInputError, match="differ in shape"):
        stereo_metrics(PRED[:, :3], GT)
    with pytest.raises(MetricInputError, match="occ mask"):
        stereo_metrics(PRED, GT, occ=OCC[:, :3])


def test_inf_ground_truth_is_no_ground_truth() -> None:
    gt = GT.copy()
    gt[0, 0] = np.inf  # Middlebury PFM convention
    assert stereo_metrics(PRED, gt)["n_all"] == 6


def test_disp_to_depth() -> None:
    disp = np.array([10.0, 0.0, -1.0, NAN], dtype=np.float32)
    depth = disp_to_depth(disp, focal_px=720.0, baseline_m=0.54)
    assert depth.dtype == np.float32
    assert depth[0] == pytest.approx(38.88, rel=1e-6) and np.isnan(depth[1:]).all()
    t = disp_to_depth(torch.from_numpy(disp), 720.0, 0.54)
    assert isinstance(t, torch.Tensor) and t[0].item() == pytest.approx(38.88, rel=1e-6)
    assert torch.isnan(t[1:]).all()
    with pytest.raises(MetricInputError):
        disp_to_depth(disp, 0.0, 0.54)


def test_depth_metrics_hand_values() -> None:
    # valid: (gt 2, pred 1) and (gt 4, pred 4); NaN, > max_depth and 0 GT are dropped
    gt = np.array([[2.0, 4.0, NAN, 100.0, 0.0]])
    pred = np.array([[1.0, 4.0, 3.0, 5.0, 5.0]])
    m = depth_metrics(pred, gt, eigen_crop=False)  # a 1-row image: no Garg crop
    assert m["abs_rel"] == pytest.approx(0.25) and m["sq_rel"] == pytest.approx(0.25)
    assert m["rmse"] == pytest.approx(math.sqrt(0.5))
    assert m["rmse_log"] == pytest.approx(math.sqrt(math.log(2) ** 2 / 2))
    assert (m["delta1"], m["delta2"], m["delta3"]) == pytest.approx((0.5, 0.5, 0.5))
    assert m["n_images"] == 1
    # pred/gt ratio 1.5 passes delta2 (1.5625) but not delta1
    m2 = depth_metrics(np.array([[3.0, 4.0]]), np.array([[2.0, 4.0]]), eigen_crop=False)
    assert (m2["delta1"], m2["delta2"]) == pytest.approx((0.5, 1.0))


def test_depth_median_scaling_clipping_and_per_image_mean() -> None:
    gt = np.array([[2.0, 4.0]])
    m = depth_metrics(np.array([[1.0, 2.0]]), gt, eigen_crop=False, median_scaling=True)
    assert m["median_ratio"] == pytest.approx(2.0) and m["abs_rel"] == pytest.approx(0.0)
    clipped = depth_metrics(np.array([[500.0, 4.0]]), np.array([[40.0, 4.0]]), eigen_crop=False,
                            max_depth=80.0)
    assert clipped["abs_rel"] == pytest.approx((40.0 / 40.0) / 2)  # 500 -> 80
    # per image then averaged (Monodepth2), not pooled over pixels
    batch = depth_metrics(np.array([[[2.0, 2.0]], [[4.0, NAN]]]), np.array([[[2.0, 2.0]], [[2.0, NAN]]]),
                          eigen_crop=False)
    assert batch["abs_rel"] == pytest.approx(0.5) and batch["n_images"] == 2
    assert math.isnan(depth_metrics(np.array([[1.0]]), np.array([[NAN]]), eigen_crop=False)["rmse"])
    with pytest.raises(MetricInputError, match="non-finite"):
        depth_metrics(np.array([[NAN]]), np.array([[2.0]]), eigen_crop=False)


def test_eigen_crop() -> None:
    mask = eigen_crop_mask(375, 1242)
    ys, xs = np.nonzero(mask)
    assert (ys.min(), ys.max() + 1, xs.min(), xs.max() + 1) == (153, 371, 44, 1197)
    gt = np.full((375, 1242), 10.0)
    pred = gt.copy()
    pred[:153] = 20.0  # wrong only outside the crop
    assert depth_metrics(pred, gt)["abs_rel"] == pytest.approx(0.0)  # the crop is the default
    assert depth_metrics(pred, gt, eigen_crop=False)["abs_rel"] > 0.3


def test_unavailable_region_is_none_with_zero_count() -> None:
    r = unavailable_region("occ")
    assert r == {"epe_occ": None, "px1_occ": None, "px3_occ": None, "d1_occ": None, "n_occ": 0}
