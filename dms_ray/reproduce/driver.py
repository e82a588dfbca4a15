"""The run: the process pool, :func:`run_reproduce` (every section, the page, MLflow) and the
command line (:func:`build_parser`, :func:`main`)."""

from __future__ import annotations

import json
import logging
import math
import multiprocessing as mp
import os
import shutil
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from dms_ray.config import to_dict
from dms_ray.data.shards import atomic_write_bytes, read_stereo_shards
from dms_ray.reproduce.ablation import TrainJob, train_and_evaluate, training_jobs
from dms_ray.reproduce.config import (
    ABLATION_ROWS,
    EVAL_VIEWS,
    EXPERIMENT,
    WORK_MARKER,
    ReproduceConfig,
    ReproduceError,
    make_config,
)
from dms_ray.reproduce.generation import (
    generate_chunk,
    generation_tasks,
    merge_chunks,
    write_view_shards,
)
from dms_ray.reproduce.holes import hole_sheet, region_quality
from dms_ray.reproduce.page import RunRecord, Sections, hardware, render_page
from dms_ray.reproduce.plots import (
    contact_sheet,
    disparity_sheet,
    plot_curves,
    plot_rows,
    plot_view_psnr,
    save_png,
)
from dms_ray.reproduce.scenes import held_out_scenes
from dms_ray.reproduce.sgm_middlebury import middlebury_section, sgm_section
from dms_ray.reproduce.views_section import view_quality, warp_baselines

log = logging.getLogger(__package__)  # "dms_ray.reproduce": one logger for the whole package

# --------------------------------------------------------------------------------------------
# the process pool
# --------------------------------------------------------------------------------------------


class InlineExecutor:
    """``submit`` runs the call at once in this process (``workers = 1``)."""

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except Exception as exc:  # noqa: BLE001 - handed to the caller through the future
            fut.set_exception(exc)
        return fut

    def __enter__(self) -> InlineExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)


def make_executor(workers: int) -> InlineExecutor | ProcessPoolExecutor:
    if workers <= 1:
        return InlineExecutor()
    return ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                               initializer=_worker_init)


# --------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------


JOBS = "jobs"  # finished stage-2 runs, one JSON each, kept by --resume


def _settings(cfg_dict: dict[str, Any]) -> str:
    """What a resumed run must share with the one it continues (all but the process count)."""
    return json.dumps({k: v for k, v in cfg_dict.items() if k != "workers"}, sort_keys=True,
                      default=str)


def prepare_work(work: Path, cfg_dict: dict[str, Any] | None = None,
                 resume: bool = False) -> Path:
    """A work folder: created, or emptied when an earlier reproduction made it. With ``resume``
    and the same settings, the finished stage-2 runs (``JOBS/``) survive; all else is redone
    (generation is seeded per item, so it gives the same views)."""
    settings = _settings(cfg_dict or {})
    if work.exists() and any(work.iterdir()):
        if not (work / WORK_MARKER).is_file():
            raise ReproduceError(f"{work}: exists, is not empty and was not made by reproduce "
                                 "(choose another --work folder)")
        keep = resume and (work / WORK_MARKER).read_text().endswith("\n" + settings + "\n")
        if resume and not keep:
            log.warning("--resume: %s was made with other settings; starting afresh", work)
        for child in work.iterdir():
            if not (keep and child.name == JOBS):
                shutil.rmtree(child) if child.is_dir() else child.unlink()
    work.mkdir(parents=True, exist_ok=True)
    (work / JOBS).mkdir(exist_ok=True)
    (work / WORK_MARKER).write_text("made by dms_ray.reproduce; emptied on the next run unless "
                                    f"--resume with these settings:\n{settings}\n")
    return work


def _finished(work: Path, key: str) -> dict[str, Any] | None:
    path = work / JOBS / f"{key}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _keep(work: Path, fut: Future) -> None:
    """Done-callback: a finished (not failed) run's result, written atomically."""
    if fut.exception() is None and "metrics" in (r := fut.result()):
        atomic_write_bytes(work / JOBS / f"{r['key']}.json",
                           json.dumps(r, default=float).encode())


