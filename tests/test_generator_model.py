"""DMS generator model: conv_in widening, prompts, tiny preset, save/load, SD folders, errors."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from diffusers import AutoencoderKL, UNet2DConditionModel

from dms_ray.generator.model import (
    DMS_FILE,
    DMSModel,
    ModelLoadError,
    inspect_model_folder,
    load,
    load_sd,
    widen_conv_in,
)
from dms_ray.generator.tiny import build_tiny, byte_level_clip_tokenizer
from dms_ray.generator.tiny_vae import PixelUnshuffleVAE


def small_unet(in_channels: int = 4, cross_dim: int = 32) -> UNet2DConditionModel:
    torch.manual_seed(0)
    return UNet2DConditionModel(
        sample_size=8, in_channels=in_channels, out_channels=in_channels,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        block_out_channels=(32, 64), layers_per_block=1, cross_attention_dim=cross_dim,
        attention_head_dim=8, norm_num_groups=32,
    )


@pytest.fixture(scope="module")
def tiny() -> DMSModel:
    return build_tiny(seed=0)


# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["copy_half", "zero_cond"])
def test_widen_conv_in_preserves_the_old_response(mode):
    unet = small_unet()
    old = torch.nn.Conv2d(4, 32, 3, padding=1)
    old.load_state_dict(unet.conv_in.state_dict())
    widen_conv_in(unet, mode)
    assert unet.conv_in.in_channels == 8 and unet.config.in_channels == 8
    g = torch.Generator().manual_seed(1)
    z = torch.randn(2, 4, 8, 8, generator=g)
    other = torch.randn(2, 4, 8, 8, generator=g)
    with torch.no_grad():
        expected = old(z)
        if mode == "copy_half":  # conv_in(cat(z, z)) == old(z)
            got = unet.conv_in(torch.cat([z, z], 1))
        else:  # the condition half is zero: conv_in(cat(anything, z)) == old(z)
            got = unet.conv_in(torch.cat([other, z], 1))
            assert torch.count_nonzero(unet.conv_in.weight[:, :4]) == 0
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(unet.conv_in.bias, old.bias)


def test_widen_conv_in_survives_save_and_load(tmp_path):
    unet = widen_conv_in(small_unet())
    unet.save_pretrained(tmp_path / "u")
    back = UNet2DConditionModel.from_pretrained(tmp_path / "u")
    assert back.conv_in.in_channels == 8
    torch.testing.assert_close(back.conv_in.weight, unet.conv_in.weight, rtol=0, atol=0)


def test_widen_conv_in_rejects_unknown_mode():
    with pytest.raises(ValueError, match="unknown mode"):
        widen_conv_in(small_unet(), "random")


# --------------------------------------------------------------------------------------------


def test_byte_tokenizer_has_514_entries_and_roundtrips_prompts(tmp_path):
    tok = byte_level_clip_tokenizer(tmp_path / "tok")
    assert len(tok) == 514
    ids = tok("to right").input_ids
    assert ids[0] == 512 and ids[-1] == 513 and len(ids) == 2 + len("toright")
    assert tok.decode(ids, skip_special_tokens=True).replace(" ", "") == "toright"
    assert tok("to left").input_ids != ids


@pytest.mark.parametrize("batch", [1, 3])
def test_prompt_embeddings_any_batch_size_keyed_by_text(tiny, batch):
    tiny._prompt_cache.clear()
    right = tiny.prompt_embeds(["to right"] * batch)
    left = tiny.prompt_embeds(["to left"] * batch)
    assert right.shape == (batch, tiny.tokenizer.model_max_length, 64)
    torch.testing.assert_close(right, right[:1].expand_as(right))  # repeated per sample
    assert (right - left).abs().max() > 1e-3  # different prompts, different embeddings
    mixed = tiny.prompt_embeds(["to left", "to right", "to left"][:batch])
    torch.testing.assert_close(mixed[0], left[0])  # the cache returns the asked prompt
    if batch == 3:
        torch.testing.assert_close(mixed[1], right[0])
    assert {k[0] for k in tiny._prompt_cache} == {"to right", "to left"}  # one entry per text


def test_prompt_embeds_rejects_a_bare_string(tiny):
    with pytest.raises(TypeError):
        tiny.prompt_embeds("to right")


def test_pixel_unshuffle_vae_is_exact_and_saves(tmp_path):
    vae = PixelUnshuffleVAE(factor=4)
    x = torch.rand(2, 3, 16, 32) * 2 - 1
    post = vae.encode(x).latent_dist
    assert post.mean.shape == (2, 48, 4, 8)
    torch.testing.assert_close(post.mode(), post.mean)
    torch.testing.assert_close(post.sample(), post.mean)
    torch.testing.assert_close(vae.decode(post.mean).sample, x, rtol=0, atol=0)
    vae.save_pretrained(tmp_path / "vae")
    back = PixelUnshuffleVAE.from_pretrained(tmp_path / "vae")
    assert back.config.latent_channels == 48 and back.config.scaling_factor == 1.0
    with pytest.raises(ValueError, match="multiple of 4"):
        vae.encode(torch.zeros(1, 3, 10, 16))


def test_tiny_model_shapes(tiny):
    assert tiny.latent_channels == 48
    assert tiny.latent_multiple == 16  # 4x unshuffle x 2^2 UNet downsamples
    assert tiny.prediction_type == "sample"
    assert not any(p.requires_grad for p in tiny.vae.parameters())
    assert not any(p.requires_grad for p in tiny.text_encoder.parameters())
    assert all(p.requires_grad for p in tiny.unet.parameters())
    x = torch.rand(1, 3, 32, 64) * 2 - 1
    z = tiny.encode(x)
    torch.testing.assert_close(tiny.decode(z), x, rtol=0, atol=1e-6)


def test_cast_keeps_modules_apart_and_warns_nothing(caplog):
    """DMSModel.to(device, dtype, frozen_dtype) casts the UNet and the frozen parts separately,
    without diffusers' "should be kept in float32" warning (printed on every dtype cast)."""
    from diffusers.utils import logging as dlogging

    model = build_tiny(seed=0)
    dlogging.enable_propagation()  # diffusers' records reach caplog
    try:
        with caplog.at_level("WARNING"):
            model.to("cpu", torch.float32, torch.float16)
    finally:
        dlogging.disable_propagation()
    assert not [r for r in caplog.records if "kept in float32" in r.getMessage()]
    assert next(model.unet.parameters()).dtype == torch.float32
    assert next(model.text_encoder.parameters()).dtype == torch.float16
    assert all(p.dtype == torch.float16 for p in model.vae.parameters())


