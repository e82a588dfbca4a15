"""Data and views of a sweep: the stereo shards and view source (:func:`prepare_data`), the
views every trial needs checked before any trial starts (:func:`check_views`), missing ones
generated once (:func:`generate_missing_views`), and the generator provenance per view.

The shards and the view source may be object-store URIs (``s3://…``): they stay strings and
are listed and read through :mod:`dms_ray.data.storage`, never resolved as local paths."""

from __future__ import annotations

import dataclasses
import logging
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dms_ray.data import storage
from dms_ray.data.storage import Location
from dms_ray.sweep.config import (
    GENERATED,
    ORACLE,
    SweepConfig,
    SweepError,
    Variant,
    resolve_location,
)
from dms_ray.views import ViewSpec, parse_views

log = logging.getLogger(__name__)


def prepare_data(cfg: SweepConfig, base: Any, root: Location) -> tuple[Location, str]:
    """(stereo shards, view source): the sweep's, else the depth config's, else a synthetic set
    rendered into ``OUTPUT/data`` (reused when it exists) with its oracle views. A URI stays a
    URI (:func:`resolve_location`). The synthetic set is rendered into a local folder only: an
    output on an object store needs ``data.path`` (:class:`SweepError` otherwise)."""
    from dms_ray.data.shards import part_files
    from dms_ray.data.synthetic_set import write_synthetic_shards

    path = cfg.data.path or base.data.path
    views = cfg.data.views or base.data.views or ORACLE
    if path:
        stereo = storage.location(resolve_location(path))
        if not storage.exists(stereo) or (storage.is_dir(stereo) and not part_files(stereo)):
            raise SweepError(f"data.path {path}: no stereo shards at {stereo}")
    elif storage.is_uri(root):
        raise SweepError(f"output {root}: the synthetic set is rendered into a local "
                         f"OUTPUT/data, not an object store; give data.path (shards, may be "
                         f"s3://…) or a local output")
    else:
        s = cfg.data.synthetic
        stereo = Path(root) / "data" / f"synthetic_{s.height}x{s.width}_n{s.num}_seed{s.seed}"
        if not (stereo.is_dir() and part_files(stereo)) or not _has_every_view(stereo):
            shutil.rmtree(stereo, ignore_errors=True)  # absent, or rendered with fewer views
            log.info("rendering %d synthetic scenes (%dx%d) into %s", s.num, s.height, s.width,
                     stereo)
            write_synthetic_shards(stereo, s.num, s.height, s.width, seed=s.seed,
                                   val_fraction=s.val_fraction)
    if views == GENERATED:
        views = str(storage.join(root, "generated", "views"))
    elif views != ORACLE:
        views = resolve_location(views)
        if storage.is_dir(views) and not storage.list_files(views) \
                and storage.is_dir(storage.join(views, "views")):
            views = str(storage.join(views, "views"))  # a generation job's OUTPUT, as stage 2
    return stereo, views


def _first_schema_names(stereo: Location) -> set[str]:
    """The column names of the first shard file (its footer only)."""
    from dms_ray.data.shards import part_files

    return set(storage.read_schema(part_files(stereo)[0]).names)


def _has_every_view(stereo: Path) -> bool:
    """Whether a rendered synthetic set has every rendered-view column of this version."""
    from dms_ray.data.shards import SYNTHETIC_VIEW_COLUMNS

    return set(SYNTHETIC_VIEW_COLUMNS) <= _first_schema_names(stereo)


def needed_views(rows: Sequence[Variant]) -> list[ViewSpec]:
    """The generated / rendered views any row uses, one per position, in first-use order."""
    out: list[ViewSpec] = []
    for row in rows:
        for spec in parse_views(list(row.use)):
            if spec.is_generated and not any(abs(spec.position - o.position) < 1e-6 for o in out):
                out.append(spec)
    return out


def train_sample_ids(stereo: Location, split: str) -> list[str]:
    """``sample_id`` of the stereo shards' training split (two small columns read)."""
    import pyarrow.compute as pc

    from dms_ray.data.shards import ShardError, read_table

    try:
        table = read_table(stereo, columns=["sample_id", "split"])
    except (ShardError, KeyError, ValueError) as exc:
        raise SweepError(f"{stereo}: not stereo shards with sample_id and split: {exc}") from exc
    ids = table.filter(pc.equal(table.column("split"), split)).column("sample_id").to_pylist()
    if not ids:
        raise SweepError(f"{stereo}: no rows in split {split!r}")
    return ids


