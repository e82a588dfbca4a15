"""Stage-2 data in plain pyarrow: stereo shards and their views, splits, examples, row batches.

An *example* is one decoded, not yet batched sample: a dict with ``sample_id``, ``left``,
``right`` (uint8 ``(H, W, 3)``), ``views`` ``{s: uint8 (H, W, 3)}`` (``views[1.0] is right``
when the real right view is used), ``disp_left`` / ``disp_right`` (float32 ``(H, W)`` or
None) and, decoded with the ground truth, the optional ``mask_occ`` / ``mask_oof`` /
``depth_gt`` / ``focal_baseline`` of the shard row. :func:`decode_example` builds one from a
shard row; :mod:`dms_ray.depth.batch` crops and batches them.

Row batches (:data:`Rows`) are lists of shard-row dicts (``left``, ``right`` and the view
columns of :func:`view_columns`); :func:`endless_batches` turns any per-epoch source of them
into the endless iterator the training loop consumes (:func:`table_batches` here, the Ray Data
shard in :mod:`dms_ray.distributed.train_depth`).

``data.path``, ``data.val_path`` and ``data.views`` are local folders or object-store URIs
(``s3://…``): the shards and view parts are listed and read through
:mod:`dms_ray.data.storage` (pyarrow filesystems), never as local paths.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from dms_ray.data import storage
from dms_ray.data.codec import decode_png, disp_from_bytes
from dms_ray.data.shards import STEREO_COLUMNS, ShardError, decode_eval_gt, read_table
from dms_ray.data.storage import Location
from dms_ray.data.views_io import MissingViewError, check_oracle_columns, join_views, wide_views
from dms_ray.depth.config import ORACLE, DepthConfig
from dms_ray.views import ViewSpec

log = logging.getLogger(__name__)

Example = dict[str, Any]
Rows = list[dict[str, Any]]


class DepthDataError(ValueError):
    """Training data that cannot be used as configured (names the folder and the problem)."""


class TrainingInputError(ValueError):
    """A sample or batch that cannot be used for stage-2 training (names the sample)."""


def view_columns(specs: Iterable[ViewSpec]) -> dict[str, float]:
    """Column of each view in the joined table -> position: ``r`` is the ``right`` column."""
    return {("right" if s.name == "r" else s.name): float(s.position) for s in specs}


# --------------------------------------------------------------------------------------------
# tables: shards, splits, views
# --------------------------------------------------------------------------------------------


def _split(table: pa.Table, split: str) -> pa.Table:
    return table.filter(pc.equal(table.column("split"), split))


def read_stereo(cfg: DepthConfig, path: str | None = None) -> pa.Table:
    """The stereo shards of ``data.path`` (or ``path``), checked to be stereo shards with a
    split column."""
    if not cfg.data.path and not path:
        raise DepthDataError("no training data: pass --data SHARDS")
    path = storage.location(path or cfg.data.path)
    try:
        stereo = read_table(path)
    except ShardError as exc:
        raise DepthDataError(str(exc)) from exc
    missing_cols = [c for c in ("sample_id", "left", "right", "split") if c not in stereo.column_names]
    if missing_cols:
        raise DepthDataError(f"{path}: not stereo shards (no column(s) {missing_cols})")
    return stereo


def val_table(cfg: DepthConfig, stereo: pa.Table | None = None) -> pa.Table:
    """The first ``data.max_val`` rows of the validation split (stereo columns, GT included),
    from ``data.val_path`` when set (``stereo``, the training shards, is then not used)."""
    if cfg.data.val_path:
        stereo = read_stereo(cfg, cfg.data.val_path)
    stereo = read_stereo(cfg) if stereo is None else stereo
    val = select_split(stereo, cfg.data.val_split, "data.val_split",
                       cfg.data.val_path or cfg.data.path)
    val = val.select([c for c in STEREO_COLUMNS if c in val.column_names])
    return val.slice(0, cfg.data.max_val) if cfg.data.max_val else val


def in_order_of(table: pa.Table, reference: pa.Table) -> pa.Table:
    """``table``'s rows in ``reference``'s ``sample_id`` order. A hash join (Arrow's
    ``Table.join``) may return rows in any order, differently run to run on tables of many
    batches: without this, a row trained with generated views would see other batches than
    the r-only row of the same seed (the paired design of ``dms_ray.reproduce``)."""
    ref = reference.column("sample_id").combine_chunks()
    pos = pc.index_in(table.column("sample_id"), value_set=ref)
    return table.take(pc.sort_indices(pos))


def select_split(table: pa.Table, split: str, key: str, where: Location) -> pa.Table:
    """The rows of ``split``; none is an error naming the split, the config key that chose
    it and the splits the data has."""
    rows = _split(table, split)
    if rows.num_rows == 0:
        found = sorted(set(table.column("split").to_pylist()) - {None})
        raise DepthDataError(f"{where}: no rows in split {split!r} ({key}; the shards hold "
                             f"{', '.join(map(repr, found)) or 'no split'})")
    return rows


def load_tables(cfg: DepthConfig) -> tuple[pa.Table, pa.Table, dict[str, float]]:
    """Train split with the views attached, val split with ground truth, view columns.

    Raises :class:`MissingViewError` (a view not in the source), :class:`DepthDataError`
    (no shards, no training rows) before any training starts.
    """
    path = storage.location(cfg.data.path)
    specs = cfg.view_specs
    generated = [s for s in specs if s.is_generated]
    stereo = read_stereo(cfg)
    train = select_split(stereo, cfg.data.train_split, "data.train_split", path)
    val = val_table(cfg, stereo)
    if generated:
        if cfg.data.views == ORACLE:
            check_oracle_columns(train, generated, where=str(path))
        else:
            views_dir = views_folder(cfg.data.views, generated)
            joined = join_views(train, wide_views(views_dir, generated), where=str(views_dir))
            train = in_order_of(joined, train)
    cols = view_columns(specs)
    keep = [c for c in ("sample_id", "left", "right", "height", "width") if c in train.column_names]
    keep += [c for c in cols if c != "right"]
    return train.select(keep), val, cols


def views_folder(views: Location, needed: Iterable[ViewSpec]) -> Location:
    """The generated-view folder ``data.views`` names: the folder of parts itself, or
    ``jobs/generate.py``'s OUTPUT holding it as ``views/`` (local or a URI). None there is a
    :class:`MissingViewError` naming the ``needed`` views."""
    folder = storage.location(views)
    if storage.is_dir(folder) and not storage.list_files(folder) \
            and storage.is_dir(storage.join(folder, "views")):
        folder = storage.join(folder, "views")  # jobs/generate.py's OUTPUT folder was named
    if not storage.exists(folder):
        raise MissingViewError(f"{folder}: generated-view folder not found "
                               f"(views {', '.join(s.name for s in needed)} needed)")
    return folder


# --------------------------------------------------------------------------------------------
# examples
# --------------------------------------------------------------------------------------------


def decode_example(row: Mapping[str, Any], view_columns: Mapping[str, float],
                   with_gt: bool = False) -> Example:
    """A shard row (PNG bytes) -> an example (see the module docstring).

    Args:
        row: ``sample_id``, ``left``, ``right``, ``height``, ``width`` and the view columns;
            ``disp_left`` / ``disp_right`` (raw float32) read when ``with_gt``.
        view_columns: column name -> baseline position s, e.g. ``{"right": 1.0, "ll": -1.0}``
            (the right image is the column ``right``; generated/oracle views are named by view).
    """
    sid = str(row.get("sample_id", "?"))
    left = decode_png(row["left"], f"sample {sid} left")
    right = decode_png(row["right"], f"sample {sid} right")
    if left.shape != right.shape:
        raise TrainingInputError(f"sample {sid}: left {left.shape} and right {right.shape} differ")
    views: dict[float, np.ndarray] = {}
    for column, s in view_columns.items():
        if column == "right":
            views[float(s)] = right
            continue
        raw = row.get(column)
        if raw is None:
            raise TrainingInputError(f"sample {sid}: no image in view column {column!r}")
        img = decode_png(raw, f"sample {sid} view {column}")
        if img.shape != left.shape:
            raise TrainingInputError(
                f"sample {sid}: view {column} is {img.shape[:2]}, left is {left.shape[:2]}")
        views[float(s)] = img
    ex: Example = {"sample_id": sid, "left": left, "right": right, "views": views,
                   "disp_left": None, "disp_right": None}
    if with_gt:
        h, w = left.shape[:2]
        for name in ("disp_left", "disp_right"):
            raw = row.get(name)
            if raw is not None:
                ex[name] = disp_from_bytes(raw, h, w, f"sample {sid} {name}")
        ex.update(decode_eval_gt(row, h, w, f"sample {sid}"))  # masks, depth_gt, f·B (or None)
    return ex


def decode_val(table: pa.Table) -> list[Example]:
    """Validation rows -> examples with ground truth (rows without ``disp_left`` are kept but
    skipped by :func:`dms_ray.depth.evaluation.evaluate`)."""
    return [decode_example(row, {}, with_gt=True) for row in table.to_pylist()]


def val_examples(cfg: DepthConfig) -> list[Example]:
    """The decoded validation frames of ``cfg`` (read from ``data.path``)."""
    return decode_val(val_table(cfg))


# --------------------------------------------------------------------------------------------
# row batches
# --------------------------------------------------------------------------------------------


def endless_batches(epoch: Callable[[int], Iterable[Rows]], start_epoch: int = 0,
                    empty: str = "an epoch gave no batch") -> Iterator[Rows]:
    """Endless epochs of row batches: ``epoch(e)`` gives the batches of epoch ``e``
    (``start_epoch``, ``start_epoch + 1``, …). An epoch without a batch raises
    :class:`DepthDataError` with the message ``empty`` (it would loop forever)."""
    e = start_epoch
    while True:
        n = 0
        for rows in epoch(e):
            n += 1
            yield rows
        if n == 0:
            raise DepthDataError(empty)
        e += 1


def fill_rows(rows: Rows, batch_size: int, rng: np.random.Generator) -> Rows:
    """A batch of ``batch_size`` from fewer rows, drawn with replacement but balanced: every row
    ``batch_size // len(rows)`` or one more times, in random order."""
    if not rows:
        raise DepthDataError("no training rows to fill a batch from")
    reps, rest = divmod(batch_size, len(rows))
    idx = np.concatenate([np.tile(np.arange(len(rows)), reps),
                          rng.choice(len(rows), rest, replace=False)])
    return [rows[int(i)] for i in rng.permutation(idx)]


