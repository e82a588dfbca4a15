"""The bundled generator against its stored reference views, without Ray, and the proof that the
tolerance of ``tests/reference_views.py`` catches a real change.

``tests/test_generate.py::test_bundled_generator_output_is_pinned`` guards the whole job on a Ray
cluster; this file runs the same samples through the bare sampler (seconds) and checks that one
more step, another seed, floor instead of rounding, or the authors' conventions instead of the
dms-ray ones the bundled model records each moves the views beyond the tolerance.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from reference_views import (
    REFERENCE_RUN,
    TOLERANCE,
    assert_matches_references,
    difference,
    differences,
    load_references,
    updating,
)

from dms_ray.data.sample import sample_dataset
from dms_ray.generator import sampler as sampler_module
from dms_ray.generator.model import load
from dms_ray.generator.sampler import DMSGenerator, StereoInput
from dms_ray.views import parse_views

pytestmark = pytest.mark.skipif(updating(), reason="the references are being regenerated")


@pytest.fixture(scope="module")
def generator():
    return DMSGenerator(load("tiny"))


@pytest.fixture(scope="module")
def inputs():
    samples = sample_dataset(REFERENCE_RUN["input"])[: REFERENCE_RUN["limit"]]
    return [StereoInput(s.left, s.right, s.sample_id) for s in samples]


def _views(generator, inputs, **change) -> dict[str, np.ndarray]:
    run = {**REFERENCE_RUN, **change}
    out = generator.generate_batch(inputs, parse_views(run["views"]), steps=run["steps"],
                                   seed=run["seed"], scheduler=run["scheduler"])
    return {f"{x.sample_id}|{name}": img for x, views in zip(inputs, out) for name, img in views.items()}


def test_the_bare_sampler_matches_the_references(generator, inputs):
    assert_matches_references(_views(generator, inputs), load_references())


def _floor_to_uint8(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """The sampler's float -> uint8 step (``sampler._to_uint8``) with floor instead of rounding."""
    x = ((img + 1.0) * 127.5).astype(np.float32)
    if x.shape[:2] != tuple(hw):
        interp = cv2.INTER_AREA if x.shape[0] * x.shape[1] > hw[0] * hw[1] else cv2.INTER_LINEAR
        x = cv2.resize(x, (hw[1], hw[0]), interpolation=interp)
    return np.clip(x, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("change", ["one more step", "another seed", "floor instead of round",
                                    "the authors' conventions"])
def test_a_deliberate_small_change_fails_the_tolerance(generator, inputs, change, monkeypatch):
    """The bundled model keeps the conventions it records (dms-ray's: padded prompts, round);
    sampling it with the authors' (the default for models that record none) is a change."""
    if change == "the authors' conventions":
        got = _views(DMSGenerator(load("tiny", conventions="authors")), inputs)
    elif change == "one more step":
        got = _views(generator, inputs, steps=REFERENCE_RUN["steps"] + 1)
    elif change == "another seed":
        got = _views(generator, inputs, seed=REFERENCE_RUN["seed"] + 1)
    else:
        monkeypatch.setattr(sampler_module, "_to_uint8", _floor_to_uint8)
        got = _views(generator, inputs)
    diffs = differences(got, load_references())
    assert not any(d.within(TOLERANCE) for d in diffs.values()), {k: str(d) for k, d in diffs.items()}


def test_the_tolerance_admits_isolated_one_dn_flips_and_nothing_coarser():
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
    flips = ref.astype(np.int16)
    idx = rng.choice(ref.size, size=ref.size // 400, replace=False)  # 0.25 % of channels
    flips.flat[idx] += np.where(ref.flat[idx] < 255, 1, -1)
    assert difference(flips.astype(np.uint8), ref).within()
    one_big = ref.copy()
    v = int(ref[0, 0, 0])
    one_big[0, 0, 0] = v + 3 if v < 253 else v - 3
    assert not difference(one_big, ref).within()  # a single pixel 3 DN away
    many = np.clip(ref.astype(np.int16) + (rng.random(ref.shape) < 0.01), 0, 255).astype(np.uint8)
    assert not difference(many, ref).within()  # 1 DN, but on ~1 % of channels
