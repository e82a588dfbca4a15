"""DMS generator: model construction (SD folders, tiny preset), training step, sampler.

``load("tiny")`` loads the bundled tiny model; ``load(path)`` any SD-family or DMS folder.

The names below are imported on first use (PEP 562): importing a light submodule (``plan``,
``outputs``, ``stages``) must not import torch and diffusers, which costs a generation job's
decode tasks several CPU-seconds per worker process on the cores the sampler needs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dms_ray.generator.model import DMSModel, ModelLoadError, load, load_sd, widen_conv_in

__all__ = ["DMSModel", "ModelLoadError", "load", "load_sd", "widen_conv_in"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from dms_ray.generator import model

        return getattr(model, name)
    raise AttributeError(f"module 'dms_ray.generator' has no attribute {name!r}")
