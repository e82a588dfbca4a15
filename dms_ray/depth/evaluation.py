"""Stage-2 evaluation in plain torch: full-frame disparity, stereo / depth metrics, pictures."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from dms_ray.data.shards import atomic_write_bytes
from dms_ray.depth.batch import gt_masks, image_tensor
from dms_ray.depth.config import DepthConfig
from dms_ray.depth.data import Example
from dms_ray.depth.metrics import depth_metrics, disp_to_depth, stereo_metrics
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
             device: torch.device | None = None, depth: Callable[[], dict] | None = None,
             predictions: list[np.ndarray] | None = None) -> dict[str, float]:
    """Stereo metrics of ``model`` on full validation frames, pixels pooled over the set.

    Ground truth ``disp_left`` NaN (no GT) and ``>= max_disp`` (outside the network's range,
    the PSMNet/GwcNet protocol) are not counted. Masks come from the ground truth
    (:func:`~dms_ray.depth.batch.gt_masks`): ``oof`` always; ``occ`` (and thus ``_noc`` /
    ``_occ``) only when **every** example has ``disp_right`` (synthetic scenes, Sintel);
    otherwise occlusion is unknown and only ``_all`` and ``_oof`` are reported.

    Args:
        val_examples: decoded examples with ``disp_left`` (``data.decode_example(with_gt=True)``);
            examples without ground truth are skipped.
        depth: optional ``dict`` of :func:`metrics.depth_metrics` options plus ``focal_baseline``
            (px·m) turning disparity into depth: adds ``depth_abs_rel``, … (Monodepth2 Eigen
            protocol for the monocular network).
        predictions: if given, the per-example predictions are appended to it (pictures).
    Returns:
        ``stereo_metrics`` keys (``epe_all``, ``px1_all``, ``px3_all``, ``d1_all``, ``n_all``,
        ``…_oof``, and with occlusion ``…_noc`` / ``…_occ``), plus ``num_images``.
    """
    preds, gts, occs, oofs = [], [], [], []
    have_occ = True
    used = 0
    for ex in val_examples:
        gt = ex.get("disp_left")
        if gt is None:
            continue
        pred = predict_disparity(model, ex, device)
        if predictions is not None:
            predictions.append(pred)
        gt = np.where(np.isfinite(gt) & (gt < max_disp), gt, np.nan).astype(np.float32)
        occ, oof = gt_masks(gt, ex.get("disp_right"))
        have_occ = have_occ and occ is not None
        preds.append(pred.ravel())
        gts.append(gt.ravel())
        oofs.append(oof.ravel())
        occs.append(occ.ravel() if occ is not None else np.zeros(gt.size, bool))
        used += 1
    if not used:
        return {"num_images": 0.0}
    p, g = np.concatenate(preds)[None], np.concatenate(gts)[None]  # [1, N]: pixels pooled
    out = stereo_metrics(p, g, occ=np.concatenate(occs)[None] if have_occ else None,
                         oof=np.concatenate(oofs)[None])
    if depth:
        opts = dict(depth)
        fb = float(opts.pop("focal_baseline"))
        dm_pred = np.stack([disp_to_depth(np.maximum(x, 1e-3), fb, 1.0) for x in preds])
        dm_gt = np.stack([disp_to_depth(x, fb, 1.0) for x in gts])
        if len({x.size for x in preds}) == 1:  # depth metrics are per image: same sizes only
            h, w = val_examples[0]["left"].shape[:2]
            dm = depth_metrics(dm_pred.reshape(-1, h, w), dm_gt.reshape(-1, h, w), **opts)
            out.update({f"depth_{k}": float(v) for k, v in dm.items()})
    out["num_images"] = float(used)
    return out


def val_picture(example: Example, pred: np.ndarray, max_disp: float) -> np.ndarray:
    """uint8 RGB grid: left | predicted disparity / ground truth | error map (≤ 5 px)."""
    from dms_ray import pictures

    vmax = float(np.nanmax(example["disp_left"])) if example.get("disp_left") is not None \
        and np.isfinite(example["disp_left"]).any() else float(max_disp)
    rows = [[("left", example["left"]), ("predicted disparity", pictures.colorize(pred, 0, vmax))]]
    gt = example.get("disp_left")
    if gt is not None:
        rows.append([("ground truth", pictures.colorize(gt, 0, vmax)),
                     ("|error| (0-5 px)", pictures.error_map(pred, gt))])
    return pictures.grid(rows)


def eval_and_pictures(model: torch.nn.Module, cfg: DepthConfig, val: list[Example],
                      device: torch.device, step: int, log_images: bool = False
                      ) -> dict[str, float]:
    """:func:`evaluate` with ``cfg.eval`` plus ``eval_seconds``; the first ``eval.pictures``
    frames with ground truth drawn by :func:`val_picture` to ``OUTPUT/pictures/step_N_i.png``
    (and logged to the active MLflow run with ``log_images``)."""
    from dms_ray.data.codec import encode_png

    depth = None
    if cfg.eval.depth:
        depth = {"focal_baseline": cfg.eval.focal_baseline, "eigen_crop": cfg.eval.eigen_crop,
                 "min_depth": cfg.eval.min_depth, "max_depth": cfg.eval.max_depth}
    preds: list[np.ndarray] = []
    t0 = time.perf_counter()
    metrics = evaluate(unwrap(model), val, cfg.model.max_disp, device, depth, preds)
    metrics["eval_seconds"] = time.perf_counter() - t0
    with_gt = [ex for ex in val if ex.get("disp_left") is not None]
    folder = Path(cfg.output) / "pictures"
    for i, (ex, pred) in enumerate(zip(with_gt[: cfg.eval.pictures], preds, strict=False)):
        picture = val_picture(ex, pred, cfg.model.max_disp)
        name = f"step_{step:08d}_{i}.png"
        atomic_write_bytes(folder / name, encode_png(picture))
        if log_images:
            from dms_ray import tracking

            tracking.log_image(picture, f"pictures/{name}")
    return metrics


__all__ = ["eval_and_pictures", "evaluate", "predict_disparity", "val_picture"]
