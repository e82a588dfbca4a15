"""Known answers for each inference convention (dms_ray/generator/conventions.py), from the
facts of the authors' published inference (Magicboomliu/DMS, commit 3aa40e8): unpadded prompt
tokens, zero padding at the bottom / right to the dataset's fixed size, pad before rescaling,
floor to uint8; and which models get which set."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dms_ray.generate.plan import GenerateConfig, conventions_key, params_key, run_conventions
from dms_ray.generator import conventions as conv
from dms_ray.generator.sampler import authors_source, authors_uint8
from dms_ray.generator.tiny import build_tiny, byte_level_clip_tokenizer
from dms_ray.views import STANDARD

AUTHORS, DMS_RAY = conv.PRESETS["authors"], conv.PRESETS["dms-ray"]
BOS, EOS = 512, 513


@pytest.fixture(scope="module")
def clip_like():
    """A CLIP BPE tokenizer where "to", "left", "right" are single tokens, as in SD2's."""
    return byte_level_clip_tokenizer(max_length=77, words=("to", "left", "right"))


# -- prompt tokens --------------------------------------------------------------------------


def test_to_right_is_four_tokens_with_bos_and_eos_unpadded(clip_like):
    ids = conv.prompt_ids(clip_like, "to right", AUTHORS)
    assert len(ids) == 4 and ids[0] == BOS and ids[-1] == EOS
    assert clip_like.convert_ids_to_tokens(ids[1:3]) == ["to</w>", "right</w>"]
    assert len(conv.prompt_ids(clip_like, "to left", AUTHORS)) == 4
    padded = conv.prompt_ids(clip_like, "to right", DMS_RAY)  # dms-ray: 77 with the pad token
    assert len(padded) == 77 and padded[:4] == ids and set(padded[4:]) == {EOS}


