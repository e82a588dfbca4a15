"""Views/s of the generation job at its defaults vs the bare DMS sampler, side by side in one run.

    .venv/bin/python benchmarks/generate_throughput.py [--samples 64] [--steps 8] [--repeats 1]

Both sides generate the same views of the same held-out synthetic scenes with the same model:

- **sampler**: ``DMSGenerator.generate_batch`` in a plain loop over units of ``batch_size``
  samples, in this process, at torch's default threads (model load not timed);
- **job**: ``run_generate`` at its defaults (actors, CPUs per actor, threads, pictures; MLflow
  off) on a local Ray cluster; its own summary figure, end to end after ``ray.init``: planning,
  actor start and model load, decode tasks, sampling, PNG encoding, Parquet writes, the count
  from disk.

The sides alternate ``--repeats`` times (medians reported) after one small warm-up job, and the
job's summary says where its time went (``summary.json`` ``stages``), printed as a breakdown.
The figures go to ``docs/PERFORMANCE.md`` (section ``generate_job``) unless ``--no-report``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import update_section  # noqa: E402

from dms_ray.config import load_config  # noqa: E402
from dms_ray.data.sample import held_out_synthetic  # noqa: E402
from dms_ray.data.shards import SYNTHETIC_VIEW_COLUMNS, write_stereo_shards  # noqa: E402
from dms_ray.generate.outputs import Summary  # noqa: E402
from dms_ray.generate.plan import GenerateConfig  # noqa: E402
from dms_ray.generator.model import load  # noqa: E402
from dms_ray.generator.sampler import DMSGenerator, StereoInput  # noqa: E402
from dms_ray.views import parse_views  # noqa: E402


def bare_sampler(gen: DMSGenerator, samples: list, views: list, steps: int, scheduler: str,
                 batch_size: int) -> float:
    """Seconds for every sample's views through the sampler, ``batch_size`` samples a call."""
    t0 = time.perf_counter()
    for i in range(0, len(samples), batch_size):
        chunk = samples[i:i + batch_size]
        gen.generate_batch([StereoInput(s.left, s.right, s.sample_id) for s in chunk], views,
                           steps=steps, scheduler=scheduler)
    return time.perf_counter() - t0


def job(inp: Path, out: Path, args: argparse.Namespace, *extra: str) -> Summary:
    from dms_ray.distributed.generate import run_generate

    cfg = load_config(GenerateConfig, None, [
        f"input={inp}", f"output={out}", f"model={args.model}", f"views=[{args.views}]",
        f"steps={args.steps}", "tracking.enabled=false", *extra])
    return run_generate(cfg, progress=False)


