"""Stage-2 evaluation in plain torch: full-frame disparity, stereo / depth metrics, pictures."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from dms_ray.data import storage
from dms_ray.depth.batch import image_tensor
from dms_ray.depth.config import DepthConfig, DepthEvalOptions
from dms_ray.depth.data import Example
from dms_ray.depth.eval_masks import example_masks, mask_source
from dms_ray.depth.metrics import (
    MetricInputError,
    disp_to_depth,
    stereo_metrics,
    unavailable_region,
)
from dms_ray.depth.mono_metrics import (
    depth_from_disparity,
    image_depth_errors,
    mean_depth_errors,
)
from dms_ray.depth.step import predict
from dms_ray.torch_utils import unwrap


@torch.no_grad()
def predict_disparity(model: torch.nn.Module, example: Example,
                      device: torch.device | None = None) -> np.ndarray:
    """Full-frame left disparity (px, float32 ``(H, W)``) of one example, model in eval mode."""
    device = device or next(model.parameters()).device
    was_training = model.training
    model.eval()
    left = image_tensor(example["left"])[None].to(device)  # [1, 3, H, W]
    right = image_tensor(example["right"])[None].to(device)
    disp = predict(model, left, right)["disp"].float()  # [1, 1, H, W]
    model.train(was_training)
    return disp[0, 0].cpu().numpy()


def evaluate(model: torch.nn.Module, val_examples: Sequence[Example], max_disp: float,
             device: torch.device | None = None, depth: Mapping[str, Any] | None = None,
             predictions: list[np.ndarray] | None = None,
             depth_from_disp: bool | None = None) -> dict[str, Any]:
    """Stereo metrics (pixels pooled over the set) and depth metrics (per image, averaged).

    Stereo, on frames with ``disp_left``: ground truth NaN (none) and ``>= max_disp`` (outside
    the network's range, the PSMNet/GwcNet protocol) is not counted; the occluded and
    out-of-frame masks come from what the dataset gives (:mod:`dms_ray.depth.eval_masks`: its
    own masks on Sintel, the left-right check where right disparity exists, else out-of-frame
    only). ``_occ`` / ``_noc`` need an occlusion source on **every** frame; otherwise they are
    reported as not available (metrics None, ``n_occ = n_noc = 0``). ``eval_mask_source`` says
    which sources were used.

    Depth (the monocular Eigen protocol, :mod:`dms_ray.depth.mono_metrics`), on frames with
    ``depth_gt`` (always) and, with ``depth_from_disp``, on frames with ``disp_left`` turned into
    depth: predicted depth = f·B / predicted disparity, f·B the frame's ``focal_baseline`` else
    ``depth["focal_baseline"]``; ``eval_depth_gt`` says which ground truth was used.

    Args:
        val_examples: decoded examples (``data.decode_example(with_gt=True)``); examples with
            neither ``disp_left`` nor ``depth_gt`` are skipped.
        depth: ``focal_baseline`` (px·m) plus :class:`~dms_ray.depth.config.
            DepthEvalOptions` fields (``eigen_crop``, ``min_depth``, ``max_depth``,
            ``median_scaling``); ``None`` = Eigen defaults.
        depth_from_disp: score depth on disparity-GT frames too (default: ``depth`` given).
        predictions: if given, the prediction of each evaluated example is appended to it.
    Returns:
        ``stereo_metrics`` keys (``epe_all``, ``px1_all``, ``px3_all``, ``d1_all``, ``n_all``,
        ``…_oof``, ``…_noc`` / ``…_occ``) and ``eval_mask_source`` when a frame has disparity;
        ``depth_abs_rel`` … ``depth_delta3``, ``depth_n_images`` and ``eval_depth_gt`` when a
        frame has depth; ``num_images`` (frames evaluated).
    """
    opts = dict(depth or {})
    fb_default = float(opts.pop("focal_baseline", 0.0)) or None
    depth_opts = DepthEvalOptions(**opts)
    from_disp = depth is not None if depth_from_disp is None else depth_from_disp
    preds, gts, occs, oofs, masks = [], [], [], [], []
    per_image: list[dict[str, float] | None] = []
    depth_sources: set[str] = set()
    used = 0
    for ex in evaluated_examples(val_examples):
        pred = predict_disparity(model, ex, device)
        if predictions is not None:
            predictions.append(pred)
        used += 1
        gt = ex.get("disp_left")
        if gt is not None:
            gt = np.where(np.isfinite(gt) & (gt < max_disp), gt, np.nan).astype(np.float32)
            m = example_masks(ex, gt)
            masks.append(m)
            preds.append(pred.ravel())
            gts.append(gt.ravel())
            oofs.append(m.oof.ravel())
            occs.append(m.occ.ravel() if m.occ is not None else np.zeros(gt.size, bool))
        gt_depth, source = _depth_ground_truth(ex, from_disp, fb_default)
        if gt_depth is not None:
            fb = _focal_baseline(ex, fb_default)
            per_image.append(image_depth_errors(depth_from_disparity(pred, fb), gt_depth,
                                                depth_opts, f"sample {ex.get('sample_id')}"))
            depth_sources.add(source)
    if not used:
        return {"num_images": 0.0}
    out: dict[str, Any] = {}
    if preds:
        have_occ = all(m.occ is not None for m in masks)
        p, g = np.concatenate(preds)[None], np.concatenate(gts)[None]  # [1, N]: pixels pooled
        out.update(stereo_metrics(p, g, occ=np.concatenate(occs)[None] if have_occ else None,
                                  oof=np.concatenate(oofs)[None]))
        if not have_occ:  # never computed from another source: not available
            out.update(unavailable_region("noc"))
            out.update(unavailable_region("occ"))
        out["eval_mask_source"] = mask_source(masks)
    if per_image:
        out.update({f"depth_{k}": float(v) for k, v in mean_depth_errors(per_image).items()})
        out["eval_depth_gt"] = "+".join(sorted(depth_sources))
    out["num_images"] = float(used)
    return out


def evaluated_examples(examples: Sequence[Example]) -> list[Example]:
    """The examples :func:`evaluate` scores (and predicts, in order): those with ``disp_left``
    or ``depth_gt``."""
    return [ex for ex in examples
            if ex.get("disp_left") is not None or ex.get("depth_gt") is not None]


def _focal_baseline(ex: Example, default: float | None) -> float:
    fb = ex.get("focal_baseline") or default
    if fb is None:
        raise MetricInputError(f"sample {ex.get('sample_id')}: depth needs f·B and the frame has "
                               "no focal_baseline; set eval.focal_baseline")
    return float(fb)


def _depth_ground_truth(ex: Example, from_disparity: bool, fb_default: float | None
                        ) -> tuple[np.ndarray | None, str]:
    """The depth GT of ``ex``: its ``depth_gt`` (Velodyne), else with ``from_disparity`` its
    disparity GT as depth (f·B / d), else none."""
    if ex.get("depth_gt") is not None:
        return np.asarray(ex["depth_gt"], np.float32), "depth_gt"
    if from_disparity and ex.get("disp_left") is not None:
        fb = _focal_baseline(ex, fb_default)
        return disp_to_depth(ex["disp_left"], fb, 1.0), "disp_left"
    return None, ""


def val_picture(example: Example, pred: np.ndarray, max_disp: float) -> np.ndarray:
    """uint8 RGB grid: left | predicted disparity / ground truth | error map (≤ 5 px); a frame
    with depth ground truth adds its (sparse) depth beside the predicted depth (0-80 m)."""
    from dms_ray import pictures

    vmax = float(np.nanmax(example["disp_left"])) if example.get("disp_left") is not None \
        and np.isfinite(example["disp_left"]).any() else float(max_disp)
    rows = [[("left", example["left"]), ("predicted disparity", pictures.colorize(pred, 0, vmax))]]
    gt = example.get("disp_left")
    if gt is not None:
        rows.append([("ground truth", pictures.colorize(gt, 0, vmax)),
                     ("|error| (0-5 px)", pictures.error_map(pred, gt))])
    depth_gt = example.get("depth_gt")
    if depth_gt is not None:
        fb = example.get("focal_baseline")
        pred_depth = depth_from_disparity(pred, float(fb)) if fb else np.full_like(pred, np.nan)
        rows.append([("ground-truth depth", pictures.colorize(depth_gt, 0, 80.0)),
                     ("predicted depth", pictures.colorize(pred_depth, 0, 80.0))])
    return pictures.grid(rows)


def eval_and_pictures(model: torch.nn.Module, cfg: DepthConfig, val: list[Example],
                      device: torch.device, step: int, log_images: bool = False
                      ) -> dict[str, Any]:
    """:func:`evaluate` with ``cfg.eval`` plus ``eval_seconds``; the first ``eval.pictures``
    evaluated frames drawn by :func:`val_picture` to ``OUTPUT/pictures/step_N_i.png`` (and
    logged to the active MLflow run with ``log_images``, with the tags ``eval_mask_source`` /
    ``eval_depth_gt``)."""
    from dms_ray.data.codec import encode_png

    e = cfg.eval
    depth = {"focal_baseline": e.focal_baseline, "eigen_crop": e.eigen_crop,
             "min_depth": e.min_depth, "max_depth": e.max_depth,
             "median_scaling": e.median_scaling}
    preds: list[np.ndarray] = []
    t0 = time.perf_counter()
    metrics = evaluate(unwrap(model), val, cfg.model.max_disp, device, depth, preds,
                       depth_from_disp=e.depth)
    metrics["eval_seconds"] = time.perf_counter() - t0
    shown = evaluated_examples(val)[: e.pictures]
    for i, (ex, pred) in enumerate(zip(shown, preds, strict=False)):
        picture = val_picture(ex, pred, cfg.model.max_disp)
        name = f"step_{step:08d}_{i}.png"
        storage.write_bytes(storage.join(cfg.output, "pictures", name), encode_png(picture))
        if log_images:
            from dms_ray import tracking

            tracking.log_image(picture, f"pictures/{name}")
    if log_images:
        _tag_sources(metrics)
    return metrics


def _tag_sources(metrics: Mapping[str, Any]) -> None:
    """The evaluation's ground-truth sources as tags of the active MLflow run (the metrics
    themselves are numbers only)."""
    import mlflow

    tags = {k: str(metrics[k]) for k in ("eval_mask_source", "eval_depth_gt") if k in metrics}
    if tags and mlflow.active_run() is not None:
        mlflow.set_tags(tags)


__all__ = ["eval_and_pictures", "evaluate", "evaluated_examples", "predict_disparity",
           "val_picture"]
