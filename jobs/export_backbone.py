"""Write a trained stage-2 network in its official checkpoint format.

    python jobs/export_backbone.py outputs/kitti_pasmnet --out pasmnet_dms.pth.tar
    python jobs/export_backbone.py outputs/kitti_monodepth2 --out md2_dms/   # encoder.pth + depth.pth

The network is rebuilt from the run's config.yaml; the file is laid out as its official
repository saves checkpoints (wrapper dict, `module.` prefixes), so the official evaluation code
loads it. Exit status 2: a missing source or config, or weights that do not fit."""

from __future__ import annotations

import argparse
import sys

from dms_ray.cli import fail, setup_logging
from dms_ray.depth.checkpoints import DepthInitError
from dms_ray.depth.export import export_run
from dms_ray.train.init_from import InitFromError


def main(argv: list[str] | None = None) -> int:
    lines = (__doc__ or "").strip().splitlines()
    p = argparse.ArgumentParser(description=lines[0], epilog="\n".join(lines[1:]),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", help="run output folder, checkpoint folder or state.pt")
    p.add_argument("--out", required=True, help="file to write (a folder for Monodepth2)")
    p.add_argument("--config", help="the run's config.yaml (default: found by the checkpoint)")
    args = p.parse_args(argv)
    setup_logging()
    try:
        done = export_run(args.source, args.out, args.config)
    except (DepthInitError, InitFromError) as exc:
        return fail("export_backbone", exc)
    print(f"exported {done.backbone} (step {done.step}, {done.source}) in the format of "
          f"{done.repository}: {', '.join(str(f) for f in done.files)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
