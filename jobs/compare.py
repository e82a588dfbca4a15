"""Paper-style ablation table (Markdown + CSV) and grouped bar chart from a sweep's MLflow runs.

    python jobs/compare.py --experiment dms-sweep-debug --tracking-uri sqlite:////ABS/runs/mlflow.db
"""

from __future__ import annotations

import sys

from dms_ray.cli import OUTPUT, TRACKING_URI, Flag, config_from_args, job_parser
from dms_ray.sweep.compare import CompareConfig, write_comparison

FLAGS = (Flag("experiment", "MLflow experiment of the sweep"), TRACKING_URI,
         Flag("parent", "parent run id (default: the newest sweep parent; 'all' = every run)"),
         OUTPUT)


def main(argv: list[str] | None = None) -> int:
    cfg = config_from_args(CompareConfig, job_parser(__doc__, FLAGS).parse_args(argv), FLAGS)
    return write_comparison(cfg)


if __name__ == "__main__":
    sys.exit(main())
