"""What both training jobs' checkpoints share: safe loading, where a run keeps them, the newest.

A checkpoint is a folder: the generator's (:mod:`dms_ray.generator.checkpoints`) is a loadable
model folder plus ``train_state.pt`` / ``trainer_state.json``, stage 2's
(:mod:`dms_ray.depth.checkpoints`) ``state.pt`` / ``meta.json``. Both are written in a staging
folder first and committed or handed to Ray Train (:mod:`dms_ray.train.staging`), and both read
their tensors with :func:`load_state_file`: ``torch.load(weights_only=True)``, so a crafted file
cannot run code. Ray Train keeps a run's checkpoints in ``OUTPUT/ray/NAME`` (:func:`ray_root`).
"""

from __future__ import annotations

import pickle
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any


class UnsafeCheckpointError(ValueError):
    """A checkpoint's state file holding pickled objects other than tensors and plain values."""


def load_state_file(path: str | Path) -> dict[str, Any]:
    """``torch.load(path, weights_only=True)``; a refused unpickling names the file."""
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UnsafeCheckpointError(
            f"{path}: refused to load: it holds pickled objects other than tensors and plain "
            f"values (torch.load weights_only=True: {first})") from exc


def output_root(output: str | Path) -> Path:
    return Path(output).expanduser().resolve()


def ray_root(output: str | Path, name: str) -> Path:
    """Where Ray Train keeps (and the job stages) run ``name``'s checkpoints: OUTPUT/ray/NAME."""
    return output_root(output) / "ray" / name


def checkpoint_folders(root: Path, marker: str) -> list[Path]:
    """``root/checkpoint_*`` folders that hold ``marker`` (complete ones), by name."""
    if not root.is_dir():
        return []
    return sorted(p for p in root.glob("checkpoint_*") if (p / marker).is_file())


def newest(folders: Iterable[Path], step: Callable[[Path], int]) -> Path | None:
    """The folder with the highest ``step`` (None if there is none)."""
    return max(folders, key=step, default=None)
