"""Parquet stereo shards and generated-view shards (schemas are contracts: docs/DESIGN.md).

Stereo shard row: ``sample_id`` (unique, stable), ``left``/``right`` (PNG bytes, 8-bit RGB),
``height``, ``width``, optional ``disp_left``/``disp_right`` (float32 LE raw bytes, NaN = no GT),
``dataset``, ``split``; synthetic sets add rendered views as PNG columns named by view.
Optional evaluation ground truth (null when the dataset has none): ``mask_occ`` / ``mask_oof``
(bool masks the dataset ships, Sintel's ``occlusions/`` and ``outofframe/``, bit-packed),
``depth_gt`` (float32 LE raw bytes, metres, NaN = no GT; KITTI raw Velodyne projections) and
``focal_baseline`` (px·m, the rectified pair's f·B, from the calibration).

Generated-view row: ``sample_id``, ``view``, ``position``, ``image`` (PNG) plus provenance.

Files are written as ``part-NNNNN.parquet`` through a temporary name and renamed into place, so a
reader never sees half a file. A writer refuses a folder that already holds parts unless told to
overwrite (``overwrite=True`` clears the old parts first) or to append (new part numbers).
"""

from __future__ import annotations

import os
import re
import uuid
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dms_ray.data.codec import (
    DecodeError,
    decode_png,
    disp_from_bytes,
    disp_to_bytes,
    encode_png,
)
from dms_ray.data.sample_ids import check_sample_id

# the optional evaluation ground truth of a stereo row (see the module docstring)
EVAL_GT_COLUMNS = ("mask_occ", "mask_oof", "depth_gt", "focal_baseline")
STEREO_COLUMNS = ("sample_id", "left", "right", "height", "width", "disp_left", "disp_right",
                  "dataset", "split", *EVAL_GT_COLUMNS)
# rendered views of the synthetic set, named by view (dms_ray.views; ll_star / rr_star = ll* / rr*)
SYNTHETIC_VIEW_COLUMNS = ("ll", "t13", "c", "t23", "rr", "ll_star", "rr_star")

STEREO_SCHEMA = pa.schema([
    ("sample_id", pa.string()),
    ("left", pa.binary()),
    ("right", pa.binary()),
    ("height", pa.int32()),
    ("width", pa.int32()),
    ("disp_left", pa.binary()),
    ("disp_right", pa.binary()),
    ("dataset", pa.string()),
    ("split", pa.string()),
    ("mask_occ", pa.binary()),
    ("mask_oof", pa.binary()),
    ("depth_gt", pa.binary()),
    ("focal_baseline", pa.float64()),
])

VIEW_SCHEMA = pa.schema([
    ("sample_id", pa.string()),
    ("view", pa.string()),
    ("position", pa.float64()),
    ("image", pa.binary()),
    ("height", pa.int32()),
    ("width", pa.int32()),
    ("generator", pa.string()),
    ("steps", pa.int32()),
    ("scheduler", pa.string()),
    ("seed", pa.int64()),
    ("params_key", pa.string()),
])


class ShardError(ValueError):
    """A shard folder or file that cannot be read or written as asked."""


def stereo_schema(extra_views: Iterable[str] = ()) -> pa.Schema:
    schema = STEREO_SCHEMA
    for name in extra_views:
        schema = schema.append(pa.field(name, pa.binary()))
    return schema


def part_files(directory: str | Path) -> list[Path]:
    """Parquet parts of a shard folder (or a single ``.parquet`` file), sorted. A URI
    (``s3://…``, :mod:`dms_ray.data.storage`) is listed on its object store: its parts are URIs."""
    from dms_ray.data import storage

    if storage.is_uri(directory):
        if str(directory).endswith(".parquet") and storage.is_file(directory):
            return [storage.location(directory)]
        if not storage.is_dir(directory):
            raise ShardError(f"{directory}: no such shard folder")
        return storage.list_files(directory, ".parquet")
    path = Path(directory)
    if path.is_file() and path.suffix == ".parquet":
        return [path]
    if not path.is_dir():
        raise ShardError(f"{path}: no such shard folder")
    return sorted(p for p in path.glob("*.parquet") if not p.name.startswith("."))