def _flat_metrics(views: Sequence[dict[str, Any]], results: dict[str, dict[str, Any]],
                  sgm_m: dict[str, dict[str, float]], mid_m: dict[str, dict[str, float]],
                  seconds: dict[str, float]) -> dict[str, float]:
    """Every number as an MLflow metric (names limited to MLflow's character set)."""
    import re

    flat: dict[str, float] = {f"seconds/{k}": v for k, v in seconds.items()}
    for r in views:
        for k, v in r.items():
            if k not in ("view", "position", "n"):
                flat[f"views/{r['view']}/{k}"] = v
    for key, r in results.items():
        for m, v in r.get("metrics", {}).items():
            flat[f"depth/{key}/{m}"] = v
    for name, m in sgm_m.items():
        for k, v in m.items():
            flat[f"sgm/{name}/{k}"] = v
    for i, (_, m) in enumerate(mid_m.items()):
        for k, v in m.items():
            flat[f"middlebury/{['ours', 'opencv'][i]}/{k}"] = v
    return {re.sub(r"[^\w\-./ :]", "_", k): float(v) for k, v in flat.items()
            if isinstance(v, (int, float)) and math.isfinite(float(v))}


def _region_methods(scenes: Sequence[Any], generated: dict[str, dict[str, np.ndarray]],
                    warped_sgm: dict[str, dict[str, np.ndarray]],
                    warped_gt: dict[str, dict[str, np.ndarray]]
                    ) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """The four methods scored by region: DMS, copying the source, SGM warp, exact warp."""
    from dms_ray.views import STANDARD

    copy = {sc.sample.sample_id: {v: (sc.sample.left if STANDARD[v].source == "left"
                                      else sc.sample.right) for v in EVAL_VIEWS}
            for sc in scenes}
    return {"DMS": generated, "copy": copy, "SGM warp": warped_sgm, "exact warp": warped_gt}


def _start(cfg: ReproduceConfig, cfg_dict: dict[str, Any], work: Path, command: str,
           resume: bool) -> tuple[Path, RunRecord]:
    """The inputs checked before anything runs, then the work folder and the run's record."""
    from dms_ray.generate.plan import generator_id
    from dms_ray.tracking import git_revision

    try:
        generator_id(cfg.model)
    except FileNotFoundError as exc:
        raise ReproduceError(f"--model {cfg.model}: {exc}") from exc
    work = prepare_work(work, cfg_dict, resume)
    rec = RunRecord(command, cfg, time.strftime("%Y-%m-%d %H:%M %Z"), hardware=hardware(),
                    git=git_revision())
    log.info("reproduce (%s): seeds scenes=%d sampler=%d training=%s; %d workers; work %s",
             cfg.mode, cfg.scene_seed, cfg.gen_seed, list(cfg.train_seeds), cfg.workers, work)
    return work, rec


def _data(cfg: ReproduceConfig, work: Path) -> tuple[list[Any], list[Any]]:
    """The held-out scenes (exact masks) and the training rows of the stage-2 shards, which
    are written under ``work``."""
    from dms_ray.data.synthetic_set import write_synthetic_shards

    scenes = held_out_scenes(cfg)
    write_synthetic_shards(work / "shards", cfg.num_train_scenes, cfg.height, cfg.width,
                           seed=cfg.scene_seed, val_fraction=0.1)
    train_samples = [s for s in read_stereo_shards(work / "shards", with_views=False)
                     if s.split == "train"]
    return scenes, train_samples


