"""Random state dicts in an official checkpoint layout, from the key -> shape files in
``tests/data/backbone_keys/`` (see its README): what a downloaded checkpoint looks like, with
weights drawn from a seed so a test can rebuild them.

Weights are scaled so a deep network stays numerically tame: ``>= 2``-D tensors
``N(0, 2 / fan_in)`` (He), other ``weight`` / scale tensors ``1 + 0.1 N(0, 1)``, biases
``0.1 N(0, 1)``, BatchNorm ``running_mean`` 0, ``running_var`` 1, ``num_batches_tracked`` 0.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

KEYS = Path(__file__).parent / "data" / "backbone_keys"


def official_shapes(name: str) -> dict:
    """``{key: shape}`` of ``<name>.json`` (for Monodepth2's ``monodepth2.json``:
    ``{file name: {key: shape}}``)."""
    return json.loads((KEYS / f"{name}.json").read_text())


def random_tensor(key: str, shape: list[int], gen: torch.Generator) -> torch.Tensor:
    """One tensor of the scheme in the module docstring."""
    leaf = key.rsplit(".", 1)[-1]
    if leaf == "num_batches_tracked":
        return torch.zeros(shape, dtype=torch.long)
    if leaf == "running_mean":
        return torch.zeros(shape)
    if leaf == "running_var":
        return torch.ones(shape)
    if len(shape) >= 2:
        fan_in = math.prod(shape[1:])
        return torch.randn(shape, generator=gen) * math.sqrt(2.0 / fan_in)
    if leaf == "bias" or leaf.startswith("beta"):
        return 0.1 * torch.randn(shape, generator=gen)
    return 1.0 + 0.1 * torch.randn(shape, generator=gen)


def random_official_state(shapes: dict, seed: int = 0) -> dict[str, torch.Tensor]:
    """A random state dict with exactly the keys and shapes of ``shapes`` (in its order)."""
    gen = torch.Generator().manual_seed(seed)
    return {key: random_tensor(key, shape, gen) for key, shape in shapes.items()}


def shapes_of(state: dict[str, torch.Tensor]) -> dict[str, list[int]]:
    """``{key: shape}`` of a state dict, to compare with :func:`official_shapes`."""
    return {key: list(value.shape) for key, value in state.items()}
