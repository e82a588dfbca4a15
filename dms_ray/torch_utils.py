"""Small torch helpers shared by both training jobs."""

from __future__ import annotations

from torch import nn


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside a DistributedDataParallel (or any ``.module`` wrapper), else ``model``."""
    return model.module if hasattr(model, "module") else model
