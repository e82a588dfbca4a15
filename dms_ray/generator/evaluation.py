"""Quality of generated views against ground truth, where ground truth exists: one module for
the generator's validation, ``jobs/eval_views.py`` and the reproduction.

* r̂ and l̂ against the real right and left views (the DMS paper's Table 2);
* ll / t13 / c / t23 / rr against the synthetic set's rendered views (its CARLA table);
* the photometric warp error under GT disparity: each view warped to the left at its position
  (x − s·d) and compared with the left image on in-frame pixels with ground truth.

Which real image a view should equal is decided in one place, :func:`ground_truth_image` (by
position). Every score also carries the copy baseline: the view's source image used as the view.
Importing this module does not import the sampler (torch / diffusers): :func:`evaluate_views`
samples, and imports it when called.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from dms_ray.data.codec import decode_png
from dms_ray.data.shards import StereoSample, read_stereo_shards, read_table
from dms_ray.pictures import warp_to_left
from dms_ray.tracking import TrackingConfig
from dms_ray.views import STANDARD, ViewSpec, get_view

if TYPE_CHECKING:
    from dms_ray.generator.sampler import DMSGenerator


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two uint8 images (peak 255)."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


def ssim_map(a: np.ndarray, b: np.ndarray, win: int = 7) -> np.ndarray:
    """Per-pixel SSIM ``(H, W)`` of two uint8 ``(H, W, 3)`` images, channel-averaged.

    Same definition as scikit-image's default ``structural_similarity`` (uniform ``win x win``
    window, sample covariance, K1 = 0.01, K2 = 0.03), borders reflected.
    """
    if a.shape != b.shape:
        raise ValueError(f"ssim: shapes differ {a.shape} vs {b.shape}")
    x = a.astype(np.float64)
    y = b.astype(np.float64)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    n = win * win
    cov_norm = n / (n - 1.0)

    def box(z: np.ndarray) -> np.ndarray:
        return cv2.blur(z, (win, win), borderType=cv2.BORDER_REFLECT)

    ux, uy = box(x), box(y)
    vx = cov_norm * (box(x * x) - ux * ux)
    vy = cov_norm * (box(y * y) - uy * uy)
    vxy = cov_norm * (box(x * y) - ux * uy)
    s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux**2 + uy**2 + c1) * (vx + vy + c2))
    return s.mean(axis=2) if s.ndim == 3 else s


def ssim(a: np.ndarray, b: np.ndarray, win: int = 7) -> float:
    """Mean SSIM of two uint8 ``(H, W, 3)`` images (:func:`ssim_map`), the border of
    ``win // 2`` excluded as scikit-image does."""
    s = ssim_map(a, b, win)
    p = win // 2
    return float(s[p:-p, p:-p].mean()) if min(a.shape[:2]) > 2 * p else float(s.mean())


@dataclass(frozen=True)
class EvalViewsConfig:
    """``jobs/eval_views.py`` settings."""

    data: str = ""  # stereo shards the views were generated from
    views: str = ""  # generated-view folder (OUTPUT/views of the generation job)
    only: tuple[str, ...] = ()  # view names to score (empty: all present)
    output: str = ""  # where eval_views.md / .csv go ("": beside the view folder, in eval/)
    tracking: TrackingConfig = field(default_factory=lambda: TrackingConfig(experiment="dms-eval-views"))


def ground_truth_image(sample: StereoSample, view: ViewSpec) -> np.ndarray | None:
    """The real image a generated view should equal: r̂ -> right, l̂ -> left, synthetic views by
    name; ``None`` when the data has none."""
    if math.isclose(view.position, 1.0):
        return sample.right
    if math.isclose(view.position, 0.0):
        return sample.left
    views = sample.views or {}
    if view.name in views:
        return views[view.name]
    for name, img in views.items():  # same position under another name
        std = STANDARD.get(name)
        if std is not None and math.isclose(std.position, view.position, abs_tol=1e-6):
            return img
    return None


def warp_error(image: np.ndarray, left: np.ndarray, disp_left_px: np.ndarray, position: float) -> float:
    """Mean |warp(image → left) − left| in grey levels over in-frame pixels with GT (occlusions
    included, so even a perfect view scores above 0 where the scene occludes)."""
    warped = warp_to_left(image, disp_left_px, position).astype(np.float32)
    w = disp_left_px.shape[1]
    xs = np.arange(w)[None, :] - position * np.nan_to_num(disp_left_px, nan=-1e9)
    valid = np.isfinite(disp_left_px) & (xs >= 0) & (xs <= w - 1)
    if not valid.any():
        return float("nan")
    return float(np.abs(warped - left.astype(np.float32)).mean(axis=2)[valid].mean())


