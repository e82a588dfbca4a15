"""Generated-view shards: long rows (one per sample and view) and their wide, per-sample form.

Long row (**contract**, ``docs/DESIGN.md``): ``sample_id``, ``view``, ``position``, ``image`` (PNG) plus
provenance (``generator``, ``steps``, ``scheduler``, ``seed``, ``params_key``).

Stage 2 needs, per stereo sample, every view it trains with. :func:`wide_views` pivots the long
rows into one row per sample with a PNG column per view, and :func:`join_views` attaches those
columns to stereo rows by ``sample_id``. Both work on Arrow tables (column-wise, no decoding).
The synthetic set's rendered views are already wide (columns ``ll``, ``c``, …, ``ll_star``,
``rr_star``: view names, never ``*``): that is the "oracle" view source.

A view folder may be an object-store URI (``s3://…``): its parts are listed and read through
:mod:`dms_ray.data.storage`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from dms_ray.data import storage
from dms_ray.data.shards import (
    SYNTHETIC_VIEW_COLUMNS,
    VIEW_SCHEMA,
    ShardError,
    ShardWriter,
    part_files,
    read_table,
    view_row,
)
from dms_ray.views import ViewSpec, get_view


class MissingViewError(ShardError):
    """A view that stage 2 asks for is not in the view source."""


def view_index(directory: str | Path) -> pa.Table:
    """``sample_id``, ``view``, ``position``, ``params_key`` of every generated row (no images;
    none when the folder does not exist)."""
    if not storage.exists(directory) or not part_files(directory):
        return pa.table({"sample_id": pa.array([], pa.string()), "view": pa.array([], pa.string()),
                         "position": pa.array([], pa.float64()),
                         "params_key": pa.array([], pa.string())})
    return read_table(directory, columns=["sample_id", "view", "position", "params_key"])


def available_positions(directory: str | Path) -> dict[str, float]:
    """View name -> position over a generated-view folder."""
    idx = view_index(directory)
    names = idx.column("view").to_pylist()
    pos = idx.column("position").to_pylist()
    return dict(zip(names, pos))


def wide_views(directory: str | Path, views: Sequence[ViewSpec]) -> pa.Table:
    """Pivot generated-view shards into ``sample_id`` + one PNG column per requested view.

    A view is matched by name, else by position (within 1e-6), so ``c`` written by one run
    and ``p0.5000`` asked by another meet. Raises :class:`MissingViewError` naming what is missing.
    """
    table = read_table(directory, columns=["sample_id", "view", "position", "image"])
    names = pc.unique(table.column("view")).to_pylist()
    positions = {}
    for name in names:
        mask = pc.equal(table.column("view"), name)
        positions[name] = table.filter(mask).column("position")[0].as_py()
    out: pa.Table | None = None
    missing = []
    for spec in views:
        if not spec.is_generated:
            continue
        match = spec.name if spec.name in positions else next(
            (n for n, s in positions.items() if abs(s - spec.position) < 1e-6), None
        )
        if match is None:
            missing.append(f"{spec.name} (s={spec.position:g})")
            continue
        sub = table.filter(pc.equal(table.column("view"), match)).select(["sample_id", "image"])
        sub = sub.rename_columns(["sample_id", spec.name])
        out = sub if out is None else out.join(sub, "sample_id", join_type="inner")
    if missing:
        have = ", ".join(f"{n} (s={s:g})" for n, s in sorted(positions.items())) or "none"
        raise MissingViewError(
            f"{directory}: generated views missing: {', '.join(missing)}; available: {have}"
        )
    if out is None:
        return pa.table({"sample_id": pa.array([], pa.string())})
    return out


def join_views(stereo: pa.Table, wide: pa.Table, where: str = "") -> pa.Table:
    """Attach the view columns of ``wide`` to ``stereo`` rows by ``sample_id`` (inner join).

    Raises :class:`MissingViewError` when a stereo sample has no generated views at all.
    """
    extra = [c for c in wide.column_names if c != "sample_id"]
    if not extra:
        return stereo
    drop = [c for c in extra if c in stereo.column_names]
    joined = stereo.drop_columns(drop).join(wide, "sample_id", join_type="inner")
    if joined.num_rows != stereo.num_rows:
        have = set(wide.column("sample_id").to_pylist())
        lost = [s for s in stereo.column("sample_id").to_pylist() if s not in have]
        raise MissingViewError(
            f"{where or 'views'}: {len(lost)} sample(s) have no generated views, e.g. {lost[:3]}"
        )
    return joined


def check_oracle_columns(stereo: pa.Table, views: Iterable[ViewSpec], where: str = "") -> None:
    """The synthetic set's rendered views are the oracle source: every view must be a column."""
    missing = [v.name for v in views if v.is_generated and v.name not in stereo.column_names]
    if missing:
        raise MissingViewError(
            f"{where or 'shards'}: no rendered column for view(s) {', '.join(missing)} "
            f"(oracle views exist only on the synthetic set: {', '.join(SYNTHETIC_VIEW_COLUMNS)})"
        )


def write_oracle_views(stereo_dir: str | Path, output: str | Path, views: Sequence[str],
                       limit: int = 0) -> Path:
    """Write the synthetic set's rendered views as a generated-view folder (generator
    ``oracle``): the generated path then sees exactly the ground-truth pixels, which separates
    the view source from everything else in an experiment. ``limit``: first N samples only."""
    table = read_table(stereo_dir)
    check_oracle_columns(table, [get_view(v) for v in views], str(stereo_dir))
    with ShardWriter(output, VIEW_SCHEMA) as writer:
        for row in table.slice(0, limit or None).to_pylist():
            for name in views:
                writer.write(view_row(row["sample_id"], name, get_view(name).position, row[name],
                                      row["height"], row["width"], "oracle", 0, "none", 0, "oracle"))
    return Path(output)
