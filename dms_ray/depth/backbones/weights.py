"""Initial weights for any backbone from a local state-dict file (nothing is downloaded).

``build_backbone(name, init_weights=PATH)`` or :func:`load_init_weights` ``(model, PATH)``:

* ``.safetensors``: read with :func:`safetensors.torch.load_file`; anything else (``.pt``,
  ``.pth``, ``.bin``, ``.ckpt``) with ``torch.load(weights_only=True)`` (no pickled code runs).
  A checkpoint dict holding the weights under ``"state_dict"`` / ``"model"`` /
  ``"model_state_dict"`` is unwrapped; DataParallel's ``module.`` prefixes are dropped;
  non-tensor entries (e.g. Monodepth2's ``height`` / ``width``) are ignored.
* The keys must match the model's: every key of the file must exist in the model with the same
  shape, and every model key must be in the file (``strict``). Otherwise
  :class:`InitWeightsError` names the file and the first offending key.
* Monodepth2 also accepts a torchvision-style ResNet state dict (``conv1.weight``, ``bn1.*``,
  ``layer1.0.conv1.weight``, ..., ``fc.*`` ignored; optionally prefixed ``encoder.`` as in
  Monodepth2's ``encoder.pth``): it is mapped onto the encoder, and only the encoder is loaded
  (the decoder keeps its initialisation).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor, nn

from dms_ray.depth.backbones import official
from dms_ray.depth.backbones.common import BackboneError
from dms_ray.torch_utils import load_weights_file, unwrap


class InitWeightsError(BackboneError):
    """A weights file that cannot be read or does not fit the network."""


_WRAPPERS = ("state_dict", "model", "model_state_dict")


def read_state_dict(path: str | os.PathLike) -> dict[str, Tensor]:
    """The tensors of a local ``.pt`` / ``.pth`` / ``.safetensors`` file, unwrapped."""
    path = Path(path)
    if not path.is_file():
        raise InitWeightsError(f"init_weights {str(path)!r}: no such file")
    try:
        raw = load_weights_file(path)
    except Exception as err:  # any reader error becomes one clear message
        raise InitWeightsError(f"init_weights {str(path)!r}: cannot read it as a state dict "
                               f"({type(err).__name__}: {err})") from err
    for key in _WRAPPERS:
        if isinstance(raw, Mapping) and isinstance(raw.get(key), Mapping):
            raw = raw[key]
    if not isinstance(raw, Mapping):
        raise InitWeightsError(f"init_weights {str(path)!r}: holds a {type(raw).__name__}, "
                               f"not a state dict")
    state = {}
    for key, value in raw.items():
        if isinstance(value, Tensor):
            state[key[len("module."):] if key.startswith("module.") else key] = value
    if not state:
        raise InitWeightsError(f"init_weights {str(path)!r}: contains no tensors")
    return state


_RESNET_KEY = re.compile(r"^(conv1|bn1|layer[1-4]\.\d+\.(conv[12]|bn[12]|downsample\.[01]))\.")


def is_torchvision_resnet(state: Mapping[str, Tensor]) -> bool:
    """Whether the keys look like torchvision's ResNet (``conv1.weight``, ``layer1.0...``)."""
    keys = [k.removeprefix("encoder.") for k in state]
    return "conv1.weight" in keys and any(k.startswith("layer1.0.") for k in keys)