def check_views(stereo: Location, views: str, needed: Sequence[ViewSpec], split: str = "train"
                ) -> list[ViewSpec]:
    """The views of ``needed`` that the view source lacks (for any training sample).

    oracle: every view must be a rendered column of the stereo shards (only the synthetic set
    has them); a generated-view folder: matched by name, else by position (within 1e-6, as
    :func:`dms_ray.data.views_io.wide_views` matches), for every training ``sample_id``.
    """
    if not needed:
        return []
    if views == ORACLE:
        columns = _first_schema_names(stereo)
        return [s for s in needed if s.name not in columns]
    from dms_ray.data.views_io import view_index

    ids = set(train_sample_ids(stereo, split))
    index = view_index(views)
    names = index.column("view").to_pylist()
    have: dict[str, set[str]] = {}
    pos: dict[str, float] = {}
    for sid, name, p in zip(index.column("sample_id").to_pylist(), names,
                            index.column("position").to_pylist()):
        have.setdefault(name, set()).add(sid)
        pos[name] = float(p)
    missing = []
    for spec in needed:
        match = spec.name if spec.name in have else next(
            (n for n, p in pos.items() if abs(p - spec.position) < 1e-6), None)
        if match is None or not ids <= have[match]:
            missing.append(spec)
    return missing


def missing_view_message(stereo: Location, views: str, missing: Sequence[ViewSpec],
                         available: Mapping[str, float]) -> str:
    what = ", ".join(f"{s.name} (s={s.position:g})" for s in missing)
    if views == ORACLE:
        from dms_ray.data.shards import SYNTHETIC_VIEW_COLUMNS

        return (f"{stereo}: oracle view source has no rendered column for {what} (only the "
                f"synthetic set has rendered views: {', '.join(SYNTHETIC_VIEW_COLUMNS)}; a set "
                f"rendered before ll_star / rr_star existed lacks those two: render it again "
                f"with jobs/make_synthetic.py)")
    have = ", ".join(f"{n} (s={p:g})" for n, p in sorted(available.items())) or "none"
    return (f"{views}: generated views missing (for some or all training samples of {stereo}): "
            f"{what}; available: {have}. Run with --generate-missing to generate them first.")


def generate_missing_views(cfg: SweepConfig, stereo: Location, views_dir: Location,
                           missing: Sequence[ViewSpec], tracking_uri: str) -> Any:
    """One pass of the generation pipeline for the missing views, written to ``views_dir``
    (which must be ``<generate output>/views``, the pipeline's layout; a URI too)."""
    from dms_ray.distributed.generate import run_generate

    if storage.name(views_dir) != "views":
        raise SweepError(f"{views_dir}: --generate-missing writes OUTPUT/views of the generation "
                         f"job; name the views folder '<something>/views'")
    gen = dataclasses.replace(
        cfg.generate, input=str(stereo), dataset="shards", output=str(storage.parent(views_dir)),
        views=tuple(s.name for s in missing),
        tracking=dataclasses.replace(cfg.generate.tracking, tracking_uri=tracking_uri))
    log.info("generating %s for %s into %s", ",".join(gen.views), stereo, views_dir)
    summary = run_generate(gen, progress=False)
    log.info(summary.line())
    return summary


def generator_by_view(views: str, needed: Sequence[ViewSpec]) -> dict[str, str]:
    """View name -> the ``generator`` provenance of its images (``oracle`` for rendered views;
    comma-joined if a folder mixes several)."""
    from dms_ray.data.shards import read_table

    if views == ORACLE or not needed:
        return {s.name: ORACLE for s in needed}
    table = read_table(views, columns=["view", "position", "generator"])
    found: dict[str, set[str]] = {s.name: set() for s in needed}
    for name, p, gen in zip(*(table.column(c).to_pylist() for c in table.column_names)):
        for s in needed:
            if s.name == name or abs(s.position - p) < 1e-6:
                found[s.name].add(str(gen))
    return {k: ",".join(sorted(v)) or "unknown" for k, v in found.items()}


def trial_generator(specs: Sequence[ViewSpec], by_view: Mapping[str, str]) -> str:
    """The generator id(s) of the views one trial uses (``none`` when it uses only ``r``)."""
    ids = sorted({g for s in specs if s.is_generated
                  for g in by_view.get(s.name, "unknown").split(",")})
    return ",".join(ids) or "none"