TMP_SUFFIX = ".tmp"


def temp_path(path: Path) -> Path:
    """A hidden, unique temporary name beside ``path`` (same filesystem, so the rename is atomic);
    :func:`remove_stale_temp_files` recognises it."""
    return path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}{TMP_SUFFIX}")


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``path`` and rename it into place; a failed write
    (disk full, …) removes its temporary file and re-raises."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


#: The names :func:`temp_path` gives (``.NAME.<8 hex>.tmp``); other tools' temporary files
#: (``.x.tmp``, ``.x.swp.tmp``, ...) never match.
TEMP_NAME = re.compile(r"^\..+\.[0-9a-f]{8}" + re.escape(TMP_SUFFIX) + "$")


def remove_stale_temp_files(folder: str | Path) -> list[Path]:
    """Remove the temporary files that killed dms-ray writers left under ``folder`` (only
    names :func:`temp_path` makes: :data:`TEMP_NAME`); returns what was removed. Call it only
    while holding the folder's lease (:mod:`dms_ray.generate.lease`): then no live job is
    writing them."""
    root = Path(folder)
    if not root.is_dir():
        return []
    stale = [p for p in root.rglob(f".*{TMP_SUFFIX}") if p.is_file() and TEMP_NAME.match(p.name)]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


class ShardWriter:
    """Writes rows to ``DIR/part-NNNNN.parquet`` files of at most ``rows_per_file`` rows."""

    def __init__(
        self,
        directory: str | Path,
        schema: pa.Schema,
        rows_per_file: int = 64,
        overwrite: bool = False,
        append: bool = False,
        prefix: str = "part",
    ) -> None:
        if rows_per_file < 1:
            raise ValueError("rows_per_file must be >= 1")
        self.directory = Path(directory)
        self.schema = schema
        self.rows_per_file = rows_per_file
        self.prefix = prefix
        self.directory.mkdir(parents=True, exist_ok=True)
        existing = sorted(self.directory.glob(f"{prefix}-*.parquet"))
        if existing and not (overwrite or append):
            raise ShardError(
                f"{self.directory}: already holds {len(existing)} shard file(s); "
                "pass --overwrite to replace them"
            )
        if existing and overwrite:
            for p in existing:
                p.unlink()
            existing = []
        self._next = 1 + max((int(p.stem.rsplit("-", 1)[1]) for p in existing), default=-1)
        self._rows: list[dict[str, Any]] = []
        self.files: list[Path] = []
        self.num_rows = 0

    def write(self, row: Mapping[str, Any]) -> None:
        self._rows.append(dict(row))
        if len(self._rows) >= self.rows_per_file:
            self.flush()

    def flush(self) -> None:
        if not self._rows:
            return
        table = pa.Table.from_pylist(self._rows, schema=self.schema)
        path = self.directory / f"{self.prefix}-{self._next:05d}.parquet"
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, path)
        self.files.append(path)
        self.num_rows += len(self._rows)
        self._next += 1
        self._rows = []

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None:
            self.close()


def _read_part(file: str | Path, columns: list[str] | None) -> pa.Table:
    from dms_ray.data import storage

    return storage.read_parquet(file, columns=columns)


def read_table(directory: str | Path, columns: list[str] | None = None) -> pa.Table:
    files = part_files(directory)
    if not files:
        raise ShardError(f"{directory}: no .parquet shard files")
    tables = []
    for f in files:
        try:
            tables.append(_read_part(f, columns))
        except Exception as exc:  # pyarrow raises several types for a corrupt file
            raise ShardError(f"{f}: unreadable Parquet file: {exc}") from exc
    return pa.concat_tables(tables, promote_options="default")


