"""RESULTS.md: the hardware record, the computed claims and every section's tables
(:func:`render_page`; nothing on the page typed by hand)."""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dms_ray.reproduce import tables as T
from dms_ray.reproduce.ceiling import ceiling_claims, ceiling_table
from dms_ray.reproduce.config import ABLATION_ROWS, RESCALE_ROWS, SECTIONS, ReproduceConfig
from dms_ray.reproduce.verdicts import RowRuns, all_comparisons, row_runs, summary_lines


def hardware() -> dict[str, str]:
    """CPU model and count (/proc/cpuinfo), load, library versions."""
    import cv2
    import torch

    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    return {"cpu": model, "cpus": str(cpus), "load_average_1_5_15": load,
            "torch": torch.__version__, "numpy": np.__version__, "opencv": cv2.__version__,
            "python": platform.python_version(), "platform": platform.platform()}


def middlebury_claim(m: dict[str, dict[str, float]]) -> str:
    ours, cv = list(m.values())
    word = "yes" if ours["epe_filled"] < cv["epe_filled"] else "no"
    return (f"this project's SGM beats OpenCV StereoSGBM on hole-filled EPE: {word} (OpenCV → "
            f"ours: {T.num(cv['epe_filled'], 3)} → {T.num(ours['epe_filled'], 3)}); density "
            f"{T.num(cv['density'], 1)} % → {T.num(ours['density'], 1)} %; time "
            f"{T.num(ours['seconds'] / cv['seconds'], 1)}× OpenCV's")


def views_claims(rows: Sequence[dict[str, Any]]) -> list[str]:
    def yn(a: float, b: float) -> str:
        return "yes" if a > b else "no"

    return [f"{r['view']}: the whole generated view beats copying the source: "
            f"{yn(r['dms_psnr'], r['copy_psnr'])} in PSNR, {yn(r['dms_ssim'], r['copy_ssim'])} in "
            f"SSIM; beats the SGM warp: {yn(r['dms_psnr'], r['warp_sgm_psnr'])} in PSNR, "
            f"{yn(r['dms_ssim'], r['warp_sgm_ssim'])} in SSIM (PSNR DMS {T.num(r['dms_psnr'])}, "
            f"copy {T.num(r['copy_psnr'])}, SGM warp {T.num(r['warp_sgm_psnr'])} dB)"
            for r in rows]


@dataclass
class RunRecord:
    """What the page's header reports."""

    command: str
    cfg: ReproduceConfig
    started: str
    seconds: dict[str, float] = field(default_factory=dict)
    hardware: dict[str, str] = field(default_factory=dict)
    git: str = ""
    failures: list[str] = field(default_factory=list)
    reused: int = 0  # stage-2 runs taken from an interrupted invocation (--resume)


@dataclass
class Sections:
    """Every section's numbers, as the run computed them."""

    views: list[dict[str, Any]]
    holes: list[dict[str, Any]]
    results: dict[str, dict[str, Any]]
    sgm: dict[str, dict[str, float]]
    middlebury: dict[str, dict[str, float]]
    middlebury_info: dict[str, Any]


