"""What the Ray cluster offers, and the one resource rule of every job, in one place.

**GPUs** are derived from the cluster, never assumed: asking for ``num_gpus=1`` on a CPU-only
cluster waits forever, so every job decides through :func:`use_gpus` whether its workers get
GPUs.

**Room for Ray Data** (docs/DESIGN.md, "Resources"): every job that runs Ray Data beside or
inside its actors or workers keeps CPUs free for the data tasks on at least one node, however
Ray places the actors (packed on few nodes or spread over many); a request that cannot fit is
refused before anything starts, with what fits (:class:`ResourceError`). Without it the actors
take every CPU, Ray Data logs "Cluster resources are not enough to run any task" and the job
waits forever without an error. :func:`leaves_room_for_data` is the check.

- Generation (``dms_ray.distributed.generate.plan_actors``): the actors are Ray Data's own, so
  ``decode_cpus`` (0.5) free beside them is enough for one decode task of that size.
- Ray Train jobs (:func:`worker_resources`; the generator and depth trainers, and a sweep
  trial's trainer): Ray Data inside Ray Train gets only what Ray Train's reservation leaves,
  shared out per node in **whole** CPUs (``ray.data``'s autoscaling coordinator divides each
  node's leftover with ``//``): 0.5 CPU left free was measured to run no read task at all. So
  ``scaling.data_cpus`` is a whole number of CPUs (default 1) left free on one node, and
  ``cpus_per_worker=auto`` gives the workers what remains (2 workers on 2 CPUs: 0.5 each; the
  workers' torch threads are set by ``train.num_threads``, not by this logical share).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

from dms_ray.train.scaling import check_scaling

DATA_CPUS = 1.0  # default whole CPUs a Ray Train job keeps free for its Ray Data tasks


class ResourceError(ValueError):
    """The requested actors or workers do not fit the cluster (the job would wait forever)."""


def cluster_resources() -> dict[str, float]:
    import ray

    return {k: float(v) for k, v in ray.cluster_resources().items()}


def use_gpus(mode: str, workers: int, resources: Mapping[str, float] | None = None) -> bool:
    """``auto``: GPUs only when the cluster has one per worker; ``yes``: required (a clear error
    when missing); ``no``: CPU only."""
    if mode not in ("auto", "yes", "no"):
        raise ValueError(f"use_gpu must be auto, yes or no, got {mode!r}")
    if mode == "no":
        return False
    gpus = float((resources if resources is not None else cluster_resources()).get("GPU", 0))
    if mode == "yes" and gpus < workers:
        raise ValueError(f"use_gpu=yes but the cluster has {gpus:g} GPU(s) for {workers} worker(s)")
    return gpus >= workers


def node_resources() -> list[dict[str, float]]:
    """CPU / GPU totals and memory (bytes, Ray's ``memory`` resource) of each alive node."""
    import ray

    return [{"CPU": float(n["Resources"].get("CPU", 0)), "GPU": float(n["Resources"].get("GPU", 0)),
             "memory": float(n["Resources"].get("memory", 0))}
            for n in ray.nodes() if n.get("Alive")]


def describe_nodes(nodes: list[dict[str, float]]) -> str:
    return ", ".join(f"{n['CPU']:g} CPU" + (f" + {n['GPU']:g} GPU" if n["GPU"] else "")
                     for n in nodes) or "none"


def place(nodes: list[dict[str, float]], n: int, cpus: float, gpus: float, spread: bool
          ) -> list[float] | None:
    """Free CPU per node after placing ``n`` actors of ``cpus`` (+ ``gpus``) each (packed: first
    fit; spread: round robin), or None when they do not fit."""
    free = [[nd["CPU"], nd["GPU"]] for nd in nodes]
    start = 0
    for _ in range(n):
        order = list(range(start, len(free))) + list(range(start)) if spread else range(len(free))
        for i in order:
            if free[i][0] >= cpus - 1e-9 and free[i][1] >= gpus - 1e-9:
                free[i][0] -= cpus
                free[i][1] -= gpus
                start = (i + 1) % len(free)
                break
        else:
            return None
    return [f[0] for f in free]


def leaves_room_for_data(nodes: list[dict[str, float]], n: int, cpus: float, gpus: float,
                         data_cpus: float, packed_only: bool = False) -> bool:
    """Whether ``n`` actors of ``cpus`` (+ ``gpus``) fit the nodes and leave ``data_cpus`` free on
    at least one node, packed or spread (Ray Data places its actors as it likes), or only
    packed (``packed_only``: Ray Train's placement group, ``PACK`` by default)."""
    for spread in (False,) if packed_only else (False, True):
        free = place(nodes, n, cpus, gpus, spread)
        if free is None or max(free, default=0.0) < data_cpus - 1e-9:
            return False
    return True


def worker_resources(mode: str, workers: int, cpus_per_worker: float | Literal["auto"],
                     data_cpus: float = DATA_CPUS, nodes: list[dict[str, float]] | None = None,
                     beside_cpus: float = 0.0) -> tuple[bool, dict[str, float]]:
    """(GPUs or not, ``resources_per_worker``) of ``workers`` Ray Train workers whose training
    data Ray Data reads beside them.

    GPUs follow :func:`use_gpus` on the cluster's totals. ``cpus_per_worker="auto"``: the most
    CPUs, up to 1 in steps of 0.05, that leave ``data_cpus`` free on one node (on one 2-CPU node,
    2 workers get 0.5 each). An explicit value that does not leave room, or workers that do not
    fit the nodes at all, raise :class:`ResourceError` naming what fits. The workers are placed
    as Ray Train places them (``PACK``); ``beside_cpus``: CPUs something else holds beside them
    (a Tune trial's own driver)."""
    nodes = node_resources() if nodes is None else nodes
    totals = {"CPU": sum(n["CPU"] for n in nodes), "GPU": sum(n["GPU"] for n in nodes)}
    gpu = use_gpus(mode, workers, totals)
    g = 1.0 if gpu else 0.0
    check_scaling(cpus_per_worker, data_cpus, 0)

    def fits(c: float, n: int = workers) -> bool:
        return leaves_room_for_data(nodes, n, c, g, data_cpus + beside_cpus, packed_only=True)

    auto = cpus_per_worker == "auto"
    top = 20 if auto else max(20, int(float(cpus_per_worker) * 20 + 1e-9))

    def most(n: int) -> float | None:  # the most CPUs (up to 1, or to the asked), in 0.05 steps
        return next((k / 20 for k in range(top, 0, -1) if fits(k / 20, n)), None)

    c = most(workers) if auto else float(cpus_per_worker)
    if c is None or not fits(c):
        best = None if auto else most(workers)
        hints = [f"cpus_per_worker={best:g}"] if best is not None else []
        fewer = next((k for k in range(workers - 1, 0, -1)
                      if (most(k) if auto else fits(float(cpus_per_worker), k))), None)
        hints += [f"{fewer} worker(s)"] if fewer else []
        placed = c is not None and any(place(nodes, workers, c, g, s) for s in (False, True))
        why = (f"do not leave {data_cpus + beside_cpus:g} CPU free on any node for Ray Data "
               f"(scaling.data_cpus)" if placed else "do not fit")
        smaller = " (or a smaller scaling.data_cpus)" if data_cpus > 1 else ""
        raise ResourceError(
            f"{workers} Ray Train worker(s) x {cpus_per_worker if auto else f'{c:g}'} CPU"
            f"{' + 1 GPU' if gpu else ''} {why} (nodes: {describe_nodes(nodes)}); the job would "
            f"wait forever. What fits: {' or '.join(hints) or 'nothing on these nodes'}{smaller}")
    return gpu, {"CPU": c, **({"GPU": 1.0} if gpu else {})}
