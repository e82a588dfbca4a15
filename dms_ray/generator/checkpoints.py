"""Checkpoints of the generator job: write, restore, list, export.

A checkpoint folder is a loadable DMS model folder (``unet/`` with the EMA weights, ``dms.json``,
the components the loader needs) plus ``trainer_state.json`` (``global_step``, MLflow run id, the
config) and ``train_state.pt`` (raw UNet weights, optimiser, EMA, grad scaler: tensors and plain
values only, read back with ``torch.load(weights_only=True)``, so a crafted file cannot run code).
The local backend keeps them in ``OUTPUT/local/NAME/checkpoint_NNNNNNNN``, Ray Train in
``OUTPUT/ray/NAME/``; both are written in a staging folder beside them first
(:mod:`dms_ray.staging`), and :func:`sweep_leftovers` removes what a killed run left there.
"""

from __future__ import annotations

import json
import pickle
import shutil
import time
from pathlib import Path
from typing import Any

import torch

from dms_ray.config import to_dict
from dms_ray.generator.config import NEW_TINY, GeneratorJobConfig
from dms_ray.generator.model import COMPONENTS, DMSModel, load_sd
from dms_ray.generator.training import TrainState
from dms_ray.staging import sweep_staging

TRAINER_STATE = "trainer_state.json"
TRAIN_STATE = "train_state.pt"


class UnsafeCheckpointError(ValueError):
    """A ``train_state.pt`` holding pickled objects other than tensors and plain values."""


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
    path = Path(folder) / TRAIN_STATE
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UnsafeCheckpointError(
            f"{path}: refused to load: it holds pickled objects other than tensors and plain "
            f"values (torch.load weights_only=True: {first})") from exc
    unet.load_state_dict(blob.pop("unet"))
    state.load_state_dict(blob)
    return json.loads((folder / TRAINER_STATE).read_text())


def read_global_step(folder: str | Path) -> int:
    return int(json.loads((Path(folder) / TRAINER_STATE).read_text())["global_step"])


def local_checkpoints(cfg: GeneratorJobConfig) -> list[Path]:
    """Checkpoint folders the local backend wrote for this run, oldest first."""
    root = Path(cfg.output).expanduser().resolve() / "local" / cfg.name
    if not root.is_dir():
        return []
    return sorted(p for p in root.glob("checkpoint_*") if (p / TRAINER_STATE).is_file())


def checkpoint_roots(cfg: GeneratorJobConfig) -> tuple[Path, Path]:
    """Where the local backend and Ray Train keep this run's checkpoints (and stage them)."""
    out = Path(cfg.output).expanduser().resolve()
    return out / "local" / cfg.name, out / "ray" / cfg.name


def sweep_leftovers(cfg: GeneratorJobConfig) -> list[Path]:
    """Remove the half-written checkpoint folders a killed run of ``cfg`` left (logged)."""
    return sweep_staging(*checkpoint_roots(cfg))


def ray_checkpoints(cfg: GeneratorJobConfig) -> list[Path]:
    """Checkpoint folders Ray Train stored for this run (``OUTPUT/ray/NAME/checkpoint_*``)."""
    root = Path(cfg.output).expanduser().resolve() / "ray" / cfg.name
    if not root.is_dir():
        return []
    return [p for p in root.glob("checkpoint_*") if (p / TRAINER_STATE).is_file()]


def latest_of(folders: list[Path]) -> Path | None:
    """The checkpoint with the highest ``global_step`` (None if there is none)."""
    return max(folders, key=read_global_step, default=None)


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