def iter_rows(directory: str | Path, columns: list[str] | None = None) -> Iterator[dict[str, Any]]:
    for f in part_files(directory):
        try:
            table = _read_part(f, columns)
        except Exception as exc:
            raise ShardError(f"{f}: unreadable Parquet file: {exc}") from exc
        yield from table.to_pylist()


@dataclass
class StereoSample:
    """A decoded stereo row. Images uint8 (H, W, 3) RGB; disparities float32 (H, W), NaN = no GT."""

    sample_id: str
    left: np.ndarray
    right: np.ndarray
    disp_left: np.ndarray | None = None
    disp_right: np.ndarray | None = None
    dataset: str = ""
    split: str = ""
    views: dict[str, np.ndarray] | None = None  # extra rendered views (synthetic sets)
    # evaluation ground truth a dataset may ship besides disparity (None = not given)
    mask_occ: np.ndarray | None = None  # bool (H, W), True = occluded in the right view
    mask_oof: np.ndarray | None = None  # bool (H, W), True = out of the right view's frame
    depth_gt: np.ndarray | None = None  # float32 (H, W) metres of the left view, NaN = no GT
    focal_baseline: float | None = None  # px·m of the rectified pair (depth = f·B / disparity)

    def __post_init__(self) -> None:
        if self.left.shape != self.right.shape:
            raise ValueError(
                f"sample {self.sample_id}: left {self.left.shape[:2]} and right "
                f"{self.right.shape[:2]} differ in size"
            )
        h, w = self.left.shape[:2]
        for name in ("disp_left", "disp_right", "mask_occ", "mask_oof", "depth_gt"):
            d = getattr(self, name)
            if d is not None and d.shape != (h, w):
                raise ValueError(
                    f"sample {self.sample_id}: {name} is {d.shape}, images are {(h, w)}"
                )

    @property
    def height(self) -> int:
        return int(self.left.shape[0])

    @property
    def width(self) -> int:
        return int(self.left.shape[1])


def view_row(sample_id: str, view: str, position: float, image_png: bytes, height: int, width: int,
             generator: str, steps: int, scheduler: str, seed: int, params_key: str) -> dict[str, Any]:
    """One row of a generated-view folder (``dms_ray.data.shards.VIEW_SCHEMA``)."""
    return {"sample_id": sample_id, "view": view, "position": float(position), "image": image_png,
            "height": int(height), "width": int(width), "generator": generator, "steps": int(steps),
            "scheduler": scheduler, "seed": int(seed), "params_key": params_key}


def encode_sample(sample: StereoSample) -> dict[str, Any]:
    """A shard row of ``sample``; its id must be usable (:func:`check_sample_id`: a
    :class:`~dms_ray.data.sample_ids.SampleIdError`, a ``ValueError``, otherwise)."""
    row: dict[str, Any] = {
        "sample_id": check_sample_id(sample.sample_id),
        "left": encode_png(sample.left),
        "right": encode_png(sample.right),
        "height": sample.height,
        "width": sample.width,
        "disp_left": None if sample.disp_left is None else disp_to_bytes(sample.disp_left),
        "disp_right": None if sample.disp_right is None else disp_to_bytes(sample.disp_right),
        "dataset": sample.dataset,
        "split": sample.split,
        **encode_eval_gt(sample),
    }
    for name, img in (sample.views or {}).items():
        row[name] = encode_png(img)
    return row


def decode_sample(row: Mapping[str, Any], with_views: bool = True) -> StereoSample:
    sid = str(row["sample_id"])
    h, w = int(row["height"]), int(row["width"])
    left = decode_png(row["left"], f"sample {sid} left")
    right = decode_png(row["right"], f"sample {sid} right")
    if left.shape[:2] != (h, w):
        raise ValueError(f"sample {sid}: left is {left.shape[:2]}, row says {(h, w)}")
    disps = {}
    for name in ("disp_left", "disp_right"):
        raw = row.get(name)
        disps[name] = None if raw is None else disp_from_bytes(raw, h, w, f"sample {sid} {name}")
    views = None
    if with_views:
        views = {
            k: decode_png(row[k], f"sample {sid} view {k}")
            for k in row
            if k not in STEREO_COLUMNS and row[k] is not None
        }
    return StereoSample(sid, left, right, disps["disp_left"], disps["disp_right"],
                        str(row.get("dataset") or ""), str(row.get("split") or ""), views or None,
                        **decode_eval_gt(row, h, w, f"sample {sid}"))


