"""Sweep settings: :class:`SweepConfig` (``conf/sweep/*.yaml``) and its sections, the table-row
:class:`Variant`, :class:`SweepError` and the base depth config every trial starts from."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from dms_ray.cli import OUTPUT, TRACKING_URI, Flag
from dms_ray.config import ConfigError, load_config, replace
from dms_ray.generate.plan import GenerateConfig
from dms_ray.tracking import TrackingConfig

ORACLE = "oracle"
GENERATED = "generated"  # data.views shorthand: OUTPUT/generated/views (made by --generate-missing)


class SweepError(ValueError):
    """A sweep that cannot run as configured (names the file, folder or key and the problem)."""


@dataclass(frozen=True)
class Variant:
    """One row of the ablation table: the views in the loss (names or positions, ``r`` = the
    real right image), its label (default ``r+ll+rr+c``) and sort key (default: list index)."""

    use: tuple[str, ...]
    label: str = ""
    order: float | None = None


@dataclass(frozen=True)
class SyntheticConfig:
    """The synthetic set rendered when the sweep is given no data (``data.path`` empty)."""

    num: int = 12
    height: int = 64
    width: int = 128
    seed: int = 0
    val_fraction: float = 0.25


@dataclass(frozen=True)
class SweepDataConfig:
    """path: stereo shards ("" = the depth config's, else a rendered synthetic set); views:
    ``oracle``, a generated-view folder (or the generation job's OUTPUT holding it as
    ``views/``), ``generated`` (= ``OUTPUT/generated/views``) or ""
    (= the depth config's). Both may be object-store URIs (``s3://…``), passed to every
    trial as given (:func:`resolve_location`)."""

    path: str = ""
    views: str = ""
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)


@dataclass(frozen=True)
class SpaceConfig:
    """The search space. Empty entries keep the depth config's value.

    backbone: registered names or ``module:callable`` plug-ins (one table block each).
    views: view subsets, each ``[r, ll]``, ``"r,ll"`` or ``{use: [...], label: ..., order: ...}``.
    x: rescale factors X > 0: one row per X with ``x_base`` + that row's views (the
        supplementary X ablation: X > 1 the view at s = 1/X, X <= 1 the two outside views at
        -1/X and 1 + 1/X, so 0.5 adds ll*, rr*), plus one row with all of them when ``x_all``.
    lr: learning rates (grid / random choice); lr_range: ``[lo, hi]`` log-uniform (sampled).
    params: dotted DepthConfig keys -> values, e.g. ``{loss.smoothness: [1e-3, 1e-2]}``.
    seeds: ``train.seed`` values (repeats of every configuration; compare averages them).
    """

    backbone: tuple[str, ...] = ()
    views: tuple[tuple[str, ...] | Variant, ...] = ()
    x: tuple[float, ...] = ()
    x_all: bool = True
    x_base: tuple[str, ...] = ("r",)
    lr: tuple[float, ...] = ()
    lr_range: tuple[float, float] | None = None
    params: dict[str, tuple[Any, ...]] = field(default_factory=dict)
    seeds: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if any(not (math.isfinite(x) and x > 0) for x in self.x):
            raise ValueError(f"space.x {list(self.x)}: rescale factors must be finite and > 0")
        if self.lr_range is not None and not 0 < self.lr_range[0] < self.lr_range[1]:
            raise ValueError(f"space.lr_range {list(self.lr_range)}: need 0 < lo < hi")


@dataclass(frozen=True)
class SchedulerConfig:
    """ASHA early stopping on ``metric`` (one Tune result per evaluation). max_t: evaluations
    per trial (0 = from the depth config's max_steps / eval_every)."""

    asha: bool = False
    metric: str = "epe_all"
    mode: Literal["min", "max"] = "min"
    grace_period: int = 1
    reduction_factor: float = 2.0
    max_t: int = 0


@dataclass(frozen=True)
class ResourcesConfig:
    """cpus_per_trial: an in-process (1 worker, CPU) trial's request; driver_cpus: a
    TorchTrainer trial's own share (its workers ask for ``scaling.*``; Tune refuses 0);
    reserve_cpus: kept free for Ray Data stages; max_concurrent: 0 = derived from the
    cluster; torch_threads: torch threads of an in-process trial."""

    cpus_per_trial: float = 1.0
    driver_cpus: float = 0.01
    reserve_cpus: float = 1.0
    max_concurrent: int = 0
    torch_threads: int = 1

    def __post_init__(self) -> None:
        if self.cpus_per_trial <= 0 or self.driver_cpus <= 0:
            raise ValueError("resources.cpus_per_trial and resources.driver_cpus must be > 0 "
                             "(Ray Tune refuses a trial with 0 CPUs; 0.01 works)")
        if self.max_concurrent < 0 or self.reserve_cpus < 0 or self.torch_threads < 1:
            raise ValueError("resources.max_concurrent/reserve_cpus >= 0, torch_threads >= 1")


@dataclass(frozen=True)
class SweepConfig:
    """``jobs/sweep.py`` settings (``conf/sweep/*.yaml``)."""

    name: str = "sweep"
    output: str = "outputs/sweep"
    depth_config: str = "conf/depth/debug.yaml"
    depth: dict[str, Any] = field(default_factory=dict)  # overrides for every trial (dotted ok)
    data: SweepDataConfig = field(default_factory=SweepDataConfig)
    space: SpaceConfig = field(default_factory=SpaceConfig)
    search: Literal["grid", "random"] = "grid"
    num_samples: int = 1
    seed: int = 0  # random search
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    resources: ResourcesConfig = field(default_factory=ResourcesConfig)
    max_failures: int = 1  # retries per trial
    generate: GenerateConfig = field(default_factory=GenerateConfig)  # for --generate-missing
    # experiment, tracking_uri, run_name (of the parent run; default: name), parent_run_id
    tracking: TrackingConfig = field(default_factory=lambda: TrackingConfig(experiment="dms-sweep"))
    compare: bool = True
    # re-running the same sweep after its driver died continues it: finished trials are kept,
    # unfinished ones resume from their checkpoints, the parent MLflow run goes on
    resume: bool = True

    def __post_init__(self) -> None:
        if self.num_samples < 1 or self.max_failures < 0:
            raise ValueError("num_samples >= 1 and max_failures >= 0")
        if not self.tracking.enabled:
            raise ValueError("tracking.enabled=false: a sweep records every trial in MLflow "
                             "(compare reads them back); point tracking.tracking_uri elsewhere")
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", self.name):
            raise ValueError(f"name {self.name!r}: letters, digits, '_', '.', '-' only")


def resolve_path(path: str | Path) -> Path:
    """Absolute path: as given, else relative to the current folder, else to the repository."""
    from dms_ray.cli import REPO_ROOT

    p = Path(path).expanduser()
    if p.is_absolute() or p.exists():
        return p.resolve()
    candidate = REPO_ROOT / p
    return candidate.resolve() if candidate.exists() else p.resolve()


def resolve_location(loc: str) -> str:
    """A data location for the trials: an object-store URI as given (never a local path),
    else :func:`resolve_path`."""
    from dms_ray.data import storage

    return str(storage.location(loc)) if storage.is_uri(loc) else str(resolve_path(loc))


def base_depth_config(cfg: SweepConfig) -> Any:
    """The depth config every trial starts from: ``depth_config`` + ``depth`` overrides."""
    from dms_ray.depth.config import DepthConfig

    path = resolve_path(cfg.depth_config)
    if not path.is_file():
        raise SweepError(f"depth_config {cfg.depth_config}: file not found ({path})")
    try:
        return replace(load_config(DepthConfig, path), **dotted(cfg.depth))
    except ConfigError as exc:
        raise SweepError(f"{path} with the sweep's depth overrides: {exc}") from exc


def dotted(overrides: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested and/or dotted overrides -> ``{"train.lr": 1e-3}`` (lists stay values)."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.update(dotted(value, f"{name}."))
        else:
            out[name] = list(value) if isinstance(value, tuple) else value
    return out


#: The sweep job's flags (``jobs/sweep.py``), each setting one config key.
FLAGS = (OUTPUT, TRACKING_URI,
         Flag("resume", "start a new sweep even if this one's last run was killed (default: "
                        "it resumes)", name="no-resume", switch=True, value="false"))
