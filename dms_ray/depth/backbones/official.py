"""Official checkpoint files: read a network's published checkpoint as its repository saves it,
and write a dms-ray network back in that layout.

Each built-in network class carries an :class:`OfficialFormat` as its class attribute
``official``. It says how the official repository saves a checkpoint:

* ``wrapper``: the key of the saved dict that holds the weights (``"model"`` for GwcNet / CFNet,
  ``"state_dict"`` for PASMnet / StereoNet), or ``None`` for a bare state dict;
* ``prefix``: ``"module."`` where the repository saved an ``nn.DataParallel``;
* ``extras``: the non-tensor entries written beside the weights on export (``epoch`` ...;
  for a split format, ``{file name: entries}``);
* ``files``: for a checkpoint split over several files (Monodepth2's ``encoder.pth`` and
  ``depth.pth``), ``(file name, key prefix)`` pairs: the combined official state dict prefixes
  each file's keys with its prefix;
* ``renames``: ``(official prefix, dms-ray prefix)`` pairs mapping key names both ways (the
  first pair whose side matches wins; unmatched keys keep their name);
* ``to_dms`` / ``to_official``: optional functions ``(net, state) -> state`` for conversions a
  rename cannot express (tensor layouts), applied after / before the renames;
* ``unused``: optional ``net -> {official key: tensor}`` of parameters the official code builds
  but never uses in its forward pass (CFNet's ``combine3``): dropped on load, written (as
  zeros of the official shape) on export so the official code's strict ``load_state_dict``
  accepts the file.

:func:`official_state` / :func:`from_official` convert between the two state dicts;
:func:`read_official` / :func:`export_official` read / write the files. Loading goes through
:func:`dms_ray.depth.backbones.weights.load_init_weights`, which tries dms-ray's own layout first.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from dms_ray.depth.backbones.common import BackboneError
from dms_ray.torch_utils import load_weights_file, unwrap

State = dict[str, Tensor]
Convert = Callable[[nn.Module, State], State]


class OfficialFormatError(BackboneError):
    """A file that is not the network's official checkpoint, or a network without one."""


@dataclass(frozen=True)
class OfficialFormat:
    """How one official repository saves its checkpoints (see the module docstring)."""

    repository: str
    wrapper: str | None = None
    prefix: str = ""
    extras: Mapping[str, Any] = field(default_factory=dict)
    files: tuple[tuple[str, str], ...] = ()
    renames: tuple[tuple[str, str], ...] = ()
    to_dms: Convert | None = None
    to_official: Convert | None = None
    unused: Callable[[nn.Module], State] | None = None


def format_of(net: nn.Module) -> OfficialFormat:
    """The :class:`OfficialFormat` of ``net`` (a DDP wrapper is seen through)."""
    fmt = getattr(type(unwrap(net)), "official", None)
    if not isinstance(fmt, OfficialFormat):
        raise OfficialFormatError(f"{type(unwrap(net)).__name__} has no official checkpoint "
                                  f"format")
    return fmt


def _rename(key: str, pairs: tuple[tuple[str, str], ...], forward: bool) -> str:
    for official, ours in pairs:
        src, dst = (official, ours) if forward else (ours, official)
        if key.startswith(src):
            return dst + key[len(src):]
    return key


def naming(net: nn.Module) -> Callable[[str], str]:
    """``dms-ray key -> "'official key'"`` (with the dms-ray key beside it where they differ),
    for error messages about an official file."""
    fmt = format_of(net)

    def name(key: str) -> str:
        theirs = _rename(key, fmt.renames, forward=False)
        return repr(theirs) if theirs == key else f"{theirs!r} (dms-ray {key!r})"

    return name


def official_state(net: nn.Module) -> State:
    """``net``'s weights as the official code names and shapes them (no prefix, no wrapper;
    for a split format, each key carries its file's prefix)."""
    net = unwrap(net)
    fmt = format_of(net)
    state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    if fmt.to_official is not None:
        state = fmt.to_official(net, state)
    out = {_rename(k, fmt.renames, forward=False): v for k, v in state.items()}
    if fmt.unused is not None:
        for key, value in fmt.unused(net).items():
            out.setdefault(key, value)
    return out


def from_official(net: nn.Module, official: Mapping[str, Tensor]) -> State:
    """An official state dict (as :func:`official_state` names it) -> dms-ray's keys for
    ``net``. Keys of the official ``unused`` parameters are dropped."""
    net = unwrap(net)
    fmt = format_of(net)
    skip = set(fmt.unused(net)) if fmt.unused is not None else set()
    state = {_rename(k, fmt.renames, forward=True): v for k, v in official.items()
             if k not in skip}
    if fmt.to_dms is not None:
        state = fmt.to_dms(net, state)
    return state


def _tensors(raw: object, fmt: OfficialFormat, where: str) -> State:
    """Unwrap one saved object: the wrapper key, then the prefix; non-tensors are dropped."""
    if fmt.wrapper is not None and isinstance(raw, Mapping) and isinstance(
            raw.get(fmt.wrapper), Mapping):
        raw = raw[fmt.wrapper]
    if not isinstance(raw, Mapping):
        raise OfficialFormatError(f"{where}: holds a {type(raw).__name__}, not a state dict")
    out = {}
    for key, value in raw.items():
        if isinstance(value, Tensor):
            out[key.removeprefix(fmt.prefix) if fmt.prefix else key] = value
    return out


def read_official(net: nn.Module, path: str | os.PathLike) -> State:
    """The official state dict stored at ``path`` (a file; for a split format, the folder
    holding its files, or one of them for a partial state). Nothing is converted yet."""
    fmt = format_of(net)
    path = Path(path)
    if not fmt.files:
        return _tensors(load_weights_file(path), fmt, str(path))
    names = dict(fmt.files)
    if path.is_dir():
        found = [(path / name, prefix) for name, prefix in fmt.files if (path / name).is_file()]
        if not found:
            raise OfficialFormatError(f"{str(path)!r}: none of {', '.join(names)} is in it")
    elif path.name in names:
        found = [(path, names[path.name])]
    else:
        raise OfficialFormatError(f"{str(path)!r}: the official {type(unwrap(net)).__name__} "
                                  f"checkpoint is the files {', '.join(names)} (or their "
                                  f"folder)")
    state = {}
    for file, prefix in found:
        for key, value in _tensors(load_weights_file(file), fmt, str(file)).items():
            state[prefix + key] = value
    return state


def export_official(net: nn.Module, path: str | os.PathLike) -> list[Path]:
    """Write ``net`` as its official repository saves a checkpoint; returns the files written
    (for a split format, ``path`` is a folder and gets each file). Written atomically."""
    fmt = format_of(net)
    state = official_state(net)
    path = Path(path)
    if not fmt.files:
        return [_save(_wrap(fmt, state), path)]
    path.mkdir(parents=True, exist_ok=True)
    written = []
    for name, prefix in fmt.files:
        part = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        written.append(_save(_wrap(fmt, part, name), path / name))
    return written


def _wrap(fmt: OfficialFormat, state: State, file: str | None = None) -> dict:
    weights = {fmt.prefix + k: v for k, v in state.items()}
    extras = fmt.extras.get(file, {}) if file is not None else fmt.extras
    if fmt.wrapper is None:
        return {**weights, **extras}
    return {**extras, fmt.wrapper: weights}


def _save(obj: dict, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)
    return path
