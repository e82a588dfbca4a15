"""Stored reference views and a tolerance that survives another CPU but not a real change.

The float kernels of torch / OpenCV give different last bits on different processors (an Intel
Xeon and an AMD EPYC with the same wheels): after a few UNet / VAE evaluations a pixel that sat
at x.5 DN rounds the other way. So a regression guard on generated pixels compares against
stored images with a tolerance, never a hash.

The tolerance (:data:`TOLERANCE`) is set from both sides (measured on the 9 reference views):
- a float difference moves isolated pixels by 1 DN. On an AMD EPYC one of the 9 views
  (``synthetic/0/000029|ll``) differed from the Intel Xeon's; here, the bare sampler (one UNet
  batch of 9 views) against the job (units of 2 samples) differs in that same view by 1 DN on
  0.008 % of its channels (89 dB). Allowed: at most 2 DN anywhere, at most 0.5 % of channels
  differing, PSNR >= 45 dB (1 DN on every channel would be 48.1 dB);
- a real change to the sampler moves far more pixels. One more DDIM step: 6-9 DN on 41-63 % of
  the channels (45.8-48.9 dB); seed 1 instead of 0: 36-68 DN on 79-85 % (31.9-38.0 dB); floor
  instead of rounding to uint8: 1 DN on 49.5-50.3 % (51.1 dB, so only the fraction catches it).
  Each fails the check on every view; ``tests/test_generator_reference.py`` shows it on every run.

The bundled model records the conventions it was trained with (``dms-ray``: padded prompts,
rounding; dms_ray/generator/conventions.py), so the authors' conventions, the default for
models that record none, leave these references as they are.

Regenerate the references (for a deliberate change of the default conventions, in the same
commit that makes it, saying so in its message) with::

    DMS_RAY_UPDATE_REFERENCES=1 .venv/bin/python -m pytest tests/test_generate.py -k pinned
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dms_ray.data.codec import decode_png, encode_png

REFERENCE_DIR = Path(__file__).parent / "data" / "bundled_generator_views"
UPDATE_ENV = "DMS_RAY_UPDATE_REFERENCES"

# The small run the references come from: the first 3 samples of the bundled sample set,
# ll / c / rr, 3 DDIM steps, seed 0, the bundled tiny generator.
REFERENCE_RUN = {"input": "default", "limit": 3, "views": ["ll", "c", "rr"], "steps": 3,
                 "scheduler": "ddim", "seed": 0}


@dataclass(frozen=True)
class Tolerance:
    max_dn: int = 2  # no pixel channel differs by more
    max_fraction: float = 0.005  # of pixel channels that differ at all
    min_psnr_db: float = 45.0


TOLERANCE = Tolerance()


@dataclass(frozen=True)
class Difference:
    max_dn: int
    fraction: float  # of pixel channels that differ
    psnr_db: float  # inf when identical

    def within(self, tol: Tolerance = TOLERANCE) -> bool:
        return (self.max_dn <= tol.max_dn and self.fraction <= tol.max_fraction
                and self.psnr_db >= tol.min_psnr_db)

    def __str__(self) -> str:
        return f"max {self.max_dn} DN, {100 * self.fraction:.3f} % differ, PSNR {self.psnr_db:.1f} dB"


def difference(got: np.ndarray, ref: np.ndarray) -> Difference:
    """How far ``got`` is from ``ref`` (both uint8, same shape)."""
    if got.shape != ref.shape:
        raise AssertionError(f"shape {got.shape} differs from the reference's {ref.shape}")
    d = np.abs(got.astype(np.int16) - ref.astype(np.int16))
    mse = float(np.mean(d.astype(np.float64) ** 2))
    psnr = math.inf if mse == 0 else 10.0 * math.log10(255.0 ** 2 / mse)
    return Difference(int(d.max()), float(np.count_nonzero(d)) / d.size, psnr)


def file_name(key: str) -> str:
    """``synthetic/0/000009|ll`` -> ``synthetic__0__000009__ll.png``."""
    return key.replace("/", "__").replace("|", "__") + ".png"


def load_references() -> dict[str, np.ndarray]:
    index = json.loads((REFERENCE_DIR / "index.json").read_text())
    return {key: decode_png((REFERENCE_DIR / name).read_bytes()) for key, name in index["views"].items()}


def save_references(images: Mapping[str, np.ndarray], how: str) -> None:
    REFERENCE_DIR.mkdir(parents=True, exist_ok=True)
    for old in REFERENCE_DIR.glob("*.png"):
        old.unlink()
    names = {key: file_name(key) for key in sorted(images)}
    for key, name in names.items():
        (REFERENCE_DIR / name).write_bytes(encode_png(images[key]))
    (REFERENCE_DIR / "index.json").write_text(json.dumps(
        {"made_by": how, "run": REFERENCE_RUN, "views": names}, indent=1) + "\n")


def updating() -> bool:
    return os.environ.get(UPDATE_ENV, "") not in ("", "0")


def differences(got: Mapping[str, np.ndarray], refs: Mapping[str, np.ndarray]) -> dict[str, Difference]:
    if set(got) != set(refs):
        raise AssertionError(f"views {sorted(got)} differ from the references' {sorted(refs)}")
    return {key: difference(got[key], refs[key]) for key in sorted(refs)}


def assert_matches_references(got: Mapping[str, np.ndarray], refs: Mapping[str, np.ndarray]) -> None:
    diffs = differences(got, refs)
    bad = {k: str(d) for k, d in diffs.items() if not d.within()}
    assert not bad, (f"generated views moved beyond {TOLERANCE} (a float difference across CPUs "
                     f"stays inside it): {bad}; if the change is deliberate, regenerate with "
                     f"{UPDATE_ENV}=1 (see tests/reference_views.py)")
