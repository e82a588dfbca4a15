"""What the generation job leaves in ``OUTPUT``: view parts, the errors table, the summary.

``OUTPUT/views/part-<digest>.parquet`` holds one actor batch. Its name is the digest of what it
holds (the sorted ``(sample_id, view, params_key)`` of its rows), and it is written whole under
that name (locally: a temporary name renamed; on an object store: one PUT, atomic per object),
so a batch that Ray runs again (a restarted actor, a lost node) rewrites the same file instead
of adding a second one. ``OUTPUT`` may be a local folder or a URI (``s3://…``): every function
here goes through :mod:`dms_ray.data.storage`, and resume and the counts come from listing.
:func:`remove_duplicate_views` is the final check that keeps exactly one row per
``(sample_id, view)`` (earlier runs of older versions could leave more); :func:`views_on_disk`
is what the summary counts.

``OUTPUT/errors/`` (``errors.parquet`` + ``errors.csv``: this run's failures),
``OUTPUT/summary.json`` (with :func:`stage_seconds`: where the time went) and the one-line
summary the job prints complete the folder.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import pyarrow as pa
import pyarrow.dataset as pads

from dms_ray.data import storage
from dms_ray.data.shards import VIEW_SCHEMA
from dms_ray.data.storage import Location

log = logging.getLogger(__name__)

ERROR_SCHEMA = pa.schema([("sample_id", pa.string()), ("stage", pa.string()), ("message", pa.string())])

#: Seconds a unit spent in each phase (``dms_ray.generate.stages``: each status row carries its
#: share of its unit's): reading and decoding the inputs (a CPU task), waiting for the actor's
#: sampler, sampling, PNG encoding, the Parquet part, the optional PNG tree and pictures.
TIMING_FIELDS = ("decode_s", "wait_s", "sample_s", "encode_s", "write_s", "extras_s")


def part_name(keys: Iterable[tuple[str, str, str]]) -> str:
    """``part-<digest>.parquet`` from the ``(sample_id, view, params_key)`` a part holds."""
    text = json.dumps(sorted(keys))
    return f"part-{hashlib.sha256(text.encode()).hexdigest()[:24]}.parquet"


def write_part(directory: Location, rows: list[dict[str, Any]]) -> Location:
    """One Parquet part named by its content, written whole (locally renamed into place, on an
    object store one PUT): an existing part of the same name holds the same views and is
    replaced by an identical file."""
    storage.make_dirs(directory)
    path = storage.join(directory, part_name((r["sample_id"], r["view"], r["params_key"])
                                             for r in rows))
    storage.write_parquet(pa.Table.from_pylist(rows, schema=VIEW_SCHEMA), path)
    return path


QUARANTINE = "quarantine"


KEY_COLUMNS = ["sample_id", "view", "params_key"]
SCAN_CHUNK = 1000  # parts read per pyarrow.dataset scan
PartKeys = list[tuple[Location, list[tuple[tuple[str, str], str]]]]


def _read_all_keys(files: list[Location]) -> PartKeys | None:
    """Every part's ``((sample_id, view), params_key)`` rows, in one multi-threaded read of all
    files (``pyarrow.dataset``: one scan instead of a read per part, ~0.3 ms per part on 2
    cores); None when a file cannot be read or lacks the columns (then the per-file path
    sorts them out)."""
    if not files:
        return []
    fs, _ = storage.resolve(files[0])
    paths = [storage.resolve(f)[1] for f in files]
    by_path: dict[str, list[tuple[tuple[str, str], str]]] = {p: [] for p in paths}
    for start in range(0, len(paths), SCAN_CHUNK):  # bounded memory: a chunk of files at once
        try:
            table = pads.dataset(paths[start:start + SCAN_CHUNK], filesystem=fs,
                                 format="parquet").to_table(columns=[*KEY_COLUMNS, "__filename"])
        except (pa.ArrowException, OSError):
            return None
        if table.num_rows and table.column("sample_id").null_count:
            return None  # a part of another schema
        for sid, view, key, fname in zip(*(table.column(c).to_pylist()
                                           for c in [*KEY_COLUMNS, "__filename"])):
            by_path[fname].append(((sid, view), key))
    return [(f, by_path[p]) for f, p in zip(files, paths)]


def part_keys(views_dir: Location) -> PartKeys:
    """Each part of ``views_dir`` (in name order) with its ``((sample_id, view), params_key)``
    rows, in order. Run :func:`quarantine_foreign_parts` first: an unreadable part raises."""
    return part_keys_of(storage.list_files(views_dir))


def part_keys_of(files: list[Location]) -> PartKeys:
    """:func:`part_keys` of the given parts (one scan; file by file when it fails)."""
    fast = _read_all_keys(files)
    if fast is not None:
        return fast
    out: PartKeys = []
    for f in files:
        t = storage.read_parquet(f, columns=KEY_COLUMNS)
        out.append((f, list(zip(zip(t.column("sample_id").to_pylist(),
                                    t.column("view").to_pylist()),
                                t.column("params_key").to_pylist()))))
    return out


def quarantine_foreign_parts(views_dir: Location) -> list[dict[str, str]]:
    """Move every ``views_dir`` Parquet file that is not a readable view part (corrupt, not
    Parquet, another schema) to ``OUTPUT/quarantine/`` and return an error row for each. Its
    samples then count as missing, so this run generates them again. Call it holding the
    folder's lease (a live job's part is never half-visible: parts are renamed into place, or
    one PUT each on an object store). On an object store the move is a copy then a delete."""
    rows: list[dict[str, str]] = []
    views_dir = storage.location(views_dir)
    files = storage.list_files(views_dir)
    if not files or _read_all_keys(files) is not None:
        return rows  # every part reads with the key columns (the usual case: one scan)
    wanted = set(VIEW_SCHEMA.names)
    for f in files:
        try:
            names = set(storage.read_schema(f).names)
            problem = "" if wanted <= names else (
                f"not a view part: it lacks the columns {sorted(wanted - names)}")
            if not problem:
                storage.read_parquet(f, columns=["sample_id", "view", "params_key"])
        except (pa.ArrowException, OSError) as exc:
            problem = f"unreadable Parquet ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})"
        if not problem:
            continue
        fname = storage.name(f)
        stem, dot, suffix = fname.rpartition(".")
        folder = storage.join(storage.parent(views_dir), QUARANTINE)
        target_name = fname
        while storage.exists(storage.join(folder, target_name)):
            stem = f"{stem}.again"
            target_name = f"{stem}{dot}{suffix}"
        storage.make_dirs(folder)
        storage.move(f, storage.join(folder, target_name))
        rows.append({"sample_id": "", "stage": "quarantine",
                     "message": f"views/{fname}: {problem}; moved to {QUARANTINE}/{target_name}, "
                                f"its samples are generated again"})
    return rows


def views_on_disk(views_dir: Location) -> dict[tuple[str, str], list[str]]:
    """(sample_id, view) -> the params_key of every row that holds it (more than one = a
    duplicate), from listing ``views_dir``. Run :func:`quarantine_foreign_parts` first: an
    unreadable part raises here."""
    out: dict[tuple[str, str], list[str]] = {}
    for _, here in part_keys(views_dir):
        for pair, key in here:
            out.setdefault(pair, []).append(key)
    return out


def remove_duplicate_views(views_dir: Location, keys: dict[str, str] | None = None) -> int:
    """Keep one row per ``(sample_id, view)``: the first (in part-name order) made with this
    run's recipe (``keys``: view -> params_key), else the first. Parts holding a row not kept
    are rewritten without it (whole, under the same name) or removed when nothing is left.
    Returns the number of rows removed."""
    return scan_views(views_dir, keys)[1]


def scan_views(views_dir: Location, keys: dict[str, str] | None = None
               ) -> tuple[list[dict[str, str]], int, dict[tuple[str, str], str]]:
    """One scan of ``views_dir``: quarantine foreign or corrupt parts
    (:func:`quarantine_foreign_parts`, only when the scan meets one), remove duplicates as
    :func:`remove_duplicate_views` does and say what is left:
    ``(quarantine error rows, rows removed, (sample_id, view) -> params_key)``.

    The parts' keys come from the key index (:data:`INDEX_NAME`) where it still describes a
    part (same name, size and modification time), and from one read of the other parts; the
    index is then written again for what is on disk. Call it holding the folder's lease."""
    keys = keys or {}
    infos = _part_infos(views_dir)
    cached = _read_index(views_dir, infos)
    new = [f for f, base, _ in infos if base not in cached]
    fresh = _read_all_keys(new)
    quarantined: list[dict[str, str]] = []
    if fresh is None:  # a part the fast read cannot take: sort them out, then read the rest
        quarantined = quarantine_foreign_parts(views_dir)
        infos = _part_infos(views_dir)
        cached = {b: r for b, r in cached.items() if b in {i[1] for i in infos}}
        fresh = part_keys_of([f for f, base, _ in infos if base not in cached])
    read = {storage.name(f): here for f, here in fresh}
    rows: PartKeys = [(f, cached[base] if base in cached else read[base]) for f, base, _ in infos]
    keeper: dict[tuple[str, str], tuple[Location, int]] = {}
    best_matches: dict[tuple[str, str], bool] = {}
    for f, here in rows:
        for i, (pair, key) in enumerate(here):
            best = keeper.get(pair)
            matches = keys.get(pair[1]) == key
            if best is None or (matches and not best_matches.get(pair, False)):
                keeper[pair] = (f, i)
                best_matches[pair] = matches
    removed = 0
    have: dict[tuple[str, str], str] = {}
    rewritten: set[str] = set()
    for f, here in rows:
        keep = [i for i, (pair, _) in enumerate(here) if keeper[pair] == (f, i)]
        have.update(here[i] for i in keep)
        if len(keep) == len(here):
            continue
        removed += len(here) - len(keep)
        rewritten.add(storage.name(f))
        if keep:
            storage.write_parquet(storage.read_parquet(f).take(pa.array(keep)), f)
        else:
            storage.delete(f)
    if new or rewritten or quarantined or len(cached) != len(infos):
        try:
            _write_index(views_dir, [(base, stamp, here) for (_, base, stamp), (_, here)
                                     in zip(infos, rows) if base not in rewritten])
        except OSError as exc:  # a cache: a full disk costs the next scan a full read, no more
            log.warning("%s: the key index was not written (%s); the next scan reads every "
                        "part", views_dir, exc)
    return quarantined, removed, have