def mask_to_bytes(mask: np.ndarray) -> bytes:
    """bool ``(H, W)`` -> bit-packed bytes (``np.packbits``, row-major, ``ceil(H·W / 8)``)."""
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got {mask.shape}")
    return np.packbits(np.asarray(mask, bool).ravel()).tobytes()


def mask_from_bytes(data: bytes, height: int, width: int, what: str = "mask") -> np.ndarray:
    """Inverse of :func:`mask_to_bytes`; the byte count must match ``height x width``."""
    n = int(height) * int(width)
    if len(data) != (n + 7) // 8:
        raise DecodeError(f"{what}: {len(data)} bytes, expected {(n + 7) // 8} for a "
                          f"bit-packed {height}x{width} mask")
    bits = np.unpackbits(np.frombuffer(data, np.uint8), count=n)
    return bits.reshape(int(height), int(width)).astype(bool)


def encode_eval_gt(sample: StereoSample) -> dict[str, Any]:
    """The optional evaluation columns of ``sample`` (``EVAL_GT_COLUMNS``; None = absent)."""
    return {
        "mask_occ": None if sample.mask_occ is None else mask_to_bytes(sample.mask_occ),
        "mask_oof": None if sample.mask_oof is None else mask_to_bytes(sample.mask_oof),
        "depth_gt": None if sample.depth_gt is None else disp_to_bytes(sample.depth_gt),
        "focal_baseline": None if sample.focal_baseline is None else float(sample.focal_baseline),
    }


def decode_eval_gt(row: Mapping[str, Any], height: int, width: int,
                   what: str = "sample") -> dict[str, Any]:
    """The optional evaluation columns of a shard row, decoded (None where absent or null):
    ``mask_occ`` / ``mask_oof`` bool ``(H, W)``, ``depth_gt`` float32 ``(H, W)``,
    ``focal_baseline`` float (> 0)."""
    out: dict[str, Any] = {}
    for name in ("mask_occ", "mask_oof"):
        raw = row.get(name)
        out[name] = None if raw is None else mask_from_bytes(raw, height, width, f"{what} {name}")
    raw = row.get("depth_gt")
    out["depth_gt"] = None if raw is None else disp_from_bytes(raw, height, width,
                                                               f"{what} depth_gt")
    fb = row.get("focal_baseline")
    if fb is not None and not (np.isfinite(fb) and fb > 0):
        raise DecodeError(f"{what} focal_baseline: must be a number > 0, got {fb!r}")
    out["focal_baseline"] = None if fb is None else float(fb)
    return out


def write_stereo_shards(
    samples: Iterable[StereoSample],
    directory: str | Path,
    rows_per_file: int = 64,
    overwrite: bool = False,
    extra_views: Iterable[str] = (),
) -> ShardWriter:
    """Encode and write samples; returns the closed writer (``.num_rows``, ``.files``)."""
    extra_views = tuple(extra_views)
    writer = ShardWriter(directory, stereo_schema(extra_views), rows_per_file, overwrite)
    seen: set[str] = set()
    for sample in samples:
        if sample.sample_id in seen:
            raise ShardError(f"duplicate sample_id {sample.sample_id!r}")
        seen.add(sample.sample_id)
        dropped = sorted(set(sample.views or {}) - set(extra_views))
        if dropped:  # the schema would silently drop them
            raise ShardError(f"sample {sample.sample_id!r}: views {dropped} are not in extra_views")
        writer.write(encode_sample(sample))
    writer.close()
    return writer


def read_stereo_shards(directory: str | Path, with_views: bool = True) -> Iterator[StereoSample]:
    for row in iter_rows(directory):
        yield decode_sample(row, with_views)
