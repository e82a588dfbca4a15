"""One filesystem layer for local paths and object-store URIs (no Ray).

A *location* is a local path (``str`` or :class:`~pathlib.Path`) or a URI whose scheme pyarrow
knows (``s3://bucket/key``, ``gs://…``, ``hdfs://…``; ``file://`` is a local path).
:func:`location` normalises one: local paths become :class:`~pathlib.Path`, URIs stay ``str``,
so local code keeps using :mod:`pathlib` unchanged and only URIs go through
:func:`pyarrow.fs.FileSystem.from_uri` (:func:`resolve`).

Writes are whole objects. Locally :func:`write_bytes` / :func:`write_parquet` write a temporary
file beside the target and rename it into place (``dms_ray.data.shards.atomic_write_bytes``); on
an object store a file is one PUT (``open_output_stream``), which is atomic per object: a reader
sees the old object or the new one, never half of one, and no temporary name is ever listed.
There is no rename on an object store (a move is a copy then a delete), so exactly-once comes
from names: a writer that runs again writes the same content under the same name.

S3 settings come from the standard environment, read by pyarrow's ``from_uri`` (pyarrow 26,
checked against moto's server): ``AWS_ENDPOINT_URL_S3`` or ``AWS_ENDPOINT_URL`` (an
S3-compatible server, e.g. ``http://127.0.0.1:9000``), ``AWS_ACCESS_KEY_ID`` /
``AWS_SECRET_ACCESS_KEY`` (or any other credential source of the AWS SDK) and
``AWS_DEFAULT_REGION``. The plain ``S3FileSystem()`` constructor does *not* read the endpoint
variables; :func:`resolve` never uses it. Query options of the URI
(``s3://b/k?endpoint_override=host:port&scheme=http``) win over the environment.
"""

from __future__ import annotations

import fnmatch
import io
import os
import threading
from collections.abc import Collection
from pathlib import Path
from urllib.parse import urlsplit

import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq

Location = Path | str

#: The environment that changes what an S3 filesystem reaches (part of the cache key).
_S3_ENV = ("AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL", "AWS_DEFAULT_REGION", "AWS_REGION",
           "AWS_ACCESS_KEY_ID", "AWS_PROFILE")
_cache: dict[tuple[str, ...], pafs.FileSystem] = {}
_lock = threading.Lock()


def is_uri(loc: Location) -> bool:
    """True for ``scheme://…`` other than ``file://`` (a Windows drive letter is not a scheme)."""
    if isinstance(loc, Path):
        return False
    scheme = str(loc).split("://", 1)[0] if "://" in str(loc) else ""
    return len(scheme) > 1 and scheme.isascii() and scheme.replace("+", "").isalnum() and \
        scheme.lower() != "file"


def location(loc: Location) -> Location:
    """``loc`` normalised: a URI as a ``str`` without a trailing slash, a local path as a Path
    (``file://`` stripped)."""
    if is_uri(loc):
        return str(loc).rstrip("/") if not str(loc).endswith("://") else str(loc)
    text = str(loc)
    return Path(text[len("file://"):] if text.startswith("file://") else text)


def resolve(loc: Location) -> tuple[pafs.FileSystem, str]:
    """(the filesystem, the path within it) of ``loc``; one filesystem per scheme, bucket,
    query and S3 environment is made once and reused (threads included)."""
    if not is_uri(loc):
        return pafs.LocalFileSystem(), str(Path(location(loc)).absolute())
    parts = urlsplit(str(loc))
    key = (parts.scheme, parts.netloc, parts.query, *(os.environ.get(k, "") for k in _S3_ENV))
    with _lock:
        fs = _cache.get(key)
        if fs is None:
            root = f"{parts.scheme}://{parts.netloc}/" + (f"?{parts.query}" if parts.query else "")
            fs, _ = pafs.FileSystem.from_uri(root)
            _cache[key] = fs
    return fs, f"{parts.netloc}{parts.path}".rstrip("/")


def absolute(loc: Location) -> Location:
    """``loc`` as a job hands it to other processes: a URI unchanged (normalised), a local path
    with ``~`` expanded and made absolute (workers and trials run in other folders)."""
    loc = location(loc)
    return loc.expanduser().resolve() if isinstance(loc, Path) else loc


