"""Sample ids that are safe to carry and to name files by, and output paths that stay inside.

A ``sample_id`` comes from data (a shard column, a file name, a split-file line), so it is
checked where it is born (:func:`check_sample_id`): a non-empty string of printable characters
(no NUL, no control characters) of at most :data:`MAX_ID_BYTES` bytes in UTF-8. A bad id is an
error row of its job, never a crash. A file named after an id goes through :func:`id_relpath`
(each ``/``-separated part kept where it is a plain name, percent-encoded otherwise, so ``..``,
``.``, empty parts and a leading ``/`` cannot climb; the encoding is one-to-one) and is joined
by :func:`inside`, which proves that the result stays inside its root.
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath
from urllib.parse import quote

MAX_ID_BYTES = 255
FILE_SAFE = "@+,=!"  # kept as they are in file names, beside letters, digits and _-.~


class SampleIdError(ValueError):
    """A sample id that is not a printable string of at most ``MAX_ID_BYTES`` bytes."""


def check_sample_id(sample_id: object, where: str = "") -> str:
    """``sample_id`` if it is a usable id, else :class:`SampleIdError` naming it (escaped)."""
    at = f"{where}: " if where else ""
    if not isinstance(sample_id, str):
        raise SampleIdError(f"{at}sample_id {sample_id!r} is not a string")
    if not sample_id:
        raise SampleIdError(f"{at}empty sample_id")
    if not sample_id.isprintable():
        raise SampleIdError(f"{at}sample_id {ascii(sample_id)} holds a NUL or control character")
    size = len(sample_id.encode("utf-8"))
    if size > MAX_ID_BYTES:
        raise SampleIdError(f"{at}sample_id {ascii(sample_id[:40])}... is {size} bytes "
                            f"(at most {MAX_ID_BYTES})")
    return sample_id


def id_relpath(sample_id: str, suffix: str = "") -> PurePosixPath:
    """A relative path for files named after ``sample_id``: ``kitti/000001`` stays
    ``kitti/000001``; ``..``, ``.`` and empty parts are percent-encoded (``%2E%2E``), as is every
    character outside letters, digits, ``_-.~`` and :data:`FILE_SAFE` within a part."""
    check_sample_id(sample_id)
    parts = []
    for part in sample_id.split("/"):
        enc = quote(part, safe=FILE_SAFE)
        if enc in ("", ".", ".."):
            enc = "".join(f"%{ord(c):02X}" for c in part) or "%00"
        parts.append(enc)
    parts[-1] += suffix
    return PurePosixPath(*parts)


def inside(root: str | Path, *relative: str | PurePosixPath) -> Path:
    """``root / relative…``, refused (:class:`ValueError`) unless it stays inside ``root``
    (compared on normalised absolute paths, before anything is created)."""
    base = os.path.normpath(os.path.abspath(root))
    path = os.path.normpath(os.path.join(base, *map(str, relative)))
    if os.path.commonpath([base, path]) != base or path == base:
        raise ValueError(f"{path}: outside the output folder {base}")
    return Path(path)
