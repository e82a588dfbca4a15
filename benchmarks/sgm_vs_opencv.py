"""Our SGM (dms_ray.baselines.sgm) next to OpenCV StereoSGBM on the half-resolution Middlebury pair.

The pair is scikit-image's ``stereo_motorcycle`` (Middlebury 2014 Motorcycle, 500×741, left GT
with +inf = no GT, L(x) ↔ R(x − d)), downsampled ×2 (images INTER_AREA, GT subsampled and
halved). Both methods run in the same process; metrics are on pixels with GT:

* ``sparse``: only pixels the method did not reject (its density is printed),
* ``filled``: holes filled row-wise from the background side (``fill_holes_rowwise``), every
  GT pixel counted.

OpenCV leaves the leftmost ``numDisparities`` columns empty, so a second table counts only
GT pixels with x >= max_disp.

Times are medians over ``--repeats`` rounds in which every method runs once (interleaved, so a
shared machine's drift hits all alike), after one warm-up call each; our SGM's first call (numba
JIT compile, or loading the compiled kernels from numba's disk cache) is reported apart.
``--cold`` points numba at an empty cache first, so that call is the full compile. The tables go
to the ``sgm`` section of ``docs/PERFORMANCE.md`` (``--no-report``: print only).

Usage: ``python benchmarks/sgm_vs_opencv.py [--max-disp 64] [--repeats 5] [--cold] [--device cuda]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable

import cv2
import numpy as np
import torch

from dms_ray.baselines.sgm import fill_holes_rowwise
from dms_ray.baselines.warp import opencv_sgbm
from dms_ray.depth.metrics import stereo_metrics


def half_resolution_middlebury() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left, right uint8 (250, 370, 3), GT disparity float32 (250, 370), NaN = no GT)."""
    from skimage.data import stereo_motorcycle

    left, right, disp = stereo_motorcycle()
    h, w = left.shape[0] // 2, left.shape[1] // 2
    left_h = cv2.resize(left, (w, h), interpolation=cv2.INTER_AREA)
    right_h = cv2.resize(right, (w, h), interpolation=cv2.INTER_AREA)
    gt = disp[: 2 * h : 2, : 2 * w : 2] / 2.0
    return left_h, right_h, np.where(np.isfinite(gt), gt, np.nan).astype(np.float32)


def _timed(methods: dict[str, Callable[[], np.ndarray]], repeats: int
           ) -> dict[str, tuple[np.ndarray, float]]:
    """(output, median seconds) per method: ``repeats`` interleaved rounds after a warm-up."""
    outs = {name: fn() for name, fn in methods.items()}  # warm-up
    times: dict[str, list[float]] = {name: [] for name in methods}
    for _ in range(repeats):
        for name, fn in methods.items():
            start = time.perf_counter()
            outs[name] = fn()
            times[name].append(time.perf_counter() - start)
    return {name: (outs[name], statistics.median(times[name])) for name in methods}


def evaluate(disp: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Sparse (rejected pixels dropped, with density) and hole-filled metrics on GT pixels."""
    sparse = stereo_metrics(disp, gt, invalid_pred="exclude")
    filled = np.nan_to_num(fill_holes_rowwise(disp), nan=0.0)
    dense = stereo_metrics(filled, gt)
    return {"density": sparse["density"], "epe_sparse": sparse["epe_all"],
            "px3_sparse": sparse["px3_all"], "epe_filled": dense["epe_all"],
            "px3_filled": dense["px3_all"], "d1_filled": dense["d1_all"]}


def _table(title: str, rows: dict[str, tuple[float, dict[str, float]]], reference: str) -> str:
    ref_s = rows[reference][0]
    lines = [f"**{title}**", "",
             "| method | time s | × OpenCV | density % | EPE | >3px % | EPE fill | >3px % fill "
             "| D1 % fill |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, (seconds, m) in rows.items():
        lines.append(f"| {name} | {seconds:.3f} | {seconds / ref_s:.1f} | {m['density']:.1f} | "
                     f"{m['epe_sparse']:.3f} | {m['px3_sparse']:.2f} | {m['epe_filled']:.3f} | "
                     f"{m['px3_filled']:.2f} | {m['d1_filled']:.2f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-disp", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default=None, help="torch device for our SGM (default CPU)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default)")
    parser.add_argument("--cold", action="store_true",
                        help="empty numba cache first: the first call is the full JIT compile")
    parser.add_argument("--no-torch", action="store_true",
                        help="skip the (slow) torch-scan SGM row")
    parser.add_argument("--no-report", action="store_true", help="do not write docs/PERFORMANCE.md")
    args = parser.parse_args()
    if args.cold:
        os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="numba-cold-")
    if args.threads:
        torch.set_num_threads(args.threads)
    from dms_ray.baselines.sgm import sgm  # after NUMBA_CACHE_DIR is set
    from dms_ray.baselines.sgm_kernels import HAVE_NUMBA

    left, right, gt = half_resolution_middlebury()
    md = args.max_disp
    start = time.perf_counter()
    sgm(left, right, md, device=args.device)
    first_call = time.perf_counter() - start
    setup = (f"Middlebury Motorcycle, half resolution {left.shape[1]}x{left.shape[0]}, max_disp "
             f"{md}, {np.isfinite(gt).mean() * 100:.1f} % pixels with GT; time = median of "
             f"{args.repeats} interleaved rounds after a warm-up call; OpenCV threads "
             f"{cv2.getNumThreads()}. Our SGM's first call in this process "
             f"({'numba JIT compile, empty cache' if args.cold else 'numba compile or cache load'}"
             f"): {first_call:.2f} s, excluded from the times. numba "
             f"{'installed' if HAVE_NUMBA else 'missing (torch scans)'}.")
    print(setup)
    methods: dict[str, Callable[[], np.ndarray]] = {
        "dms_ray sgm (census 7x9, 8 paths, LR)": lambda: sgm(left, right, md, device=args.device),
        "dms_ray sgm + adaptive P2 (gamma 10)": lambda: sgm(
            left, right, md, p2_gamma=10.0, device=args.device),
        "OpenCV StereoSGBM (HH, block 5)": lambda: opencv_sgbm(left, right, md),
    }
    if not args.no_torch:
        methods["dms_ray sgm, torch scans (kernel=torch)"] = lambda: sgm(
            left, right, md, device=args.device, kernel="torch")
    results = _timed(methods, args.repeats)
    if not args.no_torch:
        same = np.array_equal(results["dms_ray sgm (census 7x9, 8 paths, LR)"][0],
                              results["dms_ray sgm, torch scans (kernel=torch)"][0], equal_nan=True)
        setup += f" Compiled kernels vs torch scans: disparity maps {'identical' if same else 'DIFFER'}."
    gt_inner = gt.copy()
    gt_inner[:, :md] = np.nan  # OpenCV leaves x < numDisparities empty
    tables = []
    for title, g in (("all GT pixels", gt), (f"GT pixels with x >= {md}", gt_inner)):
        rows = {name: (sec, evaluate(d, g)) for name, (d, sec) in results.items()}
        tables.append(_table(title, rows, "OpenCV StereoSGBM (HH, block 5)"))
    body = setup + "\n\n" + "\n\n".join(tables)
    print("\n" + "\n\n".join(tables))
    if not args.no_report:
        from report import update_section

        print("\nwrote", update_section("sgm", "SGM vs OpenCV StereoSGBM (Middlebury, half "
                                                 "resolution)", body))


if __name__ == "__main__":
    main()