def join(loc: Location, *parts: str | os.PathLike) -> Location:
    """``loc / part / …``: a Path for a local ``loc``, a ``/``-joined URI otherwise (a URI's
    query options stay at its end)."""
    loc = location(loc)
    if isinstance(loc, Path):
        return loc.joinpath(*map(str, parts))
    base, _, query = loc.partition("?")
    joined = "/".join([base.rstrip("/"), *(str(p).strip("/") for p in parts)])
    return f"{joined}?{query}" if query else joined


def name(loc: Location) -> str:
    """The last part of ``loc`` (a file's name)."""
    return location(loc).name if not is_uri(loc) else str(loc).partition("?")[0].rsplit("/", 1)[-1]


def parent(loc: Location) -> Location:
    """The folder holding ``loc``."""
    loc = location(loc)
    if isinstance(loc, Path):
        return loc.parent
    base, _, query = loc.partition("?")
    up = base.rsplit("/", 1)[0]
    return f"{up}?{query}" if query else up


def exists(loc: Location) -> bool:
    """A file, or a folder (on an object store: any object under the prefix)."""
    if not is_uri(loc):
        return location(loc).exists()
    return _info(loc).type != pafs.FileType.NotFound


def is_file(loc: Location) -> bool:
    if not is_uri(loc):
        return location(loc).is_file()
    return _info(loc).type == pafs.FileType.File


def is_dir(loc: Location) -> bool:
    if not is_uri(loc):
        return location(loc).is_dir()
    return _info(loc).type == pafs.FileType.Directory


def _info(loc: Location) -> pafs.FileInfo:
    fs, path = resolve(loc)
    return fs.get_file_info(path)


def list_files(folder: Location, suffix: str = ".parquet") -> list[Location]:
    """The files directly in ``folder`` whose names end with ``suffix``, hidden ones (``.x``)
    left out, sorted; empty when the folder does not exist. Object stores are listed (one
    LIST per 1000 keys), never guessed."""
    folder = location(folder)
    if isinstance(folder, Path):
        if not folder.is_dir():
            return []
        return sorted(p for p in folder.glob(f"*{suffix}") if not p.name.startswith("."))
    return [loc for loc, _, _ in list_stamped(folder, suffix)]


def list_stamped(folder: Location, suffix: str = ".parquet"
                 ) -> list[tuple[Location, int, int]]:
    """:func:`list_files` with each file's size and modification time (ns; 0 where the store
    gives none), from the one listing (on an object store the LIST response carries both: no
    request per file); a local folder is listed through pyarrow's filesystem too."""
    fs, path = resolve(folder)
    infos = fs.get_file_info(pafs.FileSelector(path, allow_not_found=True))
    files = sorted((i.base_name, int(i.size or 0), int(i.mtime_ns or 0)) for i in infos
                   if i.type == pafs.FileType.File and i.base_name.endswith(suffix)
                   and not i.base_name.startswith("."))
    return [(join(folder, n), size, mtime) for n, size, mtime in files]


def find_dirs(folder: Location, pattern: str) -> list[Location]:
    """The folders under ``folder`` matching ``pattern`` (``/``-separated parts, each an
    :mod:`fnmatch` pattern, as :meth:`pathlib.Path.glob` matches: ``"checkpoint_*"``,
    ``"ray/*/checkpoint_*"``), sorted. On an object store a folder is a common prefix: each part
    costs one LIST (with a delimiter) per folder matched so far."""
    folder = location(folder)
    if isinstance(folder, Path):
        return sorted(p for p in folder.glob(pattern) if p.is_dir())
    found: list[Location] = [folder]
    for part in pattern.strip("/").split("/"):
        found = [join(f, n) for f in found for n in _subfolders(f) if fnmatch.fnmatchcase(n, part)]
    return sorted(found, key=str)


def _subfolders(folder: Location) -> list[str]:
    """The names of the folders (common prefixes) directly in an object-store ``folder``."""
    fs, path = resolve(folder)
    infos = fs.get_file_info(pafs.FileSelector(path, allow_not_found=True))
    return [i.base_name for i in infos if i.type == pafs.FileType.Directory]


def read_bytes(loc: Location) -> bytes:
    """The whole file (``FileNotFoundError`` when there is none)."""
    if not is_uri(loc):
        return location(loc).read_bytes()
    fs, path = resolve(loc)
    if _info(loc).type != pafs.FileType.File:
        raise FileNotFoundError(f"{loc}: no such object")
    # a random-access file knows its size and reads it at once: a stream's read() of unknown
    # length took 5 s for 40 MB against moto's server, this 0.1 s
    with fs.open_input_file(path) as f:
        return f.read()


