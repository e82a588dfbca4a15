"""The SD2-size DMS sampler on a GPU: s per frame, peak memory, TFLOP/s, PSNR of each fast variant.

    python benchmarks/gpu_sampler.py                    # on a GPU: one 384x1248 KITTI frame
    python benchmarks/gpu_sampler.py --smoke            # on CPU: reduced widths, 64x128, 2 steps

Builds the SD2 UNet (8-channel DMS ``conv_in``) and VAE from Stable Diffusion 2's published
configs with random weights (no download), then
generates ll + rr + c of one frame (c is sampled at x2: 768x2496) at 32 steps, once per variant,
each on the same initial noise: the fp32 reference, then bf16 (+ SDPA, diffusers' default
attention), + channels-last, + torch.compile, + tiled VAE, cumulatively. FLOPs are counted with
``torch.utils.flop_counter.FlopCounterMode`` on one UNet evaluation per input size (on the meta
device: shapes only, attention counted as its matmuls); TFLOP/s is
UNet FLOPs of the frame / wall time of the frame (VAE, text and scheduler time included), and the
fraction is of ``--peak-tflops`` (H100 SXM dense bf16: 989). Needs torch + diffusers only (no
Ray, MLflow or transformers: the text encoder is a one-layer 1024-wide stand-in, run once per
prompt and cached). Writes its section of docs/PERFORMANCE.md unless ``--no-write``.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]

from dms_ray.generator.fast import SamplerOptions, attention_processors, uses_sdpa  # noqa: E402
from dms_ray.generator.model import DMSModel  # noqa: E402
from dms_ray.generator.sampler import DMSGenerator, StereoInput  # noqa: E402
from dms_ray.views import parse_views  # noqa: E402

# Stable Diffusion 2 (stabilityai/stable-diffusion-2) unet/config.json, vae/config.json and
# scheduler/scheduler_config.json, as published; in_channels 8 is DMS's cat(z_ref, z_t).
SD2_UNET: dict[str, Any] = dict(
    sample_size=96, in_channels=8, out_channels=4, layers_per_block=2,
    down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
    up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
    block_out_channels=(320, 640, 1280, 1280), attention_head_dim=(5, 10, 20, 20),
    cross_attention_dim=1024, use_linear_projection=True, norm_num_groups=32, norm_eps=1e-5,
    flip_sin_to_cos=True, freq_shift=0, act_fn="silu",
)
SD2_VAE: dict[str, Any] = dict(
    in_channels=3, out_channels=3, latent_channels=4, layers_per_block=2, norm_num_groups=32,
    down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
    block_out_channels=(128, 256, 512, 512), sample_size=768, scaling_factor=0.18215,
)
SD2_SCHEDULER: dict[str, Any] = dict(
    _class_name="DDPMScheduler", num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012,
    beta_schedule="scaled_linear", prediction_type="v_prediction", clip_sample=False,
    set_alpha_to_one=False, steps_offset=1,
)
# --smoke: the same layout at reduced widths (CPU, seconds)
SMOKE_UNET = {**SD2_UNET, "block_out_channels": (32, 64, 64, 64), "attention_head_dim": (2, 4, 4, 4),
              "cross_attention_dim": 64, "layers_per_block": 1}
SMOKE_VAE = {**SD2_VAE, "block_out_channels": (32, 32, 64, 64), "layers_per_block": 1}
TEXT_LENGTH = 77


class PromptStandIn(nn.Module):
    """Text encoder stand-in of SD2's width: byte embeddings + one transformer layer.
    Called as ``CLIPTextModel`` is (``(ids) -> (states,)``); cached per prompt by the model."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.embed = nn.Embedding(258, dim)
        self.pos = nn.Parameter(torch.randn(TEXT_LENGTH, dim) * 0.02)
        self.layer = nn.TransformerEncoderLayer(dim, max(1, dim // 64), 2 * dim, batch_first=True)

    def forward(self, ids: torch.Tensor) -> tuple[torch.Tensor]:
        return (self.layer(self.embed(ids) + self.pos[: ids.shape[1]]),)


class Encoding(dict):
    """What a transformers tokenizer returns, as far as DMSModel reads it: ``["input_ids"]``
    (lists of ids) and ``.input_ids`` (a tensor)."""

    @property
    def input_ids(self) -> torch.Tensor:
        return torch.tensor(self["input_ids"], dtype=torch.long)


class ByteTokenizer:
    """Bytes -> ids with BOS / EOS, padded to 77 unless ``padding="do_not_pad"`` (the
    tokenizer calls DMSModel makes under either convention)."""

    model_max_length = TEXT_LENGTH

    def __call__(self, texts: list[str], max_length: int = TEXT_LENGTH,
                 padding: str = "max_length", **_: Any) -> Encoding:
        rows = [[256, *list(t.encode())[: max_length - 2], 257] for t in texts]
        if padding != "do_not_pad":
            rows = [r + [257] * (max_length - len(r)) for r in rows]
        return Encoding(input_ids=rows)


def build_model(smoke: bool, seed: int = 0) -> DMSModel:
    """The SD2-size (or smoke-size) DMS model with random weights, on CPU in fp32."""
    from diffusers import AutoencoderKL, UNet2DConditionModel

    torch.manual_seed(seed)
    unet_cfg, vae_cfg = (SMOKE_UNET, SMOKE_VAE) if smoke else (SD2_UNET, SD2_VAE)
    unet = UNet2DConditionModel(**unet_cfg)
    vae = AutoencoderKL(**vae_cfg)
    text = PromptStandIn(unet_cfg["cross_attention_dim"])
    return DMSModel(unet, vae, text, ByteTokenizer(), SD2_SCHEDULER, info={"preset": "sd2-random"})


def frame(height: int, width: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth random stereo pair (uint8): upsampled noise, the right a shifted left."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (max(2, height // 16), max(2, width // 16) + 2, 3), dtype=np.uint8)
    big = cv2.resize(coarse, (width + 32, height), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(big[:, 16:16 + width]), np.ascontiguousarray(big[:, :width])


def unet_flops(unet: nn.Module, latent_hw: tuple[int, int]) -> int:
    """FLOPs of one UNet evaluation, batch 1, at a latent size: FlopCounterMode over a copy of
    the architecture on the meta device (no memory, no compute; 1.65 TFLOP for SD2 at 48x156)."""
    from torch.utils.flop_counter import FlopCounterMode

    meta = torch.device("meta")
    net = unet
    if not next(unet.parameters()).is_meta:
        with meta:
            net = type(unet).from_config(unet.config)
    cfg = unet.config
    x = torch.empty(1, cfg.in_channels, *latent_hw, device=meta)
    emb = torch.empty(1, TEXT_LENGTH, cfg.cross_attention_dim, device=meta)
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        net(x, torch.tensor([500], device=meta), encoder_hidden_states=emb)
    return int(counter.get_total_flops())


@dataclass
class Result:
    name: str
    options: SamplerOptions
    seconds: float = math.nan
    peak_gb: float = math.nan  # torch.cuda.max_memory_allocated, 1e9 bytes
    psnr: dict[str, float] | None = None
    skipped: str = ""


def psnr_uint8(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10 * math.log10(255.0**2 / mse)


def variants(vae_tile: int, overlap: int) -> list[tuple[str, SamplerOptions]]:
    """The cumulative ladder: reference, bf16 + SDPA, + channels-last, + compile, + tiled VAE."""
    bf16 = SamplerOptions("bf16")
    cl = replace(bf16, channels_last=True)
    comp = replace(cl, compile=True)
    return [("fp32 reference", SamplerOptions()), ("bf16 + SDPA", bf16), ("+ channels-last", cl),
            ("+ compile", comp),
            ("+ tiled VAE", replace(comp, vae_tile=vae_tile, vae_tile_overlap=overlap))]


def run_variant(master: DMSModel, opts: SamplerOptions, pair: tuple[np.ndarray, np.ndarray],
                views: list, steps: int, scheduler: str, device: torch.device
                ) -> tuple[dict[str, np.ndarray], float, float]:
    """One frame with ``opts`` on a fresh copy of the weights: (views, seconds, peak GB)."""
    model = copy.deepcopy(master)
    gen = DMSGenerator(model, max_batch=16, options=opts)  # casts on the CPU copy, then moves
    model.to(device)
    sample = [StereoInput(pair[0], pair[1], "frame")]
    cuda = device.type == "cuda"
    if cuda or opts.compile:  # warm-up: CUDA context, cuDNN algorithm choice, compilation
        gen.generate_batch(sample, views, steps=1, scheduler=scheduler)
    if cuda:
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    t0 = time.perf_counter()
    out = gen.generate_batch(sample, views, steps=steps, scheduler=scheduler)[0]
    if cuda:
        torch.cuda.synchronize(device)
    seconds = time.perf_counter() - t0
    peak = torch.cuda.max_memory_allocated(device) / 1e9 if cuda else math.nan
    del gen, model
    if cuda:
        torch.cuda.empty_cache()
    return out, seconds, peak


def report(results: list[Result], a: argparse.Namespace, flops: dict[str, int], frame_flops: float,
           sdpa: str, device: torch.device) -> str:
    ref = results[0].seconds
    lines = [
        f"| variant | s / frame | × ref | peak GPU GB | TFLOP/s | of {a.peak_tflops:g} peak | "
        "PSNR vs fp32 ll / rr / c (dB) |", "|---|---|---|---|---|---|---|"]
    for r in results:
        if r.skipped:
            lines.append(f"| {r.name} | skipped: {r.skipped} | | | | | |")
            continue
        tflops = frame_flops / r.seconds / 1e12
        ps = " / ".join("ref" if r is results[0] else f"{v:.1f}" for v in (r.psnr or {}).values())
        peak = "n/a (CPU)" if math.isnan(r.peak_gb) else f"{r.peak_gb:.2f}"
        lines.append(f"| {r.name} ({r.options.describe()}) | {r.seconds:.3f} | {ref / r.seconds:.2f} | "
                     f"{peak} | {tflops:.3g} | {tflops / a.peak_tflops:.1%} | {ps} |")
    h, w = a.height, a.width
    intro = (f"ll + rr + c of one {h}×{w} frame (c sampled at ×2: {2 * h}×{2 * w}), {a.steps} "
             f"{a.scheduler} steps, ll and rr in one UNet batch; weights random "
             f"({'reduced-width SD-like smoke model' if a.smoke else 'SD2 UNet + VAE published configs'}); "
             f"device {device}. UNet FLOPs per evaluation (FlopCounterMode, batch 1): "
             + ", ".join(f"{k}: {v / 1e12:.3g} TFLOP" for k, v in flops.items())
             + f"; per frame {frame_flops / 1e12:.3g} TFLOP. Attention processors: {sdpa}.")
    notes = []
    if device.type != "cuda":
        notes.append("**CPU smoke run**: these figures only show the benchmark runs; no GPU has "
                     "been available to this project, so the SD2-size figures at 384×1248 on a GPU "
                     "(target ≤ 1.0 s per frame on an H100-class GPU, ≤ 8 GB peak, PSNR close to "
                     "the fp32 reference) are not measured yet. Run `python benchmarks/gpu_sampler.py` "
                     "on a GPU to fill this section.")
    notes.append("PSNR is each variant's uint8 views against the fp32 reference's on the same "
                 "initial noise (random weights: this measures numerical drift, not view quality).")
    return "\n\n".join([intro, "\n".join(lines), *notes])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--smoke", action="store_true", help="reduced widths, 64x128, 2 steps (CPU)")
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--scheduler", default="ddim")
    p.add_argument("--peak-tflops", type=float, default=989.0,
                   help="the GPU's dense bf16 peak (H100 SXM: 989)")
    p.add_argument("--vae-tile", type=int, default=None, help="tile of the tiled-VAE variant (px)")
    p.add_argument("--vae-tile-overlap", type=int, default=None)
    p.add_argument("--compile-on-cpu", action="store_true",
                   help="also run the compile variants without a GPU (minutes)")
    p.add_argument("--device", default=None, help="default: cuda if available, else cpu")
    p.add_argument("--variants", default="0,1,2,3,4",
                   help="which of the ladder to run, by index: 0 fp32 reference, 1 bf16 + SDPA, "
                        "2 + channels-last, 3 + compile, 4 + tiled VAE (0 is always run)")
    p.add_argument("--no-write", action="store_true", help="do not write docs/PERFORMANCE.md")
    p.add_argument("--page", default=None, help="the page to write (default docs/PERFORMANCE.md)")
    a = p.parse_args(argv)
    a.height = a.height or (64 if a.smoke else 384)
    a.width = a.width or (128 if a.smoke else 1248)
    a.steps = a.steps or (2 if a.smoke else 32)
    tile = a.vae_tile or (64 if a.smoke else 512)
    overlap = a.vae_tile_overlap if a.vae_tile_overlap is not None else (16 if a.smoke else 64)
    device = torch.device(a.device or ("cuda" if torch.cuda.is_available() else "cpu"))

    master = build_model(a.smoke)
    views = parse_views(["ll", "rr", "c"])
    pair = frame(a.height, a.width)
    f = master.latent_multiple
    pad = lambda v: -(-v // f) * f  # noqa: E731
    sizes = {"ll / rr": (pad(a.height), pad(a.width)), "c": (pad(2 * a.height), pad(2 * a.width))}
    factor = master.vae_factor
    flops = {k: unet_flops(master.unet, (h // factor, w // factor)) for k, (h, w) in sizes.items()}
    frame_flops = a.steps * (2 * flops["ll / rr"] + flops["c"])
    procs = {**attention_processors(master.unet), **attention_processors(master.vae)}
    sdpa = (f"all {len(procs)} AttnProcessor2_0 (PyTorch SDPA)" if uses_sdpa(master.unet)
            and uses_sdpa(master.vae) else f"{sorted(set(procs.values()))}")

    results: list[Result] = []
    ref_out: dict[str, np.ndarray] | None = None
    chosen = {0, *(int(i) for i in a.variants.split(",") if i.strip())}
    for i, (name, opts) in enumerate(variants(tile, overlap)):
        if i not in chosen:
            continue
        if opts.compile and device.type != "cuda" and not a.compile_on_cpu:
            if not opts.vae_tile:  # the compile step itself: recorded as skipped
                results.append(Result(name, opts, skipped="compile on CPU takes minutes here "
                                      "(--compile-on-cpu)"))
                continue
            opts, name = replace(opts, compile=False), name + " (no compile)"
        out, seconds, peak = run_variant(master, opts, pair, views, a.steps, a.scheduler, device)
        if ref_out is None:
            ref_out = out
        psnr = {v.name: psnr_uint8(out[v.name], ref_out[v.name]) for v in views}
        results.append(Result(name, opts, seconds, peak, psnr))
        ps = ", ".join(f"{k} {v:.1f} dB" for k, v in psnr.items())
        print(f"{name:>28}: {seconds:.3f} s/frame, peak {peak:.2f} GB, "
              f"{frame_flops / seconds / 1e12:.3g} TFLOP/s "
              f"({frame_flops / seconds / 1e12 / a.peak_tflops:.1%} of {a.peak_tflops:g}), "
              f"PSNR vs fp32: {ps}", flush=True)
    body = report(results, a, flops, frame_flops, sdpa, device)
    print(body)
    if not a.no_write:
        from report import PAGE, update_section

        title = "GPU sampler (SD2 size)" + (" — CPU smoke run" if device.type != "cuda" else "")
        print("wrote", update_section("gpu_sampler", title, body, Path(a.page) if a.page else PAGE))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
