"""Generate multi-baseline views (ll, rr, c, …) for a whole stereo dataset with Ray Data.

    python jobs/generate.py --input shards/kitti15 --output views/kitti15 --views ll,rr,c
    ray job submit --working-dir . -- python jobs/generate.py --input … --output /shared/views
    python jobs/generate.py --config conf/generate/kitti.yaml --model SD2 --unet KITTI-2015-DMB
"""

from __future__ import annotations

import sys

from dms_ray.cli import config_from_args, fail, job_parser
from dms_ray.data.shards import ShardError
from dms_ray.distributed.generate import OutputFolderError, ResourceError, run_generate
from dms_ray.generate.lease import LeaseHeldError
from dms_ray.generate.plan import FLAGS, GenerateConfig
from dms_ray.generator.folders import ModelLoadError


def main(argv: list[str] | None = None) -> int:
    parser = job_parser(__doc__, FLAGS, default_config="conf/generate/default.yaml")
    cfg = config_from_args(GenerateConfig, parser.parse_args(argv), FLAGS)
    try:
        summary = run_generate(cfg)
    except (ResourceError, ShardError, FileNotFoundError, ModelLoadError, LeaseHeldError,
            OutputFolderError) as exc:  # before any work
        return fail("generate", exc)
    print(summary.report())
    return 1 if summary.aborted or (cfg.strict and summary.failed) else 0


if __name__ == "__main__":
    sys.exit(main())