def write_bytes(loc: Location, data: bytes) -> None:
    """Write ``data`` whole: locally to a temporary file renamed into place, on an object store
    in one PUT (atomic per object; an existing object is replaced)."""
    if not is_uri(loc):
        from dms_ray.data.shards import atomic_write_bytes

        atomic_write_bytes(location(loc), data)
        return
    fs, path = resolve(loc)
    with fs.open_output_stream(path) as f:
        f.write(data)


def put_folder(src: Path, dst: Location, last: str | None = None) -> Location:
    """Copy the files of the local folder ``src`` (sub-folders too) to ``dst``, each written
    whole by :func:`write_bytes` (on an object store one object write per file), the file
    named ``last`` after every other one: a reader that finds ``dst/last`` finds the rest
    complete. Writing the same folder again overwrites the same objects (no rename is needed,
    so none is made)."""
    files = sorted(p for p in Path(src).rglob("*") if p.is_file())
    files.sort(key=lambda p: p.relative_to(src).as_posix() == last)  # stable: ``last`` at the end
    for f in files:
        write_bytes(join(dst, *f.relative_to(src).parts), f.read_bytes())
    return location(dst)


def write_parquet(table: pa.Table, loc: Location) -> None:
    """``table`` as one Parquet file, written as :func:`write_bytes` writes (locally through a
    temporary file beside ``loc``; on an object store serialised in memory, then one PUT)."""
    if not is_uri(loc):
        from dms_ray.data.shards import temp_path

        path = location(loc)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_path(path)
        try:
            pq.write_table(table, tmp)
            tmp.replace(path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return
    buf = io.BytesIO()
    pq.write_table(table, buf)
    write_bytes(loc, buf.getvalue())


def read_parquet(loc: Location, columns: list[str] | None = None,
                 filters: list | None = None) -> pa.Table:
    """A Parquet file (``columns``, row ``filters`` as :func:`pyarrow.parquet.read_table`)."""
    if not is_uri(loc):
        return pq.read_table(loc, columns=columns, filters=filters)
    fs, path = resolve(loc)
    return pq.read_table(path, filesystem=fs, columns=columns, filters=filters)


def read_schema(loc: Location) -> pa.Schema:
    """The Parquet schema of a file (its footer only)."""
    if not is_uri(loc):
        return pq.read_schema(loc)
    fs, path = resolve(loc)
    with fs.open_input_file(path) as f:
        return pq.read_schema(f)


def delete(loc: Location, missing_ok: bool = True) -> None:
    """Remove one file."""
    if not is_uri(loc):
        location(loc).unlink(missing_ok=missing_ok)
        return
    fs, path = resolve(loc)
    try:
        fs.delete_file(path)
    except FileNotFoundError:
        if not missing_ok:
            raise


def delete_tree(loc: Location) -> None:
    """Remove a folder and everything under it (on an object store: every object under the
    prefix); nothing when it does not exist."""
    if not is_uri(loc):
        import shutil

        if location(loc).exists():
            shutil.rmtree(location(loc))
        return
    fs, path = resolve(loc)
    if fs.get_file_info(path).type != pafs.FileType.NotFound:
        fs.delete_dir(path)


def move(src: Location, dst: Location) -> None:
    """Move a file: locally a rename (atomic), on an object store a copy then a delete (two
    requests: a reader may see both for a moment, never neither)."""
    if not is_uri(src) and not is_uri(dst):
        os.replace(location(src), location(dst))
        return
    write_bytes(dst, read_bytes(src))
    delete(src)


def make_dirs(loc: Location) -> None:
    """A local folder (and its parents); nothing on an object store, where folders are only
    prefixes of the objects' names."""
    if not is_uri(loc):
        location(loc).mkdir(parents=True, exist_ok=True)


# --------------------------------------------------------------------------------------------
# local copies of folders that are read as files (model folders)
# --------------------------------------------------------------------------------------------

#: Where :func:`local_copy` keeps its copies (``$DMS_CACHE_DIR``, default ``~/.cache/dms-ray``).
CACHE_ENV = "DMS_CACHE_DIR"
_FETCHED = ".dms-ray-fetched.json"  # the listing a complete copy was made from


def _tree(loc: str) -> tuple[pafs.FileSystem, str, list[list]]:
    """(the filesystem, the path within it, ``[relative name, size, mtime_ns]`` of every file)
    under the URI ``loc``, sorted; ``FileNotFoundError`` when there is none. A key with a part
    that is not a plain name is refused: an object's key never leads outside a local copy."""
    fs, path = resolve(loc)
    infos = [i for i in fs.get_file_info(pafs.FileSelector(path, recursive=True,
                                                           allow_not_found=True))
             if i.type == pafs.FileType.File]
    if not infos:
        raise FileNotFoundError(f"{loc}: no files under this URI")
    listing = sorted([i.path[len(path):].lstrip("/"), int(i.size or 0), int(i.mtime_ns or 0)]
                     for i in infos)
    for rel, _, _ in listing:
        if any(part in ("", ".", "..") or "\\" in part or "\0" in part
               for part in rel.split("/")):
            raise ValueError(f"{loc}: object {rel!r} has a path part that is not a plain name")
    return fs, path, listing


def _download(fs: pafs.FileSystem, path: str, names: list[str], dest: Path) -> None:
    """The files ``path/NAME`` of ``fs`` (``names`` relative, ``/``-separated) into ``dest``."""
    import shutil

    for rel in names:
        out = dest.joinpath(*rel.split("/"))
        out.parent.mkdir(parents=True, exist_ok=True)
        with fs.open_input_stream(f"{path}/{rel}") as src, out.open("wb") as f:
            shutil.copyfileobj(src, f, 1 << 20)


def get_folder(src: Location, dst: Path, skip: Collection[str] = ()) -> Path:
    """Every file under ``src`` copied into the local folder ``dst`` (made if needed; a local
    ``src`` is copied too) but those whose relative name (``/``-separated) is in ``skip``, for
    a reader that opens files by path and needs them only for a while (e.g. exporting a
    checkpoint held on an object store, without its training state). Unlike
    :func:`local_copy` the copy is the caller's to remove; nothing is cached."""
    import shutil

    src, dst = location(src), Path(dst)
    if isinstance(src, Path):
        for f in sorted(p for p in src.rglob("*") if p.is_file()):
            if f.relative_to(src).as_posix() not in skip:
                (dst / f.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(f, dst / f.relative_to(src))
        return dst
    fs, path, listing = _tree(src)
    _download(fs, path, [rel for rel, _, _ in listing if rel not in skip], dst)
    return dst


def store_root(loc: Location) -> Location:
    """Where ``loc``'s store starts: ``scheme://bucket`` (the URI's query kept) for a URI, the
    filesystem's root for a local path. A job checks it exists before it writes under ``loc``:
    on an object store nothing else tells a missing bucket from an empty prefix."""
    if not is_uri(loc):
        return Path(Path(location(loc)).absolute().anchor)
    parts = urlsplit(str(loc))
    return f"{parts.scheme}://{parts.netloc}" + (f"?{parts.query}" if parts.query else "")


def local_copy(loc: Location, kind: str = "models") -> Path:
    """``loc`` as a local folder: a local path as it is; a URI's whole tree copied once into
    ``$DMS_CACHE_DIR/KIND/<name>-<digest of the URI>`` and reused while the store's listing
    (relative names, sizes, modification times) is unchanged, else fetched again. Libraries
    that open files by path (diffusers, transformers) then read the copy. The copy is made in
    a temporary folder beside it and renamed into place, so a reader never sees half of one;
    two processes fetching at once each make their own and the first rename wins."""
    import hashlib
    import json
    import shutil
    import uuid

    loc = location(loc)
    if isinstance(loc, Path):
        return loc
    fs, path, listing = _tree(loc)
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "dms-ray") / kind
    target = root / f"{name(loc)}-{hashlib.sha256(str(loc).encode()).hexdigest()[:12]}"
    marker = target / _FETCHED
    if marker.is_file() and json.loads(marker.read_text()) == listing:
        return target
    staging = root / f".fetch-{uuid.uuid4().hex}"
    try:
        _download(fs, path, [rel for rel, _, _ in listing], staging)
        (staging / _FETCHED).write_text(json.dumps(listing))
        if marker.is_file() and json.loads(marker.read_text()) == listing:
            return target  # another process finished the same copy meanwhile: keep that one
        if target.exists():  # an older copy (the store changed since): set aside, then removed
            old = root / f".stale-{uuid.uuid4().hex}"
            os.replace(target, old)
            shutil.rmtree(old, ignore_errors=True)
        try:
            os.replace(staging, target)
        except OSError:  # another process put its copy there first
            if not (marker.is_file() and json.loads(marker.read_text()) == listing):
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return target
