"""SGM: census/popcount, exact costs, a layered scene with known disparity, extra views, Middlebury."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dms_ray.baselines.sgm import fill_holes_rowwise, sgm
from dms_ray.baselines.sgm_cost import (
    SGMInputError,
    census_transform,
    matching_cost_volume,
    popcount64,
    view_cost_volumes,
    visibility_from_disparity,
    visible_mean_cost,
)
from dms_ray.data.synthetic import SceneConfig, masks_for, render_scene
from dms_ray.data.synthetic_set import split_for_index
from dms_ray.depth.metrics import stereo_metrics

D0, D1 = 4, 12  # background and foreground-box disparities (px)
BOX = (8, 32, 40, 70)  # y0, y1, x0, x1 of the box in the left image


class LayeredScene:
    """Textured background at D0 and a textured box at D1; view_s(u) = scene at u + s·d, exact."""

    def __init__(self, seed: int = 0, h: int = 40, w: int = 96) -> None:
        rng = np.random.default_rng(seed)
        self.h, self.w, self.margin = h, w, 2 * D1 + 2
        size = (h, w + 2 * self.margin, 3)
        # 2-pixel blocks of noise: texture with some spatial correlation, still strongly unique
        self.bg = np.repeat(rng.integers(0, 256, (h, size[1] // 2 + 1, 3)), 2, axis=1)[:, : size[1]]
        self.fg = rng.integers(0, 256, size)

    def view(self, s: float) -> np.ndarray:
        assert float(s * D0).is_integer() and float(s * D1).is_integer()
        u = np.arange(self.w)
        img = self.bg[:, self.margin + u + int(s * D0)].copy()
        y0, y1, x0, x1 = BOX
        x_fg = u + int(s * D1)
        cols = (x_fg >= x0) & (x_fg < x1)
        img[y0:y1, cols] = self.fg[y0:y1, self.margin + x_fg[cols]]
        return img.astype(np.uint8)

    def gt(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Left disparity, occluded-in-right mask, out-of-frame mask (x - d < 0)."""
        y0, y1, x0, x1 = BOX
        disp = np.full((self.h, self.w), D0, np.float32)
        disp[y0:y1, x0:x1] = D1
        occ = np.zeros((self.h, self.w), bool)
        occ[y0:y1, x0 - (D1 - D0) : x0] = True  # background hidden behind the box in the right
        oof = np.zeros((self.h, self.w), bool)
        oof[:, :D0] = True
        return disp, occ, oof


@pytest.fixture(scope="module")
def scene() -> LayeredScene:
    return LayeredScene()


def test_popcount_matches_python() -> None:
    rng = np.random.default_rng(1)
    values = rng.integers(0, 2**62, 1000, dtype=np.int64)
    counts = popcount64(torch.from_numpy(values)).numpy()
    assert counts.tolist() == [bin(int(v)).count("1") for v in values]


def test_census_codes_hand_case() -> None:
    gray = torch.tensor([[5.0, 1.0, 9.0], [2.0, 5.0, 7.0], [5.0, 0.0, 5.0]])
    code = census_transform(gray, (3, 3))
    # centre pixel: neighbours in raster order 5,1,9,2,7,5,0,5 -> (n < 5) bits 0,1,0,1,0,0,1,0
    assert int(code[1, 1]) == 0b01001010
    with pytest.raises(SGMInputError):
        census_transform(gray, (9, 9))  # 80 bits do not fit one int64


def test_cost_volume_is_zero_at_the_true_shift(scene: LayeredScene) -> None:
    left = census_transform(torch.from_numpy(scene.view(0).mean(-1)))
    right = census_transform(torch.from_numpy(scene.view(1).mean(-1)))
    rr = census_transform(torch.from_numpy(scene.view(2).mean(-1)))
    vol = matching_cost_volume(left, {1.0: right, 2.0: rr}, 16, "census", 62.0)
    assert vol.shape == (16, scene.h, scene.w)
    # interior background rows, far from the box: cost 0 at d = D0, > 0 elsewhere on average
    rows, cols = slice(0, 4), slice(30, 80)
    assert vol[D0, rows, cols].max() == 0
    assert vol[:, rows, cols].mean(dim=(1, 2)).argmin() == D0
    assert (vol[0, :, :3] < 62).all() and (vol[15, :, :8] == 62).all()  # out of frame -> max