def _header(rec: RunRecord) -> list[str]:
    cfg, hw = rec.cfg, rec.hardware
    total = rec.seconds.get("total", math.nan)
    out = ["# Reproducing the DMS paper at small scale", "",
           f"Written by `{rec.command}` on {rec.started} (git {rec.git or 'unknown'}). "
           "Do not edit: re-run the command.", ""]
    if cfg.mode == "quick":
        out += ["> **Quick mode**: a smoke test that the command works. Its numbers are not "
                "results (few scenes, a few sampler and training steps, one seed).", ""]
    out += [SECTIONS["run"], ""]
    out.append(T.table(["item", "value"], [
        ["command", f"`{rec.command}`"],
        ["hardware", f"{hw.get('cpu')} ({hw.get('cpus')} CPUs available); load average at start "
                     f"{hw.get('load_average_1_5_15')}"],
        ["software", f"torch {hw.get('torch')}, numpy {hw.get('numpy')}, OpenCV "
                     f"{hw.get('opencv')}, Python {hw.get('python')}"],
        ["time taken", f"**{T.num(total / 60, 1)} min** in all; " + ", ".join(
            f"{k} {T.num(v, 0)} s" for k, v in rec.seconds.items() if k != "total")
         + (f" (this invocation; {rec.reused} stage-2 runs reused from an interrupted one "
            "with the same settings, their time not counted)" if rec.reused else "")],
        ["seeds", f"scenes {cfg.scene_seed}, sampler {cfg.gen_seed} (per item: sha256 of "
                  f"sample, view, seed), stage-2 training "
                  f"{', '.join(map(str, cfg.train_seeds))} (n = {len(cfg.train_seeds)} runs "
                  "per row; the spread is over training seeds only)"],
        ["data", f"{cfg.num_eval} held-out synthetic scenes {cfg.height}x{cfg.width} (exact GT "
                 f"disparity, views and masks); {cfg.num_train_scenes} training scenes "
                 "(seed-0 set; its val rows are never trained on)"],
        ["generator", f"`{cfg.model}`, {cfg.gen_scheduler} {cfg.gen_steps} steps"],
        ["stage 2", f"{', '.join(cfg.backbones)} (tiny widths), {cfg.train_steps} steps, batch "
                    f"{cfg.batch_size}, lr {cfg.lr:g}, from `{cfg.depth_config}`"],
        ["grid", grid_text(cfg)],
        ["workers", f"{cfg.workers} processes, 1 torch thread each"],
    ]))
    if rec.failures:
        out += ["**Failed runs** (their cells read –, n counts the runs that finished):", ""]
        out += [f"- {f}" for f in rec.failures] + [""]
    return out


def _short(rows: Sequence[tuple[str, tuple[str, ...]]]) -> str:
    """Row labels without their bracketed notes, comma-joined (``none`` when empty)."""
    return ", ".join(dict.fromkeys(label.split(" (")[0] for label, _ in rows)) or "none"


def grid_text(cfg: ReproduceConfig) -> str:
    """Which rows were trained, and what of the full grid this run cut."""
    generated = [r for r in ABLATION_ROWS[1:] + cfg.rescale_table[1:] if cfg.on_generated(r[0])]
    cut = ([f"rescale rows {_short([r for r in RESCALE_ROWS if r not in cfg.rescale_table])}"]
           if len(cfg.rescale_table) < len(RESCALE_ROWS) else [])
    if "all" not in cfg.generated_rows:
        cut.append("generated views for the other rows")
    text = (f"Table 5 rows {_short(ABLATION_ROWS)} on oracle views for every backbone; on "
            f"generated views: {_short(generated)}; rescale rows ({cfg.x_backbone}): "
            f"{_short(cfg.rescale_table[1:])}")
    return text + (f" (cut from the full grid to fit the time: {'; '.join(cut)})" if cut else "")


STATS_NOTE = (
    "Within a backbone every row of a seed starts from that seed's initial weights and sees "
    "that seed's batch order, so each stage-2 comparison is paired: the change is taken seed by "
    "seed and judged by the paired t 95 % interval (exact Student-t quantiles, "
    "`dms_ray.reproduce.stats`). A trend **holds** when the interval lies below 0, is "
    "**reversed** when it lies above 0, and is **within noise** otherwise, with its minimum "
    "detectable effect: MDE = (t(0.975, n−1) + t(0.8, n−1)) · sd(differences) / √n, the change a "
    "paired test of these n seeds finds with 80 % power at two-sided α = 0.05, given as a "
    "percentage of the r-only mean; a smaller true change can hide in the noise. n < 2 when a "
    "row has one run (no spread to judge against).")