def test_unpadded_prompts_of_other_lengths_are_masked_to_act_alone():
    """The byte-level tokenizer gives "to left" 8 tokens and "to right" 9: one UNet call with
    the shorter row masked equals each prompt's own call."""
    model = build_tiny(seed=0, block_out_channels=(32, 32), text_dim=32, text_layers=1,
                       prompt_in_time_embedding=False)
    model.conventions = "authors"
    emb, mask = model.prompt_condition(["to left", "to right"])
    assert mask is not None and mask.sum(1).tolist() == [8.0, 9.0]
    x = torch.randn(2, 2 * model.latent_channels, 8, 16, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([10, 500])
    with torch.no_grad():
        both = model.unet(x, t, encoder_hidden_states=emb, encoder_attention_mask=mask).sample
        for i, p in enumerate(["to left", "to right"]):
            alone = model.unet(x[i:i + 1], t[i:i + 1],
                               encoder_hidden_states=model.prompt_embeds([p])).sample
            torch.testing.assert_close(both[i:i + 1], alone, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="prompt_condition"):
        model.prompt_embeds(["to left", "to right"])


# -- padding --------------------------------------------------------------------------------


@pytest.mark.parametrize("hw, pad_to, want", [
    ((375, 1242), (384, 1248), (384, 1248)),  # KITTI
    ((540, 960), (576, 960), (576, 960)),  # SceneFlow
    ((436, 1024), (440, 1024), (440, 1024)),  # Sintel
    ((375, 1242), None, (384, 1280)),  # any other: the next multiple of 64
    ((64, 128), None, (64, 128)),
])
def test_padded_sizes(hw, pad_to, want):
    assert conv.padded_size(hw, pad_to, 64, 8) == want


def test_pad_to_must_hold_the_frame_and_fit_the_vae():
    with pytest.raises(ValueError, match="larger than pad_to"):
        conv.padded_size((376, 1242), (375, 1248), 64, 8)
    with pytest.raises(ValueError, match="VAE factor"):
        conv.padded_size((375, 1242), (380, 1248), 64, 8)
    with pytest.raises(ValueError, match="pad_to"):
        GenerateConfig(pad_to=(384,))


def test_a_kitti_frame_pads_to_384x1248_with_zeros_at_the_bottom_and_right():
    rng = np.random.default_rng(0)
    src = rng.integers(1, 256, (375, 1242, 3), dtype=np.uint8)  # no zero pixel of its own
    x, restore = authors_source(src, 1.0, (384, 1248), 8)
    assert x.shape == (384, 1248, 3) and x.dtype == np.float32
    assert restore.crop_hw == (384, 1248) and restore.back_hw is None
    np.testing.assert_array_equal(x[375:], -1.0)  # zero pixels, in [-1, 1]
    np.testing.assert_array_equal(x[:, 1242:], -1.0)
    want = ((src / 255.0).astype(np.float32) - 0.5) * 2.0  # /255, then (x - 0.5) x 2
    np.testing.assert_array_equal(x[:375, :1242], want)


# -- rescale X: pad first, bilinear on floats; back with cv2 linear to the pad size, crop ------


def test_rescale_pads_first_then_resizes_the_float_image():
    rng = np.random.default_rng(1)
    src = rng.integers(0, 256, (375, 1242, 3), dtype=np.uint8)
    x, restore = authors_source(src, 2.0, (384, 1248), 8)
    assert x.shape == (768, 2496, 3)  # 2 x the padded size, not the next multiple of 2 x 375
    assert restore.crop_hw == (768, 2496) and restore.back_hw == (384, 1248)
    padded, _ = authors_source(src, 1.0, (384, 1248), 8)
    want = F.interpolate(torch.from_numpy(padded).permute(2, 0, 1)[None], scale_factor=2.0,
                         mode="bilinear", align_corners=False)[0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(x, want, atol=1e-6)
    np.testing.assert_array_equal(x[752:], -1.0)  # 2 x 9 zero rows, less the blended one
    assert not np.all(x[749] == -1.0)


def test_the_way_back_resizes_to_the_pad_size_then_crops_then_floors():
    rng = np.random.default_rng(2)
    img = rng.uniform(-1.1, 1.1, (768, 2496, 3)).astype(np.float32)  # as decoded: unclamped
    restore = authors_source(np.zeros((375, 1242, 3), np.uint8), 2.0, (384, 1248), 8)[1]
    got = authors_uint8(img, restore, (375, 1242))
    unit = ((np.clip(img, -1, 1) + 1) / 2).astype(np.float32)
    want = (np.clip(cv2.resize(unit, (1248, 384), interpolation=cv2.INTER_LINEAR)[:375, :1242],
                    0, 1) * 255).astype(np.uint8)
    assert got.shape == (375, 1242, 3)
    np.testing.assert_array_equal(got, want)


def test_floor_not_round():
    unit = np.array([[100.7 / 255, 0.0, 1.0, 254.5 / 255, 1.2, -0.2]], np.float32)
    assert conv.floor_uint8(unit).tolist() == [[100, 0, 255, 254, 255, 0]]
    assert conv.round_uint8(unit).tolist() == [[101, 0, 255, 255, 255, 0]]
    img = np.full((4, 8, 3), 2 * 100.7 / 255 - 1, np.float32)  # [-1, 1] -> 100.7 DN
    restore = authors_source(np.zeros((4, 8, 3), np.uint8), 1.0, (8, 8), 8)[1]
    assert np.all(authors_uint8(np.pad(img, ((0, 4), (0, 0), (0, 0))), restore, (4, 8)) == 100)


# -- which model gets which -----------------------------------------------------------------


def test_a_model_recording_its_conventions_keeps_them_else_the_authors():
    assert conv.recorded(None) is None and conv.recorded({}) is None
    assert conv.resolve("auto", None) is AUTHORS  # SD2 + a released UNet: no dms.json
    old = {"format": "dms-ray-generator", "version": 1}  # written before they were recorded
    assert conv.recorded(old) == "dms-ray"
    assert conv.recorded({**old, "version": 2, "conventions": "authors"}) == "authors"
    assert conv.resolve("auto", "dms-ray") is DMS_RAY
    assert conv.resolve("authors", "dms-ray") is AUTHORS  # asked for: wins
    with pytest.raises(ValueError, match="conventions"):
        conv.resolve("paper", None)
    with pytest.raises(ValueError, match="unknown conventions"):
        conv.recorded({"conventions": "paper"})


def test_the_bundled_tiny_model_keeps_the_dms_ray_conventions_it_was_trained_with():
    assert run_conventions(GenerateConfig()).name == "dms-ray"
    assert run_conventions(GenerateConfig(conventions="authors")).name == "authors"


def test_saved_models_record_their_conventions(tmp_path):
    tiny = build_tiny(seed=0, block_out_channels=(32, 32), text_dim=32, text_layers=1)
    assert tiny.conventions.name == "dms-ray"  # the tiny preset's
    tiny.save(tmp_path / "a")
    record = json.loads((tmp_path / "a" / "dms.json").read_text())
    assert record["conventions"] == "dms-ray" and record["version"] == 2
    tiny.conventions = "authors"
    tiny.save(tmp_path / "b")
    assert run_conventions(GenerateConfig(model=str(tmp_path / "b"))).name == "authors"


def test_the_conventions_are_part_of_the_recipe():
    ll = STANDARD["ll"]
    old = params_key("g", ll, 32, "ddpm", 0)
    assert params_key("g", ll, 32, "ddpm", 0, "", conventions_key(DMS_RAY, ())) == old
    a = params_key("g", ll, 32, "ddpm", 0, "", conventions_key(AUTHORS, (384, 1248)))
    b = params_key("g", ll, 32, "ddpm", 0, "", conventions_key(AUTHORS, ()))
    assert len({old, a, b}) == 3


def test_training_tokenises_the_prompts_as_sampling_does():
    """dms_loss conditions the UNet on the same states the sampler uses: unpadded tokens under
    the authors' conventions (here of different lengths, so masked), padded under dms-ray's."""
    from dms_ray.generator.training import dms_loss

    model = build_tiny(seed=0, block_out_channels=(32, 32), text_dim=32, text_layers=1,
                       prompt_in_time_embedding=False)
    seen = {}

    class Spy(torch.nn.Module):
        def __init__(self, unet):
            super().__init__()
            self.unet = unet

        def forward(self, x, t, **cond):
            seen.update(cond)
            return self.unet(x, t, **cond)

    images = {"left": torch.zeros(1, 3, 32, 64), "right": torch.zeros(1, 3, 32, 64)}
    for name, lengths in (("authors", [9, 8]), ("dms-ray", [16, 16])):
        model.conventions = name
        dms_loss(model, Spy(model.unet), model.make_scheduler("ddpm"), images,
                 generator=torch.Generator().manual_seed(0))
        emb, mask = model.prompt_condition(["to right", "to left"])
        torch.testing.assert_close(seen["encoder_hidden_states"], emb)
        ids = [model.prompt_ids(p) for p in ("to right", "to left")]
        assert [len(i) for i in ids] == lengths
        with torch.no_grad():
            alone = model.text_encoder(torch.tensor([ids[0]]))[0][0]
        torch.testing.assert_close(emb[0, : lengths[0]], alone)
        assert (mask is None) == (name == "dms-ray")
