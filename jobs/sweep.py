"""Sweep stage 2 with Ray Tune over backbones, view subsets and rescale factors; one MLflow run per trial.

    python jobs/sweep.py --config conf/sweep/debug.yaml --tracking-uri sqlite:////ABS/runs/mlflow.db
    python jobs/sweep.py --config conf/sweep/kitti.yaml --tracking-uri http://mlflow:5000 --generate-missing

Exit status: 0 every trial finished (or ASHA stopped it early), 1 a trial failed (each one is
listed), 2 a setup error (config, views, resources) before any trial started. Re-running a
sweep whose driver was killed resumes it (finished trials kept, the same parent MLflow run).
"""

from __future__ import annotations

import sys

from dms_ray.cli import config_from_args, fail, job_parser
from dms_ray.data.views_io import MissingViewError
from dms_ray.sweep import SweepConfig, SweepError, run_sweep
from dms_ray.sweep.config import FLAGS


def main(argv: list[str] | None = None) -> int:
    p = job_parser(__doc__, FLAGS, default_config="conf/sweep/debug.yaml")
    p.add_argument("--generate-missing", action="store_true", help="first generate the views trials lack")
    p.add_argument("--no-compare", dest="compare", action="store_false", default=None,
                   help="skip the ablation table at the end (default: the config's compare)")
    args = p.parse_args(argv)
    cfg = config_from_args(SweepConfig, args, FLAGS)
    try:
        result = run_sweep(cfg, generate_missing=args.generate_missing, compare=args.compare)
    except (SweepError, MissingViewError) as exc:
        return fail("sweep", exc)
    print(result.report())
    failed = ", ".join(f"{t.trial_id} ({t.backbone} {t.label})" for t in result.failures)
    if failed:
        print(f"sweep: {len(result.failures)} trial(s) failed: {failed}", file=sys.stderr)
    return 1 if failed or not result.finished else 0


if __name__ == "__main__":
    sys.exit(main())
