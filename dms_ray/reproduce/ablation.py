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
from dms_ray.reproduce.config import ABLATION_ROWS, ReproduceConfig
from dms_ray.reproduce.scenes import EvalScene, held_out_scenes


@dataclass(frozen=True)
class TrainJob:
    """One stage-2 run: ``source`` is ``oracle``, ``generated`` or ``none`` (r only), trained
    with ``seed`` (initial weights, batch order, augmentation) for ``steps`` (0: the config's
    ``train_steps``; set for the longer r-only runs of the convergence check)."""

    backbone: str
    source: str
    views: tuple[str, ...]
    seed: int = 0
    steps: int = 0

    @property
    def row(self) -> str:
        """The table row this run is one seed of."""
        row = f"{self.backbone}-{self.source}-{'_'.join(self.views)}"
        return f"{row}-{self.steps}steps" if self.steps else row

    @property
    def key(self) -> str:
        return f"{self.row}-seed{self.seed}"

    @property
    def baseline(self) -> bool:
        return self.views == ("r",)


def job_for(backbone: str, source: str, views: tuple[str, ...], seed: int = 0,
            steps: int = 0) -> TrainJob:
    return TrainJob(backbone, "none" if views == ("r",) else source, views, seed, steps)


def training_jobs(cfg: ReproduceConfig) -> list[TrainJob]:
    """Every distinct run the tables need, once per training seed (the r-only row is shared by
    both view sources), seed-major so that a partial run has whole seeds; each seed ends with
    its longer r-only runs (``cfg.long_steps``) when the convergence check is on. Generated
    views train only the rows ``cfg.generated_rows`` names."""
    jobs: list[TrainJob] = []
    plan = [(bb, ABLATION_ROWS) for bb in cfg.backbones] + [(cfg.x_backbone, cfg.rescale_table)]
    for seed in cfg.train_seeds:
        for source in ("oracle", "generated"):
            for bb, rows in plan:
                for label, views in rows:
                    if source == "generated" and not cfg.on_generated(label):
                        continue
                    job = job_for(bb, source, views, seed)
                    if job not in jobs:
                        jobs.append(job)
        if cfg.long_steps:
            jobs += [job_for(bb, "none", ("r",), seed, cfg.long_steps) for bb in cfg.backbones]
    return jobs


def baseline_curves(results: dict[str, dict[str, Any]], steps: int = 0
                    ) -> dict[str, list[dict[str, Any]]]:
    """The r-only runs that recorded a training curve, by backbone, in seed order (the other
    runs carry only their final validation): those of ``train_steps``, or with ``steps`` the
    longer runs of the convergence check."""
    out: dict[str, list[dict[str, Any]]] = {}
    for r in sorted(results.values(), key=lambda r: (r.get("row", ""), r.get("seed", 0))):
        row = r.get("row", "")
        backbone = row.split("-")[0]
        if r.get("curve") and row == job_for(backbone, "oracle", ("r",), steps=steps).row:
            out.setdefault(backbone, []).append(r)
    return out


# backbones trained with their own published objective (loss.kind), the DMS minimum replacing
# its photometric term (dms_ray.depth.step._pasmnet_loss)
OWN_LOSS = {"pasmnet": "pasmnet"}


def depth_overrides(cfg: ReproduceConfig, job: TrainJob, work: Path) -> list[str]:
    """The stage-2 settings of one run. Every run of ``job.seed`` gets ``train.seed =
    job.seed`` and nothing else seeded differs between a backbone's rows, so the rows of one
    seed share their initial weights and batch order (the paired design of
    :mod:`~dms_ray.reproduce.stats`); PASMnet rows train with ``loss.kind=pasmnet``."""
    views_src = "oracle" if job.source != "generated" else str(work / "views")
    own = [f"loss.kind={OWN_LOSS[job.backbone]}"] if job.backbone in OWN_LOSS else []
    return [*own, f"data.path={work / 'shards'}", f"data.views={views_src}",
            f"data.use=[{','.join(job.views)}]", f"model.backbone={job.backbone}",
            f"output={work / 'train' / job.key}", f"train.max_steps={steps_of(cfg, job)}",
            f"train.batch_size={cfg.batch_size}", f"train.lr={cfg.lr}",
            f"train.seed={job.seed}", f"train.eval_every={curve_every(cfg, job)}",
            "train.checkpoint_every=0", f"train.log_every={max(1, steps_of(cfg, job) // 5)}",
            "train.num_threads=1", f"data.max_val={0 if curve_every(cfg, job) else 1}",
            "eval.pictures=0", "tracking.enabled=false"]


def steps_of(cfg: ReproduceConfig, job: TrainJob) -> int:
    return job.steps or cfg.train_steps


def curve_every(cfg: ReproduceConfig, job: TrainJob) -> int:
    """Validation interval of the r-only runs (their training curve; the longer runs validate
    at the same steps and on past them); 0 for the others."""
    if not (job.baseline and cfg.curve_points):
        return 0
    return max(1, cfg.train_steps // cfg.curve_points)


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
    job = TrainJob(task["backbone"], task["source"], tuple(task["views"]), task["seed"],
                   task.get("steps", 0))
    t0 = time.perf_counter()
    try:
        dcfg = load_config(DepthConfig, _resolve(cfg.depth_config),
                           depth_overrides(cfg, job, Path(task["work"])))
        curve: list[dict[str, float]] = []

        def on_report(metrics: dict[str, float], _checkpoint: Any) -> None:
            if "epe_all" in metrics:  # the validation rows of the training shards
                curve.append({"step": float(metrics["global_step"]),
                              "epe_all": float(metrics["epe_all"]),
                              "loss": float(metrics.get("loss", math.nan))})

        result = train_depth_inprocess(dcfg, report=on_report)
        train_s = time.perf_counter() - t0
        model = build_model(dcfg)
        blob = torch.load(Path(result["checkpoint"]) / STATE_FILE, map_location="cpu",
                          weights_only=True)
        model.load_state_dict(blob["model"])
        metrics, _ = evaluate_network(model, held_out_scenes(cfg))
    except Exception as exc:  # noqa: BLE001 - reported in the table and the exit code
        return {"key": job.key, "row": job.row, "seed": job.seed,
                "error": f"{type(exc).__name__}: {exc}",
                "seconds": time.perf_counter() - t0}
    return {"key": job.key, "row": job.row, "seed": job.seed, "metrics": metrics,
            "loss": float(result.get("loss", math.nan)), "curve": curve,
            "seconds": time.perf_counter() - t0, "train_seconds": train_s,
            "sec_per_step": train_s / steps_of(cfg, job)}
