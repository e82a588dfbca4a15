"""The page's plots: view PSNR bars, the generated-view contact sheet, disparity sheets."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dms_ray.data.shards import StereoSample, atomic_write_bytes
from dms_ray.reproduce.ablation import baseline_curves
from dms_ray.reproduce.config import EVAL_VIEWS
from dms_ray.reproduce.scenes import EvalScene


def _pyplot() -> Any:
    """matplotlib's pyplot on the file-only Agg backend (no display on a cluster node)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, path: Path, dpi: int) -> Path:
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_view_psnr(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    plt = _pyplot()

    series = (("DMS", "dms_psnr"), ("copy", "copy_psnr"), ("SGM warp", "warp_sgm_psnr"),
              ("exact warp", "warp_gt_psnr"))
    x = np.arange(len(rows))
    width = 0.8 / len(series)
    fig, ax = plt.subplots(figsize=(7.5, 3.4))
    for i, (label, key) in enumerate(series):
        ax.bar(x + (i - (len(series) - 1) / 2) * width, [r[key] for r in rows], width, label=label)
    top = max([r[k] for r in rows for _, k in series if math.isfinite(r[k])], default=1.0)
    ax.set_ylim(0, top * 1.2)  # room for the legend
    ax.set_xticks(x, [r["view"] for r in rows])
    ax.set_ylabel("PSNR (dB)")
    ax.set_title("Generated-view quality on held-out synthetic scenes")
    ax.legend(fontsize=8, ncol=4)
    return _save(plt, fig, path, dpi=110)


def _up(img: np.ndarray, f: int = 2) -> np.ndarray:
    import cv2

    return cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST)


def contact_sheet(scene: EvalScene, generated: dict[str, np.ndarray],
                  warped: dict[str, np.ndarray]) -> np.ndarray:
    """Rows per view: ground truth | DMS | SGM warp | |DMS − GT| (0–64 grey levels)."""
    import cv2

    from dms_ray.generator.evaluation import ground_truth_image
    from dms_ray.pictures import colorize, grid
    from dms_ray.views import STANDARD

    rows = []
    for name in EVAL_VIEWS:
        gt = ground_truth_image(scene.sample, STANDARD[name])
        err = np.abs(generated[name].astype(np.int16) - gt.astype(np.int16)).mean(axis=2)
        rows.append([(f"GT {name}", _up(gt)), (f"DMS {name}", _up(generated[name])),
                     (f"SGM warp {name}", _up(warped[name])),
                     ("|DMS - GT|", _up(colorize(err, 0, 64, cv2.COLORMAP_INFERNO)))])
    return grid(rows)


def disparity_sheet(sample: StereoSample, disps: dict[str, np.ndarray], max_disp: float,
                    upscale: int = 2) -> np.ndarray:
    """Rows: left | GT disparity, then per method its disparity (NaN black) | |error|."""
    from dms_ray.pictures import colorize, error_map, grid

    gt = sample.disp_left
    rows = [[("left", _up(sample.left, upscale)),
             ("GT disparity", _up(colorize(gt, 0, max_disp), upscale))]]
    for name, d in disps.items():
        rows.append([(name, _up(colorize(d, 0, max_disp), upscale)),
                     (f"|{name} - GT| (0-5 px)", _up(error_map(d, gt), upscale))])
    return grid(rows)


def save_png(image: np.ndarray, path: Path) -> Path:
    from dms_ray.data.codec import encode_png

    atomic_write_bytes(path, encode_png(np.ascontiguousarray(image)))
    return path


def plot_rows(summ: dict[str, dict[str, Any]], backbones: Sequence[str],
              rows: Sequence[tuple[str, tuple[str, ...]]], path: Path) -> Path:
    """EPE All / Occ / Oof per row, mean over seeds with ±1 std error bars; one panel per
    backbone and view source."""
    plt = _pyplot()

    from dms_ray.reproduce.ablation import job_for
    from dms_ray.reproduce.tables import EPE, HEADERS

    panels = [(bb, src) for bb in backbones for src in ("oracle", "generated")]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.4), squeeze=False)
    x = np.arange(len(EPE))
    width = 0.8 / len(rows)
    for ax, (bb, src) in zip(axes[0], panels):
        for i, (label, views) in enumerate(rows):
            stats = summ.get(job_for(bb, src, views).row, {})
            means = [stats[m].mean if m in stats else np.nan for m in EPE]
            stds = [stats[m].std if m in stats and stats[m].n > 1 else 0.0 for m in EPE]
            ax.bar(x + i * width - 0.4 + width / 2, means, width, yerr=stds, capsize=2,
                   label=label.split(" (")[0])
        ax.set_xticks(x, [HEADERS[m] for m in EPE])
        ax.set_title(f"{bb} · {src}", fontsize=9)
        ax.set_ylabel("px")
        ax.legend(fontsize=6)
    return _save(plt, fig, path, dpi=100)


def plot_curves(results: dict[str, dict[str, Any]], path: Path, long_steps: int = 0) -> Path:
    """Validation EPE against step of every r-only run (one panel per backbone, one colour per
    seed; dashed: the longer runs of the convergence check): does the baseline converge?"""
    plt = _pyplot()

    by_backbone = baseline_curves(results)
    longer = baseline_curves(results, long_steps) if long_steps else {}
    backbones = sorted(by_backbone) or ["(none)"]
    fig, axes = plt.subplots(1, len(backbones), figsize=(3.6 * len(backbones), 3.0),
                             squeeze=False)
    for ax, bb in zip(axes[0], backbones):
        colours = {r["seed"]: f"C{i}" for i, r in enumerate(by_backbone.get(bb, []))}
        for r in by_backbone.get(bb, []):
            ax.plot([c["step"] for c in r["curve"]], [c["epe_all"] for c in r["curve"]],
                    marker="o", ms=3, color=colours[r["seed"]], label=f"seed {r['seed']}")
        for r in longer.get(bb, []):
            colour = colours.get(r["seed"], "grey")
            ax.plot([c["step"] for c in r["curve"]], [c["epe_all"] for c in r["curve"]],
                    ls="--", marker=".", ms=3, color=colour, alpha=0.8)
        ax.set_title(f"{bb}, r only", fontsize=9)
        ax.set_xlabel("step")
        ax.set_ylabel("val EPE (px)")
        if ax.lines:
            ax.legend(fontsize=7)
    return _save(plt, fig, path, dpi=100)