def _claims(cfg: ReproduceConfig, sec: Sections, runs: RowRuns) -> list[str]:
    """The summary (holds / within noise / reversed) and the claims, computed from the tables
    below."""
    out = [SECTIONS["verdicts"], ""]
    out += [STATS_NOTE, ""]
    out += ["### Summary of the stage-2 verdicts (EPE All / Occ / Oof against r only)", ""]
    out += summary_lines(all_comparisons(runs, cfg.backbones, cfg.x_backbone, cfg.long_steps))
    out += ["### Every claim", ""]
    claims = (views_claims(sec.views) + T.holes_claims(sec.holes)
              + T.trend_claims(runs, cfg.backbones, ABLATION_ROWS, "views are added")
              + ceiling_claims(sec.results, runs, cfg.backbones)
              + T.trend_claims(runs, [cfg.x_backbone], cfg.rescale_table,
                               "views at s = 1/X are added")
              + T.convergence_claims(sec.results, cfg.backbones, cfg.train_steps,
                                     cfg.long_steps, runs)
              + T.sgm_claims(sec.sgm) + [middlebury_claim(sec.middlebury)])
    out += [f"- {c}" for c in claims] + [""]
    return out


def _views_and_holes(sec: Sections, plots: dict[str, str]) -> list[str]:
    """Sections 1 (whole generated views) and 1b (seen pixels and holes)."""
    out = [SECTIONS["views"], ""]
    out.append(T.views_table(sec.views))
    out.append("PSNR in dB, SSIM 7×7 (`dms_ray.generator.evaluation`), whole images. Ground "
               "truth: the real right / left image for r̂ / l̂, the rendered view otherwise. copy "
               "= the source view itself; SGM warp = the source forward-warped with SGM disparity "
               "(z-buffer, holes filled from the background along the row, `dms_ray.baselines.warp`); "
               "exact warp = the same with the exact disparity (not available to a real method). "
               "Paper columns: Table 2's CARLA rows (rendered novel views; r̂ = r ← l, l̂ = l ← r) "
               "and its KITTI 2015 r̂ / l̂ — other data at other sizes: compare trends only.")
    out += ["", f"![view PSNR]({plots['views']})", "", f"![contact sheet]({plots['sheet']})", ""]
    # --- 1b. holes
    out += [SECTIONS["holes"], ""]
    out.append(T.holes_table(sec.holes))
    out.append("seen = target pixels the source view sees under the exact disparity; holes = "
               "the others (occluded in the source or out of its frame), from the scene "
               "geometry (`dms_ray.reproduce.holes.source_visibility`). Pixels pooled over the "
               "held-out scenes; SSIM from the per-pixel 7×7 map averaged over the region; L1 in "
               "grey levels (0–255). A warp can only copy what the source sees: its holes are "
               "filled from the background along the row.")
    out += ["", f"![holes]({plots['holes']})", ""]
    return out


def _ablation(cfg: ReproduceConfig, runs: RowRuns, plots: dict[str, str]) -> list[str]:
    """Section 2: stage 2 with views added, and whether the r-only baseline converged."""
    out = [SECTIONS["ablation"], ""]
    out.append("Relative change of each row against the r-only row, with the paired seed "
               "verdict (noise: within noise, with its MDE), beside the paper's Table 5 "
               "(PASMnet):")
    out.append("")
    out.append(T.trend_table(runs, cfg.backbones, ABLATION_ROWS, T.table5_columns()))
    for src, title in (("oracle", "Oracle views (rendered)"),
                       ("generated", f"DMS-generated views (`{cfg.model}`)")):
        out += [f"### {title}", ""]
        for bb in cfg.backbones:
            out += [f"**{bb}** (mean ± std over seeds)", "",
                    T.runs_table(runs, bb, src, ABLATION_ROWS)]
    out.append("Stage 2 with every view against r only, beside the paper's Table 6:")
    out.append("")
    out.append(T.table6_rows(runs, cfg.backbones, ABLATION_ROWS))
    out.append(f"Evaluated on the {cfg.num_eval} held-out scenes, full frames, exact masks: Occ "
               "= left pixels hidden in the right view, Oof = x − d < 0; EPE in px, >3px in %. "
               "The r-only row is one set of runs shared by both view sources. Generated views: "
               "DMSGenerator called directly on the training scenes, written as generated-view "
               "shards, read by stage 2 (`data.views`).")
    out += ["", f"![ablation]({plots['ablation']})", ""]
    out += ["**Has the r-only baseline converged?**", ""]
    if cfg.long_steps:
        out.append(f"The r-only rows trained again for {cfg.long_steps} steps (same seeds, the "
                   "same cosine schedule stretched to the longer run) against the "
                   f"{cfg.train_steps}-step rows every table uses, held-out EPE All, paired "
                   "per seed: still improving when the longer runs are lower beyond the paired "
                   "95 % interval; converged (within noise) only when they are not and the "
                   "longer runs had at least twice the steps, with the MDE: a gain smaller than "
                   "it may still hide in the noise of these seeds.")
        out += ["", T.convergence_table(runs, cfg.backbones, cfg.train_steps, cfg.long_steps)]
    else:
        out.append("No longer r-only runs (convergence_factor < 2): convergence is not tested, "
                   "only the shape of the validation curves is shown.")
        out.append("")
    out += [f"![r-only training curves]({plots['curves']})", "",
            "Validation EPE (the training shards' val rows) along each r-only run; dashed: the "
            "longer runs.", ""]
    return out


