"""``train.init_from``: start a training job from another run's weights (weights only).

Both training jobs accept ``train.init_from=PATH`` (``--init-from PATH``). Unlike resuming, it
loads the network's weights and nothing else: the optimiser, the learning-rate schedule, the
EMA and the step counter start fresh (``global_step`` 0), and the run is a new MLflow run whose
params record the source. When the output already holds a checkpoint of the run, the job
resumes it instead and ``init_from`` is ignored (logged): re-running a command must continue
it, not start it over. This is the two-stage recipe of the DMS paper (ICCV 2025, Sec. 4.1):
stage-2 networks pretrained on SceneFlow are fine-tuned on KITTI.

This module holds what both jobs share: reading a weights file (``.safetensors`` or a
``torch.load(weights_only=True)`` file: no pickled code runs), the strict key / shape check that
names the file and the first offending key, and finding a run folder's newest checkpoint. What
a checkpoint *folder* of each job holds is read by the job's own ``checkpoints`` module.
A source may be an object-store URI (``s3://…``, :mod:`dms_ray.data.storage`): it is listed
and read there.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping

import torch
from torch import Tensor, nn

from dms_ray.data import storage
from dms_ray.data.storage import Location
from dms_ray.torch_utils import load_weights_file


class InitFromError(ValueError):
    """A ``train.init_from`` source that is missing, unreadable or does not fit the model."""


def read_weights(file: Location, key: str | None = None) -> dict[str, Tensor]:
    """The tensors of ``file`` (``.safetensors``, else ``torch.load(weights_only=True)``).

    ``key``: take the state dict nested under this key when the file holds one (a training
    state with ``model`` / ``unet`` beside the optimiser). DDP's ``module.`` prefixes are
    dropped; non-tensor entries are ignored."""
    file = storage.location(file)
    if not storage.is_file(file):
        raise InitFromError(f"train.init_from {str(file)!r}: no such file")
    try:
        raw = load_weights_file(file)
    except Exception as exc:  # any reader error becomes one message naming the file
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise InitFromError(f"train.init_from {str(file)!r}: cannot read it as weights "
                            f"({type(exc).__name__}: {first})") from exc
    if key is not None and isinstance(raw, Mapping) and isinstance(raw.get(key), Mapping):
        raw = raw[key]
    if not isinstance(raw, Mapping):
        raise InitFromError(f"train.init_from {str(file)!r}: holds a {type(raw).__name__}, "
                            f"not a state dict")
    state = {k.removeprefix("module."): v for k, v in raw.items() if isinstance(v, Tensor)}
    if not state:
        raise InitFromError(f"train.init_from {str(file)!r}: contains no tensors")
    return state


def load_into(module: nn.Module, state: Mapping[str, Tensor], file: Location, what: str) -> int:
    """Copy ``state`` into ``module`` strictly (every key, every shape); returns the number of
    tensors. ``what`` names the model in the error (e.g. ``model.backbone=pasmnet``)."""
    target = module.state_dict()
    name = f"train.init_from {str(file)!r}"
    unexpected = [k for k in state if k not in target]
    missing = [k for k in target if k not in state]
    if unexpected or missing:
        detail = []
        if missing:
            detail.append(f"lacks {len(missing)} of its keys, first {missing[0]!r}")
        if unexpected:
            detail.append(f"has {len(unexpected)} keys it does not, first {unexpected[0]!r}")
        raise InitFromError(f"{name} does not fit {what}: the file {'; '.join(detail)}")
    for key, value in state.items():
        if tuple(value.shape) != tuple(target[key].shape):
            raise InitFromError(f"{name} does not fit {what}: {key!r} has shape "
                                f"{tuple(value.shape)}, the model's is {tuple(target[key].shape)}")
    with torch.no_grad():
        for key, value in state.items():
            target[key].copy_(value.to(target[key].dtype))
    return len(state)


def newest_checkpoint(run_folder: Location, patterns: Iterable[str], marker: str,
                      step_of: Callable[[Location], int]) -> Location | None:
    """The checkpoint folder under ``run_folder`` (matching any of ``patterns``, holding
    ``marker``) with the highest ``step_of``; None when there is none."""
    found = [p for pat in patterns for p in storage.find_dirs(run_folder, pat)
             if storage.is_file(storage.join(p, marker))]
    return max(found, key=step_of, default=None)


def json_step(file: Location) -> int:
    """``global_step`` of a checkpoint's JSON record (``meta.json`` / ``trainer_state.json``)."""
    try:
        return int(json.loads(storage.read_bytes(file))["global_step"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InitFromError(f"train.init_from: {file}: no readable global_step ({exc})") from exc


__all__ = ["InitFromError", "json_step", "load_into", "newest_checkpoint", "read_weights"]
