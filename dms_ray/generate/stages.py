"""The stages of the generation pipeline as plain callables over Arrow tables (no Ray).

Ray Data runs them (``dms_ray.distributed.generate``); a test or a GPU box can call them
directly:

1. :class:`PrepareUnits` (CPU tasks): a work unit (a few sample ids) -> raw rows read from the
   stereo shards or the dataset folder (:mod:`dms_ray.generate.rows`), packed as one row per
   unit; a bad sample becomes an error row;
2. :class:`ViewWriter` (one per actor): loads the generator once, runs the DMS sampler on each
   unit, writes one Parquet part per unit (plus an optional PNG tree and contact sheets) and
   returns one status row per sample. A write that fails (disk full, …) becomes error rows for
   that unit; the other units go on. Sampling runs on one sampler thread, one unit at a time,
   and the PNG encoding and writes do not, so an actor given two units at once
   (``max_concurrent_calls``) encodes and writes one while it samples the next.

Both record where a unit's time went (``outputs.TIMING_FIELDS``: seconds, each status row
carrying its share of its unit's), so the job can say how much was decoding, sampling, PNG encoding, Parquet
writes, or waiting (:func:`dms_ray.generate.outputs.stage_seconds`).
"""

from __future__ import annotations

import os
import pickle
import socket
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import PurePosixPath
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from dms_ray.data import storage
from dms_ray.data.codec import encode_png
from dms_ray.data.sample_ids import id_relpath, inside
from dms_ray.data.shards import StereoSample, decode_sample, view_row
from dms_ray.generate.outputs import TIMING_FIELDS, write_part
from dms_ray.generate.plan import GenerateConfig, generator_id, view_keys
from dms_ray.generate.rows import error_row, pack_unit, raw_row, sample_from_raw, unpack_unit

SHARD_COLUMNS = ["sample_id", "left", "right", "height", "width", "disp_left"]

#: Per actor: seconds its constructor took (imports, model load) and the wall-clock time
#: (``time.time()``) it was ready; per unit: when the actor call began and ended.
ACTOR_FIELDS = ("load_s", "ready_at", "started_at", "ended_at")

#: What a decode task hands the actors: one row per work unit (its samples in one value).
UNIT_SCHEMA = pa.schema([("unit", pa.int64()), ("samples", pa.binary()), ("decode_s", pa.float64())])

STATUS_SCHEMA = pa.schema([
    ("sample_id", pa.string()), ("status", pa.string()), ("stage", pa.string()),
    ("message", pa.string()), ("views", pa.int32()), ("seconds", pa.float64()),
    ("worker", pa.string()),
    *[(f, pa.float64()) for f in (*TIMING_FIELDS, *ACTOR_FIELDS)],
])


def status_row(sid: str, status: str, stage: str, message: str, views: int = 0,
               seconds: float = 0.0, worker: str = "") -> dict[str, Any]:
    return {"sample_id": sid, "status": status, "stage": stage, "message": message,
            "views": views, "seconds": seconds, "worker": worker}


class _Clock:
    """Seconds per phase of one unit (``with clock("sample_s"): ...``)."""

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(TIMING_FIELDS, 0.0)

    def __call__(self, phase: str) -> _Phase:
        return _Phase(self.seconds, phase)


class _Phase:
    def __init__(self, seconds: dict[str, float], phase: str) -> None:
        self.seconds, self.phase = seconds, phase

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        self.seconds[self.phase] += time.perf_counter() - self.t0


def worker_name() -> str:
    """``host:pid`` of this process (which actor did the work)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def unit_rows(units: list[list[str]], todo: Mapping[str, list[str]],
              sources: Mapping[str, Any], pictures: frozenset[str] = frozenset(),
              start: int = 0) -> list[dict[str, Any]]:
    """One dataset row per work unit, carrying only that unit's work: ``{"unit": start + i,
    "work": pickled [(sample_id, views to do, source), ...], "pictures": [its ids in
    pictures]}``. A decode task thus receives its own unit and nothing else (a function
    closing over every sample's source pickled to 137 MB at 10^6 samples, deserialised by
    every task). Pickle: the rows pass only between this job's driver and its tasks."""
    return [{"unit": start + i,
             "work": pickle.dumps([(sid, list(todo[sid]), sources[sid]) for sid in ids]),
             "pictures": [sid for sid in ids if sid in pictures]}
            for i, ids in enumerate(units)]


