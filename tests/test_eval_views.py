from __future__ import annotations

import numpy as np

from dms_ray.data.synthetic import SceneConfig, render_scene
from dms_ray.data.synthetic_set import to_stereo_sample
from dms_ray.generator.evaluation import ground_truth_image, score_views, to_markdown, warp_error
from dms_ray.views import STANDARD, parse_views


def _sample():
    return to_stereo_sample(render_scene(0, SceneConfig(height=32, width=64), 1), "s0")


def test_perfect_views_score_infinite_psnr_and_beat_copy():
    s = _sample()
    views = parse_views("ll,c,rr,r_hat,l_hat")
    generated = {"s0": {v.name: ground_truth_image(s, v) for v in views}}
    rows = {r["view"]: r for r in score_views([s], generated, views)}
    for name in ("ll", "c", "rr", "r_hat", "l_hat"):
        assert rows[name]["psnr"] != rows[name]["psnr"] or rows[name]["psnr"] > 90  # inf is dropped
        assert rows[name]["ssim"] == 1.0
    # r_hat's copy baseline is the left image compared with the right one: a real gap
    assert rows["r_hat"]["copy_psnr"] < 40 and rows["r_hat"]["copy_ssim"] < 1.0
    assert "| c | +0.5 | 1 |" in to_markdown(list(rows.values()))


def test_warp_error_is_small_for_true_view_and_large_for_copy():
    s = _sample()
    for name in ("ll", "c", "rr"):
        v = STANDARD[name]
        true_err = warp_error(s.views[name], s.left, s.disp_left, v.position)
        copy = s.left if v.source == "left" else s.right
        copy_err = warp_error(copy, s.left, s.disp_left, v.position)
        assert true_err < 0.6 * copy_err, name  # occluded pixels keep the true view above 0


def test_ground_truth_lookup_by_position():
    s = _sample()
    assert ground_truth_image(s, STANDARD["r_hat"]) is s.right
    assert ground_truth_image(s, STANDARD["l_hat"]) is s.left
    assert np.array_equal(ground_truth_image(s, parse_views("0.5")[0]), s.views["c"])
    assert ground_truth_image(s, parse_views("0.75")[0]) is None
