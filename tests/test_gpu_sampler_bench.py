"""benchmarks/gpu_sampler.py keeps working: its CPU smoke mode, run without Ray, MLflow or
transformers importable (a GPU box may have only torch + diffusers).

The benchmark runs in this process (a fresh interpreter spends ~15 s of CPU importing torch and
diffusers alone here); for the import check every ``dms_ray`` module is imported afresh with the
three packages blocked.
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu_sampler.py"
BLOCKED = ("ray", "mlflow", "transformers")
SMALL = ["--smoke", "--height", "64", "--width", "64", "--steps", "1", "--device", "cpu"]


PURGED = (*BLOCKED, "dms_ray", "report", "gpu_sampler")


def _ours(name: str) -> bool:
    return name.split(".")[0] in PURGED


@pytest.fixture
def fresh_bench(monkeypatch):
    """The namespace of the benchmark imported afresh, every ``dms_ray`` module with it, with
    Ray / MLflow / transformers blocked; those entries of ``sys.modules`` are put back after."""
    saved = {k: v for k, v in sys.modules.items() if _ours(k)}
    for name in saved:
        del sys.modules[name]
    for name in BLOCKED:
        sys.modules[name] = None  # type: ignore[assignment]  # import -> ImportError
    monkeypatch.setattr(sys, "argv", [str(SCRIPT)])
    try:
        yield runpy.run_path(str(SCRIPT))
    finally:
        for name in [k for k in sys.modules if _ours(k)]:
            del sys.modules[name]
        sys.modules.update(saved)


@pytest.fixture
def bench(monkeypatch):
    monkeypatch.setattr(sys, "argv", [str(SCRIPT)])
    return runpy.run_path(str(SCRIPT))


def test_smoke_mode_runs_without_ray_mlflow_or_transformers(fresh_bench, tmp_path, capsys):
    page = tmp_path / "PERFORMANCE.md"
    assert fresh_bench["main"]([*SMALL, "--variants", "1,4", "--page", str(page)]) == 0
    assert not any(sys.modules.get(m) for m in BLOCKED)
    out = capsys.readouterr().out
    # the FLOP count, the SDPA check and one line per variant run
    assert "FlopCounterMode" in out and "AttnProcessor2_0 (PyTorch SDPA)" in out
    lines = {ln.split(":")[0].strip(): ln for ln in out.splitlines() if "s/frame" in ln}
    assert set(lines) == {"fp32 reference", "bf16 + SDPA", "+ tiled VAE (no compile)"}
    assert "ll inf dB" in lines["fp32 reference"]  # the reference against itself
    bf16_db = [float(p.split()[1]) for p in lines["bf16 + SDPA"].split("fp32: ")[1].split(", ")]
    # a random-weight smoke UNet: with the authors' unpadded prompts (4 keys in the
    # cross-attention) bf16 rounding weighs more; measured 27.6-44.5 dB here (over 30 dB with
    # 77 padded keys).
    assert all(25 < d < 200 for d in bf16_db), lines["bf16 + SDPA"]
    text = page.read_text()  # written to the page given, never to docs/ from a test
    assert "<!-- gpu_sampler:start -->" in text and "CPU smoke run" in text
    assert "no GPU has been available" in text and "| + compile |" not in text


def test_no_write_writes_nothing(bench, tmp_path, capsys):
    page = tmp_path / "PERFORMANCE.md"
    assert bench["main"]([*SMALL, "--variants", "", "--no-write", "--page", str(page)]) == 0
    assert "fp32 reference" in capsys.readouterr().out and not page.exists()


def test_flop_count_of_the_sd2_unet_matches_the_published_architecture(bench):
    """FlopCounterMode on the meta device: SD2's UNet with the 8-channel input costs about
    1.65 TFLOP per evaluation at 384×1248 (latent 48×156) and 11.5 at the ×2 centre input."""
    from diffusers import UNet2DConditionModel

    with torch.device("meta"):
        unet = UNet2DConditionModel(**bench["SD2_UNET"])
    assert sum(p.numel() for p in unet.parameters()) == pytest.approx(865.9e6, rel=0.01)
    assert bench["unet_flops"](unet, (48, 156)) / 1e12 == pytest.approx(1.65, rel=0.02)
    assert bench["unet_flops"](unet, (96, 312)) / 1e12 == pytest.approx(11.5, rel=0.02)