class PrepareUnits:
    """Batch fn: rows of :func:`unit_rows` (columns ``unit``, ``work``, ``pictures``) -> one row
    per unit (``unit``, ``samples``: its samples' raw rows, in order, :func:`pack_unit`,
    ``decode_s``: the seconds it took).

    Each sample's source is its shard file (``loader is None``) or a dataset-layout reference
    that ``loader`` turns into a sample. A bad sample or an unreadable file becomes an error
    row, never an exception."""

    def __init__(self, loader: Callable[[Any], StereoSample] | None = None) -> None:
        self.loader = loader

    def __call__(self, batch: dict[str, Any]) -> pa.Table:
        out = []
        for k, blob in enumerate(batch["work"]):
            t0 = time.perf_counter()
            work = pickle.loads(blob)
            todo = {sid: views for sid, views, _ in work}
            sources = {sid: source for sid, _, source in work}
            wanted = set(batch["pictures"][k]) if "pictures" in batch else set()
            rows = [{**row, "picture": row["sample_id"] in wanted}
                    for row in self._unit([sid for sid, _, _ in work], todo, sources)]
            out.append({"unit": int(batch["unit"][k]), "samples": pack_unit(rows),
                        "decode_s": time.perf_counter() - t0})
        return pa.Table.from_pylist(out, schema=UNIT_SCHEMA)

    def _unit(self, ids: list[str], todo: dict[str, list[str]], sources: dict[str, Any]
              ) -> list[dict[str, Any]]:
        loaded: dict[str, dict[str, Any]] = {}
        if self.loader is None:
            by_file: dict[str, list[str]] = {}
            for sid in ids:
                by_file.setdefault(str(sources[sid]), []).append(sid)
            for f, fids in by_file.items():
                loaded.update(self._from_shard(f, fids, todo))
        else:
            for sid in ids:
                try:
                    loaded[sid] = raw_row(self.loader(sources[sid]), todo[sid])
                except Exception as exc:  # a bad sample is recorded, never fatal
                    loaded[sid] = error_row(sid, todo[sid], str(exc))
        return [loaded[sid] for sid in ids]

    @staticmethod
    def _from_shard(file: str, ids: list[str], todo: dict[str, list[str]]
                    ) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        try:
            table = storage.read_parquet(file, columns=SHARD_COLUMNS,
                                         filters=[("sample_id", "in", ids)])
            rows = table.to_pylist()
        except Exception as exc:  # pyarrow raises several types for a damaged file
            return {sid: error_row(sid, todo[sid], f"{file}: unreadable: {exc}")
                    for sid in ids}
        for row in rows:
            sid = str(row["sample_id"])
            if sid in out or sid not in todo:
                continue
            try:
                out[sid] = raw_row(decode_sample(row, with_views=False), todo[sid])
            except Exception as exc:
                out[sid] = error_row(sid, todo[sid], str(exc))
        for sid in ids:
            if sid not in out:
                out[sid] = error_row(sid, todo[sid], f"{file}: sample not found")
        return out


