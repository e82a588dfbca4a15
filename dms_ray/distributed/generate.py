"""The generation job on Ray Data: multi-baseline views for a whole stereo dataset.

The plan is built on the driver while Ray runs it:

1. list the input (``dms_ray.generate.inputs``): stereo shards (unreadable files become error rows)
   or a dataset layout (sample references only; files are read by tasks);
2. start the pipeline (``start_actors=early``, the default): the actor pool starts now, each
   actor loading the model, while the driver goes on planning; its source is a feed of work
   units that the driver fills (``dms_ray.distributed.feed``), so nothing waits for the last
   unit to be planned;
3. resume (``dms_ray.generate.plan``): keep, per sample, only the views still missing from
   ``OUTPUT/views`` for the same parameters; split the samples to do into work units of
   ``batch_size`` (one Ray block each, sized by pixels and largest first, so every actor gets
   work and a lost actor or node costs only its units) and feed them; the actors and the
   decode tasks are checked against the cluster (:func:`plan_actors`: refuse, never hang);
4. decode in CPU tasks (``PrepareUnits``); a bad sample becomes an error row;
5. generate and write in the actor pool (``ViewWriter``, ``num_gpus=1`` each only when the
   cluster has GPUs, spread over the nodes): one content-named Parquet part per unit, straight
   from the actor to ``OUTPUT`` (a shared filesystem or an object store on a multi-node
   cluster), so a unit Ray runs again rewrites the same file and image bytes never pass through
   the driver;
6. the driver streams the status rows (progress bar), then counts what is on disk (duplicates
   removed first), writes ``OUTPUT/errors`` and ``OUTPUT/summary.json`` — also when the
   pipeline itself failed — and logs params, counts and pictures to MLflow.

``--input`` (shards) and ``--output`` may be URIs (``s3://bucket/views``): every read, write and
listing goes through :mod:`dms_ray.data.storage`; on an object store each file is one PUT under
its content name and resume and the count come from listing (docs/SCALING.md, "Object storage").
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from dms_ray.config import dump_yaml
from dms_ray.data import storage
from dms_ray.data.shards import ShardError, remove_stale_temp_files
from dms_ray.data.storage import Location
from dms_ray.distributed.cluster import (
    ResourceError,
    describe_nodes,
    leaves_room_for_data,
    node_resources,
    use_gpus,
)
from dms_ray.distributed.feed import UnitFeed, feed_source
from dms_ray.generate.inputs import bundled_sample_shards, detect_dataset, list_shard_input
from dms_ray.generate.lease import acquire
from dms_ray.generate.outputs import (
    Summary,
    scan_views,
    stage_seconds,
    write_errors,
)
from dms_ray.generate.plan import (
    GenerateConfig,
    Plan,
    generator_id,
    model_bytes,
    plan_work,
    run_conventions,
    view_keys,
    work_units,
)
from dms_ray.generate.progress import Progress
from dms_ray.generate.stages import PrepareUnits, ViewWriter, unit_rows
from dms_ray.generator.conventions import Conventions

log = logging.getLogger(__name__)

#: Units the driver puts into the feed per call: the first ones can sample while it sends the
#: rest, without one round trip per unit.
FEED_CHUNK = 512


def cpu_actors_per_node(free_cpus: float, units_per_node: int, memory: float = 0.0,
                        actor_bytes: float = 0.0) -> int:
    """Actors per CPU-only node: one per core of the node's ``free_cpus`` (rounded), each
    sampling on one thread (measured with the bundled model on 2 cores: two 1-thread processes
    make 1.32x the views/s of one 2-thread process); fewer when there are fewer work units per
    node (each then samples on more threads), and no more than half the node's ``memory`` holds
    at ``actor_bytes`` each."""
    k = max(1, min(int(free_cpus + 0.5), units_per_node))
    if memory > 0 and actor_bytes > 0:
        k = min(k, max(1, int(0.5 * memory // actor_bytes)))
    return k


def plan_actors(cfg: GenerateConfig, nodes: list[dict[str, float]], units: int,
                actor_bytes: float = 0.0) -> tuple[int, dict[str, float]]:
    """Actor count and per-actor resources, checked against what the nodes have.

    ``actors=auto``: one per GPU, or on a CPU-only cluster as many as the CPUs allow beside one
    decode task (never more than there are work units). ``cpus_per_actor=auto``: 1 beside a GPU
    or with an explicit actor count; on a CPU-only cluster with ``actors=auto`` the smallest
    node's CPUs less ``decode_cpus``, shared by :func:`cpu_actors_per_node` actors: one per
    core, or fewer with more threads each (:func:`actor_threads`) when there are few work units
    or the node's memory holds fewer copies of the model (``actor_bytes``, :func:`model_bytes`).
    The decode tasks (``decode_cpus`` each) must still find a node with room however Ray places
    the actors (packed or spread); when they would not, or the actors do not fit at all,
    :class:`ResourceError` says what fits instead of letting the job wait forever."""
    total_cpu = sum(nd["CPU"] for nd in nodes)
    total_gpu = int(sum(nd["GPU"] for nd in nodes))
    d = cfg.decode_cpus
    auto = cfg.actors in ("auto", 0)
    if cfg.cpus_per_actor != "auto":
        c = float(cfg.cpus_per_actor)
    elif auto and not total_gpu and nodes:
        smallest = min(nodes, key=lambda nd: nd["CPU"])
        free = smallest["CPU"] - d
        k = cpu_actors_per_node(free, math.ceil(units / len(nodes)),
                                smallest.get("memory", 0.0), actor_bytes)
        c = max(free / k, min(d, 1.0))
    else:
        c = 1.0
    if auto:
        n = total_gpu if total_gpu else (int((total_cpu - d) / c + 1e-9) if c > 0 else len(nodes))
        n = max(1, min(n, units))
    else:
        n = int(cfg.actors)
    gpu = 1.0 if use_gpus("auto", n, {"GPU": total_gpu}) else 0.0
    if total_gpu and not gpu:
        raise ResourceError(f"actors={n} asks for one GPU each; the cluster has {total_gpu} GPU(s): "
                            f"use actors={total_gpu} (or actors=auto)")
    if not leaves_room_for_data(nodes, n, c, gpu, d):  # the rule of dms_ray.distributed.cluster
        fits = [k for k in range(n, 0, -1) if leaves_room_for_data(nodes, k, c, gpu, d)]
        biggest = max(nd["CPU"] for nd in nodes) if nodes else 0.0
        hint = f"actors={fits[0]}" if fits else f"cpus_per_actor <= {max(0.0, biggest - d):g}"
        raise ResourceError(
            f"{n} actor(s) x {c:g} CPU{' + 1 GPU' if gpu else ''} do not leave {d:g} CPU for the "
            f"decode tasks on any node (nodes: {describe_nodes(nodes)}); the job would wait "
            f"forever. What fits: {hint} (or a smaller decode_cpus)")
    res = {"num_cpus": c, **({"num_gpus": 1} if gpu else {})}
    return n, res


def calls_per_actor(units: int, actors: int) -> int:
    """Units an actor takes at once: 2, so that one samples on the actor's sampler thread while
    the other encodes and writes its part; 1 when there are at most two units per actor, where
    the first actor ready would otherwise take two units and leave a later one idle (seen: a
    5-sample job of 2 units on 2 actors ran both units on one actor). Also the tasks queued at
    an actor, so that a unit waits in Ray Data's queue for the next actor free instead."""
    return 2 if units > 2 * actors else 1




