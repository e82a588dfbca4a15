"""Ray Train's storage for a run's output, the same for both training jobs.

A job's ``output`` is a local folder or an object-store URI (:mod:`dms_ray.data.storage`).
Ray Train keeps the run's checkpoints under ``OUTPUT/ray/NAME``: for a folder through Ray's own
local filesystem (``storage_path`` absolute), for a URI through the pyarrow filesystem of
:func:`dms_ray.data.storage.resolve` (``storage_path`` is then the path within the bucket), so
Ray's uploads reach the store with the same S3 settings as every other read and write.
A ``ray.train.Checkpoint`` names its folder by that path within its filesystem;
:func:`checkpoint_location` gives it back as the job names locations (a URI on a store).
"""

from __future__ import annotations

import posixpath
from typing import Any

from dms_ray.data import storage
from dms_ray.data.storage import Location


def ray_storage(output: Location, folder: str = "ray") -> tuple[str, Any]:
    """``(storage_path, storage_filesystem)`` of a Ray Train or Tune ``RunConfig`` for
    ``OUTPUT/folder``: absolute and no filesystem (Ray's local one) for a local output; for a
    URI the path within the bucket and its pyarrow filesystem
    (:func:`dms_ray.data.storage.resolve`)."""
    root = storage.join(storage.absolute(output), folder)
    if not storage.is_uri(root):
        return str(root), None
    fs, path = storage.resolve(root)
    return path, fs


def checkpoint_location(root: Location, checkpoint: Any) -> Location | None:
    """Where the Ray Train ``checkpoint`` of the run whose checkpoints are under ``root``
    (``OUTPUT/ray/NAME``) is: ``root/<its folder name>`` (None for no checkpoint)."""
    if checkpoint is None:
        return None
    return storage.join(root, posixpath.basename(str(checkpoint.path).rstrip("/")))


__all__ = ["checkpoint_location", "ray_storage"]
