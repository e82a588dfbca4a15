"""Checkpoints of the generator job: write, restore, list, export.

A checkpoint folder is a loadable DMS model folder (``unet/`` with the EMA weights, ``dms.json``,
the components the loader needs) plus ``trainer_state.json`` (``global_step``, MLflow run id, the
config) and ``train_state.pt`` (raw UNet weights, optimiser, EMA, grad scaler: tensors and plain
values only, read back with ``torch.load(weights_only=True)``, so a crafted file cannot run code).
The local backend keeps them in ``OUTPUT/local/NAME/checkpoint_NNNNNNNN``, Ray Train in
``OUTPUT/ray/NAME/``; both are written in a staging folder beside them first
(:mod:`dms_ray.train.staging`), and :func:`sweep_leftovers` removes what a killed run left there.

:func:`init_unet` reads ``train.init_from`` (UNet weights only, :mod:`dms_ray.train.init_from`): a
DMS model or checkpoint folder (its ``unet/``: the weights it generates with, EMA included), a
run's output folder (its newest checkpoint) or a weights file (a ``train_state.pt``: its raw
UNet weights; or a UNet state dict ``.safetensors`` / ``.pt``).
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import torch

from dms_ray.config import to_dict
from dms_ray.generator.config import NEW_TINY, GeneratorJobConfig
from dms_ray.generator.model import COMPONENTS, DMSModel, load_sd
from dms_ray.generator.training import TrainState
from dms_ray.train.checkpoints import (
    checkpoint_folders,
    load_state_file,
    newest,
    output_root,
    ray_root,
)
from dms_ray.train.context import LocalCheckpoints
from dms_ray.train.init_from import InitFromError, json_step, load_into, newest_checkpoint, read_weights
from dms_ray.train.staging import sweep_staging

log = logging.getLogger(__name__)

TRAINER_STATE = "trainer_state.json"
TRAIN_STATE = "train_state.pt"
UNET_WEIGHTS = "unet/diffusion_pytorch_model.safetensors"
RUN_PATTERNS = ("local/*/checkpoint_*", "ray/*/checkpoint_*")
# UNet config entries that must agree between an init_from folder and model.pretrained
ARCH_KEYS = ("block_out_channels", "layers_per_block", "cross_attention_dim",
             "attention_head_dim", "down_block_types", "up_block_types", "out_channels")


def save_frozen_parts(cfg: GeneratorJobConfig) -> bool:
    mode = cfg.checkpoint.save_frozen
    return mode == "yes" or (mode == "auto" and cfg.model.pretrained in (NEW_TINY, "tiny"))


def write_checkpoint(folder: Path, model: DMSModel, infer_unet: torch.nn.Module,
                     state: TrainState, cfg: GeneratorJobConfig,
                     trainer_state: dict[str, Any]) -> Path:
    """A DMS model folder (``unet/`` = ``infer_unet``, the EMA weights) + resumable state."""
    comps = COMPONENTS if save_frozen_parts(cfg) else ("unet", "tokenizer", "scheduler")
    live = model.unet
    model.unet = infer_unet
    try:
        model.save(folder, components=comps,
                   info={"global_step": state.global_step, "run_name": cfg.name,
                         "effective_batch": cfg.global_batch})
    finally:
        model.unet = live
    torch.save({"unet": {k: v.detach().cpu() for k, v in live.state_dict().items()},
                **state.state_dict()}, folder / TRAIN_STATE)
    record = {**trainer_state, "global_step": state.global_step,
              "config": to_dict(cfg), "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S")}
    (folder / TRAINER_STATE).write_text(json.dumps(record, indent=2, default=str))
    return folder


def restore_checkpoint(folder: Path, unet: torch.nn.Module, state: TrainState
                       ) -> dict[str, Any]:
    """Load raw UNet weights and optimiser/EMA/scaler state; returns ``trainer_state.json``.

    The state is unpickled with ``weights_only=True`` (tensors, containers, numbers, strings):
    anything else is refused with :class:`UnsafeCheckpointError` naming the file."""
    blob = load_state_file(Path(folder) / TRAIN_STATE)
    unet.load_state_dict(blob.pop("unet"))
    state.load_state_dict(blob)
    return json.loads((folder / TRAINER_STATE).read_text())


def read_global_step(folder: str | Path) -> int:
    return int(json.loads((Path(folder) / TRAINER_STATE).read_text())["global_step"])


def local_store(cfg: GeneratorJobConfig) -> LocalCheckpoints:
    """The local backend's store: ``OUTPUT/local/NAME/checkpoint_NNNNNNNN``, the last
    ``checkpoint.keep``."""
    return LocalCheckpoints(checkpoint_roots(cfg)[0], cfg.checkpoint.keep, TRAINER_STATE,
                            read_global_step)


def checkpoint_roots(cfg: GeneratorJobConfig) -> tuple[Path, Path]:
    """Where the local backend and Ray Train keep this run's checkpoints (and stage them)."""
    return output_root(cfg.output) / "local" / cfg.name, ray_root(cfg.output, cfg.name)