class ViewWriter:
    """Loads the generator once, then per batch of units (:class:`PrepareUnits` rows) generates
    the views still to do, writes them as one Parquet part atomically and returns status rows
    (``STATUS_SCHEMA``). Contact sheets are made for the samples in ``picture_ids`` and those
    whose row says ``picture`` (the job's driver chooses them per unit).

    ``threads`` > 0 sets torch's CPU threads first (the actor's CPUs: Ray's default of
    ``OMP_NUM_THREADS`` is their floor). Calls may run concurrently (one thread each): sampling
    is handed to one sampler thread, so a second call's sampling overlaps the first one's PNG
    encoding and writes, never another sampling (which would only split the cores or the
    GPU); ``wait_s`` is the time a unit waited for that thread."""

    def __init__(self, cfg: GenerateConfig, picture_ids: frozenset[str], device: str | None = None,
                 gen_id: str | None = None, threads: int = 0,
                 keys: Mapping[str, str] | None = None) -> None:
        t0 = time.perf_counter()
        import torch

        if threads > 0:
            torch.set_num_threads(threads)
        from dms_ray.generator.model import load
        from dms_ray.generator.sampler import DMSGenerator

        self.cfg = cfg
        self.output = storage.location(cfg.output)  # a Path, or a URI (s3://…)
        dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.model = load(cfg.model, unet=cfg.unet or None, widen=cfg.widen,
                          conventions=cfg.conventions)
        if dev != "cpu":
            self.model.to(dev)
        # the sampler's options (precision, channels-last, compile, VAE tiling) come from cfg,
        # the conventions from the model (as resolved from cfg.conventions and its dms.json)
        self.generator = DMSGenerator(self.model, max_batch=cfg.unet_batch,
                                      options=cfg.sampler, pad_to=cfg.pad_to or None)
        self.specs = cfg.specs
        self.gen_id = gen_id or generator_id(cfg.model, cfg.unet)
        # the params key of each view: the driver's (``keys``), else computed here
        self.keys = (dict(keys) if keys is not None
                     else view_keys(cfg, self.gen_id, self.model.conventions))
        self.picture_ids = picture_ids
        self.worker = worker_name()
        # Every sampling runs on this one thread: OpenMP keeps one thread team per calling
        # thread, so sampling from whichever thread Ray hands a call to may keep two teams, the
        # idle one spinning on the cores the busy one needs. (A hypothesis: with this thread
        # and the lazy imports the job's sampling is 9 % slower than the bare loop, without
        # them it was 21 %; this cause alone could not be told from the machine's noise.)
        self._sampler = ThreadPoolExecutor(1, thread_name_prefix="dms-sampler")
        self.load_s = time.perf_counter() - t0
        self.ready_at = time.time()

    def __call__(self, batch: pa.Table) -> pa.Table:
        started = time.time()
        clock = _Clock()
        clock.seconds["decode_s"] = float(pc.sum(batch.column("decode_s")).as_py() or 0.0)
        status: list[dict[str, Any]] = []
        good: list[tuple[StereoSample, list[str]]] = []
        pictures = set(self.picture_ids)
        for row in (r for blob in batch.column("samples").to_pylist() for r in unpack_unit(blob)):
            if row["error"]:
                status.append(status_row(row["sample_id"], "failed", "decode", row["error"],
                                         worker=self.worker))
            else:
                good.append((sample_from_raw(row), list(row["views_todo"])))
                if row.get("picture"):
                    pictures.add(row["sample_id"])
        if good:
            status.extend(self._generate(good, clock, pictures))
        share = {k: v / max(1, len(status)) for k, v in clock.seconds.items()}
        actor = {"load_s": self.load_s, "ready_at": self.ready_at, "started_at": started,
                 "ended_at": time.time()}
        return pa.Table.from_pylist([{**r, **share, **actor} for r in status], schema=STATUS_SCHEMA)

    def _sample(self, items: list[tuple[StereoSample, list[str]]]
                ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, str]]:
        """The views of every item (grouped by the sample's to-do set, so one call serves
        identical requests), and the error message of each item whose group failed."""
        cfg = self.cfg
        groups: dict[tuple[str, ...], list[StereoSample]] = {}
        for sample, names in items:
            groups.setdefault(tuple(names), []).append(sample)
        results: dict[str, dict[str, np.ndarray]] = {}
        failed: dict[str, str] = {}
        from dms_ray.generator.sampler import StereoInput  # torch: in the actor only

        for names, samples in groups.items():
            try:
                out = self.generator.generate_batch(
                    [StereoInput(s.left, s.right, s.sample_id) for s in samples],
                    [self.specs[n] for n in names], steps=cfg.steps, seed=cfg.seed,
                    scheduler=cfg.scheduler,
                )
                results.update({s.sample_id: o for s, o in zip(samples, out)})
            except Exception as exc:  # one failing group must not lose the others
                for s in samples:
                    failed[s.sample_id] = f"{type(exc).__name__}: {exc}"
        return results, failed

    def _timed_sample(self, items: list[tuple[StereoSample, list[str]]]
                      ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, str], float]:
        started = time.perf_counter()  # when the sampler thread took the unit
        return (*self._sample(items), started)

    def _generate(self, items: list[tuple[StereoSample, list[str]]], clock: _Clock,
                  pictures: set[str]) -> list[dict[str, Any]]:
        cfg = self.cfg
        queued = time.perf_counter()
        results, failed, started = self._sampler.submit(self._timed_sample, items).result()
        clock.seconds["wait_s"] += started - queued
        clock.seconds["sample_s"] += time.perf_counter() - started
        # from here on the next unit may sample: encoding and writing overlap it
        rows: list[dict[str, Any]] = []
        done: list[tuple[StereoSample, list[str]]] = []
        status = []
        seconds = clock.seconds["sample_s"] / max(1, len(items))
        with clock("encode_s"):
            for sample, names in items:
                sid = sample.sample_id
                if sid in failed:
                    status.append(status_row(sid, "failed", "generate", failed[sid],
                                             worker=self.worker))
                    continue
                for n in names:
                    img = results[sid][n]
                    rows.append(view_row(sid, n, self.specs[n].position, encode_png(img),
                                         img.shape[0], img.shape[1], self.gen_id, cfg.steps,
                                         cfg.scheduler, cfg.seed, self.keys[n]))
                done.append((sample, names))
        try:
            with clock("write_s"):
                if rows:
                    write_part(storage.join(self.output, "views"), rows)
        except OSError as exc:  # disk full, permissions, …: this unit fails, the others go on
            message = f"{type(exc).__name__}: {exc}"
            return status + [status_row(s.sample_id, "failed", "write", message, worker=self.worker)
                             for s, _ in done]
        for sample, names in done:
            try:  # optional files: a failure is reported, the views stay written
                with clock("extras_s"):
                    self._extras(sample, {n: results[sample.sample_id][n] for n in names},
                                 sample.sample_id in pictures)
                stage, message = "", ""
            except OSError as exc:
                stage, message = "pictures", f"{type(exc).__name__}: {exc}"
            status.append(status_row(sample.sample_id, "written", stage, message, len(names), seconds,
                                     self.worker))
        return status

    def _extras(self, sample: StereoSample, generated: dict[str, np.ndarray],
                picture: bool) -> None:
        if self.cfg.png_tree:
            for n, img in generated.items():  # named after the id, proven inside OUTPUT/png/
                storage.write_bytes(self._inside(storage.join(self.output, "png", n),
                                                 id_relpath(sample.sample_id, ".png")),
                                    encode_png(img))
        if picture:
            self._pictures(sample, generated)

    def _pictures(self, sample: StereoSample, generated: dict[str, np.ndarray]) -> None:
        from dms_ray import pictures

        views = {"l": sample.left, "r": sample.right, **generated}
        positions = {"l": 0.0, "r": 1.0, **{n: self.specs[n].position for n in generated}}
        safe = str(id_relpath(sample.sample_id)).replace("/", "__")
        folder = storage.join(self.output, "pictures")
        storage.write_bytes(self._inside(folder, f"{safe}_views.png"),
                            encode_png(pictures.view_sheet(views, positions=positions)))
        if sample.disp_left is not None and np.isfinite(sample.disp_left).any():
            sheet = pictures.warp_sheet({n: v for n, v in views.items() if n != "l"}, positions,
                                        sample.disp_left, sample.left)
            storage.write_bytes(self._inside(folder, f"{safe}_warped.png"), encode_png(sheet))

    @staticmethod
    def _inside(folder: storage.Location, relative: str | PurePosixPath) -> storage.Location:
        """``folder / relative``, proven inside ``folder`` (``id_relpath`` names hold no ``..``
        part; locally also checked on the normalised path)."""
        if storage.is_uri(folder):
            if any(p in ("", ".", "..") for p in str(relative).split("/")):
                raise ValueError(f"{relative}: outside the output folder {folder}")
            return storage.join(folder, str(relative))
        return inside(folder, relative)
