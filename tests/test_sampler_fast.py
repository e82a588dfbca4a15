"""The sampler's fast path (dms_ray/generator/fast.py, tiling.py): each switch against the default.

Figures these tests hold (tiny preset, 32×64 inputs, 3 DDIM steps, one CPU thread): channels-last
fp32 within 1e-5 of the default (measured 2-3e-6), tiled VAE equal bit-for-bit with the
pixel-unshuffle VAE, bf16 ≥ 40 dB PSNR against fp32 on the bundled model (measured 61.7 dB on a
held-out synthetic scene at 3 DDIM steps, 60.0 dB at 20); a small random ``AutoencoderKL``
tiled ≥ 20 dB against whole-image (measured 28-30 dB: its GroupNorm statistics and mid-block
attention are global).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from diffusers import AutoencoderKL, UNet2DConditionModel

from dms_ray.cli import config_from_args, job_parser
from dms_ray.config import ConfigError, load_config
from dms_ray.generate.plan import FLAGS, GenerateConfig
from dms_ray.generator.fast import SamplerOptions, attention_processors, uses_sdpa
from dms_ray.generator.model import ASSETS
from dms_ray.generator.sampler import DMSGenerator, _Item
from dms_ray.generator.tiling import blend_along, tile_starts, tiled_decode, tiled_encode
from dms_ray.generator.tiny import build_tiny
from dms_ray.views import parse_views


@pytest.fixture(scope="module")
def tiny():
    return build_tiny(seed=0)


def _items(h: int = 32, w: int = 64) -> list[_Item]:
    rng = np.random.default_rng(0)
    ll, rr = parse_views(["ll", "rr"])
    return [_Item(0, ll, rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (h, w), 11),
            _Item(0, rr, rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (h, w), 12)]


def _sample(model, options: SamplerOptions | None, items, steps: int = 3,
            kind: str = "ddim") -> np.ndarray:
    """Float images in [-1, 1] before the uint8 conversion (``model`` is copied first)."""
    gen = DMSGenerator(copy.deepcopy(model), max_batch=4, options=options)
    return np.stack(gen._sample_chunk(items, steps, kind, gen.unet))


def _psnr(a: np.ndarray, b: np.ndarray, peak: float = 2.0) -> float:
    return float(10 * np.log10(peak**2 / max(np.mean((a - b) ** 2), 1e-20)))


# -- options and config -------------------------------------------------------------------------


def test_options_validate_and_describe():
    assert SamplerOptions().describe() == "fp32" and not SamplerOptions().reduced_precision
    o = SamplerOptions("bf16", channels_last=True, compile=True, vae_tile=512, vae_tile_overlap=64)
    assert o.describe() == "bf16 + channels-last + compile + tiled VAE 512/64"
    with pytest.raises(ValueError, match="precision"):
        SamplerOptions(precision="fp8")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="smaller than"):
        SamplerOptions(vae_tile=64, vae_tile_overlap=64)


def test_generation_config_carries_the_options_and_refuses_bad_values():
    cfg = load_config(GenerateConfig, None, ["sampler.precision=bf16", "sampler.channels_last=yes",
                                             "sampler.vae_tile=512"])
    assert cfg.sampler == SamplerOptions("bf16", channels_last=True, vae_tile=512)
    assert GenerateConfig().sampler == SamplerOptions()
    args = job_parser("generate", FLAGS).parse_args(
        ["--precision", "fp16", "--channels-last", "--compile", "--vae-tile", "512"])
    assert config_from_args(GenerateConfig, args, FLAGS).sampler == SamplerOptions(
        "fp16", channels_last=True, compile=True, vae_tile=512)
    with pytest.raises(ConfigError, match="sampler.precision"):
        load_config(GenerateConfig, None, ["sampler.precision=fp8"])


def test_a_dtype_contradicting_the_precision_is_refused(tiny):
    with pytest.raises(ValueError, match="contradicts"):
        DMSGenerator(copy.deepcopy(tiny), dtype=torch.float16, options=SamplerOptions("bf16"))


# -- attention ----------------------------------------------------------------------------------


def test_diffusers_gives_every_attention_pytorch_sdpa(tiny):
    """diffusers' ``Attention`` picks ``AttnProcessor2_0`` (F.scaled_dot_product_attention) when
    torch has it: the tiny UNet, an SD2-layout UNet (linear projections, 1024-d text) and
    AutoencoderKL's mid-block attention all use it without any swap by this project."""
    assert hasattr(torch.nn.functional, "scaled_dot_product_attention")
    sd_like = UNet2DConditionModel(
        sample_size=8, in_channels=8, out_channels=4, block_out_channels=(32, 64),
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), layers_per_block=1,
        attention_head_dim=(2, 4), cross_attention_dim=64, use_linear_projection=True,
        norm_num_groups=16)
    vae = _small_vae()
    for module in (tiny.unet, sd_like, vae):
        assert uses_sdpa(module), attention_processors(module)
    assert len(attention_processors(vae)) == 2  # encoder and decoder mid-blocks