def sweep_leftovers(cfg: GeneratorJobConfig) -> list[Path]:
    """Remove the half-written checkpoint folders a killed run of ``cfg`` left (logged)."""
    return sweep_staging(*checkpoint_roots(cfg))


def ray_checkpoints(cfg: GeneratorJobConfig) -> list[Path]:
    """Checkpoint folders Ray Train stored for this run (``OUTPUT/ray/NAME/checkpoint_*``)."""
    return checkpoint_folders(checkpoint_roots(cfg)[1], TRAINER_STATE)


def latest_of(folders: list[Path]) -> Path | None:
    """The checkpoint with the highest ``global_step`` (None if there is none)."""
    return newest(folders, read_global_step)


def export_model(checkpoint: str | Path, dest: str | Path, fp16: bool = True,
                 card: str | None = None, info: dict[str, Any] | None = None) -> Path:
    """Copy a checkpoint's inference model (EMA UNet + components) to ``dest`` (no train state).

    ``info`` adds provenance to ``dms.json`` (e.g. the recommended sampler settings)."""
    model = load_sd(checkpoint)
    dest = Path(dest)
    old_card = dest / "MODEL_CARD.md"
    if card is None and old_card.is_file():
        card = old_card.read_text()  # keep the card of a previous export
    if dest.exists():
        shutil.rmtree(dest)
    model.save(dest, fp16=fp16,
               info={"exported_from": str(Path(checkpoint).resolve()), **(info or {})})
    if card:
        (dest / "MODEL_CARD.md").write_text(card)
    for f in dest.rglob("*"):
        if f.is_file():
            f.chmod(0o644)  # package data: readable by everyone
    return dest


# --------------------------------------------------------------------------------------------
# train.init_from: UNet weights only
# --------------------------------------------------------------------------------------------


def init_source(path: str | Path) -> tuple[Path, int | None]:
    """The weights file ``train.init_from`` names and the step it was written at (if known)."""
    p = Path(path).expanduser().resolve()
    if p.is_file():
        step = read_global_step(p.parent) if (p.parent / TRAINER_STATE).is_file() else None
        return p, step
    if not p.is_dir():
        raise InitFromError(f"train.init_from {str(path)!r}: no such file or folder")
    if not (p / UNET_WEIGHTS).is_file():
        found = newest_checkpoint(p, RUN_PATTERNS, TRAINER_STATE,
                                  lambda c: json_step(c / TRAINER_STATE))
        if found is None:
            hint = (" (a Stable Diffusion folder: give it as model.pretrained)"
                    if (p / "unet").is_dir() else "")
            raise InitFromError(
                f"train.init_from {str(path)!r}: neither a DMS model / checkpoint folder "
                f"({UNET_WEIGHTS}) nor a run's output folder ({', '.join(RUN_PATTERNS)}){hint}")
        p = found
    if not (p / "dms.json").is_file():
        raise InitFromError(f"train.init_from {str(p)!r}: no dms.json, not a DMS model folder "
                            f"(a Stable Diffusion folder: give it as model.pretrained)")
    info = json.loads((p / "dms.json").read_text())
    step = read_global_step(p) if (p / TRAINER_STATE).is_file() else info.get("global_step")
    return p / UNET_WEIGHTS, step


def check_init_arch(file: Path, pretrained: str) -> None:
    """Compare the UNet config beside ``file`` (a model folder's ``unet/config.json``) with
    ``model.pretrained``'s (cheap: no weights are read). Unknown on either side: no check."""
    mine, theirs = file.parent / "config.json", Path(pretrained).expanduser() / "unet/config.json"
    if file.parent.name != "unet" or not mine.is_file() or not theirs.is_file():
        return
    a, b = json.loads(mine.read_text()), json.loads(theirs.read_text())
    for key in ARCH_KEYS:
        if key in a and key in b and a[key] != b[key]:
            raise InitFromError(f"train.init_from {str(file)!r} does not fit model.pretrained="
                                f"{pretrained}: UNet {key} {a[key]} vs {b[key]}")


def init_unet(unet: torch.nn.Module, cfg: GeneratorJobConfig) -> dict[str, Any]:
    """Load ``cfg.train.init_from``'s UNet weights into ``unet`` (strict keys and shapes; the
    VAE, text encoder and scheduler stay those of ``model.pretrained``). Returns what the run's
    params record (``init_from.file``, ``init_from.step``)."""
    file, step = init_source(cfg.train.init_from)
    load_into(unet, read_weights(file, key="unet"), file,
              f"the UNet of model.pretrained={cfg.model.pretrained}")
    return {"init_from.file": str(file), "init_from.step": "n/a" if step is None else step}