def warn_small(where: str, n: int, batch_size: int) -> None:
    log.warning("%s holds %d training rows, fewer than a batch of %d: every batch repeats rows "
                "(drawn with replacement) to fill it", where, n, batch_size)


def table_batches(table: pa.Table, batch_size: int, seed: int, start_epoch: int = 0
                  ) -> Iterator[Rows]:
    """In-process data: endless epochs of shuffled row batches (last partial batch dropped).

    A table smaller than one batch gives one filled batch per epoch (:func:`fill_rows`)."""
    if table.num_rows == 0:
        raise DepthDataError(f"no training rows for a batch of {batch_size}")
    small = table.num_rows < batch_size
    if small:
        warn_small("the training split", table.num_rows, batch_size)

    def epoch(e: int) -> Iterator[Rows]:
        rng = np.random.default_rng([seed, e])
        order = rng.permutation(table.num_rows)
        if small:
            yield fill_rows(table.take(order).to_pylist(), batch_size, rng)
            return
        for i in range(0, len(order) - batch_size + 1, batch_size):
            yield table.take(order[i:i + batch_size]).to_pylist()

    yield from endless_batches(epoch, start_epoch)


__all__ = [
    "DepthDataError", "Example", "Rows", "TrainingInputError", "decode_example", "decode_val",
    "endless_batches", "fill_rows", "in_order_of", "load_tables", "read_stereo", "select_split",
    "table_batches", "val_examples", "val_table", "view_columns", "views_folder",
]


