"""Reproduce the DMS paper's claims at small scale and write docs/RESULTS.md.

    python jobs/reproduce.py --quick --output /tmp/results   # minutes: CI's smoke test
    python jobs/reproduce.py                                  # about 65 min on 2 CPU cores
    python jobs/reproduce.py --model path/to/dms_model train_steps=300 backbones=[pasmnet]

Sections: generated-view quality vs copy / SGM-warp baselines, the view ablation with oracle and
generated views, the rescale-X ablation, SGM vs SGM + DMS, and SGM vs OpenCV on Middlebury.
Every number on the page comes from the run; the paper's claims are checked, not asserted.
"""

from __future__ import annotations

import sys

from dms_ray.reproduce import main

if __name__ == "__main__":
    sys.exit(main())
