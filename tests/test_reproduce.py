"""Geometric baselines (known answers) and the reproduction command end to end (quick mode)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from dms_ray.baselines.warp import fill_from_background, forward_warp, sgm_disparities, splat
from dms_ray.config import ConfigError
from dms_ray.data.synthetic import SceneConfig, render_scene
from dms_ray.data.synthetic_render import disparity_in_view
from dms_ray.reproduce import (
    EVAL_VIEWS,
    EXPERIMENT,
    SECTIONS,
    RegionScores,
    ReproduceError,
    difference,
    held_out_scenes,
    lower_verdict,
    make_config,
    prepare_work,
    source_visibility,
    summarize,
    training_jobs,
)
from dms_ray.reproduce import main as reproduce_main
from dms_ray.reproduce.ablation import depth_overrides, job_for


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize("mode", ["two_tap", "nearest"])
def test_constant_disparity_shifts_exactly(mode):
    img = _texture(6, 20)
    disp = np.full((6, 20), 3.0, np.float32)
    out = forward_warp(img, disp, 1.0, mode=mode)  # target u = x - 3
    np.testing.assert_array_equal(out[:, :17], img[:, 3:])
    # the last 3 columns have no source: filled from the only valid side (the left)
    np.testing.assert_array_equal(out[:, 17:], np.repeat(img[:, 19:20], 3, axis=1))


def test_half_pixel_shift_interpolates():
    img = np.zeros((1, 8, 3), np.uint8)
    img[0, :, 0] = np.arange(8) * 10
    colour, disp_t = splat(img, np.full((1, 8), 1.0, np.float32), 0.5)  # u = x - 0.5
    # target u gets half of x = u + 0.5 ± 0.5 each: the mean of the two neighbours
    np.testing.assert_allclose(colour[0, :7, 0], (np.arange(7) * 10 + 5), atol=1e-4)
    assert np.isfinite(disp_t[0, :7]).all()


def _two_layers(h: int = 4, w: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Background (disp 1, colour 50) with a near block (disp 4, colour 200) at x = 10..14."""
    img = np.full((h, w, 3), 50, np.uint8)
    img[:, 10:15] = 200
    img[:, :, 1] = np.arange(w)  # column id in green, to see where pixels came from
    disp = np.full((h, w), 1.0, np.float32)
    disp[:, 10:15] = 4.0
    return img, disp


def test_near_layer_wins_the_z_buffer():
    img, disp = _two_layers()
    colour, disp_t = splat(img, disp, 1.0)
    # the block lands on 6..10; background pixels 7..9 (-> 6..8) are hidden behind it
    np.testing.assert_array_equal(disp_t[0, 6:11], 4.0)
    np.testing.assert_array_equal(colour[0, 6:11, 0], 200.0)
    np.testing.assert_array_equal(colour[0, 6:11, 1], np.arange(10, 15))
    np.testing.assert_array_equal(disp_t[0, :6], 1.0)  # background left of the block


def test_holes_filled_from_the_background_side():
    img, disp = _two_layers()
    out = forward_warp(img, disp, 1.0)
    # disoccluded: targets 11..13 (background 12..14 was behind the block); background side is
    # the right (background pixel x = 15 lands on 14), not the block on the left
    np.testing.assert_array_equal(out[0, 11:14, 0], 50)
    np.testing.assert_array_equal(out[0, 11:14, 1], 15)
    np.testing.assert_array_equal(out[0, 14:23, 1], np.arange(15, 24))


def test_fill_prefers_the_farther_neighbour_either_side():
    colour = np.zeros((1, 5, 3), np.float32)
    colour[0, 0], colour[0, 4] = 10, 90
    disp = np.array([[1.0, np.nan, np.nan, np.nan, 5.0]], np.float32)
    assert (fill_from_background(colour, disp)[0, 1:4] == 10).all()
    disp = np.array([[5.0, np.nan, np.nan, np.nan, 1.0]], np.float32)
    assert (fill_from_background(colour, disp)[0, 1:4] == 90).all()


