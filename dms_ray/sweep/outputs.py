"""The sweep's run folder on a local disk or an object store (``s3://bucket/sweeps/NAME_STAMP``).

Every read and write goes through :mod:`dms_ray.data.storage`; what this module adds is the
few things a run folder needs beyond whole-file reads and writes: Tune's storage arguments for
it (:func:`tune_storage`), an appended log line (:func:`append_line`), local copies of files
for MLflow, which logs only local files (:func:`local_files`), and a local folder whose files
are uploaded when it is complete (:func:`written_locally`). A local run folder is used as it
is: nothing is copied.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from dms_ray.data import storage
from dms_ray.data.storage import Location
from dms_ray.distributed.train_storage import ray_storage

TUNE_DIR = "tune"  # Tune's experiment folder in the run folder: RUN/tune/NAME


def check_output(root: Location) -> None:
    """Before anything runs: an output on an object store must be in a bucket that exists and
    can be reached (else the first write, of ``sweep.yaml``, would fail with the store's own
    error); :class:`~dms_ray.sweep.config.SweepError` naming it. A local folder is made later."""
    from dms_ray.sweep.config import SweepError

    if not storage.is_uri(root):
        return
    bucket = storage.store_root(root)
    try:
        found = storage.exists(bucket)
    except (OSError, ValueError) as exc:  # pyarrow: ArrowInvalid (a ValueError), OSError
        raise SweepError(f"output {root}: cannot be reached ({exc})") from exc
    if not found:
        raise SweepError(f"output {root}: bucket {bucket} not found (create it, or check the "
                         f"S3 settings)")


def tune_storage(run_dir: Location) -> tuple[str, Any]:
    """``(storage_path, storage_filesystem)`` of the sweep's Tune run in ``run_dir/tune``: the
    absolute path and no filesystem (Tune's local one) for a folder; for a URI the path within
    the bucket and its pyarrow filesystem (:func:`dms_ray.data.storage.resolve`), so Tune's
    experiment state and trial checkpoints reach the store with the job's S3 settings."""
    return ray_storage(run_dir, TUNE_DIR)


def experiment_path(run_dir: Location, name: str) -> tuple[str, Any]:
    """``(path, storage_filesystem)`` of the Tune experiment ``name`` of ``run_dir``, as
    ``Tuner.can_restore`` and ``Tuner.restore`` take them."""
    path, fs = tune_storage(run_dir)
    return f"{path.rstrip('/')}/{name}", fs


def read_text(loc: Location) -> str:
    """A small text file (``FileNotFoundError`` when there is none)."""
    return storage.read_bytes(loc).decode()


def write_text(loc: Location, text: str) -> None:
    """A small text file written whole (:func:`dms_ray.data.storage.write_bytes`)."""
    storage.write_bytes(loc, text.encode())


def append_line(loc: Location, line: str) -> None:
    """``line`` added at the end of a log file: locally an append; on an object store (no
    appends) the object read and written again whole. The sweep's logs are a few lines long
    and written by one process at a time (the driver, or a trial's one attempt)."""
    if not storage.is_uri(loc):
        with open(storage.location(loc), "a") as f:
            f.write(line + "\n")
        return
    old = storage.read_bytes(loc) if storage.is_file(loc) else b""
    storage.write_bytes(loc, old + (line + "\n").encode())


@contextmanager
def local_files(folder: Location, names: Sequence[str]) -> Iterator[Path]:
    """A local folder holding ``folder``'s files ``names`` (``/``-separated, relative): the
    folder itself when it is local; for a URI a temporary copy of those that exist, removed
    when the block ends (MLflow logs local files, as ``generate.track`` does)."""
    if not storage.is_uri(folder):
        yield Path(storage.location(folder))
        return
    with tempfile.TemporaryDirectory(prefix="dms-sweep-") as tmp:
        for name in names:
            src = storage.join(folder, name)
            if storage.is_file(src):
                (Path(tmp) / name).parent.mkdir(parents=True, exist_ok=True)
                (Path(tmp) / name).write_bytes(storage.read_bytes(src))
        yield Path(tmp)


@contextmanager
def written_locally(folder: Location, last: str | None = None) -> Iterator[Path]:
    """A local folder whose files end up in ``folder``: ``folder`` itself (made) when it is
    local; for a URI a temporary folder, uploaded file by file when the block ends without an
    error (``last`` after the others: :func:`dms_ray.data.storage.put_folder`), then removed."""
    if not storage.is_uri(folder):
        storage.make_dirs(folder)
        yield Path(storage.location(folder))
        return
    with tempfile.TemporaryDirectory(prefix="dms-sweep-") as tmp:
        yield Path(tmp)
        storage.put_folder(Path(tmp), folder, last=last)


def fetch_folder(src: Location, dst: Path) -> Path | None:
    """``src`` as a local folder: itself when local; a URI's files copied into ``dst``. None
    when there is nothing there."""
    if not storage.is_uri(src):
        path = Path(storage.location(src))
        return path if path.is_dir() else None
    if not storage.is_dir(src):
        return None
    return storage.get_folder(src, dst)


__all__ = ["TUNE_DIR", "append_line", "check_output", "experiment_path", "fetch_folder", "local_files",
           "read_text", "tune_storage", "write_text", "written_locally"]
