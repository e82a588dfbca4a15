"""Rows of the generation job between its stages.

- :func:`raw_row` / :func:`sample_from_raw`: a decoded stereo sample as raw uint8 bytes, the form
  in which the generation job moves samples between its decode tasks and its actors (decoding
  PNG once, in a CPU task, not on the GPU actor); :func:`error_row` stands for a sample that
  could not be decoded; :func:`pack_unit` / :func:`unpack_unit`: a work unit's rows as one
  value.

Stereo shard rows are decoded by :func:`dms_ray.data.shards.decode_sample` (the one decoder);
a generated-view row is built by :func:`dms_ray.data.shards.view_row`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pyarrow as pa

from dms_ray.data.shards import StereoSample

RAW_SCHEMA = pa.schema([
    ("sample_id", pa.string()), ("views_todo", pa.list_(pa.string())), ("error", pa.string()),
    ("height", pa.int32()), ("width", pa.int32()), ("left", pa.binary()), ("right", pa.binary()),
    ("disp_left", pa.binary()), ("picture", pa.bool_()),  # picture: make its contact sheets
])


def pack_unit(rows: list[dict[str, Any]]) -> bytes:
    """A unit's raw rows as one value (an Arrow IPC stream of ``RAW_SCHEMA``): the decode task
    returns one row per unit, so Ray Data, which cuts blocks into pieces of its target size,
    can never split a unit between two actor calls."""
    table = pa.Table.from_pylist(rows, schema=RAW_SCHEMA)
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, RAW_SCHEMA) as writer:
        writer.write_table(table)
    return sink.getvalue().to_pybytes()


def unpack_unit(blob: bytes) -> list[dict[str, Any]]:
    """Inverse of :func:`pack_unit`."""
    return pa.ipc.open_stream(pa.py_buffer(blob)).read_all().to_pylist()


def raw_row(sample: StereoSample, views_todo: Sequence[str]) -> dict[str, Any]:
    """``sample`` as raw bytes plus the names of the views still to generate for it."""
    return {
        "sample_id": sample.sample_id, "views_todo": list(views_todo), "error": "",
        "height": sample.height, "width": sample.width,
        "left": sample.left.tobytes(), "right": sample.right.tobytes(),
        "disp_left": None if sample.disp_left is None else sample.disp_left.astype("<f4").tobytes(),
    }


def error_row(sample_id: str, views_todo: Sequence[str], message: str) -> dict[str, Any]:
    """A sample that could not be decoded: travels with its message to the status table."""
    return {"sample_id": sample_id, "views_todo": list(views_todo), "error": message, "height": 0,
            "width": 0, "left": b"", "right": b"", "disp_left": None}


def sample_from_raw(row: dict[str, Any]) -> StereoSample:
    """Inverse of :func:`raw_row` (arrays are views of the row's bytes, read-only)."""
    h, w = int(row["height"]), int(row["width"])
    left = np.frombuffer(row["left"], np.uint8).reshape(h, w, 3)
    right = np.frombuffer(row["right"], np.uint8).reshape(h, w, 3)
    disp = None if row["disp_left"] is None else np.frombuffer(row["disp_left"], "<f4").reshape(h, w)
    return StereoSample(str(row["sample_id"]), left, right, disp)
