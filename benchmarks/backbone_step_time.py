"""Seconds per training step and peak memory of every registered depth backbone at full size.

    python benchmarks/backbone_step_time.py                      # all, 256x512, batch 1, CPU
    python benchmarks/backbone_step_time.py --backbones raft_stereo cfnet --steps 3
    python benchmarks/backbone_step_time.py --config tiny --size 64x128

One step = forward + the stage-2 self-supervised loss (multi-scale photometric loss against the
right view over ``disp_scales`` and, for iterative nets, a 0.9^k-weighted photometric loss of
the earlier ``disp_iters``) + backward + Adam. Each network runs in its own subprocess so that
its peak resident memory (``ru_maxrss``) is its own; "step memory" is the peak minus the
resident memory before the first step (activations, gradients, optimiser state). StereoNet always
runs too, first and again last: the ``x stereonet`` column is the ratio of step times to the
mean of those two StereoNet timings of the same run (on a shared machine the load can change
during a run; the two StereoNet rows show by how much). The table is printed as Markdown.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import torch
from torch import Tensor, nn

from dms_ray.depth.backbones import build_backbone, list_backbones, run_backbone, upsample_disp
from dms_ray.depth.losses import min_reprojection_loss, multiscale_loss

REFERENCE = "stereonet"


def photometric_step_loss(out: dict, left: Tensor, right: Tensor) -> Tensor:
    """Stage-2 style loss: multi-scale photometric + smoothness, plus the earlier iterates."""
    views = {1.0: right}
    loss, _ = multiscale_loss(left, views, out["disp_scales"])
    iters = out["disp_iters"]
    for i, disp in enumerate(iters[:-1]):
        pe, _ = min_reprojection_loss(left, views, upsample_disp(disp, left.shape[-2:]))
        loss = loss + 0.9 ** (len(iters) - 1 - i) * pe
    return loss


def step_time(net: nn.Module, left: Tensor, right: Tensor, steps: int, warmup: int) -> float:
    """Median seconds of one optimisation step of ``net`` on ``(left, right)``."""
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    net.train()
    times = []
    for i in range(warmup + steps):
        if left.is_cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        loss = photometric_step_loss(run_backbone(net, left, right), left, right)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if left.is_cuda:
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2 ** 20


def measure(name: str, args: argparse.Namespace) -> dict:
    """Build ``name``, time it, and report parameters, seconds and memory (this process)."""
    if args.threads:
        torch.set_num_threads(args.threads)
    height, width = args.size
    kwargs = {"preset": "tiny"} if args.config == "tiny" else {}
    with torch.random.fork_rng():
        torch.manual_seed(0)
        net = build_backbone(name, **kwargs).to(args.device)
    gen = torch.Generator().manual_seed(0)
    left = torch.rand(args.batch, 3, height, width, generator=gen).to(args.device)
    right = torch.roll(left, -8, dims=3)  # a plausible pair: 8 px disparity
    before = _rss_mb()
    seconds = step_time(net, left, right, args.steps, args.warmup)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    return {"name": name, "params": sum(p.numel() for p in net.parameters()),
            "seconds": seconds, "peak_mb": peak, "step_mb": max(0.0, peak - before),
            "max_disp": float(getattr(net, "max_disp", float("nan")))}


def parse_size(text: str) -> tuple[int, int]:
    """``"256x512"`` -> ``(256, 512)``."""
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"size {text!r} is not HxW, e.g. 256x512") from err
    return height, width


def child_command(name: str, args: argparse.Namespace) -> list[str]:
    cmd = [sys.executable, __file__, "--child", name, "--size", f"{args.size[0]}x{args.size[1]}",
           "--batch", str(args.batch), "--steps", str(args.steps), "--warmup", str(args.warmup),
           "--config", args.config, "--device", args.device]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    return cmd


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=parse_size, default=(256, 512))
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--steps", type=int, default=2, help="timed steps (median)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--config", choices=["default", "tiny"], default="default",
                        help="default: the full, published size")
    parser.add_argument("--backbones", nargs="+", default=None, help="default: all registered")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.child, args)), flush=True)
        return
    names = args.backbones or list_backbones()
    names = [REFERENCE] + [n for n in names if n != REFERENCE] + [REFERENCE]
    print(f"device {args.device}, torch threads {args.threads or torch.get_num_threads()}, "
          f"{args.config} config, {args.size[0]}x{args.size[1]}, batch {args.batch}, median of "
          f"{args.steps} steps after {args.warmup} warm-up\n")
    rows = []
    for name in names:
        done = subprocess.run(child_command(name, args), capture_output=True, text=True)
        lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
        if done.returncode or not lines:
            tail = (done.stderr or done.stdout).strip().splitlines()[-1:]
            rows.append({"name": name, "error": " ".join(tail)})
        else:
            rows.append(json.loads(lines[-1]))
        print(f"measured {name}", file=sys.stderr, flush=True)
    refs = [r["seconds"] for r in rows if r["name"] == REFERENCE and "error" not in r]
    reference = sum(refs) / len(refs) if refs else None
    print(f"| backbone | params | s / step | x {REFERENCE} | peak RSS MiB | step memory MiB |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        if "error" in row:
            print(f"| {row['name']} | failed: {row['error']} | | | | |")
            continue
        ratio = f"{row['seconds'] / reference:.1f}" if reference else "-"
        print(f"| {row['name']} | {row['params'] / 1e6:.2f} M | {row['seconds']:.2f} | {ratio} | "
              f"{row['peak_mb']:.0f} | {row['step_mb']:.0f} |", flush=True)

if __name__ == "__main__":
    main()
