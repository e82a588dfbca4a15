"""Small torch helpers shared by both training jobs."""

from __future__ import annotations

import io
from pathlib import Path

import torch
from torch import nn


def load_weights_file(path: Path | str) -> object:
    """What a weights file holds, on the CPU: ``.safetensors`` through safetensors, any other
    suffix through ``torch.load(weights_only=True)``; an object-store URI (``s3://…``) is read
    whole first (:mod:`dms_ray.data.storage`). Reader errors propagate (callers turn them into
    a message naming the file and the setting it came from)."""
    from dms_ray.data import storage

    if storage.is_uri(path):
        data = storage.read_bytes(path)
        if storage.name(path).endswith(".safetensors"):
            from safetensors.torch import load

            return load(data)
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path), device="cpu")
    return torch.load(path, map_location="cpu", weights_only=True)


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside a DistributedDataParallel (or any ``.module`` wrapper), else ``model``."""
    return model.module if hasattr(model, "module") else model


#: ``kernel=`` choices of the code that has compiled (numba) CPU kernels beside a torch path.
KERNEL_CHOICES = ("auto", "numba", "torch")


def runs_numba(kernel: str, usable: bool, where: str, needs: str,
               error: type[Exception] = ValueError) -> bool:
    """Whether to run the numba kernels: ``"numba"`` (``usable`` must hold, else ``error``
    saying ``where`` needs ``needs``), ``"auto"`` (when ``usable``) or ``"torch"`` (never)."""
    if kernel not in KERNEL_CHOICES:
        raise error(f"{where}: kernel {kernel!r}: choose one of {', '.join(KERNEL_CHOICES)}")
    if kernel == "numba" and not usable:
        raise error(f"{where}: kernel='numba' needs {needs}")
    return usable and kernel != "torch"
