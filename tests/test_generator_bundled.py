"""The bundled tiny model (dms_ray/assets/tiny): loads, and its views beat copying the source."""

from __future__ import annotations

import pytest
import torch

from dms_ray.data.sample import held_out_synthetic
from dms_ray.generator import load
from dms_ray.generator.evaluation import evaluate_views
from dms_ray.generator.model import ASSETS
from dms_ray.generator.sampler import DMSGenerator

pytestmark = pytest.mark.skipif(not (ASSETS / "tiny" / "dms.json").is_file(),
                                reason="bundled tiny model not exported yet")


def test_bundled_tiny_loads_in_fp32():
    model = load("tiny")
    assert model.unet.config.in_channels == 96 and model.dtype == torch.float32
    assert model.prediction_type == "sample" and model.latent_multiple == 16


def test_bundled_tiny_views_beat_copying_the_source():
    """Held-out synthetic scenes (never trained on): every view beats copying its source view
    in both PSNR and SSIM."""
    gen = DMSGenerator(load("tiny"), max_batch=32)
    views = ("r_hat", "l_hat", "ll", "rr", "c")
    m, outs = evaluate_views(gen, held_out_synthetic(6), views, steps=20, seed=0,
                             scheduler="ddim")
    for v in views:
        assert m[f"{v}_psnr"] > m[f"{v}_copy_psnr"], (v, m)
        assert m[f"{v}_ssim"] > m[f"{v}_copy_ssim"], (v, m)
    assert all(o["c"].std() > 10 for o in outs)  # pictures, not flat grey