def test_sgm_recovers_a_layered_scene(scene: LayeredScene) -> None:
    gt, occ, oof = scene.gt()
    disp = sgm(scene.view(0), scene.view(1), 16, lr_check=False)
    assert disp.shape == gt.shape and disp.dtype == np.float32
    m = stereo_metrics(disp, gt, occ, oof)
    # measured (seed 0): EPE 0.33 px, >3px 3.3 % (census fattening at the box edges)
    assert m["epe_noc"] < 0.5 and m["px3_noc"] < 5.0
    checked = sgm(scene.view(0), scene.view(1), 16)
    mc = stereo_metrics(checked, gt, occ, oof, invalid_pred="exclude")
    # the left-right check removes most occluded and out-of-frame pixels and the edge errors;
    # measured: density 90.9 %, 34 of 192 occluded and 0 of 160 out-of-frame pixels kept
    assert mc["n_occ"] < 0.3 * m["n_occ"] and mc["n_oof"] < 0.1 * m["n_oof"]
    assert mc["density"] > 85.0 and mc["epe_noc"] < 0.3 and mc["px3_noc"] < 1.0


def test_extra_views_fix_occluded_and_out_of_frame_pixels(scene: LayeredScene) -> None:
    gt, occ, oof = scene.gt()
    left, right = scene.view(0), scene.view(1)
    plain = stereo_metrics(sgm(left, right, 16, lr_check=False), gt, occ, oof)
    views = {-1.0: scene.view(-1), 2.0: scene.view(2), 0.5: scene.view(0.5)}
    multi = stereo_metrics(sgm(left, right, 16, views=views, lr_check=False), gt, occ, oof)
    # measured: EPE noc 0.33 -> 0.11, occ 1.44 -> 0.11, oof 3.06 -> 0.15 px (visible mean;
    # view_cost='min': 0.18, 0.06, 0.13)
    assert multi["epe_noc"] <= plain["epe_noc"] + 0.05
    assert multi["epe_occ"] < 0.3 and plain["epe_occ"] > 1.0
    assert multi["epe_oof"] < 0.3 and plain["epe_oof"] > 2.0
    # the multi-view left-right check keeps what some view confirms: occluded pixels survive
    checked = stereo_metrics(sgm(left, right, 16, views=views), gt, occ, oof, invalid_pred="exclude")
    assert checked["n_occ"] > 0.9 * plain["n_occ"] and checked["epe_occ"] < 0.5


def test_visibility_from_disparity_hand_case() -> None:
    # one row: background d = 1, a foreground block d = 4 at x = 6..8
    disp = torch.tensor([[1.0] * 6 + [4.0] * 3 + [1.0] * 3])
    vis_r = visibility_from_disparity(disp, 1.0)[0].tolist()
    # right view: x = 0 falls out of frame (0 - 1 < 0); background x = 3, 4, 5 land on columns
    # 2, 3, 4, the block's columns 2..4 -> hidden; the block is seen
    assert vis_r == [False, True, True, False, False, False, True, True, True, True, True, True]
    vis_ll = visibility_from_disparity(disp, -1.0)[0].tolist()
    # ll (x + d): the block's x = 8 and background x = 11 land on column 12 = out of frame;
    # background x = 9, 10 land on 10, 11, where the block's x = 6, 7 land -> hidden
    assert vis_ll == [True] * 8 + [False, False, False, False]


def test_visible_mean_cost_averages_only_views_that_see_the_pixel() -> None:
    vols = torch.tensor([[[[2.0]], [[8.0]]], [[[6.0]], [[0.0]]]])  # [V=2, D=2, H=1, W=1]
    in_frame = torch.ones((2, 2, 1), dtype=torch.bool)
    both = torch.ones((2, 1, 1), dtype=torch.bool)
    assert visible_mean_cost(vols, in_frame, both)[:, 0, 0].tolist() == [4.0, 4.0]
    only_first = torch.tensor([True, False]).view(2, 1, 1)
    assert visible_mean_cost(vols, in_frame, only_first)[:, 0, 0].tolist() == [2.0, 8.0]
    none = torch.zeros((2, 1, 1), dtype=torch.bool)  # nobody sees it: minimum over views
    assert visible_mean_cost(vols, in_frame, none)[:, 0, 0].tolist() == [2.0, 0.0]
    # a view whose sample leaves the frame at d = 1 does not vote there
    in_frame[1, 1] = False
    assert visible_mean_cost(vols, in_frame, both)[:, 0, 0].tolist() == [4.0, 8.0]


def test_view_cost_volumes_min_is_matching_cost_volume(scene: LayeredScene) -> None:
    feats = {s: census_transform(torch.from_numpy(scene.view(s).mean(-1))) for s in (0, 1, 2, 0.5)}
    others = {1.0: feats[1], 2.0: feats[2], 0.5: feats[0.5]}
    vols, in_frame = view_cost_volumes(feats[0], others, 16)
    assert vols.shape == (3, 16, scene.h, scene.w) and in_frame.shape == (3, 16, scene.w)
    assert torch.equal(vols.amin(0), matching_cost_volume(feats[0], others, 16))
    assert in_frame[1, 5, 10] and not in_frame[1, 5, 9]  # rr: x - 2*5 >= 0 from x = 10 on


