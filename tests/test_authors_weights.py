"""The authors' released weights as they come: a Stable Diffusion 2 folder plus a separate DMS
UNet folder (``unet/`` or ``unet/unet/``), here both with random weights at reduced widths in
SD2's published layout. Loading rules without Ray; then one ``jobs/generate.py`` command with
``conf/generate/kitti.yaml`` on a local cluster writes KITTI-size views (375x1242 in and out,
padded to 384x1248 inside) and ``summary.json`` names the conventions."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from diffusers import AutoencoderKL, UNet2DConditionModel
from test_sd_path import SCHEDULER, SD_WORDS, UNET

from dms_ray.data.shards import STEREO_SCHEMA, StereoSample, encode_sample
from dms_ray.generate.plan import GenerateConfig, generator_id, model_bytes, run_conventions
from dms_ray.generator.folders import ModelLoadError, weight_bytes
from dms_ray.generator.model import load
from dms_ray.generator.tiny import byte_level_clip_tokenizer

# a thinner 8x VAE than test_sd_path's (4 levels, widths 8-16): KITTI frames stay cheap on CPU
VAE = dict(
    in_channels=3, out_channels=3, latent_channels=4, layers_per_block=1, norm_num_groups=8,
    down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
    block_out_channels=(8, 8, 16, 16), sample_size=64, scaling_factor=0.18215,
)


@pytest.fixture(scope="module")
def released(tmp_path_factory):
    """(an SD2-layout folder with a 4-channel UNet, a download holding ``unet/unet/``)."""
    from transformers import CLIPTextConfig, CLIPTextModel

    root = tmp_path_factory.mktemp("authors")
    sd2, download = root / "stable-diffusion-2", root / "KITTI-2015-DMB"
    torch.manual_seed(0)
    UNet2DConditionModel(**UNET).save_pretrained(sd2 / "unet")
    AutoencoderKL(**VAE).save_pretrained(sd2 / "vae")
    tok = byte_level_clip_tokenizer(sd2 / "tokenizer", max_length=77, words=SD_WORDS)
    CLIPTextModel(CLIPTextConfig(
        vocab_size=len(tok), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
        num_attention_heads=2, max_position_embeddings=77, bos_token_id=512, eos_token_id=513,
        pad_token_id=513)).save_pretrained(sd2 / "text_encoder")
    (sd2 / "scheduler").mkdir()
    (sd2 / "scheduler" / "scheduler_config.json").write_text(json.dumps(SCHEDULER))
    torch.manual_seed(1)
    UNet2DConditionModel(**{**UNET, "in_channels": 8}).save_pretrained(download / "unet" / "unet")
    return sd2, download


def test_an_sd2_folder_plus_a_released_unet_loads_with_the_authors_conventions(released):
    sd2, download = released
    for where in (download, download / "unet", download / "unet" / "unet"):
        model = load(sd2, unet=where)
        assert model.unet.config.in_channels == 8 and model.prediction_type == "v_prediction"
        assert model.conventions.name == "authors"
    assert model.prompt_ids("to right")[0] == 512 and len(model.prompt_ids("to right")) == 4
    unet8 = UNet2DConditionModel.from_pretrained(download / "unet" / "unet")
    assert torch.equal(model.unet.conv_in.weight, unet8.conv_in.weight)  # released, not widened


def test_a_plain_sd2_folder_is_refused_unless_widening_is_asked_for(released):
    sd2, _ = released
    with pytest.raises(ModelLoadError, match="--unet"):
        load(sd2)
    assert load(sd2, widen=True).unet.config.in_channels == 8
    with pytest.raises(ModelLoadError, match="input channels"):
        load(sd2, unet=sd2 / "unet")  # a 4-channel UNet is no DMS UNet
    with pytest.raises(ModelLoadError, match="no UNet config.json"):
        load(sd2, unet=sd2 / "scheduler")


def test_base_model_is_relative_to_dms_json_and_linked_components_count(released, tmp_path):
    sd2, download = released
    shutil.copytree(sd2, tmp_path / "sd2")
    ck = tmp_path / "ck"
    (ck / "unet").mkdir(parents=True)
    for f in (download / "unet" / "unet").iterdir():
        (ck / "unet" / f.name).symlink_to(f)  # a linked UNet
    (ck / "dms.json").write_text(json.dumps({"format": "dms-ray-generator", "version": 2,
                                             "base_model": "../sd2", "conventions": "authors"}))
    model = load(ck)
    assert model.info["base_model"] == str((tmp_path / "sd2").resolve())
    assert model.conventions.name == "authors"
    unet_b = sum(f.stat().st_size for f in (download / "unet" / "unet").glob("*.safetensors"))
    base_b = sum(f.stat().st_size for f in (tmp_path / "sd2").rglob("*.safetensors")
                 if f.parent.name != "unet")
    assert weight_bytes(ck) == unet_b + base_b  # the linked unet/ and the base's vae / text
    assert model_bytes(str(ck)) == 2.0 * (unet_b + base_b)
    assert model_bytes(str(sd2), str(download)) == model_bytes(str(ck))
    assert generator_id(str(sd2), str(download)).startswith("KITTI-2015-DMB-")
    assert run_conventions(GenerateConfig(model=str(sd2), unet=str(download))).name == "authors"


def _kitti_shards(folder, n=1):
    folder.mkdir()
    rng = np.random.default_rng(0)
    rows = []
    for i in range(n):
        low = rng.integers(0, 256, (24, 78, 3), dtype=np.uint8)
        left = np.kron(low, np.ones((16, 16, 1), np.uint8))[:375, :1242]
        right = np.roll(left, -8, axis=1)
        rows.append(encode_sample(StereoSample(f"kitti_{i:06d}", left, right)))
    rows = [{k: r[k] for k in STEREO_SCHEMA.names} for r in rows]
    pq.write_table(pa.Table.from_pylist(rows, schema=STEREO_SCHEMA), folder / "part-0.parquet")
    return folder


@pytest.mark.ray
def test_one_generate_command_writes_kitti_size_views_from_the_released_layout(
        ray_cluster, released, tmp_path):
    from dms_ray.data.codec import decode_png
    from dms_ray.data.shards import read_table
    from jobs.generate import main

    sd2, download = released
    shards, out = _kitti_shards(tmp_path / "shards"), tmp_path / "views"
    argv = ["--config", "conf/generate/kitti.yaml", "--input", str(shards), "--output", str(out),
            "--model", str(sd2), "--unet", str(download), "--views", "ll", "--steps", "1",
            "pictures=0", "tracking.enabled=no"]
    assert main(argv) == 0
    rows = read_table(out / "views").to_pylist()
    assert [(r["sample_id"], r["view"]) for r in rows] == [("kitti_000000", "ll")]
    image = decode_png(rows[0]["image"])
    assert image.shape == (375, 1242, 3) and (rows[0]["height"], rows[0]["width"]) == (375, 1242)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == 1 and summary["conventions"]["name"] == "authors"
    assert summary["conventions"]["pad_to"] == [384, 1248]
    assert summary["conventions"]["prompt_padding"] == "none"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["conventions"] == summary["conventions"]
    # the same views with the other conventions are another recipe: refused in this folder
    assert main([*argv, "--conventions", "dms-ray"]) == 2