def test_exact_disparity_reproduces_synthetic_views():
    """Hard-edged scene, integer shifts: the splat with GT disparity equals the rendered view on
    every pixel where it shows the surface the view sees (from the left to s=1, from the right to
    s=2). Elsewhere it shows a farther surface: the view sees a layer the source cannot."""
    cfg = SceneConfig(height=32, width=64, antialias=False, disp_quantum_px=1.0, num_shapes=(2, 4))
    scene = render_scene(3, cfg, positions={"left": 0.0, "right": 1.0, "rr": 2.0})
    left, right = scene.views["left"], scene.views["right"]
    for src, disp, shift, target, s in ((left, scene.disp_left, 1.0, right, 1.0),
                                        (right, scene.disp_right, 1.0, scene.views["rr"], 2.0)):
        colour, disp_t = splat(src, disp, shift)
        seen = np.isfinite(disp_t) & (disp_t == disparity_in_view(scene.params, s))
        assert seen.mean() > 0.8
        np.testing.assert_array_equal(np.rint(colour[seen]).astype(np.uint8), target[seen])


def test_sgm_right_disparity_by_flipping():
    """On a fronto-parallel shifted texture, left and right SGM disparities agree in the middle."""
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, (24, 72, 3), dtype=np.uint8)
    left, right = base[:, 2:50], base[:, 6:54]  # right(x) = left(x + 4): d = 4 everywhere
    d_l, d_r = sgm_disparities(np.ascontiguousarray(left), np.ascontiguousarray(right), 12)
    assert np.isfinite(d_l).all() and np.isfinite(d_r).all()
    np.testing.assert_allclose(np.median(d_l[:, 8:-8]), 4.0, atol=0.25)
    np.testing.assert_allclose(np.median(d_r[:, 8:-8]), 4.0, atol=0.25)


# --------------------------------------------------------------------------------------------
# orchestration pieces
# --------------------------------------------------------------------------------------------


def test_seed_statistics_known_answers():
    a, b = summarize([1.0, 2.0, 3.0]), summarize([5.0, 6.0, 7.0])
    assert (a.mean, a.std, a.n) == (2.0, 1.0, 3)
    d = difference(a, b)  # Welch: se = sqrt(2/3), df = 4, t = 2.7764451051977987 (exact)
    assert d.diff == 4.0 and d.relative == 2.0
    t = 2.7764451051977987
    np.testing.assert_allclose([d.lo, d.hi], [4 - t * np.sqrt(2 / 3), 4 + t * np.sqrt(2 / 3)],
                               rtol=1e-12)
    assert lower_verdict(b, a) == "lower" and lower_verdict(a, b) == "higher"
    assert lower_verdict(a, summarize([1.1, 2.1, 2.9])) == "within noise"
    assert lower_verdict(summarize([2.0]), summarize([1.0])) == "n < 2"
    assert summarize([1.0, float("nan")]).n == 1