# --------------------------------------------------------------------------------------------
# the key index: what each part holds, so that planning reads only the parts written since
# --------------------------------------------------------------------------------------------

#: ``views/.keys-index.parquet``: one row per view row of every part at the last scan, with
#: the part's name, size and modification time. Hidden (a leading dot): listings
#: (:func:`dms_ray.data.storage.list_files`), pyarrow datasets and Ray Data skip it.
INDEX_NAME = ".keys-index.parquet"
INDEX_SCHEMA = pa.schema([("part", pa.string()), ("size", pa.int64()), ("mtime_ns", pa.int64()),
                          *[(c, pa.string()) for c in KEY_COLUMNS]])
Stamp = tuple[int, int]  # (size in bytes, modification time in ns; 0 where the store has none)


def _part_infos(views_dir: Location) -> list[tuple[Location, str, Stamp]]:
    """(part, its name, its stamp) of every part, in name order, from one listing."""
    return [(f, storage.name(f), (size, mtime))
            for f, size, mtime in storage.list_stamped(views_dir)]


def _read_index(views_dir: Location, infos: list[tuple[Location, str, Stamp]]
                ) -> dict[str, list[tuple[tuple[str, str], str]]]:
    """part name -> its rows, for the parts whose stamp the index still has; empty when there
    is no index or it cannot be read (then every part is read)."""
    try:
        t = storage.read_parquet(storage.join(views_dir, INDEX_NAME))
    except (FileNotFoundError, pa.ArrowException, OSError):
        return {}
    if not t.schema.equals(INDEX_SCHEMA):
        return {}
    stamps = {base: stamp for _, base, stamp in infos}
    out: dict[str, list[tuple[tuple[str, str], str]]] = {}
    for part, size, mtime, sid, view, key in zip(*(t.column(c).to_pylist()
                                                    for c in INDEX_SCHEMA.names)):
        if stamps.get(part) == (size, mtime):
            out.setdefault(part, []).append(((sid, view), key))
    return out


