"""Views beyond [-1, 2] (rescale X < 1; the supplementary's X = 0.5 row: ll* at -2, rr* at 3)
through the sampler, the generation config, the synthetic set, the stage-2 data and loss, the
view folders and the sweep's X rows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dms_ray.config import load_config
from dms_ray.data.shards import SYNTHETIC_VIEW_COLUMNS, read_stereo_shards, read_table
from dms_ray.data.synthetic import VIEW_POSITIONS, SceneConfig, masks_for, render_scene
from dms_ray.data.synthetic_render import render_view
from dms_ray.data.synthetic_set import write_synthetic_shards
from dms_ray.views import LL_STAR, RR_STAR, ViewSpec, get_view, rescale_row, view_at

# Hard edges and disparities that are multiples of 6 px: every shift s * d of the rendered
# views (s = -2, ..., 3) is a whole number of pixels, so warps back are exact.
EXACT = SceneConfig(height=32, width=64, antialias=False, disp_quantum_px=6.0, num_shapes=(2, 3),
                    max_disp_frac=0.1, bg_disp_frac=(0.05, 0.07))


def warp_to_left(view: np.ndarray, disp: np.ndarray, s: float) -> np.ndarray:
    """out(x, y) = view(x - s * d(x, y), y) at integer shifts (nearest = exact here)."""
    h, w = disp.shape
    src = np.clip(np.rint(np.arange(w)[None, :] - s * disp).astype(int), 0, w - 1)
    return view[np.arange(h)[:, None], src]


# ------------------------------------------------------------------------------------------
# generation
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bundled():
    from dms_ray.generator.model import load
    from dms_ray.generator.sampler import DMSGenerator

    return DMSGenerator(load("tiny"), max_batch=4)


def test_resize_helpers_shrink_by_area():
    from dms_ray.generator.sampler import resize_uint8, scaled_size

    assert scaled_size((64, 128), 0.5) == (32, 64) and scaled_size((64, 128), 0.3) == (19, 38)
    assert scaled_size((3, 5), 0.01) == (1, 1)  # never empty
    img = np.zeros((4, 4, 3), np.uint8)
    img[:2, :2] = 40
    img[2:, 2:] = 200
    img[:2, 2:] = [10, 20, 30]
    small = resize_uint8(img, scaled_size((4, 4), 0.5))
    assert small.shape == (2, 2, 3)  # each output pixel is the mean of a 2x2 block
    np.testing.assert_array_equal(small[0, 0], [40] * 3)
    np.testing.assert_array_equal(small[0, 1], [10, 20, 30])
    np.testing.assert_array_equal(small[1, 1], [200] * 3)


def test_bundled_model_writes_ll_star_and_rr_star_at_the_input_size(bundled):
    from dms_ray.generator.sampler import resize_uint8

    scene = render_scene(0, SceneConfig(height=64, width=128), index=9)
    left, right = scene.views["left"], scene.views["right"]
    out = bundled.generate(left, right, [get_view("ll*"), get_view("rr*")], steps=1, seed=0,
                           sample_id="s")
    assert set(out) == {"ll_star", "rr_star"}
    assert all(v.shape == (64, 128, 3) and v.dtype == np.uint8 for v in out.values())
    # X = 0.5 = the same one-baseline move on the source shrunk to 32x64, resized back: the
    # same item (name, seed) generated at X = 1 from the shrunk source, then enlarged.
    for name, src in (("ll_star", left), ("rr_star", right)):
        spec = get_view(name)
        at_one = ViewSpec(name, spec.source, spec.prompt, 1.0)
        small = bundled.generate(resize_uint8(src, (32, 64)), resize_uint8(src, (32, 64)),
                                 [at_one], steps=1, seed=0, sample_id="s")[name]
        assert small.shape == (32, 64, 3)
        back = resize_uint8(small, (64, 128)).astype(int)
        assert np.abs(back - out[name].astype(int)).mean() < 1.0, name


def test_small_sources_are_padded_to_the_latent_multiple(bundled):
    # 40x72 at X = 0.3 -> 12x22, padded to the model's multiple (16) and cropped back exactly
    rng = np.random.default_rng(0)
    left = (rng.random((40, 72, 3)) * 255).astype(np.uint8)
    views = [get_view("l-x0.3"), get_view("r+x0.3")]
    assert [round(v.position, 6) for v in views] == [round(-1 / 0.3, 6), round(1 + 1 / 0.3, 6)]
    out = bundled.generate(left, left, views, steps=1, seed=0)
    assert {k: v.shape for k, v in out.items()} == {v.name: (40, 72, 3) for v in views}


def test_generate_config_names_the_far_views():
    from dms_ray.generate.plan import GenerateConfig, params_key

    cfg = load_config(GenerateConfig, None, ['views=["ll*", "rr*", "l+x2", "r-x4"]'])
    assert list(cfg.specs) == ["ll_star", "rr_star", "c", "rl_x4"]
    assert [s.position for s in cfg.specs.values()] == [-2.0, 3.0, 0.5, 0.75]
    cli = load_config(GenerateConfig, None, ["views=ll*,rr*"])
    assert list(cli.specs) == ["ll_star", "rr_star"]
    keys = {params_key("g", get_view(n), 2, "ddim", 0) for n in ("ll", "ll*", "rr", "rr*")}
    assert len(keys) == 4  # X = 0.5 is its own recipe
    with pytest.raises(ValueError, match="rescale X must be a finite number > 0"):
        load_config(GenerateConfig, None, ["views=l+x0"])


# ------------------------------------------------------------------------------------------
# the synthetic set
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, s", [("ll_star", -2.0), ("rr_star", 3.0)])
def test_synthetic_far_views_warp_back_exactly_with_exact_masks(name, s):
    assert VIEW_POSITIONS[name] == s == get_view(name).position
    scene = render_scene(4, EXACT, index=1)
    d = scene.disp_left
    assert np.all(np.mod(d, 6.0) == 0)
    np.testing.assert_array_equal(scene.views[name], render_view(scene.params, s))
    m = masks_for(scene)[name]
    u = np.arange(d.shape[1])[None, :] - s * d
    np.testing.assert_array_equal(m.out_of_frame, (u < 0) | (u > d.shape[1] - 1))
    assert m.out_of_frame.any() and not (m.occluded & m.out_of_frame).any()
    # twice / three times the shift of ll / rr: more of the frame falls out
    nearer = "ll" if s < 0 else "rr"
    assert m.out_of_frame.sum() > masks_for(scene)[nearer].out_of_frame.sum()
    left = scene.views["left"].astype(int)
    err = np.abs(warp_to_left(scene.views[name], d, s).astype(int) - left).max(axis=2)
    assert m.valid.mean() > 0.3 and err[m.valid].max() == 0  # exact on every visible pixel
    assert err[~m.valid].max() > 0  # and the masked pixels really differ


def test_synthetic_shards_carry_the_far_views(tmp_path):
    assert {"ll_star", "rr_star"} <= set(SYNTHETIC_VIEW_COLUMNS)
    assert all("*" not in c for c in SYNTHETIC_VIEW_COLUMNS)
    write_synthetic_shards(tmp_path / "set", 2, 16, 32, seed=1, val_fraction=0.0)
    samples = list(read_stereo_shards(tmp_path / "set"))
    cfg = SceneConfig(height=16, width=32)
    for i, sample in enumerate(samples):
        params = render_scene(1, cfg, index=i).params
        np.testing.assert_array_equal(sample.views["ll_star"], render_view(params, -2.0))
        np.testing.assert_array_equal(sample.views["rr_star"], render_view(params, 3.0))


# ------------------------------------------------------------------------------------------
# stage 2: data, loss, geometry
# ------------------------------------------------------------------------------------------


def _exact_shards(tmp_path):
    from dms_ray.data.shards import ShardWriter, encode_sample, stereo_schema
    from dms_ray.data.synthetic_set import to_stereo_sample

    scenes = [render_scene(4, EXACT, index=i) for i in range(3)]
    with ShardWriter(tmp_path / "exact", stereo_schema(SYNTHETIC_VIEW_COLUMNS)) as w:
        for i, sc in enumerate(scenes):
            w.write(encode_sample(to_stereo_sample(sc, split="val" if i == 2 else "train")))
    return tmp_path / "exact", scenes


def test_oracle_far_views_reach_the_loss_with_zero_error_where_visible(tmp_path):
    from dms_ray.depth.config import DepthConfig
    from dms_ray.depth.data import decode_example, load_tables
    from dms_ray.depth.geometry import out_of_frame_mask
    from dms_ray.depth.losses import min_reprojection_loss

    path, scenes = _exact_shards(tmp_path)
    cfg = load_config(DepthConfig, None, [f"data.path={path}", "data.views=oracle",
                                          'data.use=["r", "ll*", "rr*"]'])
    assert [s.position for s in cfg.view_specs] == [1.0, -2.0, 3.0]
    train, _, cols = load_tables(cfg)
    assert cols == {"right": 1.0, "ll_star": -2.0, "rr_star": 3.0}
    assert {"ll_star", "rr_star"} <= set(train.column_names)
    ex = decode_example(train.to_pylist()[0], cols)
    scene = scenes[0]
    np.testing.assert_array_equal(ex["views"][-2.0], scene.views["ll_star"])

    def t(img: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255

    disp = torch.from_numpy(scene.disp_left)[None, None].float()
    views = {s: t(img) for s, img in ex["views"].items()}
    _, extras = min_reprojection_loss(t(ex["left"]), views, disp, alpha=0.0)  # pure L1
    masks = masks_for(scene, {"r": 1.0, "ll_star": -2.0, "rr_star": 3.0})
    any_valid = np.logical_or.reduce([m.valid for m in masks.values()])
    min_err = extras["min_error"][0, 0].numpy()
    assert any_valid.mean() > 0.9 and min_err[any_valid].max() == 0
    for s, m in ((-2.0, masks["ll_star"]), (3.0, masks["rr_star"])):
        np.testing.assert_array_equal(out_of_frame_mask(disp, s)[0, 0].numpy(), m.out_of_frame)
    in_frame = np.logical_or.reduce([~m.out_of_frame for m in masks.values()])
    np.testing.assert_array_equal(extras["in_frame_any"][0, 0].numpy(), in_frame)


def test_oracle_view_folder_round_trip_by_name_and_position(tmp_path):
    from dms_ray.data.views_io import available_positions, wide_views, write_oracle_views

    path, _ = _exact_shards(tmp_path)
    out = write_oracle_views(path, tmp_path / "views", ["ll_star", "rr_star"])
    assert available_positions(out) == {"ll_star": -2.0, "rr_star": 3.0}
    wide = wide_views(out, [get_view("ll*"), view_at(3.0, name="far_right")])  # by position
    assert wide.column_names == ["sample_id", "ll_star", "far_right"]
    rows = read_table(path).to_pylist()
    by_id = {r["sample_id"]: r for r in rows}
    for r in wide.to_pylist():
        assert r["far_right"] == by_id[r["sample_id"]]["rr_star"]


# ------------------------------------------------------------------------------------------
# the sweep's X rows and the table order
# ------------------------------------------------------------------------------------------


def test_rescale_rows_match_the_supplementary_table():
    assert [[v.name for v in rescale_row(x)] for x in (0.5, 1, 1.5, 2, 3)] == [
        ["ll_star", "rr_star"], ["ll", "rr"], ["t23"], ["c"], ["t13"]]
    assert rescale_row(0.5) == (LL_STAR, RR_STAR)
    with pytest.raises(ValueError, match="finite number > 0"):
        rescale_row(0)


def test_sweep_x_rows_parse_and_sort_x_half_first():
    from dms_ray.sweep.compare import aggregate
    from dms_ray.sweep.config import SpaceConfig, SweepError
    from dms_ray.sweep.space import variants
    from dms_ray.sweep.views import needed_views

    rows = variants(SpaceConfig(views=(("r", "ll*", "rr*"),), x=(2, 0.5, 1)))
    assert [(r.label, r.use) for r in rows] == [
        ("r+ll_star+rr_star", ("r", "ll_star", "rr_star")), ("X=2", ("r", "c")),
        ("X=0.5", ("r", "ll_star", "rr_star")), ("X=1", ("r", "ll", "rr")),
        ("X=all", ("r", "c", "ll_star", "rr_star", "ll", "rr"))]
    assert [s.position for s in needed_views(rows)] == [-2.0, 3.0, 0.5, -1.0, 2.0]
    runs = [{"params": {"backbone": "pasmnet", "label": r.label, "order": f"{r.order:g}"},
             "metrics": {"epe_all": 1.0}} for r in rows]
    assert [r.label for r in aggregate(runs)] == [
        "r+ll_star+rr_star", "X=0.5", "X=1", "X=2", "X=all"]
    with pytest.raises(ValueError, match="space.x"):
        SpaceConfig(x=(0.0,))
    with pytest.raises(SweepError, match="space.views"):
        variants(SpaceConfig(views=(("r", "l+x0"),)))


def test_shipped_scale_x_sweep_has_the_half_row():
    from dms_ray.sweep.config import SweepConfig
    from dms_ray.sweep.space import variants

    conf = Path(__file__).resolve().parents[1] / "conf" / "sweep" / "scale_x.yaml"
    cfg = load_config(SweepConfig, conf)
    rows = {r.label: r for r in variants(cfg.space)}
    assert rows["X=0.5"].use == ("r", "ll_star", "rr_star")
    assert sorted(rows, key=lambda k: rows[k].order) == [
        "r", "X=0.5", "X=1", "X=1.5", "X=2", "X=3", "X=all"]
    assert json.dumps(rows["X=all"].use) == json.dumps(
        ["r", "ll_star", "rr_star", "ll", "rr", "t23", "c", "t13"])


def test_sweep_rerenders_a_synthetic_set_without_the_far_views(tmp_path):
    import pyarrow.parquet as pq

    from dms_ray.data.shards import ShardWriter, encode_sample, part_files, stereo_schema
    from dms_ray.data.synthetic_set import to_stereo_sample
    from dms_ray.sweep.config import SweepConfig, base_depth_config
    from dms_ray.sweep.views import check_views, prepare_data

    conf = Path(__file__).resolve().parents[1] / "conf" / "sweep" / "debug.yaml"
    cfg = load_config(SweepConfig, conf, [f"output={tmp_path}", "data.path=", "data.views=oracle",
                                          "data.synthetic={num: 2, height: 16, width: 32}"])
    s = cfg.data.synthetic
    old = tmp_path / "data" / f"synthetic_{s.height}x{s.width}_n{s.num}_seed{s.seed}"
    five = ("ll", "t13", "c", "t23", "rr")  # a set rendered before ll_star / rr_star
    with ShardWriter(old, stereo_schema(five)) as w:
        sample = to_stereo_sample(render_scene(0, SceneConfig(height=16, width=32)))
        sample.views = {k: sample.views[k] for k in five}
        w.write(encode_sample(sample))
    stereo, views = prepare_data(cfg, base_depth_config(cfg), tmp_path)
    assert stereo == old and views == "oracle"
    assert set(SYNTHETIC_VIEW_COLUMNS) <= set(pq.read_schema(part_files(stereo)[0]).names)
    assert check_views(stereo, views, [LL_STAR, RR_STAR]) == []
