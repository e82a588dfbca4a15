"""View quality by region: pixels of a target view that its source view sees, and the holes it
cannot see (occluded in the source or out of its frame), from the synthetic scene's geometry.

Warping a source view (with SGM or exact disparity) can only copy what the source sees; the
holes are where a generator must earn its place, so the page scores every method on both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from dms_ray.data.synthetic_render import SceneParams, layer_ids, layer_sdf

REGIONS = ("seen", "holes")


def source_visibility(params: SceneParams, target: float, source: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(occluded, out_of_frame) bool (H, W) masks of the pixels of the view at ``target`` with
    respect to the view at ``source``; disjoint (out of frame wins).

    A target pixel ``u`` on layer ``k`` (disparity ``d_k``) is the left point ``u + t·d_k``, which
    the source sees at ``u' = u + (t − b)·d_k``: out of frame when ``u'`` leaves [0, W − 1],
    occluded when a nearer layer ``j`` covers ``u'`` (its shape at left coordinate
    ``u' + b·d_j``). With ``target = 0`` this is exactly ``dms_ray.data.synthetic.masks_for``.
    """
    t, b = float(target), float(source)
    h, w = params.height, params.width
    ids = layer_ids(params, t)
    disps = np.array([layer.disp_px for layer in params.layers], np.float64)
    d = disps[ids]
    u = np.arange(w, dtype=np.float64)[None, :] + (t - b) * d
    y = np.arange(h, dtype=np.float64)[:, None]
    oof = (u < 0) | (u > w - 1)
    occ = np.zeros((h, w), bool)
    if t != b:
        for j, layer in enumerate(params.layers):
            if layer.kind == "background":
                continue
            nearer = ids < j  # layers are sorted back to front
            if nearer.any():
                occ |= nearer & (layer_sdf(layer, u + b * layer.disp_px, y) <= 0)
    return occ & ~oof, oof


class RegionScores:
    """Pixels pooled over scenes per region: squared and absolute error sums, SSIM sums."""

    def __init__(self) -> None:
        self.sq = dict.fromkeys(REGIONS, 0.0)
        self.abs = dict.fromkeys(REGIONS, 0.0)
        self.ssim = dict.fromkeys(REGIONS, 0.0)
        self.pixels = dict.fromkeys(REGIONS, 0)
        self.ssim_pixels = dict.fromkeys(REGIONS, 0)
        self.total = 0

    def add(self, pred: np.ndarray, gt: np.ndarray, holes: np.ndarray, win: int = 7) -> None:
        from dms_ray.generator.evaluation import ssim_map

        err = pred.astype(np.float64) - gt.astype(np.float64)
        smap = ssim_map(pred, gt, win)
        inner = np.zeros(holes.shape, bool)  # SSIM's border excluded, as in the whole-image score
        p = win // 2
        inner[p:-p, p:-p] = True
        self.total += holes.size
        for region, mask in (("seen", ~holes), ("holes", holes)):
            self.sq[region] += float((err[mask] ** 2).sum())
            self.abs[region] += float(np.abs(err[mask]).sum())
            self.pixels[region] += int(mask.sum())
            self.ssim[region] += float(smap[mask & inner].sum())
            self.ssim_pixels[region] += int((mask & inner).sum())

    def row(self) -> dict[str, float]:
        """psnr_/ssim_/l1_ per region (L1 in grey levels of 255) and the hole fraction (%)."""
        out: dict[str, float] = {"hole_percent": 100.0 * self.pixels["holes"] / max(1, self.total)}
        for r in REGIONS:
            values = 3 * self.pixels[r]
            mse = self.sq[r] / values if values else math.nan
            out[f"psnr_{r}"] = (math.inf if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)
                                ) if values else math.nan
            out[f"l1_{r}"] = self.abs[r] / values if values else math.nan
            out[f"ssim_{r}"] = (self.ssim[r] / self.ssim_pixels[r] if self.ssim_pixels[r]
                                else math.nan)
        return out


def hole_mask(scene: Any, view: str) -> np.ndarray:
    """bool (H, W): pixels of the view's target image its source does not see."""
    from dms_ray.views import BASE, STANDARD

    spec = STANDARD[view]
    occ, oof = source_visibility(scene.params, spec.position, BASE[spec.source])
    return occ | oof


def region_quality(scenes: Sequence[Any], methods: dict[str, dict[str, dict[str, np.ndarray]]],
                   views: Sequence[str]) -> list[dict[str, Any]]:
    """Rows ``{view, method, hole_percent, psnr_seen, psnr_holes, ssim_*, l1_*}``.

    ``methods``: name -> sample_id -> view -> uint8 image (e.g. DMS, copy, SGM warp, exact warp);
    ground truth from ``eval_views.ground_truth_image``. Pixels pooled over the scenes.
    """
    from dms_ray.generator.evaluation import ground_truth_image
    from dms_ray.views import STANDARD

    rows = []
    for view in views:
        masks = [hole_mask(sc, view) for sc in scenes]
        for name, images in methods.items():
            acc = RegionScores()
            for sc, holes in zip(scenes, masks):
                gt = ground_truth_image(sc.sample, STANDARD[view])
                acc.add(images[sc.sample.sample_id][view], gt, holes)
            rows.append({"view": view, "method": name, **acc.row()})
    return rows


def hole_sheet(scene: Any, methods: dict[str, dict[str, np.ndarray]], views: Sequence[str],
               upscale: int = 2) -> np.ndarray:
    """Rows per view: GT with its holes tinted magenta, then each method with |error| in the
    holes (0–64 grey levels; seen pixels dimmed)."""
    from dms_ray.generator.evaluation import ground_truth_image
    from dms_ray.pictures import colorize, grid
    from dms_ray.views import STANDARD

    def up(img: np.ndarray) -> np.ndarray:
        return cv2.resize(img, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_NEAREST)

    rows = []
    for view in views:
        gt = ground_truth_image(scene.sample, STANDARD[view])
        holes = hole_mask(scene, view)
        tinted = gt.copy()
        tinted[holes] = (0.5 * tinted[holes] + 0.5 * np.array([255, 0, 255])).astype(np.uint8)
        row = [(f"GT {view}, holes {100 * holes.mean():.0f} %", up(tinted))]
        for name, images in methods.items():
            err = np.abs(images[view].astype(np.int16) - gt.astype(np.int16)).mean(axis=2)
            panel = colorize(err, 0, 64, cv2.COLORMAP_INFERNO)
            panel[~holes] = (panel[~holes] * 0.35).astype(np.uint8)
            row.append((f"{name} |err|", up(panel)))
        rows.append(row)
    return grid(rows)
