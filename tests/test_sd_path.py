"""The Stable Diffusion path on CPU: a real ``AutoencoderKL`` (scaling 0.18215) and a
``v_prediction`` DDPM scheduler, in Stable Diffusion 2's published layout at reduced widths,
loaded through :func:`load_sd` (the code path of an SD2 folder: conv_in widened to 8 channels),
then sampled with the project sampler and trained a step with the project training step. The
latent scaling and the v target are checked against computations written out here."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from diffusers import AutoencoderKL, UNet2DConditionModel

from dms_ray.generator.model import load_sd
from dms_ray.generator.sampler import DMSGenerator, item_seed
from dms_ray.generator.tiny import byte_level_clip_tokenizer
from dms_ray.generator.training import (
    StepSettings,
    diffusion_target,
    dms_loss,
    make_train_state,
    train_step,
)
from dms_ray.views import STANDARD

SD_SCALING = 0.18215
# Stable Diffusion 2 (768-v): unet/config.json and vae/config.json as published, with the widths
# (and layers per block) reduced; 4 resolution levels each, so the same 8x VAE and 8x UNet.
UNET = dict(
    sample_size=8, in_channels=4, out_channels=4, layers_per_block=1,
    down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
    up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
    block_out_channels=(32, 32, 64, 64), attention_head_dim=(2, 2, 4, 4),
    cross_attention_dim=32, use_linear_projection=True, norm_num_groups=32,
    flip_sin_to_cos=True, freq_shift=0,
)
VAE = dict(
    in_channels=3, out_channels=3, latent_channels=4, layers_per_block=1, norm_num_groups=32,
    down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
    block_out_channels=(32, 32, 32, 32), sample_size=64, scaling_factor=SD_SCALING,
)
SCHEDULER = {  # SD2 768-v's scheduler_config.json, as a DDPM scheduler
    "_class_name": "DDPMScheduler", "num_train_timesteps": 1000, "beta_schedule": "scaled_linear",
    "beta_start": 0.00085, "beta_end": 0.012, "clip_sample": False, "set_alpha_to_one": False,
    "steps_offset": 1, "prediction_type": "v_prediction",
}
H, W = 64, 128  # multiples of the 64-pixel latent multiple: no padding
SD_WORDS = ("to", "left", "right")


@pytest.fixture(scope="module")
def sd_folder(tmp_path_factory):
    """An SD2-layout folder (4-channel UNet, as a base model has) with random weights."""
    from transformers import CLIPTextConfig, CLIPTextModel

    folder = tmp_path_factory.mktemp("sd2_small")
    torch.manual_seed(0)
    UNet2DConditionModel(**UNET).save_pretrained(folder / "unet")
    AutoencoderKL(**VAE).save_pretrained(folder / "vae")
    # "to", "left", "right" one token each, as in SD2's CLIP vocabulary: "to right" is 4 tokens
    tok = byte_level_clip_tokenizer(folder / "tokenizer", max_length=77, words=SD_WORDS)
    CLIPTextModel(CLIPTextConfig(
        vocab_size=len(tok), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
        num_attention_heads=2, max_position_embeddings=77, bos_token_id=512, eos_token_id=513,
        pad_token_id=513)).save_pretrained(folder / "text_encoder")
    (folder / "scheduler").mkdir()
    (folder / "scheduler" / "scheduler_config.json").write_text(json.dumps(SCHEDULER))
    return folder


@pytest.fixture(scope="module")
def model(sd_folder):
    """Shared by the tests that only read it (the training test loads its own)."""
    return load_sd(sd_folder)


def _images(seed: int, n: int = 1) -> torch.Tensor:
    """Smooth random images in [-1, 1], ``[n, 3, H, W]``."""
    g = torch.Generator().manual_seed(seed)
    low = torch.rand(n, 3, H // 8, W // 8, generator=g) * 2 - 1
    return F.interpolate(low, size=(H, W), mode="bilinear", align_corners=False)


def _uint8(x: torch.Tensor) -> np.ndarray:
    """[3, H, W] in [-1, 1] -> uint8 (H, W, 3), floored as the sampler does for an SD folder
    (the authors' conventions: clip to [0, 1], x 255, truncate)."""
    unit = np.clip((x.permute(1, 2, 0).numpy() + 1.0) / 2.0, 0.0, 1.0)
    return (unit * 255).astype(np.uint8)


def test_loaded_as_an_sd2_dms_model(model):
    assert type(model.vae).__name__ == "AutoencoderKL"
    assert model.scaling_factor == SD_SCALING
    assert model.prediction_type == "v_prediction"
    assert model.unet.config.in_channels == 8 and model.latent_channels == 4
    assert model.latent_multiple == 8 * 8  # 8x VAE, three UNet downsamples


def test_latent_scaling_matches_the_vae_times_0_18215(model):
    x = _images(1, 2)
    vae = model.vae
    with torch.no_grad():
        dist = vae.encode(x).latent_dist
        want = dist.mean * 0.18215
        z = model.encode(x)
        torch.testing.assert_close(z, want, rtol=1e-5, atol=1e-6)
        assert not torch.allclose(z, dist.mean, atol=1e-3)  # the factor is applied
        torch.testing.assert_close(model.decode(z), vae.decode(z / 0.18215).sample,
                                   rtol=1e-5, atol=1e-5)


def test_v_target_is_sqrt_abar_eps_minus_sqrt_one_minus_abar_x0(model):
    sched = model.make_scheduler("ddpm")
    abar = sched.alphas_cumprod.double()
    g = torch.Generator().manual_seed(2)
    x0, eps = torch.randn(3, 4, 8, 16, generator=g), torch.randn(3, 4, 8, 16, generator=g)
    t = torch.tensor([0, 499, 999])
    a = abar[t].sqrt().view(-1, 1, 1, 1)
    s = (1 - abar[t]).sqrt().view(-1, 1, 1, 1)
    want = (a * eps.double() - s * x0.double()).float()
    got = diffusion_target(sched, x0, eps, t, model.prediction_type)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    # and the noisy input the same step trains on: sqrt(abar) x0 + sqrt(1 - abar) eps
    torch.testing.assert_close(sched.add_noise(x0, eps, t),
                               (a * x0.double() + s * eps.double()).float(),
                               rtol=1e-5, atol=1e-5)


def test_training_loss_equals_an_independent_v_prediction_loss(model):
    """dms_loss on a fixed generator vs the same loss written out: both directions, latents
    from the VAE mean x 0.18215, x_t and the v target from alphas_cumprod."""
    left, right = _images(3), _images(4)
    sched = model.make_scheduler("ddpm")
    loss = dms_loss(model, model.unet, sched, {"left": left, "right": right},
                    generator=torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(5)  # the same draws, in dms_loss's order
    with torch.no_grad():
        z_l = model.vae.encode(left).latent_dist.mean * SD_SCALING
        z_r = model.vae.encode(right).latent_dist.mean * SD_SCALING
        ref, tgt = torch.cat([z_l, z_r]), torch.cat([z_r, z_l])
        t = torch.randint(0, 1000, (2,), generator=g)
        eps = torch.randn(tgt.shape, generator=g)
        abar = sched.alphas_cumprod[t].view(-1, 1, 1, 1)
        x_t = abar.sqrt() * tgt + (1 - abar).sqrt() * eps
        v = abar.sqrt() * eps - (1 - abar).sqrt() * tgt
        emb = model.prompt_embeds(["to right", "to left"])
        pred = model.unet(torch.cat([ref, x_t], 1), t, encoder_hidden_states=emb).sample
        want = F.mse_loss(pred, v)
    assert abs(float(loss.detach()) - float(want)) < 1e-4 * max(1.0, float(want))


def test_one_training_step_updates_the_unet_only(sd_folder):
    model = load_sd(sd_folder)
    s = StepSettings(lr=1e-3, warmup_steps=0, ema_decay=0.9)
    state = make_train_state(model.unet, s)
    before = model.unet.conv_in.weight.detach().clone()
    vae_before = model.vae.encoder.conv_in.weight.detach().clone()
    out = train_step(model, model.unet, model.make_scheduler("ddpm"), state,
                     [{"left": _images(6), "right": _images(7)}], s,
                     generator=torch.Generator().manual_seed(0))
    assert np.isfinite(out["loss"]) and out["loss"] > 0 and out["grad_norm"] > 0
    assert state.global_step == 1
    assert not torch.equal(model.unet.conv_in.weight, before)
    assert torch.equal(model.vae.encoder.conv_in.weight, vae_before)  # the VAE stays frozen


@pytest.mark.parametrize("kind", ["ddpm", "dpmpp"])
def test_sampler_makes_ll_deterministically(model, kind):
    gen = DMSGenerator(model, max_batch=4)
    left, right = _uint8(_images(8)[0]), _uint8(_images(9)[0])
    out = gen.generate(left, right, [STANDARD["ll"]], steps=2, seed=1, scheduler=kind,
                       sample_id="s")
    again = gen.generate(left, right, [STANDARD["ll"]], steps=2, seed=1, scheduler=kind,
                         sample_id="s")
    assert out["ll"].shape == (H, W, 3) and out["ll"].dtype == np.uint8
    np.testing.assert_array_equal(out["ll"], again["ll"])


def test_one_step_sample_is_the_decoded_x0_of_the_v_prediction(model):
    """DPM-Solver++ with one step ends at sigma 0, so it returns the model's x0 estimate from
    pure noise at t = 999: x0 = sqrt(abar) x_t - sqrt(1 - abar) v, decoded from x0 / 0.18215.
    Rebuilt here from the UNet and VAE directly, on the sampler's per-item noise."""
    gen = DMSGenerator(model, max_batch=4)
    left, right = _uint8(_images(10)[0]), _uint8(_images(11)[0])
    got = gen.generate(left, right, [STANDARD["ll"]], steps=1, seed=2, scheduler="dpmpp",
                       sample_id="s")["ll"]
    with torch.no_grad():
        src = torch.from_numpy(left).permute(2, 0, 1)[None].float() / 127.5 - 1.0
        z_ref = model.vae.encode(src).latent_dist.mean * SD_SCALING  # [1, 4, 8, 16]
        noise_gen = torch.Generator("cpu").manual_seed(item_seed("s", "ll", 2))
        x_t = torch.randn(tuple(z_ref.shape[1:]), generator=noise_gen)[None]
        emb = model.prompt_embeds(["to left"])
        v = model.unet(torch.cat([z_ref, x_t], 1), torch.tensor([999]),
                       encoder_hidden_states=emb).sample
        abar = model.make_scheduler("ddpm").alphas_cumprod[999]
        x0 = abar.sqrt() * x_t - (1 - abar).sqrt() * v
        img = model.vae.decode(x0 / SD_SCALING).sample.clamp(-1, 1)[0]
    want = _uint8(img)
    assert np.abs(got.astype(int) - want.astype(int)).max() <= 1


def test_components_with_safetensors_never_read_a_pickled_bin(tmp_path):
    """``use_safetensors=True`` wherever a component folder has ``.safetensors`` weights: a
    ``.bin`` beside them that would run code when unpickled is never opened."""
    from dms_ray.generator.model import load, safetensors_only
    from dms_ray.generator.tiny import build_tiny

    folder = tmp_path / "tiny"
    build_tiny(seed=0, block_out_channels=(32, 32), text_dim=32, text_layers=1).save(folder)
    assert safetensors_only(folder / "unet") == {"use_safetensors": True}
    assert safetensors_only(tmp_path) == {}
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    torch.save({"x": Payload()}, folder / "unet" / "diffusion_pytorch_model.bin")
    model = load(str(folder))
    assert model.unet is not None and not marker.exists()