def _write_index(views_dir: Location,
                 parts: list[tuple[str, Stamp, list[tuple[tuple[str, str], str]]]]) -> None:
    """The index of ``parts`` (name, stamp, rows), written whole."""
    cols: dict[str, list[Any]] = {c: [] for c in INDEX_SCHEMA.names}
    for base, (size, mtime), here in parts:
        for (sid, view), key in here:
            for c, v in zip(INDEX_SCHEMA.names, (base, size, mtime, sid, view, key)):
                cols[c].append(v)
    storage.write_parquet(pa.table(cols, schema=INDEX_SCHEMA), storage.join(views_dir, INDEX_NAME))


def write_errors(output: Location, errors: list[dict[str, str]]) -> None:
    """``OUTPUT/errors/errors.parquet`` and ``errors.csv``: this run's failures (replaced each run,
    so a sample that succeeds on a re-run leaves the list)."""
    folder = storage.join(output, "errors")
    storage.make_dirs(folder)
    storage.write_parquet(pa.Table.from_pylist(errors, schema=ERROR_SCHEMA),
                          storage.join(folder, "errors.parquet"))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["sample_id", "stage", "message"])
    w.writeheader()
    w.writerows(errors)
    storage.write_bytes(storage.join(folder, "errors.csv"), buf.getvalue().encode())


