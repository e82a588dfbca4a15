"""The generator job's training data: the Parquet parts of its stereo shard folders.

A shard folder (``data.shards``, ``--data``) is a local folder or an object-store URI
(``s3://bucket/shards``): its parts are listed and read through :mod:`dms_ray.data.storage`
(pyarrow filesystems), never as local paths. A location that cannot be used (no such folder,
no bucket, a scheme pyarrow does not know) is a :class:`TrainDataError` naming it, before
anything trains.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from dms_ray.data import storage
from dms_ray.data.shards import part_files
from dms_ray.data.storage import Location


class TrainDataError(ValueError):
    """Training data that cannot be used (no shards, wrong layout)."""


def _exists(loc: Location, what: str) -> bool:
    """Whether ``loc`` exists; a URI pyarrow cannot resolve or a store it cannot reach is a
    :class:`TrainDataError` naming ``what`` and the location."""
    try:
        return storage.exists(loc)
    except (OSError, ValueError) as exc:  # pyarrow: ArrowInvalid (a ValueError), OSError
        raise TrainDataError(f"{what} {loc}: cannot be reached ({exc})") from exc


def _no_folder(loc: Location, what: str) -> str:
    """Why ``loc`` does not exist, for the error: a missing bucket is named as such."""
    if storage.is_uri(loc) and not _exists(storage.store_root(loc), what):
        return f"{loc}: no such {what} (bucket {storage.store_root(loc)} not found)"
    return f"{loc}: no such {what}"


def _parts(folder: Location) -> list[Location]:
    """``folder``'s Parquet parts; a listing the object store refuses (permissions) is a
    :class:`TrainDataError` naming the folder (a local folder's errors are left as they are)."""
    try:
        return part_files(folder)
    except OSError as exc:
        if not storage.is_uri(folder):
            raise
        raise TrainDataError(f"{folder}: cannot list its shards ({exc})") from exc


def shard_files(shards: tuple[str, ...] | list[str]) -> list[Location]:
    """All Parquet parts of the shard folders (local Paths, or URIs for a folder on an object
    store); a clear error for a folder that is missing or holds none."""
    if not shards:
        raise TrainDataError("no training data: pass --data SHARDS_DIR (stereo Parquet shards)")
    files: list[Location] = []
    for d in shards:
        path = storage.location(d)
        if isinstance(path, Path):
            path = path.expanduser()
        if not _exists(path, "shard folder"):
            raise TrainDataError(_no_folder(path, "shard folder"))
        found = _parts(path)
        if not found:
            raise TrainDataError(f"{path}: no .parquet stereo shards in this folder")
        files.extend(found)
    return files


def check_output(output: Location) -> None:
    """Before training: an output on an object store must be in a bucket that exists (a
    missing one would only fail at the first checkpoint's upload). A local folder is made
    when needed, as before."""
    if storage.is_uri(output) and not _exists(storage.store_root(output), "--output"):
        raise TrainDataError(f"--output {output}: bucket {storage.store_root(output)} not "
                             f"found (create it, or check the S3 settings)")


def parquet_source(files: list[Location]) -> tuple[list[str], Any]:
    """The parts as a reader that takes one filesystem wants them (Ray Data's
    ``read_parquet(paths, filesystem=…)``): local paths and no filesystem (the reader's own),
    or the paths within one object store and its pyarrow filesystem
    (:func:`dms_ray.data.storage.resolve`). Parts on several stores (local and a URI, or
    different schemes or URI options) cannot be read with one: an error naming two of them."""
    if not any(storage.is_uri(f) for f in files):
        return [str(f) for f in files], None

    def store(f: Location) -> tuple[str, str]:
        parts = urlsplit(str(f))
        return (parts.scheme, parts.query) if storage.is_uri(f) else ("local", "")

    first = store(files[0])
    other = next((f for f in files if store(f) != first), None)
    if other is not None:
        raise TrainDataError(f"data.shards: {files[0]} and {other} are on different stores; "
                             f"the shards are read with one filesystem: put them on one")
    resolved = [storage.resolve(f) for f in files]
    return [path for _, path in resolved], resolved[0][0]
