"""Time to the first written view, and views/s against the bare sampler, before and after a change.

    .venv/bin/python benchmarks/startup.py --before /tmp/before [--samples 64] [--no-demo]

``--before`` is another checkout of dms-ray (``git worktree add /tmp/before <commit>``); this
checkout is "after". Each side runs ``jobs/generate.py`` as a user does, in a fresh process
(Python start, imports, ``ray.init``, the job), alternating, on the same input:

- ``--samples`` held-out synthetic scenes (64x128), ``--views``, ``--steps``, MLflow off,
  between two runs of the bare sampler (their mean is the baseline);
- the demo (``conf/generate/default.yaml``: the bundled sample, 5 views, 28 steps), unless
  ``--no-demo``.

Time to first view is measured from outside: from the process start until the first view part
appears in ``OUTPUT/views`` (polled every 20 ms), so the same clock serves both sides whatever
their code records. Views/s is the job's own figure (``summary.json``: its views over its
seconds after ``ray.init``), set against the bare sampler (``DMSGenerator.generate_batch`` in
a plain loop in this process, model load not timed) measured in the same run. The figures go to
``docs/PERFORMANCE.md`` (section ``startup``) unless ``--no-report``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from generate_throughput import bare_sampler  # noqa: E402
from report import update_section  # noqa: E402

from dms_ray.data.sample import held_out_synthetic  # noqa: E402
from dms_ray.data.shards import SYNTHETIC_VIEW_COLUMNS, write_stereo_shards  # noqa: E402
from dms_ray.generate.plan import GenerateConfig  # noqa: E402
from dms_ray.generator.model import load  # noqa: E402
from dms_ray.generator.sampler import DMSGenerator  # noqa: E402
from dms_ray.views import parse_views  # noqa: E402

AFTER = Path(__file__).resolve().parents[1]


def run_job(checkout: Path, args: list[str], out: Path) -> dict[str, float]:
    """Run ``jobs/generate.py`` of ``checkout``; its wall time, time to the first view part in
    ``out/views`` and its summary's views and views/s."""
    env = {**os.environ, "PYTHONPATH": str(checkout)}  # ahead of an editable install
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "jobs/generate.py", "--output", str(out), *args,
                             "tracking.enabled=false"], cwd=checkout, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    first = None
    while proc.poll() is None:
        if first is None and any(out.glob("views/part-*.parquet")):
            first = time.perf_counter() - t0
        time.sleep(0.02)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{checkout}: jobs/generate.py exited {proc.returncode}:\n"
                         f"{proc.stderr.read()[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    if summary["failed"]:
        raise SystemExit(f"{checkout}: {summary['failed']} sample(s) failed")
    views = float(summary["views"])
    print(f"{checkout}: stages {json.dumps(summary.get('stages', {}))}", flush=True)
    return {"wall": wall, "first": first if first is not None else wall, "views": views,
            "rate": views / summary["seconds"], "seconds": summary["seconds"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", type=Path, required=True, help="a checkout of the earlier code")
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--views", default="ll,rr,c")
    p.add_argument("--no-demo", action="store_true", help="skip the demo's time to first view")
    p.add_argument("--no-report", action="store_true", help="do not write docs/PERFORMANCE.md")
    args = p.parse_args()
    before = args.before.resolve()
    if not (before / "jobs" / "generate.py").is_file():
        p.error(f"--before {before}: not a dms-ray checkout")
    sides = {"before": before, "after": AFTER}
    rev = {k: subprocess.run(["git", "-C", str(v), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True).stdout.strip() or "?"
           for k, v in sides.items()}
    defaults = GenerateConfig()
    samples = held_out_synthetic(args.samples)
    views = parse_views(args.views)
    gen = DMSGenerator(load("tiny"), max_batch=defaults.unet_batch)
    results: dict[str, dict[str, dict[str, float]]] = {k: {} for k in sides}
    loads: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        inp = Path(tmp) / "in"
        write_stereo_shards(samples, inp, extra_views=SYNTHETIC_VIEW_COLUMNS)
        job_args = ["--input", str(inp), "--model", "tiny", "--views", args.views,
                    "--steps", str(args.steps)]
        sampler_s: list[float] = []  # before and after the two jobs: the machine may drift
        for name, checkout in [("", None), *sides.items(), ("", None)]:
            loads.append(os.getloadavg()[0])
            if checkout is None:
                sampler_s.append(bare_sampler(gen, samples, views, args.steps, defaults.scheduler,
                                              defaults.batch_size))
                print("sampler", sampler_s[-1], flush=True)
                continue
            results[name]["job"] = run_job(checkout, job_args, Path(tmp) / f"{name}-job")
            print(name, "job", results[name]["job"], flush=True)
        if not args.no_demo:
            for name, checkout in sides.items():
                loads.append(os.getloadavg()[0])
                results[name]["demo"] = run_job(
                    checkout, ["--config", "conf/generate/default.yaml"], Path(tmp) / f"{name}-demo")
                print(name, "demo", results[name]["demo"], flush=True)
        loads.append(os.getloadavg()[0])
    s_rate = len(samples) * len(views) / (sum(sampler_s) / len(sampler_s))
    rows = ["| side | commit | job views/s | job / sampler | time to first view | job wall "
            "(process) |" + (" demo: time to first view | demo wall |" if not args.no_demo else ""),
            "|---|---|---|---|---|---|" + ("---|---|" if not args.no_demo else "")]
    for name in sides:
        j = results[name]["job"]
        row = (f"| {name} | {rev[name]} | {j['rate']:.3f} | **{j['rate'] / s_rate:.2f}x** | "
               f"{j['first']:.1f} s | {j['wall']:.1f} s |")
        if not args.no_demo:
            d = results[name]["demo"]
            row += f" {d['first']:.1f} s | {d['wall']:.1f} s |"
        rows.append(row)
    body = "\n".join([
        f"{args.samples} held-out synthetic samples (64x128), views {args.views} = "
        f"{len(samples) * len(views)} views, {args.steps} steps, scheduler {defaults.scheduler}; "
        f"bare sampler in this process, before and after the two jobs: {s_rate:.3f} views/s "
        f"({' and '.join(f'{x:.1f}' for x in sampler_s)} s; {defaults.batch_size} samples a "
        f"call, torch's default threads, model load not timed)."
        + ("" if args.no_demo else " Demo: `jobs/generate.py --config "
           "conf/generate/default.yaml` (the bundled sample: 5 inputs, 5 views, 28 steps)."),
        "", *rows, "",
        "Each job is `jobs/generate.py` in a fresh process, MLflow off. Time to first view: from "
        "the process start (Python, imports, `ray.init`) until the first view part is in "
        "`OUTPUT/views`. Job views/s: the job's summary (its views over its seconds after "
        "`ray.init`). One run per side, alternating; 1-minute load average around the runs: "
        f"{', '.join(f'{x:.1f}' for x in loads)} on {os.cpu_count()} cores.",
    ])
    print(body)
    if not args.no_report:
        print(f"wrote {update_section('startup', 'Start-up: time to first view, before and after', body)}")


if __name__ == "__main__":
    main()