def resnet_to_monodepth2(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """torchvision ResNet keys -> keys of our Monodepth2 encoder (``encoder.stem``,
    ``encoder.stages.i.j.conv1.0`` ...); ``fc.*`` and other keys are dropped."""
    out = {}
    for key, value in state.items():
        key = key.removeprefix("encoder.")
        if not _RESNET_KEY.match(key):
            continue
        if key.startswith("conv1."):
            new = "stem.0." + key[len("conv1."):]
        elif key.startswith("bn1."):
            new = "stem.1." + key[len("bn1."):]
        else:
            layer, block, rest = key.split(".", 2)
            stage = int(layer[len("layer"):]) - 1
            part, param = rest.split(".", 1)
            table = {"conv1": "conv1.0", "bn1": "conv1.1", "conv2": "conv2.0", "bn2": "conv2.1"}
            if part == "downsample":
                idx, param = param.split(".", 1)
                mapped = f"skip.{idx}"
            else:
                mapped = table[part]
            new = f"stages.{stage}.{block}.{mapped}.{param}"
        out["encoder." + new] = value
    return out


def _fits(model: nn.Module, state: Mapping[str, Tensor]) -> bool:
    """Whether ``state`` has exactly ``model``'s keys and shapes (dms-ray's own layout)."""
    target = model.state_dict()
    return set(state) == set(target) and all(
        tuple(v.shape) == tuple(target[k].shape) for k, v in state.items())


def _official(model: nn.Module, path: Path) -> tuple[dict[str, Tensor], list[str] | None]:
    """The official checkpoint at ``path`` in dms-ray's keys, and the keys it must cover
    (``None``: all; fewer for one file of a split format, e.g. Monodepth2's ``encoder.pth``)."""
    fmt = official.format_of(model)
    try:
        raw = official.read_official(model, path)
    except official.OfficialFormatError as err:
        raise InitWeightsError(f"init_weights {str(path)!r}: {err}") from err
    except Exception as err:  # any reader error becomes one clear message
        raise InitWeightsError(f"init_weights {str(path)!r}: cannot read it "
                               f"({type(err).__name__}: {err})") from err
    state = official.from_official(model, raw)
    read = {prefix for _, prefix in fmt.files if any(k.startswith(prefix) for k in raw)}
    if not fmt.files or len(read) == len(fmt.files):
        return state, None
    expected = official.official_state(model)
    part = {k: v for k, v in expected.items() if any(k.startswith(p) for p in read)}
    return state, list(official.from_official(model, part))


def _torchvision_file(model: nn.Module, state: Mapping[str, Tensor], path: Path) -> bool:
    """Whether ``path`` is a torchvision ResNet for Monodepth2's encoder under a name that is
    not one of its official files (those go through :mod:`.official`)."""
    return (type(unwrap(model)).__name__ == "Monodepth2" and is_torchvision_resnet(state)
            and path.name not in dict(official.format_of(model).files))


def load_init_weights(model: nn.Module, path: str | os.PathLike, strict: bool = True
                      ) -> nn.Module:
    """Load the weights at ``path`` into ``model`` (in place; returns it): dms-ray's own state
    dict, the network's official checkpoint as its repository saves it
    (:mod:`.official`), or for Monodepth2 a torchvision ResNet. See the module docstring.
    Raises :class:`InitWeightsError` naming the file and the first missing / unexpected /
    mis-shaped key."""
    path = Path(path)
    has_official = isinstance(getattr(type(unwrap(model)), "official", None),
                              official.OfficialFormat)
    wanted: list[str] | None = None
    label = repr  # how a key is named in an error: the official name where the file is official
    if has_official and (path.is_dir() or not (_fits(model, state := read_state_dict(path))
                                                or _torchvision_file(model, state, path))):
        state, wanted = _official(model, path)
        label = official.naming(model)
    else:
        state = read_state_dict(path)
    target = model.state_dict()
    if wanted is None and type(unwrap(model)).__name__ == "Monodepth2" and \
            is_torchvision_resnet(state) and not any(k.startswith("upconv") for k in state):
        state = resnet_to_monodepth2(state)
        wanted = [k for k in target if k.startswith("encoder.")]  # only the encoder
    name = f"init_weights {str(path)!r}"
    for key, value in state.items():
        if key not in target:
            raise InitWeightsError(f"{name}: key {label(key)} is not in "
                                   f"{type(model).__name__} (e.g. it has "
                                   f"{label(next(iter(target)))})")
        if tuple(value.shape) != tuple(target[key].shape):
            raise InitWeightsError(f"{name}: key {label(key)} has shape "
                                   f"{tuple(value.shape)}, the model's is "
                                   f"{tuple(target[key].shape)}")
    missing = [k for k in (target if wanted is None else wanted) if k not in state]
    if strict and missing:
        raise InitWeightsError(f"{name}: lacks {len(missing)} of the model's keys, first "
                               f"{label(missing[0])}")
    with torch.no_grad():
        for key, value in state.items():
            target[key].copy_(value.to(target[key].dtype))
    return model