# -- equal output against the default path --------------------------------------------------------


def test_channels_last_fp32_matches_the_default_within_1e5(tiny):
    items = _items()
    ref = _sample(tiny, None, items)
    fast = _sample(tiny, SamplerOptions(channels_last=True), items)
    assert np.abs(fast - ref).max() <= 1e-5
    assert ref.std() > 0.05  # not a constant image


def test_tiled_vae_is_exact_for_the_pixel_unshuffle_vae(tiny):
    """A local VAE: tiles blended by lerp give the whole-image result bit-for-bit, through the
    whole sampler (encode 32×64 in 16-px tiles with 8-px overlaps, decode likewise), DDPM too."""
    items = _items()
    opts = SamplerOptions(vae_tile=16, vae_tile_overlap=8)
    for kind in ("ddim", "ddpm"):
        assert np.array_equal(_sample(tiny, opts, items, 2, kind), _sample(tiny, None, items, 2, kind))


def test_tiled_encode_decode_exact_on_pixel_unshuffle_any_layout(tiny):
    x = torch.rand(2, 3, 48, 80) * 2 - 1
    z = tiny.encode(x)
    for tile, overlap in ((16, 4), (24, 8), (32, 12), (20, 0)):
        zt = tiled_encode(tiny.encode, x, tile, overlap, tiny.vae_factor)
        assert torch.equal(zt, z), (tile, overlap)
        assert torch.equal(tiled_decode(tiny.decode, z, tile, overlap, tiny.vae_factor), x)


def _small_vae() -> AutoencoderKL:
    torch.manual_seed(0)
    return AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, layers_per_block=1,
                         down_block_types=("DownEncoderBlock2D",) * 2,
                         up_block_types=("UpDecoderBlock2D",) * 2, block_out_channels=(32, 32),
                         norm_num_groups=8).eval()


@torch.no_grad()
def test_tiled_autoencoder_kl_is_close_to_whole_image():
    """A random AutoencoderKL (factor 2) on a smooth 64×128 image, 32-px tiles, 16-px overlaps:
    its GroupNorm / attention see one tile only, so tiles differ a little (measured 28-30 dB);
    the linear blend leaves no hard seam: no column jump is larger than the whole image's."""
    vae = _small_vae()
    torch.manual_seed(1)
    x = torch.nn.functional.interpolate(torch.rand(1, 3, 8, 16) * 2 - 1, size=(64, 128),
                                        mode="bilinear")
    enc = lambda im: vae.encode(im).latent_dist.mean
    dec = lambda z: vae.decode(z).sample
    z = enc(x)
    zt = tiled_encode(enc, x, 32, 16, 2)
    assert zt.shape == z.shape
    assert _psnr(zt.numpy(), z.numpy(), float(z.max() - z.min())) >= 20
    y, yt = dec(z), tiled_decode(dec, z, 32, 16, 2)
    assert yt.shape == y.shape == x.shape
    assert _psnr(yt.numpy(), y.numpy(), float(y.max() - y.min())) >= 20
    jump = lambda im: (im[..., 1:] - im[..., :-1]).abs().amax(dim=(0, 1, 2))
    assert jump(yt).max() <= 1.5 * jump(y).max()


