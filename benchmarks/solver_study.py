"""Fast ODE solvers vs DDIM / DDPM on identical noise with the bundled tiny generator.

    python benchmarks/solver_study.py [--num 4] [--views ll rr] [--steps 4 8 12 16 20 24 28 32]
        [--paper-steps 32 50] [--reference-steps 250] [--threads 2] [--no-write]

Every setting (scheduler, steps) samples the same held-out synthetic scenes (64x128) through the
project sampler with the same seed, so every (scene, view) starts from the same initial noise
(``dms_ray.generator.sampler.item_seed``) whatever the scheduler. Per setting it reports:

- ``Q_ode``: mean PSNR (dB, over scenes x views, uint8 images) against the converged solution of
  the sampler's probability-flow ODE on that noise: DDIM (eta 0, trailing spacing) at
  ``--reference-steps`` (250). For the deterministic solvers (DDIM, DPM-Solver++, UniPC) this is
  their discretisation error. DDPM is ancestral: it draws fresh noise at every step, so its
  output is another sample of the same conditional distribution, not an approximation of the ODE
  solution; its ``Q_ode`` measures how far two samples lie apart, and does not shrink with more
  steps.
- ``Q_gt``: mean PSNR against the rendered ground-truth view (what stage 2 cares about).
- wall and CPU time per generated view (this run, this machine; on a machine shared with other
  jobs the process's CPU time is the steadier figure). Every scheduler here makes one UNet
  evaluation per step, so the cost is proportional to the steps.

The default rule ("within 0.3 dB"). For a paper step count N (32 KITTI, 50 SceneFlow), a setting
``s`` is *within 0.3 dB at N* when both hold:

1. ``Q_gt(s) >= max(Q_gt(DDIM N), Q_gt(DDPM N)) - 0.3``: as close to the true view as the better
   of the paper's two samplers at N steps, and
2. ``Q_ode(s) >= Q_ode(DDIM N) - 0.3``: it solves the same ODE at least about as accurately as
   DDIM at N steps (DDPM has no ODE error to compare; see above).

Condition 2 is there because on this x0-predicting model fewer steps give *higher* ``Q_gt`` (one
x0 step is near the minimum-MSE estimate: blurrier, yet closer in PSNR), so ``Q_gt`` alone would
pick the fewest steps. The fastest setting is the one with the fewest UNet evaluations per view
(ties: less measured CPU time). The table goes to ``docs/PERFORMANCE.md`` (section
``solvers``) unless ``--no-write``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dms_ray.data.sample import held_out_synthetic
from dms_ray.data.shards import StereoSample
from dms_ray.generator.evaluation import ground_truth_image, psnr
from dms_ray.generator.model import load
from dms_ray.generator.sampler import DMSGenerator, StereoInput
from dms_ray.views import STANDARD

SOLVERS = ("ddim", "dpmpp", "unipc")  # deterministic ODE solvers
NAMES = {"ddim": "DDIM", "dpmpp": "DPM-Solver++(2M)", "unipc": "UniPC-bh2", "ddpm": "DDPM"}
TOLERANCE_DB = 0.3
PSNR_CAP_DB = 99.0  # identical images (inf) count as this in the means


@dataclass(frozen=True)
class Row:
    """One setting's figures: means over every (scene, view)."""

    scheduler: str
    steps: int
    q_ode: float  # PSNR vs the converged ODE solution (dB)
    q_gt: float  # PSNR vs the ground-truth view (dB)
    s_per_view: float  # wall seconds per generated view
    cpu_s_per_view: float  # this process's CPU seconds per view (steadier on a shared machine)


Views = list[dict[str, np.ndarray]]


def _mean_psnr(outs: Views, refs: Sequence[dict[str, np.ndarray]], views: Sequence[str]) -> float:
    vals = [min(psnr(o[v], r[v]), PSNR_CAP_DB) for o, r in zip(outs, refs, strict=True)
            for v in views]
    return float(np.mean(vals))


def sample(gen: DMSGenerator, scenes: Sequence[StereoSample], views: Sequence[str],
           scheduler: str, steps: int, seed: int) -> tuple[Views, float, float]:
    """The views of every scene with one setting, and the wall and CPU seconds it took."""
    inputs = [StereoInput(s.left, s.right, s.sample_id) for s in scenes]
    t0, c0 = time.perf_counter(), time.process_time()
    outs = gen.generate_batch(inputs, [STANDARD[v] for v in views], steps=steps, seed=seed,
                              scheduler=scheduler)
    return outs, time.perf_counter() - t0, time.process_time() - c0


def measure(gen: DMSGenerator, scenes: Sequence[StereoSample], views: Sequence[str],
            settings: Sequence[tuple[str, int]], reference_steps: int, seed: int = 0
            ) -> list[Row]:
    """One :class:`Row` per setting; the ODE reference is DDIM at ``reference_steps``."""
    gts = [{v: ground_truth_image(s, STANDARD[v]) for v in views} for s in scenes]
    missing = [v for v in views if gts[0][v] is None]
    if missing:
        raise ValueError(f"views {missing} have no ground truth on the synthetic scenes")
    ref, ref_s, ref_c = sample(gen, scenes, views, "ddim", reference_steps, seed)
    n_views = len(scenes) * len(views)
    rows = [Row("ddim", reference_steps, PSNR_CAP_DB, _mean_psnr(ref, gts, views),
                ref_s / n_views, ref_c / n_views)]
    for kind, steps in settings:
        if (kind, steps) == ("ddim", reference_steps):
            continue
        outs, secs, cpu = sample(gen, scenes, views, kind, steps, seed)
        print(f"{kind} {steps}: {secs:.1f} s", file=sys.stderr, flush=True)
        rows.append(Row(kind, steps, _mean_psnr(outs, ref, views), _mean_psnr(outs, gts, views),
                        secs / n_views, cpu / n_views))
    return rows


