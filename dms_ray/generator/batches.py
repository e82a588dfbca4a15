"""Training batches from stereo pairs: random crops, mirror-and-swap, uint8 -> float tensors.

Pairs are uint8 ``(H, W, 3)`` numpy images ``(left, right)``; a batch is the dict the training
step takes, ``{"left": [B, 3, H, W], "right": [B, 3, H, W]}`` of floats in [-1, 1].
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


def random_crop_pair(left: np.ndarray, right: np.ndarray, crop_hw: tuple[int, int],
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The same random window from both views (a stereo pair stays rectified).

    Images smaller than the crop are edge-padded first. ``left``/``right`` uint8 ``(H, W, 3)``.
    """
    ch, cw = crop_hw
    h, w = left.shape[:2]
    if h < ch or w < cw:
        pad = ((0, max(0, ch - h)), (0, max(0, cw - w)), (0, 0))
        left, right = np.pad(left, pad, mode="edge"), np.pad(right, pad, mode="edge")
        h, w = left.shape[:2]
    y = int(rng.integers(0, h - ch + 1))
    x = int(rng.integers(0, w - cw + 1))
    return left[y:y + ch, x:x + cw], right[y:y + ch, x:x + cw]


def mirror_swap(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flip both views horizontally and swap them: still a valid (left, right) stereo pair."""
    return right[:, ::-1], left[:, ::-1]


def to_tensor(images: Sequence[np.ndarray]) -> torch.Tensor:
    """uint8 ``(H, W, 3)`` images -> float ``[B, 3, H, W]`` in [-1, 1]."""
    arr = np.stack([np.ascontiguousarray(im) for im in images], 0)  # [B, H, W, 3]
    return torch.from_numpy(arr).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)


def augment_batch(pairs: Sequence[tuple[np.ndarray, np.ndarray]], crop_hw: tuple[int, int],
                  rng: np.random.Generator, mirror: bool = True) -> dict[str, torch.Tensor]:
    """Random crops (+ mirror-and-swap with probability 1/2) -> ``{"left", "right"}`` tensors."""
    lefts, rights = [], []
    for left, right in pairs:
        l_c, r_c = random_crop_pair(left, right, crop_hw, rng)
        if mirror and rng.random() < 0.5:
            l_c, r_c = mirror_swap(l_c, r_c)
        lefts.append(l_c)
        rights.append(r_c)
    return {"left": to_tensor(lefts), "right": to_tensor(rights)}


def fill_indices(n: int, batch_size: int, rng: np.random.Generator) -> np.ndarray:
    """``batch_size`` indices into ``n < batch_size`` items, drawn with replacement but balanced:
    every item ``batch_size // n`` or one more times, in random order."""
    if n < 1:
        raise ValueError("no items to fill a batch from")
    reps, rest = divmod(batch_size, n)
    idx = np.concatenate([np.tile(np.arange(n), reps), rng.choice(n, rest, replace=False)])
    return rng.permutation(idx)
