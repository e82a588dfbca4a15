"""Sections 4 and 5: SGM vs SGM + DMS on the held-out scenes (paper Table 6 idea), and this
project's SGM next to OpenCV StereoSGBM on the real Middlebury pair."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from dms_ray.reproduce.config import SGM_EXTRA, SGM_RULES, ReproduceConfig
from dms_ray.reproduce.scenes import EvalScene


def _sgm_metrics(disps: Sequence[np.ndarray], scenes: Sequence[EvalScene]) -> dict[str, float]:
    """Sparse density + hole-filled metrics (every GT pixel counted) with exact masks."""
    from dms_ray.baselines.sgm import fill_holes_rowwise
    from dms_ray.depth.metrics import stereo_metrics

    gt = np.stack([s.sample.disp_left for s in scenes])
    occ, oof = np.stack([s.occ for s in scenes]), np.stack([s.oof for s in scenes])
    sparse = stereo_metrics(np.stack(disps), gt, invalid_pred="exclude")
    filled = np.stack([np.nan_to_num(fill_holes_rowwise(d), nan=0.0) for d in disps])
    out = stereo_metrics(filled, gt, occ=occ, oof=oof)
    out["density"] = sparse["density"]
    out["epe_sparse"] = sparse["epe_all"]
    return out


def sgm_method(rule: str, source: str) -> str:
    """The table's name of SGM + DMS with combination ``rule`` and ``source`` extra views."""
    return f"sgm+dms {rule} {source}"


def sgm_section(scenes: Sequence[EvalScene], generated: dict[str, dict[str, np.ndarray]],
                max_disp: int) -> tuple[dict[str, dict[str, float]], dict[str, list[np.ndarray]]]:
    """SGM with 2 views, and with {ll, rr, c} from the rendered set (oracle) or the generator,
    each combined by the paper's per-pixel minimum and by this project's ``visible_mean``."""
    from dms_ray.baselines.sgm import sgm

    names = ["sgm"] + [sgm_method(rule, src) for rule in SGM_RULES
                       for src in ("oracle", "generated")]
    disps: dict[str, list[np.ndarray]] = {n: [] for n in names}
    seconds: dict[str, float] = dict.fromkeys(disps, 0.0)
    for sc in scenes:
        s = sc.sample
        extra = {"oracle": {p: s.views[n] for n, p in SGM_EXTRA.items()},
                 "generated": {p: generated[s.sample_id][n] for n, p in SGM_EXTRA.items()}}
        for name in names:
            t0 = time.perf_counter()
            if name == "sgm":
                disps[name].append(sgm(s.left, s.right, max_disp))
            else:
                _, rule, src = name.split(" ")
                disps[name].append(sgm(s.left, s.right, max_disp, views=extra[src],
                                       view_cost=rule))
            seconds[name] += time.perf_counter() - t0
    metrics = {}
    for name, ds in disps.items():
        metrics[name] = _sgm_metrics(ds, scenes)
        metrics[name]["seconds_per_scene"] = seconds[name] / len(scenes)
    return metrics, disps


def middlebury_section(cfg: ReproduceConfig) -> tuple[dict[str, dict[str, float]], dict[str, Any]]:
    """Our SGM vs OpenCV StereoSGBM on ``middlebury_motorcycle(scale)``: sparse (with density)
    and hole-filled metrics, and the mean run time over ``middlebury_repeats`` after a warm-up."""
    import cv2

    from dms_ray.baselines.sgm import fill_holes_rowwise, sgm
    from dms_ray.baselines.warp import opencv_sgbm
    from dms_ray.data.sample import middlebury_motorcycle
    from dms_ray.depth.metrics import stereo_metrics

    pair = middlebury_motorcycle(cfg.middlebury_scale)
    methods: dict[str, Callable[[], np.ndarray]] = {
        "dms_ray SGM (census 7x9, 8 paths, LR check, 1 thread)":
            lambda: sgm(pair.left, pair.right, cfg.middlebury_max_disp),
        f"OpenCV StereoSGBM (HH, block 5, {cv2.getNumThreads()} threads)":
            lambda: opencv_sgbm(pair.left, pair.right, cfg.middlebury_max_disp),
    }
    out, disps = {}, {}
    for name, fn in methods.items():
        disp = fn()  # warm-up
        t0 = time.perf_counter()
        for _ in range(cfg.middlebury_repeats):
            disp = fn()
        sec = (time.perf_counter() - t0) / cfg.middlebury_repeats
        sparse = stereo_metrics(disp, pair.disp_left, invalid_pred="exclude")
        dense = stereo_metrics(np.nan_to_num(fill_holes_rowwise(disp), nan=0.0), pair.disp_left)
        out[name] = {"seconds": sec, "density": sparse["density"], "epe_sparse": sparse["epe_all"],
                     "px3_sparse": sparse["px3_all"], "epe_filled": dense["epe_all"],
                     "px3_filled": dense["px3_all"], "d1_filled": dense["d1_all"]}
        disps[name] = disp
    info = {"size": f"{pair.left.shape[1]}x{pair.left.shape[0]}", "pair": pair,
            "gt_percent": float(100 * np.isfinite(pair.disp_left).mean()), "disps": disps}
    return out, info
