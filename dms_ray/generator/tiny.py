"""The tiny DMS preset: an SD-architecture generator built fully offline, trainable on 2 CPU cores.

- Autoencoder: exact pixel-unshuffle x4 (:class:`~dms_ray.generator.tiny_vae.PixelUnshuffleVAE`,
  48 latent channels at H/4 x W/4) behind the interface the code uses for ``AutoencoderKL``. A
  learned 8x VAE trained from scratch reached only 19 dB in minutes, so the tiny preset spends no
  capacity on it.
- UNet: a small ``UNet2DConditionModel`` (widths (64, 128, 128), one layer per block, attention
  only at the lowest resolution) with the condition concatenated on the input. The prompt also
  enters through diffusers' ``addition_embed_type="text"`` (pooled text tokens added to the time
  embedding), so every ResNet block sees the direction, not only the lowest-resolution attention.
- Text: a small random ``CLIPTextModel`` (frozen, as SD's) and a byte-level CLIP BPE tokenizer
  (514 entries: the 256 byte symbols, their ``</w>`` forms, two specials; no merges).
- Scheduler: DDPM, 1000 steps, linear betas, ``sample`` (x0) prediction with ``clip_sample``.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import torch

from dms_ray.generator.model import DMSModel
from dms_ray.generator.tiny_vae import PixelUnshuffleVAE


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2/CLIP's reversible byte -> printable unicode map (256 symbols)."""
    keep = (list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1))
            + list(range(ord("®"), ord("ÿ") + 1)))
    chars = list(keep)
    extra = 0
    for b in range(256):
        if b not in keep:
            keep.append(b)
            chars.append(256 + extra)
            extra += 1
    return dict(zip(keep, (chr(c) for c in chars), strict=True))


def byte_level_clip_tokenizer(folder: str | Path | None = None, max_length: int = 16,
                              words: tuple[str, ...] = ()) -> Any:
    """A CLIP tokenizer over bytes only (514 entries, empty merges), saved in ``folder``.

    ``words``: lower-case words that become one token each, as in CLIP's own vocabulary (BPE
    merges of their letters, the new entries after the 514): ``("to", "left", "right")`` makes
    "to right" BOS, ``to</w>``, ``right</w>``, EOS as with Stable Diffusion's tokenizer."""
    from transformers import CLIPTokenizer

    symbols = list(_bytes_to_unicode().values())
    vocab = {s: i for i, s in enumerate(symbols)}
    vocab.update({s + "</w>": i + 256 for i, s in enumerate(symbols)})
    vocab["<|startoftext|>"] = 512
    vocab["<|endoftext|>"] = 513
    merges: list[str] = []
    for word in words:
        parts = [*word[:-1], word[-1] + "</w>"]
        while len(parts) > 1:  # merge left to right: "r i", "ri g", "rig h", "righ t</w>"
            merges.append(f"{parts[0]} {parts[1]}")
            parts = [parts[0] + parts[1], *parts[2:]]
            vocab.setdefault(parts[0], len(vocab))
    with tempfile.TemporaryDirectory() as tmp:
        vocab_path = Path(tmp) / "vocab.json"
        merges_path = Path(tmp) / "merges.txt"
        vocab_path.write_text(json.dumps(vocab))
        merges_path.write_text("#version: 0.2\n" + "".join(m + "\n" for m in dict.fromkeys(merges)))
        # transformers 5: CLIPTokenizer is the fast class; vocab_file=/merges_file= keywords are
        # silently ignored, so the paths go positionally.
        tok = CLIPTokenizer(str(vocab_path), str(merges_path), model_max_length=max_length,
                            pad_token="<|endoftext|>")
        if folder is not None:
            tok.save_pretrained(str(folder))
            tok = CLIPTokenizer.from_pretrained(str(folder))
        else:
            out = Path(tmp) / "saved"
            tok.save_pretrained(str(out))
            tok = CLIPTokenizer.from_pretrained(str(out))
    return tok


def tiny_scheduler_config() -> dict[str, Any]:
    return {
        "_class_name": "DDPMScheduler",
        "num_train_timesteps": 1000,
        "beta_schedule": "linear",
        "beta_start": 0.0001,
        "beta_end": 0.02,
        "prediction_type": "sample",
        "clip_sample": True,
        "clip_sample_range": 1.0,
        "timestep_spacing": "leading",
        "steps_offset": 0,
    }


def build_tiny(
    seed: int = 0,
    block_out_channels: tuple[int, ...] = (64, 128, 128),
    layers_per_block: int = 1,
    text_dim: int = 64,
    text_layers: int = 2,
    factor: int = 4,
    prompt_in_time_embedding: bool = True,
    prediction_type: str = "sample",
) -> DMSModel:
    """The tiny DMS generator (random init from ``seed``), built without any download."""
    from diffusers import UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    gen_state = torch.random.get_rng_state()
    torch.manual_seed(seed)  # module initialisers draw from the global RNG; restored below
    try:
        vae = PixelUnshuffleVAE(factor=factor)
        c = vae.config.latent_channels  # 48 for factor 4
        n = len(block_out_channels)
        down = ["DownBlock2D"] * (n - 1) + ["CrossAttnDownBlock2D"]
        up = ["CrossAttnUpBlock2D"] + ["UpBlock2D"] * (n - 1)
        extra: dict[str, Any] = {}
        if prompt_in_time_embedding:
            extra = {"addition_embed_type": "text", "addition_embed_type_num_heads": 4}
        unet = UNet2DConditionModel(
            sample_size=32,
            in_channels=2 * c,
            out_channels=c,
            down_block_types=tuple(down),
            up_block_types=tuple(up),
            block_out_channels=tuple(block_out_channels),
            layers_per_block=layers_per_block,
            cross_attention_dim=text_dim,
            attention_head_dim=8,
            norm_num_groups=32,
            **extra,
        )
        text_encoder = CLIPTextModel(CLIPTextConfig(
            vocab_size=514, hidden_size=text_dim, intermediate_size=2 * text_dim,
            num_hidden_layers=text_layers, num_attention_heads=4, max_position_embeddings=77,
            bos_token_id=512, eos_token_id=513, pad_token_id=513, projection_dim=text_dim,
        ))
    finally:
        torch.random.set_rng_state(gen_state)
    tokenizer = byte_level_clip_tokenizer()
    sched = tiny_scheduler_config()
    sched["prediction_type"] = prediction_type
    # the tiny preset keeps the conventions the bundled model was trained with (padded prompts)
    info = {"preset": "tiny", "seed": seed, "conventions": "dms-ray"}
    return DMSModel(unet, vae, text_encoder, tokenizer, sched, prediction_type, info)