@dataclass
class ViewScores:
    view: str
    position: float
    psnr: list[float] = field(default_factory=list)
    ssim: list[float] = field(default_factory=list)
    copy_psnr: list[float] = field(default_factory=list)
    copy_ssim: list[float] = field(default_factory=list)
    warp: list[float] = field(default_factory=list)
    copy_warp: list[float] = field(default_factory=list)

    def row(self) -> dict[str, float | str | int]:
        def mean(v: list[float]) -> float:
            finite = [x for x in v if math.isfinite(x)]
            return float(np.mean(finite)) if finite else float("nan")

        return {"view": self.view, "position": round(self.position, 4), "n": len(self.psnr),
                "psnr": mean(self.psnr), "ssim": mean(self.ssim), "copy_psnr": mean(self.copy_psnr),
                "copy_ssim": mean(self.copy_ssim), "warp_err": mean(self.warp),
                "copy_warp_err": mean(self.copy_warp)}


def score_views(samples: Iterable[StereoSample], generated: dict[str, dict[str, np.ndarray]],
                views: Sequence[ViewSpec]) -> list[dict[str, float | str | int]]:
    """Per-view mean scores over the samples that have both the generated view and its GT."""
    scores = {v.name: ViewScores(v.name, v.position) for v in views}
    for sample in samples:
        out = generated.get(sample.sample_id, {})
        for v in views:
            if v.name not in out:
                continue
            img = out[v.name]
            src = sample.left if v.source == "left" else sample.right
            s = scores[v.name]
            gt = ground_truth_image(sample, v)
            if gt is not None:
                s.psnr.append(psnr(img, gt))
                s.ssim.append(ssim(img, gt))
                s.copy_psnr.append(psnr(src, gt))
                s.copy_ssim.append(ssim(src, gt))
            if sample.disp_left is not None:
                s.warp.append(warp_error(img, sample.left, sample.disp_left, v.position))
                s.copy_warp.append(warp_error(src, sample.left, sample.disp_left, v.position))
    return [s.row() for s in scores.values() if s.psnr or s.warp]


def load_generated(views_dir: str | Path) -> dict[str, dict[str, np.ndarray]]:
    table = read_table(views_dir, columns=["sample_id", "view", "image"])
    out: dict[str, dict[str, np.ndarray]] = {}
    for sid, view, png in zip(*(table.column(c).to_pylist() for c in ("sample_id", "view", "image"))):
        out.setdefault(sid, {})[view] = decode_png(png, f"{views_dir}: {sid} {view}")
    return out


COLUMNS = ("view", "position", "n", "psnr", "ssim", "copy_psnr", "copy_ssim", "warp_err", "copy_warp_err")


