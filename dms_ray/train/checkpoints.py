"""What both training jobs' checkpoints share: safe loading, where a run keeps them, the newest.

A checkpoint is a folder: the generator's (:mod:`dms_ray.generator.checkpoints`) is a loadable
model folder plus ``train_state.pt`` / ``trainer_state.json``, stage 2's
(:mod:`dms_ray.depth.checkpoints`) ``state.pt`` / ``meta.json``. Both are written in a staging
folder first and committed or handed to Ray Train (:mod:`dms_ray.train.staging`), and both read
their tensors with :func:`load_state_file`: ``torch.load(weights_only=True)``, so a crafted file
cannot run code. Ray Train keeps a run's checkpoints in ``OUTPUT/ray/NAME`` (:func:`ray_root`).

``OUTPUT`` may be an object-store URI (``s3://…``, :mod:`dms_ray.data.storage`): the roots are
then URIs and checkpoints are listed and read there (their files are whole objects).
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Callable, Iterable
from typing import Any

from dms_ray.data import storage
from dms_ray.data.storage import Location


class UnsafeCheckpointError(ValueError):
    """A checkpoint's state file holding pickled objects other than tensors and plain values."""


def load_state_file(path: Location) -> dict[str, Any]:
    """``torch.load(path, weights_only=True)`` (a URI read whole first); a refused unpickling
    names the file."""
    import torch

    source = io.BytesIO(storage.read_bytes(path)) if storage.is_uri(path) else path
    try:
        return torch.load(source, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UnsafeCheckpointError(
            f"{path}: refused to load: it holds pickled objects other than tensors and plain "
            f"values (torch.load weights_only=True: {first})") from exc


def output_root(output: Location) -> Location:
    """A run's output: an absolute local Path, or a URI as given."""
    return storage.absolute(output)


def ray_root(output: Location, name: str) -> Location:
    """Where Ray Train keeps run ``name``'s checkpoints: OUTPUT/ray/NAME."""
    return storage.join(output_root(output), "ray", name)


def checkpoint_folders(root: Location, marker: str) -> list[Location]:
    """``root/checkpoint_*`` folders that hold ``marker`` (complete ones), by name."""
    if not storage.is_dir(root):
        return []
    return [p for p in storage.find_dirs(root, "checkpoint_*")
            if storage.is_file(storage.join(p, marker))]


def newest(folders: Iterable[Location], step: Callable[[Location], int]) -> Location | None:
    """The folder with the highest ``step`` (None if there is none)."""
    return max(folders, key=step, default=None)