def stage_seconds(rows: Iterable[dict[str, Any]], started: float, ended: float,
                  began: float | None = None) -> dict[str, float]:
    """Where the pipeline's time went, from the status rows (the last run of each sample) and
    the wall-clock times (``time.time()``) the pipeline started and ended; with ``began`` (when
    the job began) also ``first_view_s``, from then until the first unit's views were written,
    and ``actors_ready_s``, until the actors were ready (averaged).

    Sums over the rows for :data:`TIMING_FIELDS` (CPU seconds of the decode tasks, of the actors'
    sampling, PNG encoding and writes); per actor (averaged): ``actor_start_s`` from the
    pipeline's start until it was ready (Ray starting the process, imports, the model load),
    ``model_load_s`` its constructor alone, and ``sampler_idle_s`` the time after it was ready
    that it did not sample (waiting for input, scheduling, the last unit's writes)."""
    rows = [r for r in rows if r.get("worker")]
    out = {f: sum(float(r.get(f) or 0.0) for r in rows) for f in TIMING_FIELDS}
    actors: dict[str, dict[str, float]] = {}
    for r in rows:
        a = actors.setdefault(r["worker"], {"ready": float(r.get("ready_at") or started),
                                            "load": float(r.get("load_s") or 0.0), "busy": 0.0})
        a["busy"] += float(r.get("sample_s") or 0.0)
    n = max(1, len(actors))
    out.update(
        pipeline_s=max(0.0, ended - started), actors=float(len(actors)),
        actor_start_s=sum(max(0.0, a["ready"] - started) for a in actors.values()) / n,
        model_load_s=sum(a["load"] for a in actors.values()) / n,
        sampler_idle_s=sum(max(0.0, ended - max(a["ready"], started) - a["busy"])
                           for a in actors.values()) / n,
    )
    if began is not None:
        written = [float(r["ended_at"]) for r in rows if r.get("status") == "written"
                   and r.get("ended_at")]
        if written:
            out["first_view_s"] = max(0.0, min(written) - began)
        if actors:
            out["actors_ready_s"] = sum(max(0.0, a["ready"] - began) for a in actors.values()) / n
    return out


@dataclass
class Summary:
    """The run's account, counted from what is on disk: ``inputs = written + skipped + failed``."""

    inputs: int
    written: int  # samples whose requested views were all written by this run
    skipped: int  # samples whose requested views were already on disk
    failed: int  # samples (or unreadable input files) with an error row
    views: int  # (sample, view) pairs this run added to OUTPUT/views
    seconds: float
    output: str
    duplicates_removed: int = 0
    aborted: str = ""  # why the pipeline stopped early ("" = it ran to the end)
    workers: dict[str, int] = field(default_factory=dict)  # actor (node:pid) -> samples written
    stages: dict[str, float] = field(default_factory=dict)  # seconds per phase (stage_seconds)
    # the inference conventions the views were made with (Conventions.describe)
    conventions: dict[str, Any] = field(default_factory=dict)

    @property
    def views_per_s(self) -> float:
        return self.views / self.seconds if self.seconds > 0 else 0.0

    def line(self) -> str:
        text = (f"generate: {self.inputs} inputs, {self.written} written, {self.skipped} skipped, "
                f"{self.failed} failed, {self.views} views in {self.seconds:.1f} s "
                f"({self.views_per_s:.2f} views/s) -> {self.output}")
        return text + (f" [ABORTED: {self.aborted}]" if self.aborted else "")

    def report(self) -> str:
        """The summary line and where everything is."""
        lines = [self.line(),
                 f"views:    {self.output}/views   (Parquet, one row per sample and view)",
                 f"pictures: {self.output}/pictures"]
        if self.conventions:
            c = self.conventions
            pad = f", padded to {c['pad_to']}" if isinstance(c.get("pad_to"), list) else ""
            lines.append(f"conventions: {c.get('name')}{pad}")
        if self.workers:
            shares = ", ".join(f"{w}: {n}" for w, n in sorted(self.workers.items()))
            lines.append(f"actors:   {len(self.workers)} ({shares} samples)")
        if self.stages.get("sample_s"):
            st = self.stages
            first = (f"; first view after {st['first_view_s']:.1f} s" if "first_view_s" in st
                     else "")
            lines.append(f"time:     {st.get('plan_s', 0):.1f} s planning, {st['actor_start_s']:.1f} s "
                         f"actor start{first}; per actor "
                         f"{st['sample_s'] / max(1, st['actors']):.1f} s "
                         f"sampling, {st['sampler_idle_s']:.1f} s not; {st['decode_s']:.1f} s "
                         f"decoding, {st['encode_s'] + st['write_s']:.1f} s encoding + writing")
        if self.duplicates_removed:
            lines.append(f"removed:  {self.duplicates_removed} duplicate view rows left by earlier runs")
        if self.failed:
            lines.append(f"errors:   {self.output}/errors/errors.csv ({self.failed} failed)")
        return "\n".join(lines)

    def write(self, output: Location) -> None:
        record = {**asdict(self), "views_per_s": self.views_per_s}
        storage.write_bytes(storage.join(output, "summary.json"), json.dumps(record, indent=2).encode())
