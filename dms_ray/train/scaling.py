"""``scaling:`` of both training jobs: how many Ray Train workers, GPUs or not, their CPUs, the
CPUs left to Ray Data, and how often a lost worker restarts the group.

How the CPUs are sized, and why ``data_cpus`` is a whole number, is the resource rule of
``dms_ray.distributed.cluster`` (docs/DESIGN.md, "Resources").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


def check_scaling(cpus_per_worker: float | str, data_cpus: float, max_failures: int) -> None:
    """The checks of a ``scaling`` section (also run by ``worker_resources``)."""
    if cpus_per_worker != "auto" and (isinstance(cpus_per_worker, str) or cpus_per_worker < 0):
        raise ValueError(f"scaling.cpus_per_worker must be auto or >= 0, got {cpus_per_worker!r}")
    if data_cpus < 1 or data_cpus != int(data_cpus):
        raise ValueError(f"scaling.data_cpus must be a whole number of CPUs >= 1, got "
                         f"{data_cpus:g} (inside Ray Train, Ray Data is given only the whole CPUs "
                         f"left free on a node)")
    if max_failures < -1:
        raise ValueError(f"scaling.max_failures must be >= 0 (or -1: no limit), got {max_failures}")


@dataclass(frozen=True)
class ScalingConfig:
    """workers: Ray Train workers (the local backend / in-process runner is one);
    use_gpu: auto (GPUs only when the cluster has one per worker), yes, no;
    cpus_per_worker: Ray resources per worker, auto = up to 1, less where the workers would
    leave no ``data_cpus`` free on any node for Ray Data; data_cpus: whole CPUs kept free on one
    node for the Ray Data tasks that feed the workers; max_failures: times a lost worker
    restarts the group from the last checkpoint (Ray Train's ``FailureConfig``) before the run
    fails."""

    workers: int = 1
    use_gpu: Literal["auto", "yes", "no"] = "auto"
    cpus_per_worker: Literal["auto"] | float = "auto"
    data_cpus: float = 1.0
    max_failures: int = 2

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"scaling.workers must be >= 1, got {self.workers}")
        check_scaling(self.cpus_per_worker, self.data_cpus, self.max_failures)
