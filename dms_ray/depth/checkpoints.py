"""Stage-2 checkpoints: one folder holding ``state.pt`` (model, optimizer, scheduler, scaler) and
``meta.json`` (``global_step``, backbone, views, the MLflow run id, …), plain torch.

The same folder is what Ray Train stores (``ray.train.Checkpoint.from_directory``) and what the
in-process runner keeps under ``OUTPUT/checkpoints`` (:func:`local_store`). It is written
in a staging folder inside the output first (:mod:`dms_ray.train.staging`; :func:`sweep_leftovers`
removes what a killed run left). ``state.pt`` holds tensors and plain values only and is read
with ``torch.load(weights_only=True)``: a file that would unpickle anything else is refused.

:func:`init_from` reads ``train.init_from`` (weights only, :mod:`dms_ray.train.init_from`): a
checkpoint folder, a run's output folder (its newest checkpoint) or a weights file.

An output on an object store (``s3://…``) keeps its checkpoints there as whole objects, step-named
(``checkpoint_NNNNNNNN/state.pt``, then ``meta.json``, the marker, last: a retried write
overwrites the same objects); they are written locally first (:func:`write_checkpoint` always
writes a local folder) and read back from the URI (resume, ``train.init_from``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from dms_ray.data import storage
from dms_ray.data.storage import Location
from dms_ray.depth.config import DepthConfig
from dms_ray.depth.data import DepthDataError
from dms_ray.depth.step import StepState
from dms_ray.torch_utils import unwrap
from dms_ray.train.checkpoints import (
    checkpoint_folders,
    load_state_file,
    output_root,
    ray_root,
)
from dms_ray.train.context import LocalCheckpoints
from dms_ray.train.init_from import InitFromError, json_step, load_into, newest_checkpoint, read_weights
from dms_ray.train.staging import sweep_staging

STATE_FILE = "state.pt"
META_FILE = "meta.json"


def write_checkpoint(folder: Path, model: torch.nn.Module, state: StepState, cfg: DepthConfig
                     ) -> Path:
    """``state.pt`` (model, optimizer, scheduler, scaler) + ``meta.json`` (global_step, …)."""
    folder.mkdir(parents=True, exist_ok=True)
    torch.save({
        "model": unwrap(model).state_dict(),
        "optimizer": state.optimizer.state_dict(),
        "scheduler": state.scheduler.state_dict() if state.scheduler is not None else None,
        "scaler": state.scaler.state_dict() if state.scaler is not None else None,
    }, folder / STATE_FILE)
    meta = {"global_step": state.global_step, "backbone": cfg.model.backbone,
            "views": [s.name for s in cfg.view_specs], **state.extra}
    (folder / META_FILE).write_text(json.dumps(meta, indent=2))
    return folder


def read_checkpoint(folder: Location, model: torch.nn.Module, state: StepState) -> None:
    """Load what :func:`write_checkpoint` wrote into ``model`` and ``state`` (a local folder or
    a URI)."""
    blob = load_state_file(storage.join(folder, STATE_FILE))
    unwrap(model).load_state_dict(blob["model"])
    state.optimizer.load_state_dict(blob["optimizer"])
    if state.scheduler is not None and blob.get("scheduler") is not None:
        state.scheduler.load_state_dict(blob["scheduler"])
    if state.scaler is not None and blob.get("scaler") is not None:
        state.scaler.load_state_dict(blob["scaler"])
    meta = read_meta(folder)
    state.global_step = int(meta["global_step"])
    state.extra = {k: v for k, v in meta.items() if k not in ("global_step", "backbone", "views")}


def read_meta(folder: Location) -> dict[str, Any]:
    """A checkpoint folder's ``meta.json``."""
    return json.loads(storage.read_bytes(storage.join(folder, META_FILE)))


def checkpoint_step(folder: Location) -> int:
    """The ``global_step`` a checkpoint folder was written at."""
    return int(read_meta(folder)["global_step"])


def checkpoint_roots(cfg: DepthConfig) -> tuple[Location, Location]:
    """Where the in-process runner and Ray Train keep this run's checkpoints (local folders or
    URIs, as ``output``; :func:`dms_ray.train.staging.staging_root` says where they are
    staged)."""
    return storage.join(output_root(cfg.output), "checkpoints"), ray_root(cfg.output, cfg.name)