def actor_threads(cfg: GenerateConfig, res: dict[str, float], pinned: int = 0) -> int:
    """Torch threads of each actor: ``cfg.threads``, else ``pinned`` (an ``OMP_NUM_THREADS``
    the job's environment sets on purpose, :func:`pinned_threads`), else its CPUs rounded up:
    Ray would set ``OMP_NUM_THREADS`` to their floor, leaving 1.5 CPUs sampling on one core
    (the decode share beside the actor is busy only while a unit is read)."""
    return cfg.threads or pinned or max(1, math.ceil(res.get("num_cpus", 1.0) - 1e-9))


def pinned_threads() -> int:
    """``OMP_NUM_THREADS`` set by the job's runtime environment or, for the workers of a local
    cluster that inherit it, the driver's environment; 0 when neither sets one."""
    env = (ray.get_runtime_context().runtime_env or {}).get("env_vars") or {}
    value = str(env.get("OMP_NUM_THREADS") or os.environ.get("OMP_NUM_THREADS") or "")
    return int(value) if value.isdigit() else 0


def run_generate(cfg: GenerateConfig, progress: bool = True) -> Summary:
    """Generate the missing views of ``cfg.input`` into ``cfg.output`` holding the folder's
    lease (:mod:`dms_ray.generate.lease`): a second job on the same folder is refused
    (:class:`LeaseHeldError`) before it touches anything."""
    cfg, output = _absolute_output(cfg)
    with acquire(output) as lease:
        log.info("%s: lease held by job %s", output, lease.job_id)
        return _generate(cfg, output, progress)


