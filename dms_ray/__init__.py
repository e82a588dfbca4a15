"""dms-ray: DMS (Diffusion-based Multi-baseline Stereo generation, ICCV 2025) on Ray.

The Python API (the README's "From Python"); each name is imported on first use, so
``import dms_ray`` stays light:

- :func:`load_generator` — a generator (``"tiny"``, bundled, or a DMS folder), loaded once;
- :func:`generate_views` — views of in-memory stereo pairs;
- :class:`MultiViewDataset` / :func:`read_multiview` — a generated-view folder joined with its
  stereo shards, as decoded multi-view samples (a ``torch.utils.data.Dataset`` by protocol);
- :func:`build_backbone` — a registered disparity network (or a plug-in);
- :func:`sample_data` — the bundled sample pairs (synthetic scenes, the Middlebury pair).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from dms_ray.data.sample import sample_dataset as sample_data
    from dms_ray.depth.backbones import build_backbone
    from dms_ray.depth.data import MultiViewDataset, read_multiview
    from dms_ray.generator.sampler import generate_views, load_generator

_API = {
    "load_generator": ("dms_ray.generator.sampler", "load_generator"),
    "generate_views": ("dms_ray.generator.sampler", "generate_views"),
    "MultiViewDataset": ("dms_ray.depth.data", "MultiViewDataset"),
    "read_multiview": ("dms_ray.depth.data", "read_multiview"),
    "build_backbone": ("dms_ray.depth.backbones", "build_backbone"),
    "sample_data": ("dms_ray.data.sample", "sample_dataset"),
}
__all__ = ["MultiViewDataset", "build_backbone", "generate_views", "load_generator", "read_multiview",
           "sample_data"]


def __getattr__(name: str) -> Any:
    if name in _API:
        import importlib

        module, attr = _API[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'dms_ray' has no attribute {name!r}")