def _submit(pool: Any, job: TrainJob, cfg_dict: dict[str, Any], work: Path) -> Future:
    """A stage-2 run: its kept result when an earlier run finished it, else submitted to the
    pool (and kept once it finishes)."""
    fut: Future = Future()
    if (done := _finished(work, job.key)) is not None:
        fut.set_result(done)
        return fut
    task = {"cfg": cfg_dict, "backbone": job.backbone, "source": job.source,
            "views": list(job.views), "seed": job.seed, "steps": job.steps, "work": str(work)}
    fut = pool.submit(train_and_evaluate, task)
    fut.add_done_callback(lambda f: _keep(work, f))
    return fut


def _generate(pool: Any, cfg: ReproduceConfig, cfg_dict: dict[str, Any], work: Path,
              scenes: Sequence[Any], train_samples: Sequence[Any], jobs: Sequence[TrainJob],
              rec: RunRecord) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, Future]]:
    """Generation (held-out scenes, training scenes) with the stage-2 runs submitted as
    their inputs are ready: those needing no generator at once, the rest once the training
    views are written. Returns the held-out scenes' views and every run's future."""
    t0 = time.perf_counter()
    eval_tasks = generation_tasks(cfg, [s.sample for s in scenes], EVAL_VIEWS)
    train_views = cfg.generated_train_views  # none when no row trains on generated views
    train_tasks = generation_tasks(cfg, train_samples, train_views) if train_views else []
    eval_futs = [pool.submit(generate_chunk, t) for t in eval_tasks]
    train_futs = [pool.submit(generate_chunk, t) for t in train_tasks]
    early = {j.key: _submit(pool, j, cfg_dict, work) for j in jobs
             if j.source != "generated"}
    generated_train = merge_chunks(train_tasks, [f.result() for f in train_futs])
    if generated_train:
        write_view_shards(work / "views", generated_train, cfg)
    late = {j.key: _submit(pool, j, cfg_dict, work) for j in jobs
            if j.source == "generated"}
    generated = merge_chunks(eval_tasks, [f.result() for f in eval_futs])
    rec.seconds["generation"] = time.perf_counter() - t0
    log.info("generated %d views in %.0f s", len(generated) * len(EVAL_VIEWS)
             + len(generated_train) * len(train_views), rec.seconds["generation"])
    return generated, {**early, **late}


def _collect(futs: dict[str, Future], n_jobs: int, rec: RunRecord) -> dict[str, dict[str, Any]]:
    """Every stage-2 run's result, in submission order; failed runs go to ``rec.failures``."""
    results: dict[str, dict[str, Any]] = {}
    for i, (key, fut) in enumerate(futs.items()):
        results[key] = fut.result()
        r = results[key]
        if "error" in r:
            rec.failures.append(f"{key}: {r['error']}")
            log.error("[%d/%d] %s failed: %s", i + 1, n_jobs, key, r["error"])
        else:
            log.info("[%d/%d] %s: EPE all %.3f occ %.3f oof %.3f (%.0f s, %.2f s/step)",
                     i + 1, n_jobs, key, r["metrics"]["epe_all"], r["metrics"]["epe_occ"],
                     r["metrics"]["epe_oof"], r["seconds"], r["sec_per_step"])
    return results


