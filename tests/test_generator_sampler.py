"""The DMS sampler: shapes for every rescale, odd sizes, seeds, batching independence."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dms_ray.data.padding import pad_to_multiple
from dms_ray.generator.sampler import (
    DMSGenerator,
    SamplerInputError,
    StereoInput,
    item_seed,
)
from dms_ray.generator.tiny import build_tiny
from dms_ray.views import STANDARD, ViewSpec, get_view


@pytest.fixture(scope="module")
def gen() -> DMSGenerator:
    return DMSGenerator(build_tiny(seed=0), max_batch=8)


def images(seed: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return ((rng.random((h, w, 3)) * 255).astype(np.uint8),
            (rng.random((h, w, 3)) * 255).astype(np.uint8))


@pytest.mark.parametrize("x", [1.0, 1.5, 2.0, 3.0])
def test_shapes_and_dtype_for_every_rescale_and_odd_sizes(gen, x):
    left, right = images(0, 21, 35)  # odd, not a multiple of the model's 16
    view = ViewSpec(f"x{x}", "left", "to right", x)
    out = gen.generate(left, right, [view, STANDARD["l"]], steps=1, seed=0)
    assert out[view.name].shape == (21, 35, 3) and out[view.name].dtype == np.uint8
    assert np.array_equal(out["l"], left)  # real views are copies


def test_accepts_chw_tensors(gen):
    left, right = images(1, 16, 32)
    t_l = torch.from_numpy(left).permute(2, 0, 1)
    t_r = torch.from_numpy(right).permute(2, 0, 1).float() / 255
    a = gen.generate(t_l, t_r, [STANDARD["r_hat"]], steps=1, seed=3, sample_id="s")
    b = gen.generate(left, right, [STANDARD["r_hat"]], steps=1, seed=3, sample_id="s")
    assert np.abs(a["r_hat"].astype(int) - b["r_hat"].astype(int)).max() <= 1


@pytest.mark.parametrize("scheduler", ["ddim", "ddpm"])
def test_deterministic_and_independent_of_batching(gen, scheduler):
    views = [get_view(v) for v in ("ll", "r_hat", "c")]
    pairs = [StereoInput(*images(i, 16, 32), sample_id=f"s{i}") for i in range(4)]
    one = gen.generate(pairs[2].left, pairs[2].right, views, steps=2, seed=7,
                       scheduler=scheduler, sample_id="s2")
    again = gen.generate(pairs[2].left, pairs[2].right, views, steps=2, seed=7,
                         scheduler=scheduler, sample_id="s2")
    assert all(np.array_equal(one[k], again[k]) for k in one)  # identical bytes
    four = gen.generate_batch(pairs, views, steps=2, seed=7, scheduler=scheduler)[2]
    for k in one:
        assert np.abs(one[k].astype(int) - four[k].astype(int)).max() <= 1
    other_seed = gen.generate(pairs[2].left, pairs[2].right, views, steps=2, seed=8,
                              scheduler=scheduler, sample_id="s2")
    assert not np.array_equal(one["ll"], other_seed["ll"])


def test_item_seed_is_stable_and_distinct():
    assert item_seed("a", "ll", 0) == item_seed("a", "ll", 0)
    assert len({item_seed("a", "ll", 0), item_seed("a", "rr", 0), item_seed("b", "ll", 0),
                item_seed("a", "ll", 1)}) == 4
    assert item_seed("kitti/000001", "c", 0) == 2786291051751910116  # fixed across processes


def test_pad_to_multiple_and_crop_back():
    x = torch.arange(2 * 3 * 5 * 7, dtype=torch.float32).reshape(2, 3, 5, 7)
    p, pad = pad_to_multiple(x, 4)
    h, w = pad.height, pad.width
    assert p.shape == (2, 3, 8, 8) and (h, w) == (5, 7)
    assert torch.equal(p[..., :h, :w], x) and torch.equal(p[..., 7, :7], x[..., 4, :])


def test_bad_inputs(gen):
    left, right = images(0, 16, 32)
    with pytest.raises(SamplerInputError, match="differ in size"):
        gen.generate(left, right[:8], [STANDARD["ll"]])
    with pytest.raises(SamplerInputError, match="scheduler"):
        gen.generate(left, right, [STANDARD["ll"]], scheduler="euler")
    with pytest.raises(SamplerInputError, match="no views"):
        gen.generate(left, right, [])
    with pytest.raises(SamplerInputError, match="image"):
        gen.generate(left[..., 0], right[..., 0], [STANDARD["ll"]])