def test_training_jobs_share_the_r_only_run_per_seed():
    cfg = make_config(quick=False, overrides=["backbones=[pasmnet, stereonet]",
                                              "train_seeds=[0, 1]", "generated_rows=[all]",
                                              "rescale_rows=[all]"])
    jobs = training_jobs(cfg)
    keys = [j.key for j in jobs]
    assert len(keys) == len(set(keys))
    # per backbone: r + 3 oracle + 3 generated; the rescale backbone adds X=0.5, t23, t13,
    # all (x2); once per seed
    # ... and the longer r-only run of the convergence check per backbone and seed
    assert len(jobs) == 2 * (2 * 7 + 2 * 4 + 2)
    assert cfg.generated_train_views == ("ll", "rr", "c", "t13", "t23", "ll_star", "rr_star")
    # the page's cut grid: generated views for +ll+rr+c only, rescale rows X=1 and X=2 (the
    # +ll+rr and +c runs): per backbone r + 3 oracle + 1 generated, plus the longer r-only run
    cut = make_config(quick=False, overrides=["backbones=[pasmnet, stereonet]",
                                              "train_seeds=[0, 1]"])
    cut_jobs = training_jobs(cut)
    assert len(cut_jobs) == 2 * (2 * 5 + 2)
    assert {j.views for j in cut_jobs if j.source == "generated"} == {("r", "ll", "rr", "c")}
    assert cut.generated_train_views == ("ll", "rr", "c")
    assert [label for label, _ in cut.rescale_table] == [
        "r (baseline)", "X=1 (s=-1, 2)", "X=2 (s=1/2)"]
    with pytest.raises(ConfigError, match="unknown row"):
        make_config(overrides=["generated_rows=[+ll]"])
    assert sum(j.views == ("r",) and not j.steps for j in jobs) == 2 * 2
    assert all(j.source == "none" for j in jobs if j.views == ("r",))
    assert {j.row for j in jobs if j.seed == 0} == {j.row for j in jobs if j.seed == 1}
    longer = [j for j in jobs if j.steps]
    assert {(j.backbone, j.seed, j.steps) for j in longer} == {
        (bb, seed, 2 * cfg.train_steps) for bb in ("pasmnet", "stereonet") for seed in (0, 1)}
    assert all(j.views == ("r",) and j.row.endswith(f"-{2 * cfg.train_steps}steps") for j in longer)
    assert jobs[len(jobs) // 2 - 1].steps  # each seed's block ends with its longer runs
    overrides = depth_overrides(cfg, longer[0], Path("/w"))
    assert f"train.max_steps={2 * cfg.train_steps}" in overrides
    assert f"train.eval_every={cfg.train_steps // cfg.curve_points}" in overrides
    off = make_config(quick=False, overrides=["convergence_factor=1"])
    assert off.long_steps == 0 and not [j for j in training_jobs(off) if j.steps]


def test_convergence_verdict_compares_the_longer_runs_beyond_the_noise():
    """Known answers: longer runs lower beyond the seed spread = still improving; within it =
    no gain beyond the noise; the claim line names the verdict, both EPEs and the change."""
    from dms_ray.reproduce.tables import convergence_claims, convergence_rows
    from dms_ray.reproduce.verdicts import row_runs

    def results(short: list[float], long: list[float], long_steps: int = 200) -> dict:
        out = {}
        for steps, epes in ((0, short), (long_steps, long)):
            for seed, e in enumerate(epes):
                job = job_for("gwcnet", "oracle", ("r",), seed, steps)
                out[job.key] = {"key": job.key, "row": job.row, "seed": seed,
                                "metrics": {"epe_all": e},
                                "curve": [{"step": 50.0, "epe_all": e + 1}, {"step": 100.0,
                                                                             "epe_all": e}]}
        return out

    improving = results([2.0, 2.1, 1.9], [1.0, 1.1, 0.9])
    flat = results([2.0, 2.1, 1.9], [2.05, 1.9, 2.0])
    assert convergence_rows(row_runs(improving), ["gwcnet"], 100, 200)[0][4] == "still improving"
    word = convergence_rows(row_runs(flat), ["gwcnet"], 100, 200)[0][4]
    assert word.startswith("converged (within noise, MDE ") and word.endswith(" %)")
    # at 1.5x the steps "within noise" is not called converged
    at_1_5 = convergence_rows(row_runs(results([2.0, 2.1, 1.9], [2.05, 1.9, 2.0], 300)),
                              ["gwcnet"], 200, 300)[0][4]
    assert at_1_5.startswith("no gain beyond the noise at 1.5× the steps (MDE ")
    line = convergence_claims(flat, ["gwcnet"], 100, 200)[0]
    assert "converged (within noise" in line and "2.000 ± 0.100" in line and "200 steps" in line
    assert "mean change −0.8 %" in line  # (2.05 + 1.9 + 2.0) / 3 = 1.983 against 2.0
    one_seed = results([2.0], [1.0])
    assert convergence_rows(row_runs(one_seed), ["gwcnet"], 100, 200)[0][4] == "n < 2"
    # paired: a shift the same on every seed is beyond the noise although the seeds' spread
    # (Welch, unpaired) would hide it
    shifted = results([2.0, 2.4, 1.6], [1.9, 2.3, 1.5])
    assert convergence_rows(row_runs(shifted), ["gwcnet"], 100, 200)[0][4] == "still improving"
    assert lower_verdict(summarize([2.0, 2.4, 1.6]), summarize([1.9, 2.3, 1.5])) == "within noise"


def test_source_visibility_from_the_left_is_masks_for():
    """With the left view as target, the holes of a view seen from s are masks_for's masks."""
    from dms_ray.data.synthetic import SceneConfig, masks_for, sample_scene

    params = sample_scene(np.random.default_rng([0, 5]), SceneConfig(height=32, width=64))
    for s in (1.0, 2.0, -1.0, 0.5):
        occ, oof = source_visibility(params, 0.0, s)
        m = masks_for(params, {"v": s})["v"]
        np.testing.assert_array_equal(occ, m.occluded)
        np.testing.assert_array_equal(oof, m.out_of_frame)


def test_holes_of_a_moved_view_are_where_a_shift_cannot_copy():
    """Hard-edged scene, integer disparities: target pixels the source sees are exactly the
    ones the exact-disparity splat fills with the right surface; the holes are the rest."""
    from dms_ray.baselines.warp import splat

    cfg = SceneConfig(height=32, width=64, antialias=False, disp_quantum_px=1.0,
                      num_shapes=(2, 4))
    scene = render_scene(3, cfg, positions={"left": 0.0, "right": 1.0})
    occ, oof = source_visibility(scene.params, 1.0, 0.0)  # r seen from l
    holes = occ | oof
    assert 0.02 < holes.mean() < 0.5 and oof[:, -1].all()
    _, disp_t = splat(scene.views["left"], scene.disp_left, 1.0, mode="nearest")
    hit = np.isfinite(disp_t) & (disp_t == disparity_in_view(scene.params, 1.0))
    np.testing.assert_array_equal(hit, ~holes)


def test_region_scores_known_answer():
    gt = np.full((16, 16, 3), 100, np.uint8)
    pred = gt.copy()
    holes = np.zeros((16, 16), bool)
    holes[:, 8:] = True
    pred[holes] = 110  # error 10 everywhere in the holes, none where seen
    acc = RegionScores()
    acc.add(pred, gt, holes)
    row = acc.row()
    assert row["hole_percent"] == 50.0 and row["l1_seen"] == 0.0 and row["l1_holes"] == 10.0
    assert row["psnr_seen"] == float("inf")
    np.testing.assert_allclose(row["psnr_holes"], 10 * np.log10(255 ** 2 / 100))
    assert row["ssim_holes"] < row["ssim_seen"] < 1.0  # windows straddling the edge mix both
    same = RegionScores()
    same.add(gt, gt, holes)
    assert same.row()["ssim_seen"] == same.row()["ssim_holes"] == 1.0


def test_config_presets_overrides_and_errors():
    quick = make_config(quick=True, overrides=["train_steps=7"])
    assert quick.mode == "quick" and quick.train_steps == 7 and quick.backbones == ("stereonet",)
    assert make_config().x_backbone == "pasmnet"
    with pytest.raises(ValueError, match="unknown config key"):
        make_config(overrides=["no_such_key=1"])
    with pytest.raises(ValueError, match="sheet_scene"):
        make_config(quick=True, overrides=["sheet_scene=9"])


def test_work_folder_not_ours_is_refused(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(ReproduceError, match="not made by reproduce"):
        prepare_work(tmp_path)
    ours = prepare_work(tmp_path / "work")
    (ours / "stale").mkdir()
    assert not (prepare_work(ours) / "stale").exists()  # ours: emptied


def test_resume_keeps_finished_runs_only_with_the_same_settings(tmp_path):
    cfg = {"train_steps": 5, "workers": 2}
    work = prepare_work(tmp_path / "work", cfg)
    (work / "jobs" / "a-seed0.json").write_text("{}")
    (work / "shards").mkdir()
    kept = prepare_work(work, {**cfg, "workers": 1}, resume=True)  # workers may differ
    assert (kept / "jobs" / "a-seed0.json").is_file() and not (kept / "shards").exists()
    assert not (prepare_work(work, {**cfg, "train_steps": 6}, resume=True)
                / "jobs" / "a-seed0.json").exists()


def test_held_out_scenes_have_exact_masks():
    cfg = make_config(quick=True, overrides=["num_eval=2"])
    scenes = held_out_scenes(cfg)
    assert [s.sample.split for s in scenes] == ["val", "val"]
    for s in scenes:
        h, w = s.sample.left.shape[:2]
        x = np.arange(w)[None, :]
        np.testing.assert_array_equal(s.oof, x - s.sample.disp_left < 0)
        assert s.occ.any() and not (s.occ & s.oof).any()


# --------------------------------------------------------------------------------------------
# the command, end to end
# --------------------------------------------------------------------------------------------


def _table_cells(markdown: str) -> list[str]:
    return [c.strip() for line in markdown.splitlines() if line.startswith("|")
            for c in line.strip("|").split("|")]


@pytest.mark.slow
def test_reproduce_quick_end_to_end(tmp_path, mlflow_uri):
    out = tmp_path / "docs"
    code = reproduce_main(["--quick", "--output", str(out), "--work", str(tmp_path / "work"),
                           "--tracking-uri", mlflow_uri])
    assert code == 0
    page = (out / "RESULTS.md").read_text()
    for header in SECTIONS.values():
        assert header + "\n" in page, header
    assert "--quick" in page and "torch" in page
    cells = _table_cells(page)
    assert cells and not [c for c in cells if "nan" in c.lower()]
    # every metric cell of the ablation and SGM tables holds a number (quick mode has data)
    body = page.split(SECTIONS["ablation"])[1].split(SECTIONS["middlebury"])[0]
    ours = "\n".join(line for line in body.splitlines() if not line.startswith("| paper"))
    numeric = [c.strip("*") for c in _table_cells(ours) if re.fullmatch(r"[\d.*–-]+", c)]
    assert numeric and "–" not in numeric
    numbers = json.loads((out / "results" / "results.json").read_text())
    assert numbers["failures"] == []
    assert {r["view"] for r in numbers["views"]} == set(EVAL_VIEWS)
    assert {r["view"] for r in numbers["holes"]} == set(EVAL_VIEWS)
    assert {r["method"] for r in numbers["holes"]} == {"DMS", "copy", "SGM warp", "exact warp"}
    # both SGM + DMS rules, each with oracle and generated views, labelled on the page
    assert set(numbers["sgm"]) == {"sgm", "sgm+dms min oracle", "sgm+dms min generated",
                                   "sgm+dms visible_mean oracle", "sgm+dms visible_mean generated"}
    assert "per-pixel minimum (paper)" in page and "visible_mean (this project)" in page
    # the paper's figures beside ours: Table 5's SceneFlow +ll+rr+c Occ change is -50.8 %
    assert "paper SceneFlow" in page and "−50.8 %" in page and "−13.5 %" in page
    # the r-only run has its training curve; quick mode has one seed, so n < 2 verdicts
    assert any(r.get("curve") for r in numbers["depth"].values())
    assert "n < 2" in page
    for name in ("view_psnr", "contact_sheet", "holes", "ablation", "curves", "rescale_x", "sgm",
                 "middlebury"):
        png = out / "results" / f"{name}.png"
        assert png.stat().st_size > 1000 and f"results/{name}.png" in page
    import mlflow

    runs = mlflow.MlflowClient(mlflow_uri).search_runs(
        [mlflow.MlflowClient(mlflow_uri).get_experiment_by_name(EXPERIMENT).experiment_id])
    assert len(runs) == 1 and "views/c/dms_psnr" in runs[0].data.metrics
    # the page again from results.json (no run), with the README's summary between its markers
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- reproduce-summary:start -->\nold\n"
                      "<!-- reproduce-summary:end -->\nrest\n")
    (out / "RESULTS.md").unlink()
    assert reproduce_main(["--page-only", "--output", str(out), "--readme", str(readme)]) == 0
    again = (out / "RESULTS.md").read_text()
    assert again.split(SECTIONS["verdicts"])[1] == page.split(SECTIONS["verdicts"])[1]
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("<!-- reproduce-summary:end -->\nrest\n")
    assert "\nold\n" not in text and "Stage 2 at small scale (stereonet; 1 seeds" in text
    readme.write_text("no markers")
    assert reproduce_main(["--page-only", "--output", str(out), "--readme", str(readme)]) == 2


def test_missing_model_is_a_clear_error_before_any_work(tmp_path, capsys):
    code = reproduce_main(["--quick", "--model", str(tmp_path / "nope"), "--work",
                           str(tmp_path / "work"), "--output", str(tmp_path / "out"),
                           "--no-tracking"])
    assert code == 2
    assert "nope" in capsys.readouterr().err and not (tmp_path / "work").exists()


def test_training_curves_come_from_the_r_only_runs_alone(tmp_path) -> None:
    """Every run ends with one validation; only the r-only runs record a curve along training,
    and only they are drawn and judged for convergence."""
    from dms_ray.reproduce.ablation import baseline_curves
    from dms_ray.reproduce.plots import plot_curves
    from dms_ray.reproduce.tables import convergence_claims

    def run(row: str, seed: int, epes: list[float]) -> dict:
        return {"row": row, "seed": seed, "key": f"{row}-seed{seed}",
                "curve": [{"step": 50.0 * (i + 1), "epe_all": e} for i, e in enumerate(epes)]}

    results = {r["key"]: r for r in [
        run("gwcnet-none-r", 1, [2.1, 2.0, 2.02, 2.0]), run("gwcnet-none-r", 0, [2.1, 2.0, 2.0, 2.0]),
        run("gwcnet-oracle-r_c", 0, [9.0]), run("gwcnet-generated-r_ll_rr", 1, [9.0]),
        run("stereonet-none-r", 0, [4.0, 3.0, 2.0, 1.0])]}
    curves = baseline_curves(results)
    assert sorted(curves) == ["gwcnet", "stereonet"]
    assert [r["seed"] for r in curves["gwcnet"]] == [0, 1]
    assert all(r["row"].endswith("-none-r") for runs in curves.values() for r in runs)
    claims = convergence_claims(results, ["gwcnet", "stereonet"])
    assert "gwcnet: validation curve flat" in claims[0] and ": yes;" in claims[0]
    assert "2 seed(s)" in claims[0] and "stereonet" in claims[1] and ": no;" in claims[1]
    # without longer runs nothing is called converged
    assert not any("converged" in c.replace("not called converged", "") for c in claims)
    assert plot_curves(results, tmp_path / "curves.png").stat().st_size > 0


# --------------------------------------------------------------------------------------------
# the paired design: one seed's rows share init and batch order (issue 28)
# --------------------------------------------------------------------------------------------


def test_rows_of_a_seed_share_initial_weights_and_batch_order(tmp_path, monkeypatch):
    """Two rows of one backbone and seed (r only; + generated ll, rr) get the same initial
    weights and the same batches; another seed differs. The generated-view join may return
    rows in any order (Arrow's hash join does on many batches): simulated by reversing it."""
    import torch

    import dms_ray.depth.data as depth_data
    from dms_ray.config import load_config
    from dms_ray.data.synthetic_set import write_synthetic_shards
    from dms_ray.data.views_io import write_oracle_views
    from dms_ray.depth.config import DepthConfig
    from dms_ray.depth.data import load_tables, table_batches
    from dms_ray.depth.loop import build_model

    work = tmp_path / "work"
    write_synthetic_shards(work / "shards", 12, 16, 32, seed=3, val_fraction=0.2)
    write_oracle_views(work / "shards", work / "views", ["ll", "rr"])
    real_join = depth_data.join_views
    monkeypatch.setattr(depth_data, "join_views",
                        lambda *a, **k: real_join(*a, **k).take(list(range(9, -1, -1))))
    cfg = make_config(quick=False, overrides=["backbones=[stereonet]", "train_seeds=[0, 1]"])

    def setup(views: tuple[str, ...], seed: int) -> tuple[list[list[str]], dict]:
        job = job_for("stereonet", "generated", views, seed)
        dcfg = load_config(DepthConfig, Path("conf/depth/synthetic_tiny.yaml"),
                           depth_overrides(cfg, job, work))
        train, _, _ = load_tables(dcfg)
        batches = table_batches(train, dcfg.train.batch_size, dcfg.train.seed)
        order = [[r["sample_id"] for r in next(batches)] for _ in range(5)]
        with torch.random.fork_rng(devices=[]):  # as dms_ray.depth.loop._build_training
            torch.manual_seed(dcfg.train.seed)
            weights = build_model(dcfg).state_dict()
        return order, weights

    base_order, base_w = setup(("r",), 0)
    row_order, row_w = setup(("r", "ll", "rr"), 0)
    other_order, other_w = setup(("r", "ll", "rr"), 1)
    assert row_order == base_order and other_order != base_order
    assert all(torch.equal(base_w[k], row_w[k]) for k in base_w)
    assert not all(torch.equal(base_w[k], other_w[k]) for k in base_w)


def test_pasmnet_rows_train_with_its_own_objective_and_five_seeds_by_default():
    cfg = make_config(quick=False)
    assert cfg.train_seeds == (0, 1, 2, 3, 4)
    pasm = depth_overrides(cfg, job_for("pasmnet", "oracle", ("r", "c")), Path("/w"))
    assert "loss.kind=pasmnet" in pasm
    assert not any(o.startswith("loss.kind") for o in
                   depth_overrides(cfg, job_for("stereonet", "oracle", ("r", "c")), Path("/w")))


def test_page_regenerates_from_results_json_with_paired_verdicts():
    """The shipped results.json renders again (older files lack the run record); the summary
    lists holds / within noise (with an MDE) / reversed, and nothing is called converged
    except by the paired test at twice the steps."""
    from dms_ray.reproduce.page import page_from_numbers
    from dms_ray.reproduce.verdicts import readme_summary

    numbers = json.loads(Path("docs/results/results.json").read_text())
    page = page_from_numbers(numbers)
    for header in SECTIONS.values():
        assert header + "\n" in page, header
    claims = page.split(SECTIONS["verdicts"])[1].split(SECTIONS["views"])[0]
    assert "**Holds**" in claims and "**Within noise**" in claims and "**Reversed**" in claims
    assert re.search(r"within noise \(MDE \d+\.\d %\)|MDE \d+\.\d %", claims)
    assert "Welch" not in claims
    verdicts = [ln for ln in page.splitlines() if "**converged" in ln]
    assert verdicts and all("**converged (within noise, MDE" in ln for ln in verdicts)
    assert "converged (within noise)**" not in page  # the old, untested wording
    text = readme_summary(numbers)
    assert text.startswith("Stage 2 at small scale") and "EPE All" in text
    assert "**Holds**" in text and "MDE" in text


def test_the_hidden_pixel_ceiling_on_known_numbers():
    """Two seeds of an r-only row and of the +ll+rr+c row with round pixel counts: 100 pixels,
    10 occluded at EPE 4, 10 out of frame at EPE 6, 80 visible at EPE 1 (EPE All 1.8)."""
    from dms_ray.reproduce.ceiling import baseline_shares, ceiling_table, visible_change
    from dms_ray.reproduce.verdicts import row_runs

    def run(row: str, seed: int, occ: float, vis: float) -> dict:
        all_ = (occ * 10 + 6.0 * 10 + vis * 80) / 100
        return {"row": row, "seed": seed, "metrics": {
            "epe_all": all_, "n_all": 100, "epe_occ": occ, "n_occ": 10, "epe_oof": 6.0,
            "n_oof": 10, "epe_noc": (all_ * 100 - occ * 10) / 90}}

    results = {f"{row}-{s}": run(row, s, occ, vis) for s in (0, 1)
               for row, occ, vis in (("stereonet-none-r", 4.0, 1.0),
                                     ("stereonet-oracle-r_ll_rr_c", 2.0, 1.1))}
    s = baseline_shares(results, "stereonet")
    assert s["occ_pct"] == 10 and s["oof_pct"] == 10
    assert s["share"] == pytest.approx(100 / 180)  # hidden error 40 + 60 of 180
    assert s["ratio"] == pytest.approx(5.0 / 1.8)
    assert s["ceiling"] == pytest.approx((100 - 1.0 * 20) / 180)  # hidden at EPE 1: 80 saved
    assert visible_change(results, "stereonet-none-r", "stereonet-oracle-r_ll_rr_c") == \
        pytest.approx(0.1)
    assert visible_change(results, "stereonet-none-r", "gwcnet-none-r") != \
        visible_change(results, "stereonet-none-r", "stereonet-none-r")  # nan: no seed shared
    table = ceiling_table(results, row_runs(results), ["stereonet"])
    assert "−44.4 %" in table and "+10.0 %" in table and "not run" in table
