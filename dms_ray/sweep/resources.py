"""Resources of a sweep: GPUs per trial (the shared rule :func:`dms_ray.distributed.cluster.use_gpus`), each
trial's Tune request and footprint, how many trials run at once, and the ASHA scheduler."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import Any

from dms_ray.distributed.cluster import use_gpus
from dms_ray.sweep.config import ResourcesConfig, SchedulerConfig, SweepError

log = logging.getLogger(__name__)


def trial_use_gpu(scaling: Any, cluster: Mapping[str, float]) -> bool:
    """Whether a trial's workers get GPUs: the depth job's rule (:func:`dms_ray.distributed.cluster.use_gpus`:
    only when the cluster has one per worker), its error raised as :class:`SweepError`."""
    try:
        return use_gpus(scaling.use_gpu, scaling.workers, cluster)
    except ValueError as exc:
        raise SweepError(f"scaling.{exc} per trial") from exc


def trial_footprint(mode: str, res: ResourcesConfig, scaling: Any, gpu: bool
                    ) -> tuple[dict[str, float], float, float]:
    """(Tune resource request of the trial, CPUs and GPUs the whole trial occupies)."""
    if mode == "inprocess":
        return {"cpu": res.cpus_per_trial}, res.cpus_per_trial, 0.0
    cpus = res.driver_cpus + scaling.workers * scaling.cpus_per_worker
    return {"cpu": res.driver_cpus}, cpus, float(scaling.workers) if gpu else 0.0


def max_concurrent(cluster: Mapping[str, float], trial_cpus: float, trial_gpus: float,
                   reserve_cpus: float, requested: int = 0) -> int:
    """How many trials may run at once: the CPUs left after ``reserve_cpus`` (Ray Data stages)
    divided by a trial's CPUs, bounded by the GPUs; at least 1 when one trial fits at all.

    >>> max_concurrent({"CPU": 2}, 1, 0, 1)
    1
    >>> max_concurrent({"CPU": 64, "GPU": 8}, 1.01, 1, 1)
    8
    """
    cpus = float(cluster.get("CPU", 0))
    if trial_cpus > cpus:
        raise SweepError(f"a trial needs {trial_cpus:g} CPUs, the cluster has {cpus:g}")
    n = max(1, math.floor((cpus - reserve_cpus) / trial_cpus + 1e-9))
    if trial_gpus > 0:
        gpus = float(cluster.get("GPU", 0))
        if trial_gpus > gpus:
            raise SweepError(f"a trial needs {trial_gpus:g} GPUs, the cluster has {gpus:g}")
        n = min(n, math.floor(gpus / trial_gpus + 1e-9))
    if requested:
        if requested > n:
            log.warning("resources.max_concurrent=%d > %d that fit the cluster now; Tune will "
                        "queue the rest (or the autoscaler adds nodes)", requested, n)
        return requested
    return n


def evaluations_per_trial(base: Any, num_train: int = 0) -> int:
    """Tune results a trial reports: one per evaluation (``eval_every``), the last included.
    ``train.max_steps`` 0 means epochs of ``num_train`` rows (as the depth job counts them)."""
    steps, every = base.train.max_steps, base.train.eval_every
    if not steps:
        steps = base.train.epochs * (num_train // (base.train.batch_size * base.scaling.workers))
    return max(1, math.ceil(steps / every)) if steps and every else 1


def asha_scheduler(s: SchedulerConfig, base: Any, num_train: int = 0) -> Any:
    """ASHA over evaluations (``training_iteration`` = one Tune result per evaluation);
    ``max_t`` defaults to :func:`evaluations_per_trial`."""
    from ray.tune.schedulers import ASHAScheduler

    max_t = s.max_t or evaluations_per_trial(base, num_train)
    if s.grace_period > max_t:
        raise SweepError(f"scheduler.grace_period {s.grace_period} > max_t {max_t} evaluations")
    return ASHAScheduler(time_attr="training_iteration", max_t=max_t,
                         grace_period=s.grace_period, reduction_factor=s.reduction_factor)