def _generate(cfg: GenerateConfig, output: Location, progress: bool) -> Summary:
    # 1. clean what killed runs left (the lease is held: no live job is writing here)
    _prepare_output(cfg, output)
    if not ray.is_initialized():
        ray.init(log_to_driver=False)
    t0, began = time.perf_counter(), time.time()
    # 2. list the input (a bundled sample is first written as shards beside the output)
    pixels: dict[str, int] = {}  # H x W per sample where the shard rows say (units by cost)
    ids, sources, loader, list_errors = _list_input(cfg, output, pixels)
    n_inputs = len(ids) + len(list_errors)  # an unreadable shard file counts as one input
    gen_id = generator_id(cfg.model, cfg.unet)
    conventions = run_conventions(cfg)  # once: a URI model's folder is listed for it
    keys = view_keys(cfg, gen_id, conventions)
    # the actors start (and load the model) now, while the driver scans OUTPUT and plans
    pipeline = None
    if cfg.start_actors == "early" and ids:
        pipeline = _Pipeline(cfg, loader, gen_id, keys, -(-len(ids) // cfg.batch_size), progress)
    try:
        # 3. resume: keep only what is missing for these parameters
        plan, before = _plan(cfg, output, ids, list_errors, gen_id, keys, conventions)
        todo = list(plan.todo)
        units = work_units(todo, cfg.batch_size,
                           pixels if all(pixels.get(s) for s in todo) else None)
        log.info("%d inputs: %d to do in %d unit(s), %d already written", plan.inputs,
                 len(plan.todo), len(units), len(plan.skipped))
        if units and pipeline is None:
            pipeline = _Pipeline(cfg, loader, gen_id, keys, len(units), progress)
        if pipeline is not None:  # 4.-5. the Ray Data plan runs as its units arrive
            pipeline.put(units, plan.todo, sources, frozenset(todo[: cfg.pictures]))
    except BaseException:
        if pipeline is not None:  # a planning error ends the started pipeline, then propagates
            with contextlib.suppress(Exception):
                pipeline.close()
                pipeline.wait(began)
        raise
    if pipeline is not None:
        pipeline.close()
    plan_s = time.perf_counter() - t0
    status: dict[str, dict[str, Any]] = {}
    aborted = ""
    stages: dict[str, float] = {}
    if pipeline is not None:
        status, aborted, stages = pipeline.wait(began)
    # 6. the account, from what is on disk
    t_account = time.perf_counter()
    summary, errors = account(output, plan, keys, before, status, n_inputs, aborted)
    summary.seconds = time.perf_counter() - t0
    summary.stages = {**stages, "plan_s": plan_s, "account_s": time.perf_counter() - t_account}
    summary.conventions = conventions.describe(cfg.pad_to)
    write_errors(output, errors)
    summary.write(output)
    if cfg.tracking.enabled:
        track(cfg, summary, output)
    return summary


def _absolute_output(cfg: GenerateConfig) -> tuple[GenerateConfig, Location]:
    """The config with an absolute output folder, or a URI as given (``--input`` and
    ``--output`` given)."""
    if not cfg.input:
        raise ValueError("--input is required")
    if not cfg.output:
        raise ValueError("--output is required")
    if storage.is_uri(cfg.output):
        output = storage.location(cfg.output)
        return dataclasses.replace(cfg, output=str(output)), output
    output = Path(cfg.output).resolve()
    return dataclasses.replace(cfg, output=str(output)), output


class OutputFolderError(ValueError):
    """The output folder cannot be used as asked (e.g. ``--overwrite`` through a link)."""


def _prepare_output(cfg: GenerateConfig, output: Location) -> None:
    """Clear the output for ``--overwrite`` (never through a symbolic link) and remove dms-ray's
    temporary files of killed runs (an object store has none: one PUT per object). Called
    holding the lease; the planning scan then quarantines foreign parts."""
    if storage.is_uri(output):
        if cfg.overwrite:
            for sub in ("views", "png", "pictures", "errors"):
                storage.delete_tree(storage.join(output, sub))
        return
    if cfg.overwrite:
        for sub in ("views", "png", "pictures", "errors"):
            target = output / sub
            if target.is_symlink():
                raise OutputFolderError(
                    f"--overwrite: {target} is a symbolic link (to {os.readlink(target)}); "
                    f"dms-ray does not delete through links: remove the link or its contents "
                    f"yourself")
            if target.exists():
                shutil.rmtree(target)
    output.mkdir(parents=True, exist_ok=True)
    stale = remove_stale_temp_files(output)
    if stale:
        log.info("removed %d temporary file(s) left by an interrupted run", len(stale))


def _list_input(cfg: GenerateConfig, output: Location, pixels: dict[str, int]
                ) -> tuple[list[str], dict[str, Any], Any, list[dict[str, str]]]:
    """(sample ids, each id's source, the loader of a dataset layout's references or None, error
    rows of unreadable shard files); ``pixels`` gets each shard sample's H x W."""
    in_path = storage.location(cfg.input)
    dataset = detect_dataset(cfg.input) if cfg.dataset == "auto" else cfg.dataset
    if storage.is_uri(in_path) and dataset not in ("shards", "sample"):
        raise ShardError(f"{cfg.input}: --dataset {dataset} reads local (or shared) folders; a "
                         f"URI input must hold stereo shards (jobs/make_shards.py)")
    if dataset == "sample":
        in_path = bundled_sample_shards(cfg.input, storage.join(output, "input"))
    list_errors: list[dict[str, str]] = []
    loader = None
    if dataset in ("shards", "sample"):
        sources: dict[str, Any]
        sources, ids, list_errors = list_shard_input(in_path, pixels)
    else:
        from dms_ray.data import layouts

        refs = layouts.open_layout(dataset, in_path, split=cfg.split).list_refs()
        ids = [r.sample_id for r in refs]
        sources, loader = {r.sample_id: r for r in refs}, layouts.load_ref
    if cfg.limit:
        ids = ids[: cfg.limit]
    return ids, sources, loader, list_errors


def _plan(cfg: GenerateConfig, output: Location, ids: list[str],
          list_errors: list[dict[str, str]], gen_id: str, keys: dict[str, str],
          conventions: Conventions) -> tuple[Plan, dict[tuple[str, str], str]]:
    """(the plan of what is missing, the views on disk before this run); writes
    ``manifest.json`` and ``config.yaml``."""
    views_dir = storage.join(output, "views")
    # one scan: foreign parts quarantined, a duplicate keeps this recipe's row, what is there
    quarantined, dupes, before = scan_views(views_dir, keys)
    for row in quarantined:
        log.warning("%s", row["message"])
    if dupes:
        log.warning("%s: removed %d duplicate view row(s) left by an earlier run", views_dir, dupes)
    plan = plan_work(ids, keys, before, cfg.overwrite, output)
    plan.errors = quarantined + list_errors
    manifest = {"generator": gen_id, "model": cfg.model, "unet": cfg.unet,
                "conventions": conventions.describe(cfg.pad_to),
                "views": {n: s.position for n, s in cfg.specs.items()},
                "steps": cfg.steps, "scheduler": cfg.scheduler, "seed": cfg.seed, "params_keys": keys}
    storage.write_bytes(storage.join(output, "manifest.json"),
                        json.dumps(manifest, indent=2).encode())
    storage.write_bytes(storage.join(output, "config.yaml"), dump_yaml(cfg).encode())
    return plan, before


class _Pipeline:
    """The Ray Data plan (a streaming read of a :class:`UnitFeed`, decode tasks, the actor pool),
    run by a driver thread from the moment it is built: the actors start and load the model
    while the driver plans, and each unit samples as soon as it is fed (:mod:`.feed`).

    ``units`` sizes the actor pool (:func:`plan_actors`): the known count, or before the plan
    the input's sample count over ``batch_size``."""

    def __init__(self, cfg: GenerateConfig, loader: Any, gen_id: str, keys: dict[str, str],
                 units: int, progress: bool) -> None:
        n_actors, res = plan_actors(cfg, node_resources(), units, model_bytes(cfg.model, cfg.unet))
        threads = actor_threads(cfg, res, pinned_threads())
        log.info("%d actor(s), each %s, %d torch thread(s)", n_actors, res, threads)
        if not sys.stderr.isatty():  # ray job logs, CI, a file: the job's one line per interval
            ray.data.DataContext.get_current().enable_progress_bars = False
            log.info("the actors are starting; Ray logs an 'E ... core_worker.cc' line saying "
                     "their constructor arguments are in the object store: a notice, not an "
                     "error (the job holds those arguments until it ends)")
        # the feed lives on the driver's node (which the job cannot outlive anyway), so a lost
        # worker node never takes the plan with it
        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
        self.feed = UnitFeed.options(scheduling_strategy=here).remote()
        self.fed = 0
        # One block per fed unit (its own ids, views, sources and picture choice), passed on
        # as soon as it is fed: Ray Data gathers a task's output into blocks of its target
        # size (128 MiB: the whole feed, held to the end) and splits a read into
        # read_op_min_num_blocks (200). A 1-byte target makes every row its own block (a
        # decode task returns a unit as one row, so no unit is ever split), and
        # override_num_blocks=1 keeps the one read whole.
        ds = ray.data.read_datasource(feed_source(self.feed), num_cpus=0, override_num_blocks=1)
        ds.context.target_max_block_size = 1
        ds = ds.map_batches(PrepareUnits(loader), batch_size=None, num_cpus=cfg.decode_cpus)
        # Ray Data spreads actors over the nodes by default; calls_per_actor: why 1 or 2 (also
        # the tasks queued at an actor: Ray Data's default queues more, so the first actor ready
        # took both units of a 2-unit job and the idle second actor was released)
        calls = calls_per_actor(units, n_actors)
        self.ds = ds.map_batches(
            ViewWriter, fn_constructor_args=(cfg, frozenset(), None, gen_id, threads, keys),
            batch_format="pyarrow", batch_size=None,
            compute=ray.data.ActorPoolStrategy(
                size=n_actors, max_concurrent_calls_per_actor=calls,
                max_tasks_in_flight_per_actor=calls, enable_true_multi_threading=True),
            **res,
        )
        self.status: dict[str, dict[str, Any]] = {}
        self.aborted = ""
        self.bar = Progress(0, "generate", enabled=progress)
        self.started = time.time()
        self.thread = threading.Thread(target=self._run, name="dms-pipeline", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        """Stream the status rows back (a unit run twice reports twice)."""
        try:
            for batch in self.ds.iter_batches(batch_format="pyarrow", batch_size=None):
                for row in batch.to_pylist():
                    if row["sample_id"] not in self.status:
                        self.bar.update(1)
                    self.status[row["sample_id"]] = row
        except Exception as exc:  # the pipeline itself failed: account for what is on disk
            self.aborted = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            log.error("generation pipeline stopped: %s", exc)

    def put(self, units: list[list[str]], todo: dict[str, list[str]], sources: dict[str, Any],
            pictures: frozenset[str]) -> None:
        """Feed ``units`` (numbered on from the units fed before), a chunk at a time."""
        self.bar.set_total(self.bar.total + sum(len(u) for u in units))
        for i in range(0, len(units), FEED_CHUNK):
            rows = unit_rows(units[i:i + FEED_CHUNK], todo, sources, pictures, self.fed)
            self.fed += len(rows)
            ray.get(self.feed.put.remote(rows))

    def close(self) -> None:
        """No more units: the pipeline ends once the fed ones are done."""
        ray.get(self.feed.close.remote())

    def wait(self, began: float) -> tuple[dict[str, dict[str, Any]], str, dict[str, float]]:
        """(status by sample, why the pipeline stopped early or "", stage seconds; times to the
        first written view and to the actors' start measured from ``began``)."""
        self.thread.join()
        self.bar.close()
        ray.kill(self.feed)
        stages = stage_seconds(self.status.values(), self.started, time.time(), began)
        return self.status, self.aborted, stages


def account(output: Location, plan: Plan, keys: dict[str, str], before: dict[tuple[str, str], str],
            status: dict[str, dict[str, Any]], n_inputs: int, aborted: str
            ) -> tuple[Summary, list[dict[str, str]]]:
    """Summary and error rows counted from ``OUTPUT/views`` after the run (duplicates removed
    first): a sample is written when every view asked for it is on disk with this run's
    parameters; any other sample to do is failed, with its actor's message or "no output"."""
    views_dir = storage.join(output, "views")
    quarantined, dupes, have = scan_views(views_dir, keys)  # a foreign part may appear meanwhile
    errors = list(plan.errors) + quarantined
    if dupes:
        log.warning("%s: removed %d duplicate view row(s)", views_dir, dupes)
    written, new_views, workers = 0, 0, {}
    for sid, names in plan.todo.items():
        row = status.get(sid, {})
        if all(have.get((sid, n)) == keys[n] for n in names):
            written += 1
            new_views += sum((sid, n) not in before for n in names)
            if row.get("worker"):
                workers[row["worker"]] = workers.get(row["worker"], 0) + 1
            if row.get("stage"):  # written, but an optional file failed
                errors.append({"sample_id": sid, "stage": row["stage"], "message": row["message"]})
            continue
        if row.get("status") == "failed":
            errors.append({"sample_id": sid, "stage": row["stage"], "message": row["message"]})
        else:
            errors.append({"sample_id": sid, "stage": "lost",
                           "message": aborted or "no views on disk and no status from the actors"})
    failed = n_inputs - len(plan.skipped) - written
    summary = Summary(inputs=n_inputs, written=written, skipped=len(plan.skipped), failed=failed,
                      views=new_views, seconds=0.0, output=str(output), duplicates_removed=dupes,
                      aborted=aborted, workers=workers)
    return summary, errors


def track(cfg: GenerateConfig, summary: Summary, output: Location) -> None:
    """Params, counts, pictures and the summary files in one MLflow run, FAILED when the
    pipeline stopped early. A tracking failure is a warning (with its reason): the views on disk
    are the job's result and stay. An object-store output's files are copied to a temporary
    folder first (MLflow logs local files)."""
    if storage.is_uri(output):
        with tempfile.TemporaryDirectory(prefix="dms-track-") as tmp:
            local = Path(tmp)
            names = ["summary.json", "manifest.json", "config.yaml", "errors/errors.csv"]
            names += [f"pictures/{storage.name(f)}"
                      for f in storage.list_files(storage.join(output, "pictures"), ".png")[:16]]
            try:
                for n in names:
                    if storage.is_file(storage.join(output, n)):
                        (local / n).parent.mkdir(parents=True, exist_ok=True)
                        (local / n).write_bytes(storage.read_bytes(storage.join(output, n)))
            except OSError as exc:  # tracking must never lose the generated views
                log.warning("MLflow logging: reading %s failed (%s); the views are complete",
                            output, exc)
                return
            _track(cfg, summary, local, storage.name(output))
        return
    _track(cfg, summary, output, output.name)


def _track(cfg: GenerateConfig, summary: Summary, output: Path, name: str) -> None:
    import mlflow

    from dms_ray import tracking

    t = cfg.tracking
    try:
        with tracking.start_run(t.experiment, t.run_name or name, t.tracking_uri, params=cfg):
            tracking.log_metrics({"inputs": summary.inputs, "written": summary.written,
                                  "skipped": summary.skipped, "failed": summary.failed,
                                  "views": summary.views, "views_per_s": summary.views_per_s,
                                  "seconds": summary.seconds, "actors": len(summary.workers),
                                  "duplicates_removed": summary.duplicates_removed})
            for sheet in sorted((output / "pictures").glob("*.png"))[:16]:
                tracking.log_artifact(sheet, "pictures")
            for name in ("summary.json", "manifest.json", "config.yaml"):
                tracking.log_artifact(output / name)
            if (output / "errors" / "errors.csv").exists():
                tracking.log_artifact(output / "errors" / "errors.csv")
            if summary.aborted:
                mlflow.set_tag("aborted", summary.aborted[:5000])
                mlflow.end_run(status="FAILED")
    except Exception as exc:  # tracking must never lose the generated views
        log.warning("MLflow logging to %s failed (%s: %s); the views and summary.json in %s are "
                    "complete", t.tracking_uri or "the default store", type(exc).__name__, exc, output)
