"""Name -> builder registry of depth backbones, with a ``"package.module:callable"`` plug-in path.

The public names are re-exported by :mod:`dms_ray.depth.backbones`; see its docstring for the
output contract every builder's network follows.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from torch import Tensor, nn

from dms_ray.depth.backbones.common import BackboneError, BackboneOutputError, disp_output

Builder = Callable[..., nn.Module]
B = TypeVar("B", bound=Callable[..., Any])

#: Registered builders by name (``build_backbone`` reads it; ``register`` fills it).
BACKBONES: dict[str, Builder] = {}
#: Keyword arguments of a tiny configuration per registered name (tests, debug configs).
TINY_KWARGS: dict[str, dict[str, Any]] = {}
#: Named presets per registered name (``"tiny"`` always; e.g. RAFT-Stereo's ``"realtime"``).
PRESETS: dict[str, dict[str, dict[str, Any]]] = {}


class UnknownBackboneError(BackboneError):
    """No backbone is registered under the name and it is not a ``module:callable`` path."""


class PluginError(BackboneError):
    """A ``module:callable`` plug-in cannot be imported, found, called, or is not a Module."""


def register(name: str, *, tiny: Mapping[str, Any] | None = None,
             presets: Mapping[str, Mapping[str, Any]] | None = None) -> Callable[[B], B]:
    """Class/function decorator: register a builder under ``name``.

    ``tiny``: keyword arguments of a small configuration that trains a step at 64x128 on CPU in
    well under a second (what the tests and debug configs use); it is also the preset
    ``"tiny"``. ``presets``: further named configurations, ``build_backbone(name,
    preset="realtime")``.
    """
    if not name or ":" in name:
        raise BackboneError(f"backbone name {name!r} must be non-empty and contain no ':'")

    def decorator(builder: B) -> B:
        if name in BACKBONES and BACKBONES[name] is not builder:
            raise BackboneError(f"backbone {name!r} is already registered "
                                f"({BACKBONES[name].__module__}.{BACKBONES[name].__name__})")
        BACKBONES[name] = builder
        TINY_KWARGS[name] = dict(tiny or {})
        PRESETS[name] = {"tiny": TINY_KWARGS[name],
                         **{k: dict(v) for k, v in (presets or {}).items()}}
        return builder

    return decorator


def list_backbones() -> list[str]:
    """Sorted names of the registered backbones."""
    return sorted(BACKBONES)


def tiny_kwargs(name: str) -> dict[str, Any]:
    """A copy of the tiny configuration registered for ``name``."""
    if name not in BACKBONES:
        raise UnknownBackboneError(_unknown_message(name))
    return dict(TINY_KWARGS[name])


def list_presets(name: str) -> list[str]:
    """Sorted preset names of a registered backbone (always includes ``"tiny"``)."""
    if name not in BACKBONES:
        raise UnknownBackboneError(_unknown_message(name))
    return sorted(PRESETS[name])


def preset_kwargs(name: str, preset: str) -> dict[str, Any]:
    """A copy of the keyword arguments of ``preset`` of ``name``."""
    if name not in BACKBONES:
        raise UnknownBackboneError(_unknown_message(name))
    if preset not in PRESETS[name]:
        raise BackboneError(f"backbone {name!r} has no preset {preset!r}; presets: "
                            f"{', '.join(sorted(PRESETS[name]))}")
    return dict(PRESETS[name][preset])


def _unknown_message(name: str) -> str:
    return (f"unknown backbone {name!r}; registered: {', '.join(list_backbones())}; "
            f"or name a plug-in as 'package.module:callable'")


def resolve_plugin(path: str) -> Builder:
    """``"package.module:callable"`` (the attribute may be dotted, ``mod:Class.build``) ->
    the callable. Raises :class:`PluginError` with the path and the reason."""
    module_name, _, attr_path = path.partition(":")
    if not module_name or not attr_path:
        raise PluginError(f"plug-in backbone {path!r}: expected 'package.module:callable'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise PluginError(f"plug-in backbone {path!r}: cannot import module "
                          f"{module_name!r}: {err}") from err
    obj: Any = module
    for part in attr_path.split("."):
        if not hasattr(obj, part):
            raise PluginError(f"plug-in backbone {path!r}: module {module_name!r} "
                              f"({getattr(module, '__file__', '?')}) has no attribute "
                              f"{attr_path!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise PluginError(f"plug-in backbone {path!r}: {attr_path!r} is a "
                          f"{type(obj).__name__}, not callable")
    return obj


def build_backbone(name: str, *, preset: str | None = None,
                   init_weights: str | os.PathLike | None = None, **kwargs: Any) -> nn.Module:
    """Build a registered backbone, or a plug-in named ``"package.module:callable"``.

    ``kwargs`` go to the builder (``max_disp``, ``width`` and each net's own options).
    ``preset``: start from a registered preset (``"tiny"``, or e.g. ``"realtime"`` for
    RAFT-Stereo, see :func:`list_presets`); ``kwargs`` override its entries.
    ``init_weights``: path of a local state dict (``.pt`` / ``.pth`` / ``.safetensors``) loaded
    into the built network (:func:`~dms_ray.depth.backbones.weights.load_init_weights`; nothing
    is downloaded).
    A plug-in's network may return the contract dictionary or a bare ``[B, 1, H, W]`` disparity
    tensor (:func:`run_backbone` wraps it); it is stereo unless it sets ``is_stereo = False``.
    """
    if ":" in name:
        if preset is not None:
            raise PluginError(f"plug-in backbone {name!r}: presets exist only for registered "
                              f"backbones (got preset={preset!r})")
        builder = resolve_plugin(name)
    elif name in BACKBONES:
        builder = BACKBONES[name]
        if preset is not None:
            kwargs = {**preset_kwargs(name, preset), **kwargs}
    else:
        raise UnknownBackboneError(_unknown_message(name))
    try:
        net = builder(**kwargs)
    except TypeError as err:
        raise BackboneError(f"backbone {name!r} rejected its arguments {sorted(kwargs)}: "
                            f"{err}") from err
    if not isinstance(net, nn.Module):
        raise PluginError(f"backbone {name!r}: the builder returned a {type(net).__name__}, "
                          f"not a torch.nn.Module")
    if init_weights is not None:
        from dms_ray.depth.backbones.weights import load_init_weights

        load_init_weights(net, init_weights)
    return net


def is_stereo(net: nn.Module) -> bool:
    """Whether ``net`` takes ``(left, right)`` (default) or only ``left`` (monocular)."""
    return bool(getattr(net, "is_stereo", True))


def as_disp_dict(out: Any, net: str = "backbone") -> dict:
    """A network output -> the contract dict. A bare ``[B, 1, H, W]`` tensor becomes
    ``{"disp": t, "disp_scales": [t], "disp_iters": [t]}``; a dict lacking the list keys gets
    ``[disp]`` for them."""
    if isinstance(out, Tensor):
        if out.ndim != 4 or out.shape[1] != 1:
            raise BackboneOutputError(f"{net}: a tensor output must be [B, 1, H, W] disparity, "
                                      f"got {tuple(out.shape)}")
        return disp_output(out)
    if isinstance(out, dict) and isinstance(out.get("disp"), Tensor):
        filled = dict(out)
        filled.setdefault("disp_scales", [out["disp"]])
        filled.setdefault("disp_iters", [out["disp"]])
        return filled
    raise BackboneOutputError(f"{net}: output must be a dict with 'disp' or a [B, 1, H, W] "
                              f"tensor, got {type(out).__name__}")


def run_backbone(net: nn.Module, left: Tensor, right: Tensor | None = None) -> dict:
    """Call ``net`` the way its kind wants (stereo: ``(left, right)``; mono: ``(left)``) and
    return the contract dict."""
    if is_stereo(net):
        if right is None:
            raise BackboneError(f"{type(net).__name__} is a stereo network: pass right too")
        out = net(left, right)
    else:
        out = net(left)
    return as_disp_dict(out, type(net).__name__)
