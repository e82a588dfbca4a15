"""Sections 2 and 3: the view ablation (paper Table 5) and the rescale-X ablation
(supplementary) as stage-2 training runs; the worker :func:`train_and_evaluate` runs one."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dms_ray.config import from_dict
from dms_ray.reproduce.config import ABLATION_ROWS, RESCALE_ROWS, ReproduceConfig
from dms_ray.reproduce.scenes import EvalScene, held_out_scenes


@dataclass(frozen=True)
class TrainJob:
    """One stage-2 run: ``source`` is ``oracle``, ``generated`` or ``none`` (r only)."""

    backbone: str
    source: str
    views: tuple[str, ...]

    @property
    def key(self) -> str:
        return f"{self.backbone}-{self.source}-{'_'.join(self.views)}"


def job_for(backbone: str, source: str, views: tuple[str, ...]) -> TrainJob:
    return TrainJob(backbone, "none" if views == ("r",) else source, views)


def training_jobs(cfg: ReproduceConfig) -> list[TrainJob]:
    """Every distinct run the tables need (the r-only row is shared by both view sources)."""
    jobs: list[TrainJob] = []
    plan = [(bb, ABLATION_ROWS) for bb in cfg.backbones] + [(cfg.x_backbone, RESCALE_ROWS)]
    for source in ("oracle", "generated"):
        for bb, rows in plan:
            for _, views in rows:
                job = job_for(bb, source, views)
                if job not in jobs:
                    jobs.append(job)
    return jobs


def depth_overrides(cfg: ReproduceConfig, job: TrainJob, work: Path) -> list[str]:
    views_src = "oracle" if job.source != "generated" else str(work / "views")
    return [f"data.path={work / 'shards'}", f"data.views={views_src}",
            f"data.use=[{','.join(job.views)}]", f"model.backbone={job.backbone}",
            f"output={work / 'train' / job.key}", f"train.max_steps={cfg.train_steps}",
            f"train.batch_size={cfg.batch_size}", f"train.lr={cfg.lr}",
            f"train.seed={cfg.train_seed}", "train.eval_every=0", "train.checkpoint_every=0",
            f"train.log_every={max(1, cfg.train_steps // 5)}", "train.num_threads=1",
            "data.max_val=1", "eval.pictures=0", "tracking.enabled=false"]


def _resolve(path: str) -> Path:
    from dms_ray.cli import REPO_ROOT

    p = Path(path)
    return p if p.is_absolute() or p.exists() else REPO_ROOT / p


def evaluate_network(model: Any, scenes: Sequence[EvalScene]) -> tuple[dict[str, float],
                                                                       list[np.ndarray]]:
    """``stereo_metrics`` of a disparity network on the held-out scenes, exact masks, pixels
    pooled over the scenes. Returns (metrics, per-scene predictions)."""
    from dms_ray.depth.evaluation import predict_disparity
    from dms_ray.depth.metrics import stereo_metrics

    preds = [predict_disparity(model, {"left": s.sample.left, "right": s.sample.right})
             for s in scenes]
    gt = np.stack([s.sample.disp_left for s in scenes])
    metrics = stereo_metrics(np.stack(preds), gt, occ=np.stack([s.occ for s in scenes]),
                             oof=np.stack([s.oof for s in scenes]))
    return metrics, preds


def train_and_evaluate(task: dict[str, Any]) -> dict[str, Any]:
    """Worker: one stage-2 run (``train_depth_inprocess``) and its held-out evaluation.

    Failures come back as ``{"error": ...}`` so one bad run never loses the others."""
    import torch

    from dms_ray.config import load_config
    from dms_ray.depth.checkpoints import STATE_FILE
    from dms_ray.depth.config import DepthConfig
    from dms_ray.depth.loop import build_model, train_depth_inprocess

    cfg = from_dict(ReproduceConfig, task["cfg"])
    job = TrainJob(task["backbone"], task["source"], tuple(task["views"]))
    t0 = time.perf_counter()
    try:
        dcfg = load_config(DepthConfig, _resolve(cfg.depth_config),
                           depth_overrides(cfg, job, Path(task["work"])))
        result = train_depth_inprocess(dcfg)
        train_s = time.perf_counter() - t0
        model = build_model(dcfg)
        blob = torch.load(Path(result["checkpoint"]) / STATE_FILE, map_location="cpu",
                          weights_only=True)
        model.load_state_dict(blob["model"])
        metrics, _ = evaluate_network(model, held_out_scenes(cfg))
    except Exception as exc:  # noqa: BLE001 - reported in the table and the exit code
        return {"key": job.key, "error": f"{type(exc).__name__}: {exc}",
                "seconds": time.perf_counter() - t0}
    return {"key": job.key, "metrics": metrics, "loss": float(result.get("loss", math.nan)),
            "seconds": time.perf_counter() - t0, "train_seconds": train_s,
            "sec_per_step": train_s / cfg.train_steps}