def _plots(cfg: ReproduceConfig, figs: Path, scenes: Sequence[Any],
           generated: dict[str, dict[str, np.ndarray]],
           warped_sgm: dict[str, dict[str, np.ndarray]],
           warped_gt: dict[str, dict[str, np.ndarray]], views: list[dict[str, Any]],
           results: dict[str, dict[str, Any]], summ: dict[str, dict[str, Any]],
           sgm_disps: dict[str, list[np.ndarray]], mid_info: dict[str, Any]) -> dict[str, Path]:
    """Every figure, written under ``figs``; returns each one's path by name."""
    sheet_scene = scenes[cfg.sheet_scene]
    sid = sheet_scene.sample.sample_id
    region_methods = _region_methods([sheet_scene], generated, warped_sgm, warped_gt)
    return {"views": plot_view_psnr(views, figs / "view_psnr.png"),
            "sheet": save_png(contact_sheet(sheet_scene, generated[sid], warped_sgm[sid]),
                              figs / "contact_sheet.png"),
            "holes": save_png(hole_sheet(sheet_scene, {k: v[sid] for k, v in
                                                       region_methods.items()},
                                         ("r_hat", "ll", "rr", "c")), figs / "holes.png"),
            "ablation": plot_rows(summ, cfg.backbones, ABLATION_ROWS, figs / "ablation.png"),
            "curves": plot_curves(results, figs / "curves.png", cfg.long_steps),
            "rescale": plot_rows(summ, [cfg.x_backbone], cfg.rescale_table,
                                 figs / "rescale_x.png"),
            "sgm": save_png(disparity_sheet(sheet_scene.sample, {k: v[cfg.sheet_scene] for k, v
                                                                 in sgm_disps.items()},
                                            cfg.sgm_max_disp), figs / "sgm.png"),
            "middlebury": save_png(disparity_sheet(
                mid_info["pair"], {k.split(" (")[0]: v for k, v in mid_info["disps"].items()},
                cfg.middlebury_max_disp, upscale=1), figs / "middlebury.png")}


def _write_numbers(json_path: Path, cfg_dict: dict[str, Any], command: str, rec: RunRecord,
                   sec: Sections, summ: dict[str, dict[str, Any]]) -> None:
    """``results.json``: every section's numbers, the run's record and the paper's figures."""
    from dms_ray.reproduce import paper

    numbers = {"config": cfg_dict, "command": command, "hardware": rec.hardware,
               "seconds": rec.seconds, "views": sec.views, "holes": sec.holes,
               "depth": sec.results,
               "depth_summary": {row: {m: vars(v) for m, v in ms.items()}
                                 for row, ms in summ.items()},
               "sgm": sec.sgm, "middlebury": sec.middlebury, "failures": rec.failures,
               # what the page needs beyond the numbers (page.page_from_numbers)
               "run": {"started": rec.started, "git": rec.git, "reused": rec.reused},
               "middlebury_info": {k: sec.middlebury_info[k] for k in ("size", "gt_percent")
                                   if k in sec.middlebury_info},
               "paper": {"table2": paper.TABLE2, "carla": paper.CARLA, "table5": paper.TABLE5,
                         "rescale": paper.RESCALE, "table6_d1": paper.TABLE6_D1}}
    atomic_write_bytes(json_path, json.dumps(numbers, indent=2, default=float).encode())


def _track(cfg: ReproduceConfig, cfg_dict: dict[str, Any], command: str,
           tracking_uri: str | None, rec: RunRecord, sec: Sections, md_path: Path,
           figs: Path) -> None:
    """One MLflow run: the settings, every number as a metric, the page and its figures."""
    from dms_ray import tracking

    with tracking.start_run(EXPERIMENT, f"reproduce-{cfg.mode}", tracking_uri,
                            params={**cfg_dict, "command": command}):
        flat = list(_flat_metrics(sec.views, sec.results, sec.sgm, sec.middlebury,
                                  rec.seconds).items())
        for i in range(0, len(flat), 500):  # MLflow takes at most 1000 per batch
            tracking.log_metrics(dict(flat[i:i + 500]))
        tracking.log_artifact(md_path)
        tracking.log_artifact(figs, "results")