# --------------------------------------------------------------------------------------------
# a generated-view folder as multi-view samples, for users' own training code
# --------------------------------------------------------------------------------------------


class MultiViewDataset:
    """Stereo shards joined with a generated-view folder, one decoded example per sample.

    ``views_dir``: a generation job's ``OUTPUT/views`` (or any folder in that layout);
    ``stereo_dir``: the stereo shards it was generated from; ``views``: the view names or
    positions to attach (``"ll"``, ``"c"``, ``"p0.75"``, …: matched by name, else by position).
    Item ``i`` is an example (module docstring): ``views`` maps each position ``s`` to its
    image, the real right view at ``1.0`` included. A ``torch.utils.data.Dataset`` by protocol
    (``__len__`` / ``__getitem__``); batch with ``collate_fn=dms_ray.depth.batch.collate``.
    """

    def __init__(self, views_dir: str | Path, stereo_dir: str | Path, views: Iterable[str],
                 split: str | None = None, with_gt: bool = True) -> None:
        from dms_ray.views import parse_views

        specs = [v for v in parse_views(list(views)) if v.is_generated]
        stereo = read_table(stereo_dir)
        if split is not None:
            stereo = stereo.filter(pc.equal(stereo.column("split"), split))
        self.table = join_views(stereo, wide_views(views_dir, specs), where=str(views_dir))
        self.columns = {"right": 1.0, **{v.name: v.position for v in specs}}
        self.with_gt = with_gt

    def __len__(self) -> int:
        return self.table.num_rows

    def __getitem__(self, i: int) -> Example:
        if not 0 <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} samples")
        return decode_example(self.table.slice(i, 1).to_pylist()[0], self.columns, self.with_gt)


def read_multiview(views_dir: str | Path, stereo_dir: str | Path, views: Iterable[str],
                   split: str | None = None, with_gt: bool = True) -> list[Example]:
    """Every sample of :class:`MultiViewDataset`, decoded, as a list."""
    ds = MultiViewDataset(views_dir, stereo_dir, views, split, with_gt)
    return [ds[i] for i in range(len(ds))]
