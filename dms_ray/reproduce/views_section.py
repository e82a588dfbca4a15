"""Section 1: generated-view quality next to copying the source and forward-warping it with
SGM (and exact) disparity (paper Table 2 and its CARLA table)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from dms_ray.reproduce.config import EVAL_VIEWS
from dms_ray.reproduce.scenes import EvalScene


def warp_baselines(scenes: Sequence[EvalScene], views: Sequence[str], max_disp: int
                   ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict[str, np.ndarray]]]:
    """Forward-warped views of every scene: with SGM disparity and with exact disparity.

    shift = s - base(source): the left image with the left disparity, the right image with the
    right disparity (SGM with the pair mirrored, :func:`dms_ray.baselines.warp.sgm_disparities`)."""
    from dms_ray.baselines.warp import forward_warp, sgm_disparities
    from dms_ray.views import BASE, STANDARD

    by_sgm: dict[str, dict[str, np.ndarray]] = {}
    by_gt: dict[str, dict[str, np.ndarray]] = {}
    for sc in scenes:
        s = sc.sample
        d_l, d_r = sgm_disparities(s.left, s.right, max_disp)
        by_sgm[s.sample_id], by_gt[s.sample_id] = {}, {}
        for name in views:
            spec = STANDARD[name]
            src = s.left if spec.source == "left" else s.right
            shift = spec.position - BASE[spec.source]
            d_sgm, d_gt = (d_l, s.disp_left) if spec.source == "left" else (d_r, s.disp_right)
            by_sgm[s.sample_id][name] = forward_warp(src, d_sgm, shift)
            by_gt[s.sample_id][name] = forward_warp(src, d_gt, shift)
    return by_sgm, by_gt


def view_quality(scenes: Sequence[EvalScene], generated: dict[str, dict[str, np.ndarray]],
                 warped_sgm: dict[str, dict[str, np.ndarray]],
                 warped_gt: dict[str, dict[str, np.ndarray]]) -> list[dict[str, Any]]:
    """Per view: PSNR/SSIM of DMS, copy, warp (SGM), warp (exact disparity) via ``score_views``."""
    from dms_ray.generator.evaluation import score_views
    from dms_ray.views import STANDARD

    views = [STANDARD[v] for v in EVAL_VIEWS]
    samples = [s.sample for s in scenes]
    dms = {r["view"]: r for r in score_views(samples, generated, views)}
    sgm = {r["view"]: r for r in score_views(samples, warped_sgm, views)}
    gt = {r["view"]: r for r in score_views(samples, warped_gt, views)}
    rows = []
    for v in views:
        if v.name not in dms:
            continue
        d = dms[v.name]
        rows.append({"view": v.name, "position": float(v.position), "n": int(d["n"]),
                     "dms_psnr": d["psnr"], "dms_ssim": d["ssim"],
                     "copy_psnr": d["copy_psnr"], "copy_ssim": d["copy_ssim"],
                     "warp_sgm_psnr": sgm[v.name]["psnr"], "warp_sgm_ssim": sgm[v.name]["ssim"],
                     "warp_gt_psnr": gt[v.name]["psnr"], "warp_gt_ssim": gt[v.name]["ssim"]})
    return rows
