"""Driver-side planning of the generation job at 10^4 .. 10^6 samples: wall time and peak memory.

    .venv/bin/python benchmarks/plan_scale.py [--sizes 10000,100000,1000000] [--batch-size 4]

"Planning" is everything the driver does before the first unit can be generated, without Ray
and without generating: listing the input shards (``list_shard_input``: ids, sources, id
checks, duplicates), resume against an output folder that already holds half the views (the
quarantine check, the duplicate clean-up and what is on disk (``scan_views``), ``plan_work``),
and building the units and their Ray Data rows (``work_units``, ``unit_rows``). Resume is timed
twice: the first scan of a folder with no key index (every part read; it writes the index) and
the usual case, a folder whose last scan (the earlier job's final count) wrote the index (no
part read). Each size is prepared in one process (shards of 5 000 rows with empty image bytes,
and view parts of ``batch_size`` samples x 2 views, as the job writes them) and planned in a
fresh one, whose peak RSS (``ru_maxrss``) is reported, so the figures hold only the planning.
The table goes to ``docs/SCALING.md`` (section ``plan_scale``) unless ``--no-report``. Goal on
a 2-core machine: 10^6 in <= 30 s and <= 2 GB, growing linearly.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

VIEWS = ("ll", "rr")
ROWS_PER_SHARD = 5000


def prepare(folder: Path, n: int, batch_size: int) -> None:
    """Shards of ``n`` samples (ids like KITTI raw's) and view parts for the first half."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from dms_ray.data.shards import STEREO_SCHEMA, VIEW_SCHEMA
    from dms_ray.generate.outputs import part_name

    shards, views = folder / "shards", folder / "out" / "views"
    shards.mkdir(parents=True)
    views.mkdir(parents=True)
    ids = [f"kitti_raw/2011_09_26_drive_{i // 1000:04d}_sync/{i:010d}" for i in range(n)]
    for start in range(0, n, ROWS_PER_SHARD):
        chunk = ids[start:start + ROWS_PER_SHARD]
        cols = {f.name: pa.nulls(len(chunk), f.type) for f in STEREO_SCHEMA}
        cols.update(sample_id=pa.array(chunk), left=pa.array([b""] * len(chunk)),
                    right=pa.array([b""] * len(chunk)),
                    height=pa.array([375] * len(chunk), pa.int32()),
                    width=pa.array([1242] * len(chunk), pa.int32()))
        pq.write_table(pa.table(cols, schema=STEREO_SCHEMA),
                       shards / f"part-{start // ROWS_PER_SHARD:05d}.parquet")
    key = {"ll": "key-ll", "rr": "key-rr"}
    done = ids[: n // 2]
    for start in range(0, len(done), batch_size):
        rows = [{"sample_id": sid, "view": v, "position": -1.0 if v == "ll" else 2.0,
                 "image": b"", "height": 375, "width": 1242, "generator": "g", "steps": 32,
                 "scheduler": "ddpm", "seed": 0, "params_key": key[v]}
                for sid in done[start:start + batch_size] for v in VIEWS]
        name = part_name((r["sample_id"], r["view"], r["params_key"]) for r in rows)
        pq.write_table(pa.Table.from_pylist(rows, schema=VIEW_SCHEMA), views / name)


def plan(folder: Path, batch_size: int) -> dict[str, float]:
    """Time each planning phase (what ``run_generate`` does before its Ray Data plan)."""
    from dms_ray.generate.inputs import list_shard_input
    from dms_ray.generate.outputs import scan_views
    from dms_ray.generate.plan import plan_work, work_units
    from dms_ray.generate.stages import unit_rows

    out, views = folder / "out", folder / "out" / "views"
    keys = {"ll": "key-ll", "rr": "key-rr"}
    t0 = time.perf_counter()
    sources, ids, errors = list_shard_input(folder / "shards")
    list_s = time.perf_counter() - t0

    def resume() -> tuple[float, Any]:
        t = time.perf_counter()
        _, _, have = scan_views(views, keys)  # as the job does: one scan
        todo = plan_work(ids, keys, have, False, out).todo
        return time.perf_counter() - t, todo

    no_index_s, todo = resume()  # no index yet: every part is read (and the index written)
    n_todo = len(todo)
    del todo
    index_s, todo = resume()  # the usual case: the index of the earlier job's final count
    t = time.perf_counter()
    units = work_units(list(todo), batch_size)
    rows = unit_rows(units, todo, {s: sources[s] for s in todo})
    units_s = time.perf_counter() - t
    assert len(ids) == len(sources) and not errors and len(todo) == len(ids) - len(ids) // 2
    assert len(todo) == n_todo
    return {"samples": len(ids), "todo": len(todo), "units": len(rows),
            "parts_on_disk": sum(not p.name.startswith(".") for p in views.glob("*.parquet")),
            "list_s": list_s, "resume_s": no_index_s, "resume_index_s": index_s,
            "units_s": units_s, "total_s": list_s + index_s + units_s,
            "total_no_index_s": list_s + no_index_s + units_s,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def run_size(n: int, batch_size: int) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="plan_scale") as tmp:
        me = [sys.executable, __file__, "--batch-size", str(batch_size), "--folder", tmp]
        t0 = time.perf_counter()
        subprocess.run([*me, "--prepare", str(n)], check=True)
        prep = time.perf_counter() - t0
        out = subprocess.run([*me, "--plan"], check=True, capture_output=True, text=True)
        result = json.loads(out.stdout.strip().splitlines()[-1])
        result["prepare_s"] = prep
        return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="10000,100000,1000000")
    p.add_argument("--batch-size", type=int, default=4, help="samples per unit (the job's default)")
    p.add_argument("--no-report", action="store_true")
    p.add_argument("--folder", help=argparse.SUPPRESS)
    p.add_argument("--prepare", type=int, help=argparse.SUPPRESS)
    p.add_argument("--plan", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.prepare:
        return prepare(Path(args.folder), args.prepare, args.batch_size)
    if args.plan:
        return print(json.dumps(plan(Path(args.folder), args.batch_size)))
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        r = run_size(n, args.batch_size)
        rows.append(r)
        print(f"{n:>9,} samples ({r['parts_on_disk']:,} parts on disk): list {r['list_s']:.1f} s, "
              f"resume {r['resume_s']:.1f} s (with the key index {r['resume_index_s']:.1f} s), "
              f"units {r['units_s']:.1f} s, total {r['total_s']:.1f} s (no index "
              f"{r['total_no_index_s']:.1f} s), peak {r['peak_rss_mb']:.0f} MB", flush=True)
    if not args.no_report:
        report(rows, args.batch_size)


def report(rows: list[dict[str, float]], batch_size: int) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from report import update_section

    lines = [f"Units of {batch_size} samples; the output already holds half the views (2 views per "
             f"sample, one part per unit, as the job writes them). Resume: with the key index "
             f"the earlier job's final count wrote (the usual case: no part is read), and the "
             f"first scan of a folder without one (every part read). Total = list + resume "
             f"with the index + units; peak RSS of the process that ran both.", "",
             "| samples | parts on disk | list | resume, index | resume, no index | units | "
             "total | total, no index | per 10^5 samples | peak RSS |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['samples']:,} | {r['parts_on_disk']:,} | {r['list_s']:.1f} s | "
                     f"{r['resume_index_s']:.1f} s | {r['resume_s']:.1f} s | "
                     f"{r['units_s']:.1f} s | **{r['total_s']:.1f} s** | "
                     f"{r['total_no_index_s']:.1f} s | "
                     f"{r['total_s'] / r['samples'] * 1e5:.1f} s | {r['peak_rss_mb']:.0f} MB |")
    page = Path(__file__).resolve().parents[1] / "docs" / "SCALING.md"
    print(update_section("plan_scale", "Planning at scale (benchmarks/plan_scale.py)",
                         "\n".join(lines), page=page))


if __name__ == "__main__":
    main()