@pytest.mark.skipif(not (ASSETS / "tiny" / "dms.json").is_file(), reason="no bundled tiny model")
def test_bf16_within_40db_of_fp32_on_the_bundled_model():
    """bf16 UNet + VAE with fp32 latents and scheduler step, on a held-out synthetic scene:
    ≥ 40 dB PSNR against the fp32 default (measured 61.7 dB at 3 DDIM steps)."""
    from dms_ray.data.sample import held_out_synthetic
    from dms_ray.generator import load

    model = load("tiny")
    s = held_out_synthetic(1, height=32, width=64)[0]
    ll, rr = parse_views(["ll", "rr"])
    items = [_Item(0, ll, s.left, (32, 64), 11), _Item(0, rr, s.right, (32, 64), 12)]
    ref = _sample(model, None, items)
    gen = DMSGenerator(copy.deepcopy(model), options=SamplerOptions("bf16"))
    assert gen.model.unet.dtype == torch.bfloat16 and gen.state_dtype == torch.float32
    fast = np.stack(gen._sample_chunk(items, 3, "ddim", gen.unet))
    assert fast.dtype == np.float32
    assert 40 <= _psnr(fast, ref) < 200  # close, and really computed in bf16 (not identical)


# -- compile ------------------------------------------------------------------------------------


def test_compile_option_wraps_the_unet_lazily(tiny):
    """``compile=True`` hands the sampler ``torch.compile(unet)`` (nothing compiles until the first
    call). Running it is left to the GPU test below: dynamo alone took 36 s on the tiny UNet here
    (backend "eager") and inductor over 4 min on the 2 shared CPU cores."""
    model = copy.deepcopy(tiny)
    gen = DMSGenerator(model, options=SamplerOptions(compile=True))
    assert isinstance(gen.unet, torch._dynamo.eval_frame.OptimizedModule)
    assert gen.unet._orig_mod is model.unet
    plain = DMSGenerator(copy.deepcopy(tiny))
    assert plain.unet is plain.model.unet  # no compile: the model's own UNet


@pytest.mark.gpu
def test_compiled_bf16_channels_last_on_gpu_matches_eager(tiny):
    items = _items()
    model = copy.deepcopy(tiny).to("cuda")
    eager = _sample(model, SamplerOptions("bf16", channels_last=True), items)
    fast = _sample(model, SamplerOptions("bf16", channels_last=True, compile=True), items)
    assert _psnr(fast, eager) >= 40


# -- tiling geometry ----------------------------------------------------------------------------


def test_tile_starts_cover_with_the_overlap_and_end_flush():
    assert tile_starts(10, 16, 4) == [0]
    for length, tile, overlap in ((100, 32, 8), (64, 16, 0), (97, 20, 19), (33, 32, 1)):
        s = tile_starts(length, tile, overlap)
        assert s[0] == 0 and s[-1] + tile == length
        assert all(b - a <= tile - overlap and b > a for a, b in zip(s, s[1:]))
    with pytest.raises(ValueError):
        tile_starts(10, 4, 4)


def test_blend_is_a_linear_ramp_across_the_overlap():
    a, b = torch.zeros(1, 1, 1, 6), torch.ones(1, 1, 1, 6)
    out = blend_along([a, b], [0, 2], axis=-1)[0, 0, 0]  # overlap = columns 2..5
    assert out.shape == (8,)
    assert torch.allclose(out, torch.tensor([0, 0, 0.125, 0.375, 0.625, 0.875, 1, 1]))