def breakdown(s: Summary) -> list[tuple[str, float, str]]:
    """(phase, seconds, how it relates to the job's wall time) from the job's summary."""
    st = s.stages
    n = max(1.0, st.get("actors", 1.0))
    # the pipeline starts once the input is listed and runs beside the rest of the planning
    known = max(st.get("plan_s", 0.0), st.get("pipeline_s", 0.0)) + st.get("account_s", 0.0)
    return [
        ("job, end to end (its summary)", s.seconds, "wall"),
        ("planning (list input, resume, units fed; the actors start meanwhile)",
         st.get("plan_s", 0.0), "wall"),
        ("first view written (from the job's start)", st.get("first_view_s", 0.0), "wall"),
        ("pipeline (actors started to last status row)", st.get("pipeline_s", 0.0), "wall"),
        ("  actor start until ready (Ray, process, imports, model load)", st.get("actor_start_s", 0.0),
         "wall, per actor"),
        ("    of which the constructor (imports + model load)", st.get("model_load_s", 0.0),
         "wall, per actor"),
        ("  sampling", st.get("sample_s", 0.0) / n, "per actor"),
        ("  sampler idle after ready (input, scheduling, last writes)", st.get("sampler_idle_s", 0.0),
         "per actor"),
        ("  decode tasks (read + PNG decode)", st.get("decode_s", 0.0), "CPU tasks, overlapped"),
        ("  PNG encode", st.get("encode_s", 0.0), "in the actor, overlapped"),
        ("  Parquet writes", st.get("write_s", 0.0), "in the actor, overlapped"),
        ("  pictures / PNG tree", st.get("extras_s", 0.0), "in the actor, overlapped"),
        ("count from disk, errors, summary", st.get("account_s", 0.0), "wall"),
        ("driver, other", max(0.0, s.seconds - known), "wall"),
    ]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="tiny")
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--views", default="ll,rr,c")
    p.add_argument("--repeats", type=int, default=1, help="alternations of the two sides")
    p.add_argument("--no-report", action="store_true", help="do not write docs/PERFORMANCE.md")
    args = p.parse_args()
    if args.samples < 1 or args.repeats < 1:
        p.error("--samples and --repeats must be >= 1")
    import ray

    defaults = GenerateConfig()
    threads = torch.get_num_threads()  # torch's default, left as it is
    samples = held_out_synthetic(args.samples)
    views = parse_views(args.views)
    n_views = len(samples) * len(views)
    t0 = time.perf_counter()
    gen = DMSGenerator(load(args.model), max_batch=defaults.unet_batch)
    load_s = time.perf_counter() - t0
    ray.init(log_to_driver=False)
    actor_cpus = _actor_cpus(defaults, -(-args.samples // defaults.batch_size))
    sampler_s: list[float] = []
    loads: list[float] = []  # 1-minute load average before / between / after the sides
    jobs: list[Summary] = []
    with tempfile.TemporaryDirectory() as tmp:
        inp = Path(tmp) / "in"
        write_stereo_shards(samples, inp, extra_views=SYNTHETIC_VIEW_COLUMNS)
        job(inp, Path(tmp) / "warm", args, "limit=2", "steps=1", "pictures=0")  # Ray's workers up
        for r in range(args.repeats):
            loads.append(os.getloadavg()[0])
            sampler_s.append(bare_sampler(gen, samples, views, args.steps, defaults.scheduler,
                                          defaults.batch_size))
            loads.append(os.getloadavg()[0])
            jobs.append(job(inp, Path(tmp) / f"out{r}", args))
            loads.append(os.getloadavg()[0])
            print(f"repeat {r + 1}: sampler {n_views / sampler_s[-1]:.3f} views/s, job "
                  f"{jobs[-1].views_per_s:.3f} views/s ({jobs[-1].views} views)", flush=True)
    ray.shutdown()
    bad = [s for s in jobs if s.views != n_views or s.failed]
    if bad:
        raise SystemExit(f"a job run did not write every view: {bad[0].line()}")
    s_rate = statistics.median(n_views / s for s in sampler_s)
    j_rate = statistics.median(s.views_per_s for s in jobs)
    median_job = sorted(jobs, key=lambda s: s.views_per_s)[len(jobs) // 2]
    st = median_job.stages
    n_actors = int(st.get("actors", 1))
    ratio = j_rate / s_rate
    table = ["| path | views | seconds (median) | views/s |", "|---|---|---|---|",
             f"| bare sampler, plain loop ({threads} torch threads) | {n_views} | "
             f"{statistics.median(sampler_s):.1f} | {s_rate:.3f} |",
             f"| generation job at its defaults ({n_actors} actor(s)) | {median_job.views} | "
             f"{statistics.median(s.seconds for s in jobs):.1f} | {j_rate:.3f} |"]
    rows = ["| phase | seconds | |", "|---|---|---|"]
    rows += [f"| {name} | {sec:.2f} | {how} |" for name, sec, how in breakdown(median_job)]
    body = "\n".join([
        f"**job / sampler views/s: {ratio:.2f}x** ({args.samples} samples, {args.steps} steps, "
        f"views {args.views} = {n_views} views, scheduler {defaults.scheduler}, "
        f"batch_size {defaults.batch_size}, {args.repeats} alternation(s); the sampler's model "
        f"load, {load_s:.1f} s, is not timed)",
        "", *table, "",
        f"Where the job's time went (the median run, {n_actors} actor(s) of "
        f"{actor_cpus}):", "", *rows, "",
        "Sampling runs on the actor's one sampler thread; PNG encoding and writes of one unit "
        "overlap the next "
        "unit's sampling, and the decode tasks run beside the actor, so the overlapped rows are "
        "CPU seconds, not wall time. 1-minute load average of this machine around the sides "
        f"(before, between, after): {', '.join(f'{x:.1f}' for x in loads)} on "
        f"{os.cpu_count()} cores; with other work running, repeat with `--repeats 3`.",
    ])
    print(body)
    if not args.no_report:
        print(f"wrote {update_section('generate_job', 'Generation job vs the bare sampler', body)}")


def _actor_cpus(cfg: GenerateConfig, units: int) -> str:
    """What the job's defaults give each actor on this cluster."""
    from dms_ray.distributed.cluster import node_resources
    from dms_ray.distributed.generate import actor_threads, model_bytes, plan_actors

    _, res = plan_actors(cfg, node_resources(), units, model_bytes(cfg.model, cfg.unet))
    return f"{res['num_cpus']:g} CPU, {actor_threads(cfg, res)} torch thread(s) each"


if __name__ == "__main__":
    main()