def _held_out_scenes(num: int) -> list:
    """The first ``num`` held-out synthetic scenes (as ``held_out_synthetic``) with their masks."""
    cfg = SceneConfig(height=64, width=128)
    positions = {"left": 0.0, "right": 1.0, "ll": -1.0, "rr": 2.0, "c": 0.5}
    out, index = [], 0
    while len(out) < num:
        if split_for_index(index, 0.1) == "val":
            sc = render_scene(0, cfg, index=index, positions=positions)
            out.append((sc, masks_for(sc, {"right": 1.0})["right"]))
        index += 1
    return out


def test_oracle_views_do_not_hurt_on_held_out_synthetic_scenes() -> None:
    """SGM + {ll, rr, c} oracle views vs plain SGM on 16 held-out scenes, every region.

    The paper's per-pixel minimum over views is the union of the views' false matches: on the
    scenes with a repetitive texture it made non-occluded pixels worse (min: D1 noc 13.6 -> 14.4 %
    without the check, 11.1 -> 13.3 % with it). Measured with the visible mean (default):
    no check, D1 all / noc / occ / oof 16.8 / 13.6 / 69.9 / 60.7 -> 5.1 / 3.0 / 39.6 / 6.7 %;
    with the check (holes excluded): density 87.2 -> 98.2 %, D1 noc 11.1 -> 2.6 %.
    """
    scenes = _held_out_scenes(16)
    gt = np.stack([sc.disp_left for sc, _ in scenes])
    occ = np.stack([m.occluded for _, m in scenes])
    oof = np.stack([m.out_of_frame for _, m in scenes])

    def run(with_views: bool, lr_check: bool) -> np.ndarray:
        return np.stack([
            sgm(sc.views["left"], sc.views["right"], 16, lr_check=lr_check,
                views={-1.0: sc.views["ll"], 2.0: sc.views["rr"], 0.5: sc.views["c"]}
                if with_views else None)
            for sc, _ in scenes])

    plain = stereo_metrics(run(False, False), gt, occ, oof)
    multi = stereo_metrics(run(True, False), gt, occ, oof)
    for region in ("all", "noc", "occ", "oof"):
        assert multi[f"d1_{region}"] <= plain[f"d1_{region}"], region
        assert multi[f"epe_{region}"] <= plain[f"epe_{region}"], region
    assert multi["d1_noc"] < 0.5 * plain["d1_noc"] and multi["d1_oof"] < 0.25 * plain["d1_oof"]
    plain_c = stereo_metrics(run(False, True), gt, occ, oof, invalid_pred="exclude")
    multi_c = stereo_metrics(run(True, True), gt, occ, oof, invalid_pred="exclude")
    assert multi_c["density"] > plain_c["density"] + 5.0
    assert multi_c["d1_noc"] < plain_c["d1_noc"] and multi_c["epe_noc"] < plain_c["epe_noc"]


@pytest.mark.parametrize("kwargs", [dict(cost="ad"), dict(paths=4), dict(p2_gamma=10.0),
                                    dict(subpixel=False)])
def test_variants_work_on_the_layered_scene(scene: LayeredScene, kwargs: dict) -> None:
    gt, occ, oof = scene.gt()
    disp = sgm(scene.view(0), scene.view(1), 16, lr_check=False, **kwargs)
    assert stereo_metrics(disp, gt, occ, oof)["px3_noc"] < 6.0  # measured <= 3.6 %
    if kwargs.get("subpixel") is False:
        assert np.array_equal(disp, np.round(disp))


def test_bad_inputs_raise(scene: LayeredScene) -> None:
    left, right = scene.view(0), scene.view(1)
    with pytest.raises(SGMInputError, match="uint8"):
        sgm(left.astype(np.float32), right, 16)
    with pytest.raises(SGMInputError, match="right has shape"):
        sgm(left, right[:, :-1], 16)
    with pytest.raises(SGMInputError, match="not 0 or 1"):
        sgm(left, right, 16, views={0.0: left})
    with pytest.raises(SGMInputError, match="max_disp"):
        sgm(left, right, scene.w)
    with pytest.raises(SGMInputError, match="p1"):
        sgm(left, right, 16, p1=10, p2=5)