def run_reproduce(cfg: ReproduceConfig, output: str | Path, work: str | Path, command: str,
                  tracking_uri: str | None = None, track: bool = True,
                  resume: bool = False) -> dict[str, Any]:
    """Run every section and write ``OUTPUT/RESULTS.md`` + ``OUTPUT/results/``; with
    ``resume``, stage-2 runs an interrupted run with the same settings finished are reused.

    Returns ``{"results_md", "results_json", "failures", "seconds"}``.
    """
    import torch

    from dms_ray.reproduce.tables import row_summaries

    torch.set_num_threads(1)  # SGM and (with workers = 1) everything else: many small ops
    t_start = time.perf_counter()
    output = Path(output).resolve()
    cfg_dict = to_dict(cfg)
    # 0. check inputs before anything runs
    work, rec = _start(cfg, cfg_dict, Path(work).resolve(), command, resume)
    figs = output / "results"

    # 1. data: held-out scenes (exact masks) and the stage-2 training shards
    scenes, train_samples = _data(cfg, work)
    jobs = training_jobs(cfg)
    reused_keys = {j.key for j in jobs if _finished(work, j.key) is not None}
    if reused_keys:
        log.info("--resume: %d of %d stage-2 runs already finished in %s", len(reused_keys),
                 len(jobs), work / JOBS)

    with make_executor(cfg.workers) as pool:
        # 2. generation (held-out scenes, training scenes) and the runs that need no generator
        generated, futs = _generate(pool, cfg, cfg_dict, work, scenes, train_samples, jobs, rec)
        # 3. sections 1 and 4 here while the pool trains
        t0 = time.perf_counter()
        warped_sgm, warped_gt = warp_baselines(scenes, EVAL_VIEWS, cfg.sgm_max_disp)
        views = view_quality(scenes, generated, warped_sgm, warped_gt)
        holes = region_quality(scenes, _region_methods(scenes, generated, warped_sgm, warped_gt),
                               EVAL_VIEWS)
        sgm_m, sgm_disps = sgm_section(scenes, generated, cfg.sgm_max_disp)
        rec.seconds["views + SGM sections"] = time.perf_counter() - t0
        # 4. collect the training runs
        results = _collect(futs, len(jobs), rec)
    rec.seconds["until the last stage-2 run"] = time.perf_counter() - t_start
    rec.reused = len(reused_keys)
    rec.seconds["stage-2 runs summed over workers"] = sum(
        r["seconds"] for k, r in results.items() if k not in reused_keys)
    # 5. Middlebury timing with the pool closed (nothing else of ours running)
    t0 = time.perf_counter()
    mid_m, mid_info = middlebury_section(cfg)
    rec.seconds["Middlebury"] = time.perf_counter() - t0

    # 6. plots, the page and results.json
    summ = row_summaries(results)
    plots = _plots(cfg, figs, scenes, generated, warped_sgm, warped_gt, views, results, summ,
                   sgm_disps, mid_info)
    rel = {k: os.path.relpath(v, output) for k, v in plots.items()}
    rec.seconds["total"] = time.perf_counter() - t_start
    sec = Sections(views, holes, results, sgm_m, mid_m, mid_info)
    md_path = output / "RESULTS.md"
    atomic_write_bytes(md_path, render_page(rec, sec, rel).encode())
    json_path = figs / "results.json"
    _write_numbers(json_path, cfg_dict, command, rec, sec, summ)
    log.info("wrote %s (%.1f min)", md_path, rec.seconds["total"] / 60)

    # 7. MLflow
    if track:
        _track(cfg, cfg_dict, command, tracking_uri, rec, sec, md_path, figs)
    return {"results_md": str(md_path), "results_json": str(json_path),
            "failures": rec.failures, "seconds": rec.seconds}


def build_parser():
    """The job's parser in the common style (``dms_ray.cli``) plus its own switches."""
    from dms_ray.cli import Flag, job_parser

    flags = (Flag("model", "generator: tiny or a model folder (default: tiny)"),
             Flag("workers", "processes (default: the preset's 2)"))
    p = job_parser("Reproduce the DMS paper's claims at small scale and write RESULTS.md.\n\n"
                   "Trailing KEY=VALUE arguments override ReproduceConfig fields, e.g. "
                   "train_steps=200 backbones=[pasmnet].", flags)
    p.add_argument("--quick", action="store_true", help="the CI preset (minutes; not results)")
    p.add_argument("--output", default="docs", help="where RESULTS.md and results/ go (default: docs)")
    p.add_argument("--work", help="scratch folder for shards, views, checkpoints "
                                  "(default: outputs/reproduce_MODE)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in the same --work folder: its finished "
                        "stage-2 runs are reused when the settings are the same")
    p.add_argument("--page-only", action="store_true",
                   help="no run: write OUTPUT/RESULTS.md again from OUTPUT/results/results.json "
                        "(after a change to the page or the statistics)")
    p.add_argument("--readme", help="also write the summary of the verdicts into this file "
                                    "(e.g. README.md) between its reproduce summary markers")
    p.add_argument("--tracking-uri", help="MLflow URI (default: sqlite under ./runs)")
    p.add_argument("--no-tracking", action="store_true", help="do not log to MLflow")
    return p, flags


