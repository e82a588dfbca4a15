"""What a job was given as input: stereo shards, a bundled sample name, or a dataset folder.

:func:`detect_dataset` names the kind, :func:`list_shard_input` maps sample ids to their
shard files (an unreadable file becomes an error row, never a crash), and
:func:`bundled_sample_shards` writes a bundled sample set as shards once and reuses them.
"""

from __future__ import annotations

from pathlib import Path

from dms_ray.data import storage
from dms_ray.data.sample_ids import SampleIdError, check_sample_id
from dms_ray.data.shards import ShardError, part_files

LAYOUT_NAMES = "kitti2012, kitti2015, kitti_raw, flyingthings3d, sintel, middlebury2014"


def detect_dataset(input_path: str) -> str:
    """``auto``: Parquet files -> shards; a bundled sample name -> sample; ``left/`` + ``right/``
    folders -> the generic layout. Anything else needs ``--dataset``. A URI (``s3://…``) must
    hold Parquet shards: dataset layouts are read from local (or shared) folders only."""
    from dms_ray.data.sample import SAMPLE_DATASETS

    if storage.is_uri(input_path):
        try:
            if part_files(input_path):
                return "shards"
        except ShardError:
            raise FileNotFoundError(f"{input_path}: input not found") from None
        raise ValueError(f"{input_path}: no Parquet shards (a URI input must hold stereo shards; "
                         f"dataset layouts are read from local or shared folders)")
    path = Path(input_path)
    if path.is_file() and path.suffix == ".parquet" or path.is_dir() and part_files(path):
        return "shards"
    if not path.exists() and input_path.lower() in SAMPLE_DATASETS:
        return "sample"
    if (path / "left").is_dir() and (path / "right").is_dir():
        return "generic"
    if not path.exists():
        names = ", ".join(SAMPLE_DATASETS)
        raise FileNotFoundError(f"{path}: input not found (nor a bundled sample: {names})")
    raise ValueError(f"{path}: no Parquet shards and no left/ + right/ folders; name the layout "
                     f"with --dataset ({LAYOUT_NAMES})")


def list_shard_input(path: storage.Location, pixels: dict[str, int] | None = None
                     ) -> tuple[dict[str, str], list[str], list[dict[str, str]]]:
    """Each sample's shard file (sample_id -> path), the sample ids in file order, and one error
    row per unreadable file, per unusable id (``dms_ray.data.sample_ids``) and per repeated
    copy of an id (naming both files; the first copy is the one generated). ``pixels``, if
    given, is filled with each listed sample's ``height x width`` from the same read (what
    :func:`~dms_ray.generate.plan.work_units` sizes units by)."""
    sources: dict[str, str] = {}
    ids: list[str] = []
    errors: list[dict[str, str]] = []
    files = part_files(path)
    for f in files:
        try:
            table = storage.read_parquet(f, columns=["sample_id", "height", "width"]
                                         if pixels is not None else ["sample_id"])
            found = table.column("sample_id").to_pylist()
            sizes = ([int(h or 0) * int(w or 0) for h, w in zip(table.column("height").to_pylist(),
                                                                 table.column("width").to_pylist())]
                     if pixels is not None else [0] * len(found))
        except Exception as exc:  # pyarrow raises several types for a corrupt file
            errors.append({"sample_id": str(f), "stage": "read",
                           "message": f"{f}: unreadable Parquet shard: {exc}"})
            continue
        for sid, size in zip(found, sizes):
            try:
                check_sample_id(sid, str(f))
            except SampleIdError as exc:  # an error row (escaped id), the rest go on
                errors.append({"sample_id": ascii(sid), "stage": "read", "message": str(exc)})
                continue
            if sid in sources:  # the first copy is generated, each later one is an error row
                errors.append({"sample_id": sid, "stage": "read", "message":
                               f"duplicate sample_id {sid!r}: in {sources[sid]} and again in {f} "
                               f"(this copy skipped)"})
                continue
            ids.append(sid)
            sources[sid] = str(f)
            if pixels is not None:
                pixels[sid] = size
    if not files:
        raise ShardError(f"{path}: no .parquet shard files")
    return sources, ids, errors


def bundled_sample_shards(name: str, folder: storage.Location) -> storage.Location:
    """Shards of a bundled sample set (``dms_ray.data.sample``), written once and reused (on an
    object store: written locally, then each file uploaded in one PUT)."""
    from dms_ray.data.sample import sample_dataset
    from dms_ray.data.shards import write_stereo_shards

    if not storage.list_files(folder):
        samples = sample_dataset(name)
        extra = sorted({v for s in samples for v in (s.views or {})})  # rendered GT views
        if not storage.is_uri(folder):
            write_stereo_shards(samples, folder, overwrite=True, extra_views=extra)
            return storage.location(folder)
        import tempfile

        with tempfile.TemporaryDirectory(prefix="dms-sample-") as tmp:
            writer = write_stereo_shards(samples, tmp, overwrite=True, extra_views=extra)
            for f in writer.files:
                storage.write_bytes(storage.join(folder, f.name), f.read_bytes())
    return storage.location(folder)