def has_checkpoint(cfg: DepthConfig) -> bool:
    """Whether the run's output holds a complete checkpoint (of either runner)."""
    return any(checkpoint_folders(root, META_FILE) for root in checkpoint_roots(cfg))


def sweep_leftovers(cfg: DepthConfig) -> list[Path]:
    """Remove the half-written checkpoint folders a killed run of ``cfg`` left (logged)."""
    return sweep_staging(*checkpoint_roots(cfg))


def local_store(cfg: DepthConfig) -> LocalCheckpoints:
    """The in-process runner's store: ``OUTPUT/checkpoints/checkpoint_NNNNNNNN``, the last
    ``train.keep_last``."""
    return LocalCheckpoints(checkpoint_roots(cfg)[0], cfg.train.keep_last, META_FILE, checkpoint_step)


class DepthInitError(InitFromError, DepthDataError):
    """A ``train.init_from`` of the depth job that cannot be used (a user error: exit 2)."""


# where a run's output folder keeps its checkpoints (in process, Ray Train)
RUN_PATTERNS = ("checkpoints/checkpoint_*", "ray/*/checkpoint_*")


def init_source(path: Location, setting: str = "train.init_from"
                ) -> tuple[Location, dict[str, Any]]:
    """Where ``train.init_from`` takes its weights: ``(file, meta)``.

    A checkpoint folder (``state.pt`` + ``meta.json``, as resume uses; a Ray Train one too), a
    run's output folder (its newest checkpoint) or a weights file (a ``state.pt``, or a plain
    state dict ``.pt`` / ``.pth`` / ``.safetensors``). ``meta``: the checkpoint's ``meta.json``
    (empty for a bare file). ``setting`` names where the path came from in errors. Any of
    these may be an object-store URI."""
    p = storage.absolute(path)
    if storage.is_file(p):
        folder = storage.parent(p)
        return p, (read_meta(folder) if storage.name(p) == STATE_FILE
                   and storage.is_file(storage.join(folder, META_FILE)) else {})
    if not storage.is_dir(p):
        raise DepthInitError(f"{setting} {str(path)!r}: no such file or folder")
    folder = p if storage.is_file(storage.join(p, STATE_FILE)) else newest_checkpoint(
        p, RUN_PATTERNS, META_FILE, lambda c: json_step(storage.join(c, META_FILE)))
    if folder is None or not storage.is_file(storage.join(folder, META_FILE)):
        raise DepthInitError(
            f"{setting} {str(path)!r}: a folder with neither a checkpoint ({STATE_FILE} + "
            f"{META_FILE}) nor a run's checkpoints ({', '.join(RUN_PATTERNS)})")
    return storage.join(folder, STATE_FILE), read_meta(folder)


def init_from(model: torch.nn.Module, cfg: DepthConfig) -> dict[str, Any]:
    """Load ``cfg.train.init_from``'s network weights into ``model`` (weights only: no
    optimiser, schedule or step). Returns what the run's params record about the source
    (``init_from.file``, ``init_from.step``, ``init_from.backbone``). A source written for
    another backbone, or whose keys / shapes do not fit, is a :class:`DepthInitError` naming
    the file."""
    what = f"model.backbone={cfg.model.backbone}" + (" (tiny)" if cfg.model.tiny else "")
    try:
        file, meta = init_source(cfg.train.init_from)
        if meta.get("backbone") not in (None, cfg.model.backbone):
            raise DepthInitError(f"train.init_from {str(file)!r}: written by model.backbone="
                                 f"{meta['backbone']}, this run builds {what}")
        load_into(unwrap(model), read_weights(file, key="model"), file, what)
    except DepthInitError:
        raise
    except InitFromError as exc:
        raise DepthInitError(str(exc)) from exc
    return {"init_from.file": str(file), "init_from.step": meta.get("global_step", "n/a"),
            "init_from.backbone": meta.get("backbone", "n/a")}


__all__ = [
    "META_FILE", "STATE_FILE", "DepthInitError", "checkpoint_roots", "local_store",
    "checkpoint_step", "has_checkpoint", "init_from", "init_source", "read_checkpoint",
    "read_meta", "sweep_leftovers", "write_checkpoint",
]