def to_csv(rows: Sequence[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def to_markdown(rows: Sequence[dict]) -> str:
    head = ["view", "s", "n", "PSNR ↑", "SSIM ↑", "copy PSNR", "copy SSIM", "warp err ↓", "copy warp err"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        better_p = r["psnr"] > r["copy_psnr"]
        better_s = r["ssim"] > r["copy_ssim"]
        lines.append("| " + " | ".join([
            str(r["view"]), f"{r['position']:+.3g}", str(r["n"]),
            f"**{r['psnr']:.2f}**" if better_p else f"{r['psnr']:.2f}",
            f"**{r['ssim']:.3f}**" if better_s else f"{r['ssim']:.3f}",
            f"{r['copy_psnr']:.2f}", f"{r['copy_ssim']:.3f}",
            f"{r['warp_err']:.2f}", f"{r['copy_warp_err']:.2f}",
        ]) + " |")
    lines.append("")
    lines.append("PSNR in dB, SSIM 7×7 (scikit-image's definition), warp error in grey levels (0–255) "
                 "over in-frame pixels with GT disparity. Bold: beats copying the source view.")
    return "\n".join(lines) + "\n"


def evaluate_folder(stereo_dir: str | Path, views_dir: str | Path, view_names: Sequence[str] | None = None
                    ) -> list[dict[str, float | str | int]]:
    """Score a generated-view folder against the stereo shards it was generated from."""
    generated = load_generated(views_dir)
    names = view_names or sorted({v for per in generated.values() for v in per})
    views = [get_view(n) if n not in STANDARD else STANDARD[n] for n in names]
    samples = (s for s in read_stereo_shards(stereo_dir) if s.sample_id in generated)
    return score_views(samples, generated, views)


def run_eval_views(cfg: EvalViewsConfig) -> int:
    """Score ``cfg.views`` against ``cfg.data``, write the tables, log them; exit status."""
    import sys

    from dms_ray.data.shards import atomic_write_bytes

    if not cfg.data or not cfg.views:
        print("eval_views: error: --data and --views are required", file=sys.stderr)
        return 2
    rows = evaluate_folder(cfg.data, cfg.views, list(cfg.only) or None)
    out = Path(cfg.output) if cfg.output else Path(cfg.views).resolve().parent / "eval"
    md, csv_text = to_markdown(rows), to_csv(rows)
    atomic_write_bytes(out / "eval_views.md", md.encode())
    atomic_write_bytes(out / "eval_views.csv", csv_text.encode())
    print(md)
    print(f"tables: {out}/eval_views.md, {out}/eval_views.csv")
    if cfg.tracking.enabled:
        from dms_ray import tracking

        t = cfg.tracking
        params = {"data": str(Path(cfg.data).resolve()), "views": str(Path(cfg.views).resolve())}
        with tracking.start_run(t.experiment, t.run_name or Path(cfg.views).resolve().parent.name,
                                t.tracking_uri, params=params):
            tracking.log_metrics({f"{r['view']}_{k}": r[k] for r in rows
                                  for k in ("psnr", "ssim", "copy_psnr", "copy_ssim", "warp_err")})
            tracking.log_artifact(out / "eval_views.md")
            tracking.log_artifact(out / "eval_views.csv")
    return 0


# ----------------------------------------------------------------------------------------
# the generator's validation: sample, then score
# ----------------------------------------------------------------------------------------


def evaluate_views(gen: DMSGenerator, samples: Sequence[StereoSample], view_names: Sequence[str],
                   steps: int, seed: int, scheduler: str, unet=None
                   ) -> tuple[dict[str, float], list[dict[str, np.ndarray]]]:
    """Per-view mean PSNR/SSIM of generated views and of copying their source, where GT exists.

    Returns ``(metrics, outputs)``; metrics keys: ``{view}_psnr``, ``{view}_ssim``,
    ``{view}_copy_psnr``, ``{view}_copy_ssim``, ``{view}_n``.
    """
    from dms_ray.generator.sampler import StereoInput  # torch / diffusers: only to sample

    views = [STANDARD[v] for v in view_names]
    inputs = [StereoInput(s.left, s.right, s.sample_id) for s in samples]
    outs = gen.generate_batch(inputs, views, steps=steps, seed=seed, scheduler=scheduler,
                              unet=unet)
    acc: dict[str, list[float]] = {}
    for s, out in zip(samples, outs, strict=True):
        for v in views:
            gt = ground_truth_image(s, v)
            if gt is None:
                continue
            src = s.left if v.source == "left" else s.right
            for key, val in ((f"{v.name}_psnr", psnr(out[v.name], gt)),
                             (f"{v.name}_ssim", ssim(out[v.name], gt)),
                             (f"{v.name}_copy_psnr", psnr(src, gt)),
                             (f"{v.name}_copy_ssim", ssim(src, gt))):
                acc.setdefault(key, []).append(val)
    metrics = {k: float(np.mean(v)) for k, v in acc.items()}
    for v in views:
        if f"{v.name}_psnr" in acc:
            metrics[f"{v.name}_n"] = float(len(acc[f"{v.name}_psnr"]))
    return metrics, outs


def comparison_picture(sample: StereoSample, out: dict[str, np.ndarray],
                       view_names: Sequence[str]) -> np.ndarray:
    """Rows of ``source | generated | target`` (target = GT, or black where none)."""
    rows = []
    for name in view_names:
        v = STANDARD[name]
        src = sample.left if v.source == "left" else sample.right
        gt = ground_truth_image(sample, v)
        gt = np.zeros_like(src) if gt is None else gt
        rows.append(np.concatenate([src, out[name], gt], 1))
    return np.concatenate(rows, 0)