def test_save_load_roundtrip_is_bit_identical(tiny, tmp_path):
    folder = tiny.save(tmp_path / "m", info={"note": "test"})
    back = load(folder)
    a, b = tiny.unet.state_dict(), back.unet.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    te_a, te_b = tiny.text_encoder.state_dict(), back.text_encoder.state_dict()
    assert all(torch.equal(te_a[k], te_b[k]) for k in te_a)
    assert back.prediction_type == tiny.prediction_type
    assert json.loads((folder / DMS_FILE).read_text())["note"] == "test"
    g = torch.Generator().manual_seed(0)
    z = torch.randn(2, 96, 8, 16, generator=g)
    t = torch.tensor([10, 900])
    with torch.no_grad():
        out_a = tiny.unet(z, t, encoder_hidden_states=tiny.prompt_embeds(["to right"] * 2)).sample
        out_b = back.unet(z, t, encoder_hidden_states=back.prompt_embeds(["to right"] * 2)).sample
    assert torch.equal(out_a, out_b)


def test_fp16_save_loads_back_as_fp32(tiny, tmp_path):
    back = load(tiny.save(tmp_path / "h", fp16=True))
    assert back.dtype == torch.float32
    w, w16 = tiny.unet.conv_in.weight, back.unet.conv_in.weight
    torch.testing.assert_close(w16, w.half().float(), rtol=0, atol=0)


def test_prediction_type_is_overridable(tiny, tmp_path):
    back = load_sd(tiny.save(tmp_path / "m"), prediction_type="epsilon")
    assert back.prediction_type == "epsilon"


# --------------------------------------------------------------------------------------------
# SD-family folders