def _ceiling(cfg: ReproduceConfig, sec: Sections, runs: RowRuns) -> list[str]:
    """Section 2b: the ceiling on the EPE All change (``dms_ray.reproduce.ceiling``)."""
    out = [SECTIONS["ceiling"], ""]
    out.append("The extra views enter the loss only where the per-pixel minimum prefers them: "
               "at pixels r does not see (occluded or out of frame). If they made those pixels "
               "as accurate as the visible ones and changed nothing else, EPE All would fall "
               "by the ceiling = (E_hidden − EPE_visible · N_hidden) / (EPE All · N_all), "
               "hidden = occluded ∪ out of frame, E_hidden their summed error, measured on each "
               "backbone's r-only runs (mean over seeds). For the paper (no pixel counts) the "
               "ratio column is EPE Occ / EPE All, and the last column is the share of the "
               "EPE All error the occluded pixels would have to carry for its EPE Occ change "
               "alone to explain its EPE All change (ΔAll / ΔOcc). \"visible\" is the change of the EPE "
               "over the pixels r sees, where r alone supervised the r-only runs: the per-pixel "
               "minimum lets the other views replace r there too.")
    out.append("")
    out.append(ceiling_table(sec.results, runs, cfg.backbones))
    return out


def _rescale(cfg: ReproduceConfig, runs: RowRuns, plots: dict[str, str]) -> list[str]:
    """Section 3: stage 2 with views at s = 1/X added."""
    out = [SECTIONS["rescale"], ""]
    out.append(T.trend_table(runs, [cfg.x_backbone], cfg.rescale_table, T.rescale_columns()))
    out.append("The paper's column is its KITTI 2015 val table (PASMnet; its >3px columns are "
               "D1 there).")
    out.append("")
    for src in ("oracle", "generated"):
        out += [f"**{cfg.x_backbone} · {src}** (mean ± std over seeds)", "",
                T.runs_table(runs, cfg.x_backbone, src, cfg.rescale_table)]
    out += [f"![rescale X]({plots['rescale']})", ""]
    return out


def _sgm_and_middlebury(cfg: ReproduceConfig, sec: Sections, plots: dict[str, str]) -> list[str]:
    """Sections 4 (SGM with the views) and 5 (Middlebury against OpenCV)."""
    out = [SECTIONS["sgm"], ""]
    out.append(T.sgm_table(sec.sgm))
    out.append(f"Census SGM, {cfg.sgm_max_disp} candidates, 8 paths, multi-view left-right "
               "check (`dms_ray.baselines.sgm`). Two ways to combine the views' matching costs: the "
               "paper's per-pixel minimum, and this project's visible_mean (a minimum pass gives "
               "each view's visibility, then the mean over the views that see the pixel). D1 and "
               "EPE on hole-filled maps (every GT pixel counted, exact masks); density and "
               "sparse EPE before filling; the change in brackets is D1 All against SGM.")
    out += ["", f"![SGM]({plots['sgm']})", ""]
    # --- 5. middlebury
    info = sec.middlebury_info
    out += [SECTIONS["middlebury"], ""]
    out.append(f"Middlebury 2014 Motorcycle at scale {cfg.middlebury_scale:g} "
               f"({info['size']}, {T.num(info['gt_percent'], 1)} % of pixels with GT), "
               f"{cfg.middlebury_max_disp} disparity candidates, time = mean of "
               f"{cfg.middlebury_repeats} runs after a warm-up, on the machine above.")
    out.append("")
    out.append(T.table(["method", "time s", "density %", "EPE", ">3px %", "EPE filled",
                        ">3px % filled", "D1 % filled"],
                       [[k, T.num(v["seconds"], 3), T.num(v["density"], 1),
                         T.num(v["epe_sparse"], 3), T.num(v["px3_sparse"]),
                         T.num(v["epe_filled"], 3), T.num(v["px3_filled"]),
                         T.num(v["d1_filled"])] for k, v in sec.middlebury.items()]))
    out += [f"![Middlebury]({plots['middlebury']})", ""]
    return out


