"""Checkpoint folders written beside where they land, then renamed into place.

Both training jobs write a checkpoint into ``ROOT/.staging-<uuid>/`` (a folder inside the run's
output, so on the same filesystem as the final ``checkpoint_*`` folder), then either rename it
atomically into place (:func:`commit_folder`) or hand it to Ray Train, which copies it; what is
left of a staging folder is removed when its block ends, failed or not (:func:`staging_folder`).
A process killed mid-write (SIGKILL) cannot clean up: :func:`sweep_staging` removes such
leftovers when the next run of the job starts. Nothing goes to the system temp dir, except
for an output on an object store (``s3://…``), which has no rename: there a checkpoint is
written in a local folder (:func:`staging_root`: ``$DMS_STAGING_DIR``, default the system
temp dir, one sub-folder per destination) and uploaded file by file, each a whole object
(``dms_ray.train.context.LocalCheckpoints``, or Ray Train's own upload).
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from dms_ray.data import storage
from dms_ray.data.storage import Location

log = logging.getLogger(__name__)

STAGING_PREFIX = ".staging-"
# the temporary name of a move into place cut short (``ROOT/.checkpoint_NNNNNNNN.tmp``): swept too
LEGACY_PATTERN = ".checkpoint_*.tmp"


def staging_root(root: Location) -> Path:
    """Where checkpoints bound for ``root`` are written first: ``root`` itself when it is local
    (committing is then a rename), else a local folder named after the URI, under
    ``$DMS_STAGING_DIR`` (default: the system temp dir)."""
    if not storage.is_uri(root):
        return Path(storage.location(root))
    digest = hashlib.sha256(str(storage.location(root)).encode()).hexdigest()[:16]
    base = Path(os.environ.get("DMS_STAGING_DIR") or tempfile.gettempdir())
    return base / "dms-ray-staging" / digest


def is_staging(path: str | Path) -> bool:
    return Path(path).name.startswith(STAGING_PREFIX)


def new_staging_folder(root: str | Path) -> Path:
    """A fresh, empty ``root/.staging-<uuid>`` (``root`` created if needed)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / f"{STAGING_PREFIX}{uuid.uuid4().hex}"
    path.mkdir()
    return path


@contextmanager
def staging_folder(root: str | Path) -> Iterator[Path]:
    """``new_staging_folder(root)`` for the block; whatever is still there at its end (a write
    that failed, a copy Ray Train made) is removed."""
    path = new_staging_folder(root)
    try:
        yield path
    finally:
        if path.exists():
            shutil.rmtree(path, ignore_errors=True)


def commit_folder(staged: str | Path, final: str | Path) -> Path:
    """Rename ``staged`` to ``final`` (replacing an older ``final``). A folder from elsewhere is
    first moved into a staging folder beside ``final``, so the last step is always a rename on
    one filesystem: ``final`` appears whole or not at all."""
    staged, final = Path(staged), Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    if staged.parent.resolve() != final.parent.resolve():
        beside = final.parent / f"{STAGING_PREFIX}{uuid.uuid4().hex}"
        try:
            shutil.move(str(staged), beside)
        except BaseException:
            shutil.rmtree(beside, ignore_errors=True)
            raise
        staged = beside
    try:
        if final.exists():
            shutil.rmtree(final)
        os.replace(staged, final)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    return final


def sweep_staging(*roots: Location) -> list[Path]:
    """Remove the staging folders a killed run left for ``roots`` (:func:`staging_root`); logs
    each one."""
    removed = []
    for root in map(staging_root, roots):
        if not root.is_dir():
            continue
        for path in sorted([*root.glob(f"{STAGING_PREFIX}*"), *root.glob(LEGACY_PATTERN)]):
            log.warning("removing %s: a checkpoint folder a killed run left half-written", path)
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed.append(path)
    return removed


__all__ = ["STAGING_PREFIX", "commit_folder", "is_staging", "new_staging_folder", "staging_folder",
           "staging_root", "sweep_staging"]