def write_page_again(output: str | Path, readme: str | Path | None = None) -> Path:
    """``OUTPUT/RESULTS.md`` from ``OUTPUT/results/results.json`` (no run), and with ``readme``
    the verdict summary (:func:`~dms_ray.reproduce.verdicts.readme_summary`) into that file."""
    from dms_ray.reproduce.page import page_from_numbers

    output = Path(output)
    json_path = output / "results" / "results.json"
    if not json_path.is_file():
        raise ReproduceError(f"{json_path}: no results.json to write the page from (run the "
                             "command without --page-only first)")
    numbers = json.loads(json_path.read_text())
    md_path = output / "RESULTS.md"
    atomic_write_bytes(md_path, page_from_numbers(numbers).encode())
    if readme:
        update_readme(readme, numbers)
    return md_path


README_MARKERS = ("<!-- reproduce-summary:start -->", "<!-- reproduce-summary:end -->")


def update_readme(readme: str | Path, numbers: dict[str, Any]) -> None:
    """Replace the text between :data:`README_MARKERS` in ``readme`` with the verdict summary
    of ``numbers`` (``results.json``); an error when the markers are missing."""
    from dms_ray.reproduce.verdicts import readme_summary

    path = Path(readme)
    text = path.read_text()
    start, end = README_MARKERS
    if start not in text or end not in text.split(start, 1)[1]:
        raise ReproduceError(f"{path}: no {start} ... {end} section to write the summary into")
    head, rest = text.split(start, 1)
    tail = rest.split(end, 1)[1]
    atomic_write_bytes(path, f"{head}{start}\n{readme_summary(numbers)}{end}{tail}".encode())


def main(argv: Sequence[str] | None = None, prog: str = "python jobs/reproduce.py") -> int:
    """The command line; exit status 1 when any stage-2 run failed."""
    import shlex
    import sys

    from dms_ray.cli import flag_overrides, setup_logging
    from dms_ray.config import ConfigError

    argv = list(sys.argv[1:] if argv is None else argv)
    parser, flags = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    try:
        cfg = make_config(args.quick, args.config, [*flag_overrides(args, flags), *args.overrides])
    except (ConfigError, ReproduceError) as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    if args.page_only:
        try:
            md_path = write_page_again(args.output, args.readme)
        except (ReproduceError, OSError, ValueError) as exc:
            print(f"reproduce: {exc}", file=sys.stderr)
            return 2
        print(f"reproduce: {md_path} written again from its results.json")
        return 0
    work = args.work or str(Path("outputs") / f"reproduce_{cfg.mode}")
    try:
        out = run_reproduce(cfg, args.output, work, f"{prog} {shlex.join(argv)}".strip(),
                            tracking_uri=args.tracking_uri, track=not args.no_tracking,
                            resume=args.resume)
    except ReproduceError as exc:
        print(f"reproduce: {exc}", file=sys.stderr)
        return 2
    if args.readme:
        update_readme(args.readme, json.loads(Path(out["results_json"]).read_text()))
    print(f"reproduce: {out['results_md']} ({out['seconds']['total'] / 60:.1f} min, "
          f"{len(out['failures'])} failed runs)")
    return 1 if out["failures"] else 0