def _notes(cfg: ReproduceConfig) -> list[str]:
    """The notes on scale and provenance."""
    out = [SECTIONS["notes"], ""]
    out += [
        f"- Scale: {cfg.height}x{cfg.width} synthetic scenes and tiny networks on CPU, not "
        "KITTI / SceneFlow with Stable Diffusion 2 on GPUs; absolute numbers are not "
        "comparable with the paper's, only the trends (relative changes) are.",
        f"- The generator is `{cfg.model}` (the bundled tiny model unless `--model` is given), "
        "trained on this synthetic family's training scenes; the held-out scenes are its "
        "validation split.",
        "- Oracle views are the renderer's exact views: an upper bound on what generated views "
        "can give.",
        "- SGM + DMS and the geometric warp baselines have no published code; these are this "
        "project's implementations. The paper's figures are copied into "
        "`dms_ray/reproduce/paper.py` from its tables.",
    ]
    return out


# the figures' names under OUTPUT/results/ (driver._plots), as the page links them
PLOT_FILES = {"views": "view_psnr.png", "sheet": "contact_sheet.png", "holes": "holes.png",
              "ablation": "ablation.png", "curves": "curves.png", "rescale": "rescale_x.png",
              "sgm": "sgm.png", "middlebury": "middlebury.png"}


def page_from_numbers(numbers: dict[str, Any], plots_dir: str = "results") -> str:
    """RESULTS.md again from a run's ``results.json`` (``numbers``), e.g. after a change to the
    page or to the statistics; no run repeated. Items older files lack (the start time, the
    git revision, the Middlebury pair's size) read ``unknown``."""
    from dms_ray.config import from_dict

    cfg = from_dict(ReproduceConfig, numbers["config"])
    run = numbers.get("run", {})
    rec = RunRecord(numbers.get("command", "python jobs/reproduce.py"), cfg,
                    run.get("started", "unknown (regenerated from results.json)"),
                    seconds=dict(numbers.get("seconds", {})),
                    hardware=dict(numbers.get("hardware", {})), git=run.get("git", ""),
                    failures=list(numbers.get("failures", [])), reused=int(run.get("reused", 0)))
    info = {"size": "size unknown", "gt_percent": math.nan, **numbers.get("middlebury_info", {})}
    sec = Sections(numbers["views"], numbers["holes"], numbers["depth"], numbers["sgm"],
                   numbers["middlebury"], info)
    return render_page(rec, sec, {k: f"{plots_dir}/{v}" for k, v in PLOT_FILES.items()})


def render_page(rec: RunRecord, sec: Sections, plots: dict[str, str]) -> str:
    """RESULTS.md from the run's numbers."""
    cfg = rec.cfg
    runs = row_runs(sec.results)
    out = _header(rec)
    out += _claims(cfg, sec, runs)
    out += _views_and_holes(sec, plots)
    out += _ablation(cfg, runs, plots)
    out += _ceiling(cfg, sec, runs)
    out += _rescale(cfg, runs, plots)
    out += _sgm_and_middlebury(cfg, sec, plots)
    out += _notes(cfg)
    return "\n".join(out) + "\n"
