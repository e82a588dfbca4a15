"""Train a disparity network self-supervised with DMS views (stage 2) on Ray Train.

    python jobs/train_depth.py --config conf/depth/synthetic_tiny.yaml --data shards/synthetic \
        --views oracle --use r,ll,rr,c --output outputs/depth
    python jobs/train_depth.py --config conf/depth/kitti_pasmnet.yaml --data shards/kitti_raw \
        --views views/kitti_raw/views --output outputs/kitti_pasmnet   # re-run to resume

SIGTERM/SIGINT stop it cleanly: the MLflow run ends KILLED, exit status 143/130."""

from __future__ import annotations

import sys

from dms_ray import tracking
from dms_ray.cli import config_from_args, fail, job_parser
from dms_ray.data.shards import ShardError
from dms_ray.depth.config import FLAGS, DepthConfig
from dms_ray.depth.data import DepthDataError
from dms_ray.depth.loop import summary_line, train_depth_inprocess
from dms_ray.distributed.train_depth import ResourceError, train_depth


def main(argv: list[str] | None = None) -> int:
    p = job_parser(__doc__, FLAGS, default_config="conf/depth/base.yaml")
    p.add_argument("--in-process", action="store_true", help="run in this process (one worker, no Ray)")
    args = p.parse_args(argv)
    cfg = config_from_args(DepthConfig, args, FLAGS)
    try:  # data problems found before training (missing views, no shards) are user errors
        with tracking.stop_signals():  # SIGTERM unwinds like Ctrl-C: the MLflow run ends KILLED
            result = train_depth_inprocess(cfg) if args.in_process else train_depth(cfg)
    except (DepthDataError, ShardError, ResourceError) as exc:
        return fail("train_depth", exc)
    except tracking.Interrupted as exc:
        return fail("train_depth", exc, exc.exit_code)
    print(summary_line(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
