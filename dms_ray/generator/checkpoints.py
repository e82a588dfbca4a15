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

An output on an object store (``s3://…``, :mod:`dms_ray.data.storage`) keeps the checkpoints
there as whole objects: they are written in a local staging folder
(:func:`dms_ray.train.staging.staging_root`) and uploaded file by file, the local backend's
under their step's name with ``trainer_state.json`` (the marker) last
(``dms_ray.train.context.LocalCheckpoints``), Ray Train's by its own upload; they are read back
from the URI (resume, ``train.init_from``), and :func:`export_model` fetches one into a
temporary folder first (diffusers opens files by path).
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from dms_ray.config import to_dict
from dms_ray.data import storage
from dms_ray.data.storage import Location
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


def restore_checkpoint(folder: Location, unet: torch.nn.Module, state: TrainState
                       ) -> dict[str, Any]:
    """Load raw UNet weights and optimiser/EMA/scaler state; returns ``trainer_state.json``.
    ``folder`` is local or a URI (its files read straight from the store).

    The state is unpickled with ``weights_only=True`` (tensors, containers, numbers, strings):
    anything else is refused with :class:`UnsafeCheckpointError` naming the file."""
    blob = load_state_file(storage.join(folder, TRAIN_STATE))
    unet.load_state_dict(blob.pop("unet"))
    state.load_state_dict(blob)
    return read_trainer_state(folder)


def read_trainer_state(folder: Location) -> dict[str, Any]:
    """A checkpoint folder's ``trainer_state.json`` (local or a URI)."""
    return json.loads(storage.read_bytes(storage.join(folder, TRAINER_STATE)))


def read_global_step(folder: Location) -> int:
    """The ``global_step`` a checkpoint folder (local or a URI) was written at."""
    return int(read_trainer_state(folder)["global_step"])


def local_store(cfg: GeneratorJobConfig) -> LocalCheckpoints:
    """The local backend's store: ``OUTPUT/local/NAME/checkpoint_NNNNNNNN``, the last
    ``checkpoint.keep``."""
    return LocalCheckpoints(checkpoint_roots(cfg)[0], cfg.checkpoint.keep, TRAINER_STATE,
                            read_global_step)


def checkpoint_roots(cfg: GeneratorJobConfig) -> tuple[Location, Location]:
    """Where the local backend and Ray Train keep this run's checkpoints (local folders or
    URIs, as ``output``; :func:`dms_ray.train.staging.staging_root` says where they are
    staged)."""
    return storage.join(output_root(cfg.output), "local", cfg.name), ray_root(cfg.output, cfg.name)


def sweep_leftovers(cfg: GeneratorJobConfig) -> list[Path]:
    """Remove the half-written checkpoint folders a killed run of ``cfg`` left (logged)."""
    return sweep_staging(*checkpoint_roots(cfg))


def ray_checkpoints(cfg: GeneratorJobConfig) -> list[Location]:
    """Checkpoint folders Ray Train stored for this run (``OUTPUT/ray/NAME/checkpoint_*``)."""
    return checkpoint_folders(checkpoint_roots(cfg)[1], TRAINER_STATE)


def latest_of(folders: list[Location]) -> Location | None:
    """The checkpoint with the highest ``global_step`` (None if there is none)."""
    return newest(folders, read_global_step)


def export_model(checkpoint: Location, dest: str | Path, fp16: bool = True,
                 card: str | None = None, info: dict[str, Any] | None = None) -> Path:
    """Copy a checkpoint's inference model (EMA UNet + components) to ``dest`` (no train state).

    ``info`` adds provenance to ``dms.json`` (e.g. the recommended sampler settings). A
    checkpoint on an object store is fetched into a temporary folder first (removed after)."""
    if not storage.is_uri(checkpoint):
        return _export(load_sd(checkpoint), Path(dest), fp16, card,
                       {"exported_from": str(Path(checkpoint).resolve()), **(info or {})})
    with tempfile.TemporaryDirectory(prefix="dms-export-") as tmp:
        folder = storage.get_folder(checkpoint, Path(tmp) / storage.name(checkpoint),
                                    skip=(TRAIN_STATE,))  # most of its bytes, not needed here
        return _export(load_sd(folder), Path(dest), fp16, card,
                       {"exported_from": str(storage.location(checkpoint)), **(info or {})})


def _export(model: DMSModel, dest: Path, fp16: bool, card: str | None,
            info: dict[str, Any]) -> Path:
    """``model`` written to ``dest`` as an inference model (the card of a previous export
    kept unless ``card`` is given; files readable by everyone)."""
    old_card = dest / "MODEL_CARD.md"
    if card is None and old_card.is_file():
        card = old_card.read_text()  # keep the card of a previous export
    if dest.exists():
        shutil.rmtree(dest)
    model.save(dest, fp16=fp16, info=info)
    if card:
        (dest / "MODEL_CARD.md").write_text(card)
    for f in dest.rglob("*"):
        if f.is_file():
            f.chmod(0o644)  # package data: readable by everyone
    return dest


# --------------------------------------------------------------------------------------------
# train.init_from: UNet weights only
# --------------------------------------------------------------------------------------------


def init_source(path: Location) -> tuple[Location, int | None]:
    """The weights file ``train.init_from`` names and the step it was written at (if known).
    ``path`` may be an object-store URI: it is listed and read there."""
    p = storage.absolute(path)
    if storage.is_file(p):
        beside = storage.parent(p)
        step = (read_global_step(beside) if storage.is_file(storage.join(beside, TRAINER_STATE))
                else None)
        return p, step
    if not storage.is_dir(p):
        raise InitFromError(f"train.init_from {str(path)!r}: no such file or folder")
    if not storage.is_file(storage.join(p, UNET_WEIGHTS)):
        found = newest_checkpoint(p, RUN_PATTERNS, TRAINER_STATE,
                                  lambda c: json_step(storage.join(c, TRAINER_STATE)))
        if found is None:
            hint = (" (a Stable Diffusion folder: give it as model.pretrained)"
                    if storage.is_dir(storage.join(p, "unet")) else "")
            raise InitFromError(
                f"train.init_from {str(path)!r}: neither a DMS model / checkpoint folder "
                f"({UNET_WEIGHTS}) nor a run's output folder ({', '.join(RUN_PATTERNS)}){hint}")
        p = found
    if not storage.is_file(storage.join(p, "dms.json")):
        raise InitFromError(f"train.init_from {str(p)!r}: no dms.json, not a DMS model folder "
                            f"(a Stable Diffusion folder: give it as model.pretrained)")
    info = json.loads(storage.read_bytes(storage.join(p, "dms.json")))
    step = (read_global_step(p) if storage.is_file(storage.join(p, TRAINER_STATE))
            else info.get("global_step"))
    return storage.join(p, UNET_WEIGHTS), step


def check_init_arch(file: Location, pretrained: str) -> None:
    """Compare the UNet config beside ``file`` (a model folder's ``unet/config.json``, local or
    a URI) with ``model.pretrained``'s (cheap: no weights are read). Unknown on either side: no
    check."""
    folder = storage.parent(file)
    mine, theirs = storage.join(folder, "config.json"), Path(pretrained).expanduser() / "unet/config.json"
    if storage.name(folder) != "unet" or not storage.is_file(mine) or not theirs.is_file():
        return
    a, b = json.loads(storage.read_bytes(mine)), json.loads(theirs.read_text())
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
