"""Score generated views against ground truth: PSNR/SSIM and warp error, next to copying.

    python jobs/eval_views.py --data shards/synthetic --views outputs/generate/views
"""

from __future__ import annotations

import sys

from dms_ray.cli import NO_TRACKING, OUTPUT, TRACKING_URI, Flag, config_from_args, job_parser
from dms_ray.generator.evaluation import EvalViewsConfig, run_eval_views

FLAGS = (Flag("data", "stereo shards the views were generated from"),
         Flag("views", "generated-view folder (OUTPUT/views of generate.py)"),
         Flag("only", "comma-separated view names to score (default: all present)"),
         OUTPUT, TRACKING_URI, NO_TRACKING)


def main(argv: list[str] | None = None) -> int:
    cfg = config_from_args(EvalViewsConfig, job_parser(__doc__, FLAGS).parse_args(argv), FLAGS)
    return run_eval_views(cfg)


if __name__ == "__main__":
    sys.exit(main())