def write_fake_sd(folder, prediction_type="v_prediction"):
    """A tiny SD-layout folder: 4-channel UNet, AutoencoderKL, CLIP text encoder, tokenizer."""
    from transformers import CLIPTextConfig, CLIPTextModel

    small_unet(4, cross_dim=32).save_pretrained(folder / "unet")
    torch.manual_seed(0)
    AutoencoderKL(block_out_channels=(32, 32), down_block_types=("DownEncoderBlock2D",) * 2,
                  up_block_types=("UpDecoderBlock2D",) * 2, latent_channels=4,
                  norm_num_groups=32).save_pretrained(folder / "vae")
    CLIPTextModel(CLIPTextConfig(vocab_size=514, hidden_size=32, intermediate_size=64,
                                 num_hidden_layers=1, num_attention_heads=2, bos_token_id=512,
                                 eos_token_id=513, pad_token_id=513)).save_pretrained(
        folder / "text_encoder")
    byte_level_clip_tokenizer(folder / "tokenizer")
    (folder / "scheduler").mkdir()
    (folder / "scheduler" / "scheduler_config.json").write_text(json.dumps(
        {"_class_name": "PNDMScheduler", "num_train_timesteps": 1000,
         "beta_schedule": "scaled_linear", "beta_start": 0.00085, "beta_end": 0.012,
         "prediction_type": prediction_type, "steps_offset": 1}))
    return folder


def test_load_sd_folder_widens_and_reads_prediction_type(tmp_path):
    sd = write_fake_sd(tmp_path / "sd")
    model = load_sd(sd)
    assert model.unet.config.in_channels == 8
    assert model.prediction_type == "v_prediction"
    assert model.latent_multiple == 2 * 2  # 2x VAE x one UNet downsample
    assert model.info["base_model"] == str(sd.resolve())
    # a DMS checkpoint that omits the frozen parts takes them from its base model
    ck = model.save(tmp_path / "ck", components=("unet", "tokenizer", "scheduler"))
    back = load(ck)
    assert back.unet.config.in_channels == 8
    assert torch.equal(back.unet.conv_in.weight, model.unet.conv_in.weight)


def test_missing_component_is_named(tmp_path):
    sd = write_fake_sd(tmp_path / "sd")
    shutil.rmtree(sd / "text_encoder")
    with pytest.raises(ModelLoadError, match="text_encoder"):
        inspect_model_folder(sd)
    with pytest.raises(ModelLoadError, match="text_encoder"):
        load_sd(sd)
    with pytest.raises(ModelLoadError, match="no such model folder"):
        load_sd(tmp_path / "nowhere")


def test_dms_checkpoint_with_a_4_channel_unet_is_refused(tiny, tmp_path):
    folder = tiny.save(tmp_path / "m")
    cfg = json.loads((folder / "unet" / "config.json").read_text())
    cfg["in_channels"] = 48
    (folder / "unet" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelLoadError, match="expected 96"):
        load(folder)


def test_dms_model_refuses_a_narrow_unet(tiny):
    with pytest.raises(ModelLoadError, match="input channels"):
        DMSModel(small_unet(4, 64), tiny.vae, tiny.text_encoder, tiny.tokenizer,
                 tiny.scheduler_config)


@pytest.mark.slow
def test_sd2_unet_architecture_forward_with_8_input_channels():
    """The real SD2 UNet layout (random weights) widened to 8 channels, one CPU forward."""
    unet = UNet2DConditionModel(
        sample_size=96, in_channels=4, out_channels=4,
        down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
        up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
        block_out_channels=(320, 640, 1280, 1280), layers_per_block=2,
        attention_head_dim=(5, 10, 20, 20), cross_attention_dim=1024,
        use_linear_projection=True,
    )
    widen_conv_in(unet)
    assert unet.config.in_channels == 8
    x = torch.randn(1, 8, 16, 16)
    emb = torch.randn(1, 77, 1024)
    with torch.no_grad():
        out = unet(x, torch.tensor([500]), encoder_hidden_states=emb).sample
    assert out.shape == (1, 4, 16, 16) and torch.isfinite(out).all()