def _find(rows: Sequence[Row], scheduler: str, steps: int) -> Row | None:
    return next((r for r in rows if r.scheduler == scheduler and r.steps == steps), None)


def qualifies(row: Row, rows: Sequence[Row], paper_steps: int,
              tolerance: float = TOLERANCE_DB) -> bool:
    """The module docstring's rule: within ``tolerance`` dB at ``paper_steps`` (GT and ODE)."""
    ddim, ddpm = _find(rows, "ddim", paper_steps), _find(rows, "ddpm", paper_steps)
    if ddim is None:
        raise ValueError(f"no DDIM {paper_steps}-step row to compare against")
    gt_bar = max(r.q_gt for r in (ddim, ddpm) if r is not None) - tolerance
    ode_bar = ddim.q_ode - tolerance
    return row.scheduler != "ddpm" and row.q_gt >= gt_bar and row.q_ode >= ode_bar


def fastest_within(rows: Sequence[Row], paper_steps: int, max_steps: int,
                   tolerance: float = TOLERANCE_DB) -> Row | None:
    """Fewest steps (then least CPU time) among qualifying settings of at most ``max_steps``
    steps (the reference row, DDIM at the reference step count, is never a candidate)."""
    cands = [r for r in rows if r.steps <= max_steps and r.q_ode < PSNR_CAP_DB
             and qualifies(r, rows, paper_steps, tolerance)]
    return min(cands, key=lambda r: (r.steps, r.cpu_s_per_view), default=None)


def table(rows: Sequence[Row], reference_steps: int) -> str:
    """Markdown: one line per (scheduler, steps), the reference first."""
    lines = ["| scheduler | steps | PSNR vs ODE ref (dB) | PSNR vs GT (dB) | wall s / view "
             "| CPU s / view |", "|---|---|---|---|---|---|"]
    for r in rows:
        ode = "reference" if (r.scheduler, r.steps) == ("ddim", reference_steps) else (
            f"{r.q_ode:.2f}" + (" (stochastic)" if r.scheduler == "ddpm" else ""))
        lines.append(f"| {NAMES[r.scheduler]} | {r.steps} | {ode} | {r.q_gt:.2f} | "
                     f"{r.s_per_view:.3f} | {r.cpu_s_per_view:.3f} |")
    return "\n".join(lines)


def verdict(rows: Sequence[Row], paper_steps: Sequence[int], max_steps: int) -> list[str]:
    out = []
    for n in paper_steps:
        ddim, ddpm = _find(rows, "ddim", n), _find(rows, "ddpm", n)
        best = fastest_within(rows, n, max_steps)
        refs = f"DDIM {n}: Q_gt {ddim.q_gt:.2f}, Q_ode {ddim.q_ode:.2f}" if ddim else f"DDIM {n}: -"
        if ddpm is not None:
            refs += f"; DDPM {n}: Q_gt {ddpm.q_gt:.2f}"
        pick = (f"{NAMES[best.scheduler]} {best.steps} steps (Q_gt {best.q_gt:.2f}, Q_ode "
                f"{best.q_ode:.2f}, {best.cpu_s_per_view:.3f} CPU s/view)" if best else
                f"none of the settings up to {max_steps} steps")
        out.append(f"- at N = {n} ({refs}): fastest within {TOLERANCE_DB} dB: {pick}")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="tiny")
    p.add_argument("--num", type=int, default=4, help="held-out synthetic scenes (64x128)")
    p.add_argument("--views", nargs="+", default=["ll", "rr"])
    p.add_argument("--steps", type=int, nargs="+", default=[4, 8, 12, 16, 20, 24, 28, 32])
    p.add_argument("--paper-steps", type=int, nargs="+", default=[32, 50])
    p.add_argument("--reference-steps", type=int, default=250)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-write", action="store_true", help="print only (no docs/PERFORMANCE.md)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    gen = DMSGenerator(load(a.model), max_batch=64)
    scenes = held_out_synthetic(a.num)
    grid = sorted(set(a.steps) | set(a.paper_steps))
    settings = [(k, n) for k in (*SOLVERS, "ddpm") for n in grid
                if n in a.steps or k in ("ddim", "ddpm")]
    rows = measure(gen, scenes, a.views, settings, a.reference_steps, a.seed)
    max_steps = max(a.steps)
    body = "\n".join([
        f"Model `{a.model}`, {a.num} held-out synthetic scenes at 64x128, views "
        f"{', '.join(a.views)}, seed {a.seed}: identical initial noise for every setting. ODE "
        f"reference: DDIM {a.reference_steps} steps (trailing). `PSNR vs ODE` of DDPM compares "
        "two different samples (DDPM draws new noise every step), not a solver error. Rule "
        f"(`benchmarks/solver_study.py` docstring): a setting is within {TOLERANCE_DB} dB at N "
        f"when its PSNR vs GT >= max(DDIM N, DDPM N) - {TOLERANCE_DB} and its PSNR vs the ODE "
        f"reference >= DDIM N's - {TOLERANCE_DB}; fastest = fewest UNet evaluations.",
        "", table(rows, a.reference_steps), "", *verdict(rows, a.paper_steps, max_steps)])
    print(body)
    if not a.no_write:
        sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/report.py
        from report import update_section

        print("wrote", update_section("solvers", "Sampling solvers (tiny generator, CPU)", body))
    return 0 if all(math.isfinite(r.q_gt) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