def test_fill_holes_rowwise() -> None:
    nan = np.nan
    d = np.array([[nan, 5.0, nan, nan, 2.0, nan], [nan, nan, nan, nan, nan, nan]], np.float32)
    filled = fill_holes_rowwise(d)
    assert filled[0].tolist() == [5.0, 5.0, 2.0, 2.0, 2.0, 2.0]  # background (smaller) side
    assert np.isnan(filled[1]).all() and np.isnan(d[0, 0])  # input untouched
    t = fill_holes_rowwise(torch.from_numpy(d))
    assert isinstance(t, torch.Tensor) and t[0].tolist() == filled[0].tolist()


def _half_resolution_middlebury() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cv2 = pytest.importorskip("cv2")
    data = pytest.importorskip("skimage.data")
    left, right, disp = data.stereo_motorcycle()
    h, w = left.shape[0] // 2, left.shape[1] // 2
    left_h = cv2.resize(left, (w, h), interpolation=cv2.INTER_AREA)
    right_h = cv2.resize(right, (w, h), interpolation=cv2.INTER_AREA)
    gt = disp[: 2 * h : 2, : 2 * w : 2] / 2.0
    return left_h, right_h, np.where(np.isfinite(gt), gt, np.nan).astype(np.float32)


def test_middlebury_half_resolution() -> None:
    left, right, gt = _half_resolution_middlebury()
    disp = sgm(left, right, 64)
    # measured: density 91.5 %, EPE 0.72 px, >3px 4.6 %; filled: EPE 0.86 px, >3px 5.7 %
    sparse = stereo_metrics(disp, gt, invalid_pred="exclude")
    assert sparse["density"] > 85.0 and sparse["epe_all"] < 1.0 and sparse["px3_all"] < 7.0
    dense = stereo_metrics(np.nan_to_num(fill_holes_rowwise(disp), nan=0.0), gt)
    assert dense["epe_all"] < 1.3 and dense["px3_all"] < 9.0


# --- the compiled (numba) kernels against the torch scans they replace on CPU ------------------

@pytest.mark.parametrize("kwargs", [
    dict(), dict(paths=4), dict(p2_gamma=10.0), dict(subpixel=False), dict(cost="ad"),
    dict(views="all"), dict(views="all", view_cost="min"), dict(lr_check=False, p1=5, p2=40),
])
def test_compiled_kernels_equal_torch_scans(scene: LayeredScene, kwargs: dict) -> None:
    pytest.importorskip("numba")
    kwargs = dict(kwargs)
    if kwargs.pop("views", None):  # fractional (c = 0.5) and negative positions included
        kwargs["views"] = {-1.0: scene.view(-1), 2.0: scene.view(2), 0.5: scene.view(0.5)}
    new = sgm(scene.view(0), scene.view(1), 16, kernel="numba", **kwargs)
    old = sgm(scene.view(0), scene.view(1), 16, kernel="torch", **kwargs)
    assert np.array_equal(new, old, equal_nan=True)
    assert np.isfinite(new).mean() > 0.8


def test_compiled_aggregation_and_census_equal_torch() -> None:
    kernels = pytest.importorskip("dms_ray.baselines.sgm_kernels")
    from dms_ray.baselines.sgm import _adaptive_p2, aggregate_costs

    rng = np.random.default_rng(3)
    h, w, d = 11, 17, 9
    vol = torch.from_numpy((rng.random((d, h, w)) * 40).astype(np.float32))  # fractional costs
    gray = torch.from_numpy((rng.random((h, w)) * 255).astype(np.float32))
    hwd = np.ascontiguousarray(vol.permute(1, 2, 0).numpy())
    order = kernels.FORWARD_PATHS + kernels.BACKWARD_PATHS
    for paths in (8, 4):
        for gamma in (None, 5.0):
            p2 = (np.full((8, h, w), 30.0, np.float32) if gamma is None else torch.stack(
                [_adaptive_p2(gray, dy, dx, 3.0, 30.0, gamma) for dy, dx in order]).numpy())
            ref = aggregate_costs(vol, 3.0, 30.0, paths, gray, gamma).permute(1, 2, 0).numpy()
            assert np.array_equal(kernels.aggregate_hwd(hwd, 3.0, p2, paths), ref)
    best, c_m, c_0, c_p = kernels.winner_hwd(hwd)
    assert np.array_equal(best, vol.argmin(0).numpy())
    assert np.array_equal(c_0, vol.amin(0).numpy())
    gray[2:5, 3:12] = 7.0  # ties with the centre: not "less than"
    for window in ((7, 9), (3, 3), (1, 5)):
        assert torch.equal(census_transform(gray, window, compiled=True),
                           census_transform(gray, window))
    with pytest.raises(SGMInputError, match="kernel"):
        sgm(np.zeros((8, 8), np.uint8), np.zeros((8, 8), np.uint8), 4, kernel="fast")
