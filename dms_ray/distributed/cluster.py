"""What the Ray cluster offers, in one place: GPU requests are derived from it, never assumed.

Asking for ``num_gpus=1`` on a CPU-only cluster waits forever, so every job decides
through :func:`use_gpus` whether its workers get GPUs.
"""

from __future__ import annotations

from collections.abc import Mapping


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
    """CPU / GPU totals of each alive node."""
    import ray

    return [{"CPU": float(n["Resources"].get("CPU", 0)), "GPU": float(n["Resources"].get("GPU", 0))}
            for n in ray.nodes() if n.get("Alive")]


def worker_resources(mode: str, workers: int, cpus_per_worker: float,
                     nodes: list[dict[str, float]] | None = None) -> tuple[bool, dict[str, float]]:
    """(GPUs or not, ``resources_per_worker``) of ``workers`` Ray Train workers: the rule of
    :func:`use_gpus` on the cluster's totals, then a check that the workers fit on the nodes
    as they are (a GPU node with fewer CPUs than ``GPUs x cpus_per_worker`` cannot host a
    worker per GPU): a ``ValueError`` that says what fits instead of a job that waits forever."""
    nodes = node_resources() if nodes is None else nodes
    totals = {"CPU": sum(n["CPU"] for n in nodes), "GPU": sum(n["GPU"] for n in nodes)}
    gpu = use_gpus(mode, workers, totals)
    c = float(cpus_per_worker)
    fits = sum(min(int(n["GPU"] + 1e-9) if gpu else workers,
                   int(n["CPU"] / c + 1e-9) if c > 0 else workers) for n in nodes)
    if fits < workers:
        have = ", ".join(f"{n['CPU']:g} CPU" + (f" + {n['GPU']:g} GPU" if n["GPU"] else "")
                         for n in nodes)
        raise ValueError(f"{workers} worker(s) x {c:g} CPU{' + 1 GPU' if gpu else ''} do not fit the "
                         f"nodes ({have}): {fits} fit; the job would wait forever. Use fewer workers "
                         f"or a smaller cpus_per_worker")
    return gpu, {"CPU": c, **({"GPU": 1.0} if gpu else {})}
