"""Convert a stereo dataset folder to Parquet shards.

    python jobs/make_shards.py --dataset kitti2015 --root /data/kitti15 --output shards/kitti15

Exit status: 0 ok, 1 no sample could be converted, 2 a usage error (bad dataset / root / split,
or the output holds shards without --overwrite).
"""

from __future__ import annotations

from dms_ray.cli import OUTPUT, Flag, config_from_args, fail, job_parser
from dms_ray.data.layouts import LAYOUTS, LayoutError
from dms_ray.data.make_shards import MakeShardsConfig, make_shards
from dms_ray.data.shards import ShardError

FLAGS = (Flag("dataset", f"layout: {', '.join(sorted(LAYOUTS))}"), Flag("root", "dataset root folder"),
         OUTPUT, Flag("split", "subset name or split file (layout default if omitted)"),
         Flag("rows_per_file", "rows per Parquet file"),
         Flag("overwrite", "replace shards already in --output", switch=True),
         Flag("limit", "convert only the first N samples"))


def main(argv: list[str] | None = None) -> int:
    cfg = config_from_args(MakeShardsConfig, job_parser(__doc__, FLAGS).parse_args(argv), FLAGS)
    missing = [k for k in ("dataset", "root", "output") if not getattr(cfg, k)]
    if missing:
        return fail("make_shards", ValueError(f"missing --{', --'.join(missing)}"))
    try:
        report = make_shards(cfg)
    except (LayoutError, ShardError) as exc:
        return fail("make_shards", exc)
    print(report.summary())
    return 0 if report.num_written or not report.num_listed else 1


if __name__ == "__main__":
    raise SystemExit(main())
