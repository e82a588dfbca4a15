"""The DMS paper's dataset-preparation rules, applied by ``jobs/make_shards.py``.

- **KITTI-raw exclusion** (:class:`~dms_ray.data.kitti_mapping.FrameExclusion`): the generator's
  KITTI-raw training set leaves out the KITTI 2012 / 2015 training frames that stage 2
  evaluates on, found through the devkits' mapping files. Applied to the listing (no image
  opened).
- **FlyingThings3D occlusion filter** (:func:`occlusion_fraction`): the paper drops pairs with
  more than 80 % occlusion from its *training* data. Applied to each decoded training pair
  with both ground-truth disparities; a test pair (:func:`is_test_pair`: FlyingThings3D
  ``TEST``, a ``test`` / ``testing`` split) is always kept, whatever ``max_occlusion`` says, so
  the evaluation set is the benchmark's whole test set.

Occlusion follows the project's convention (docs/DESIGN.md, :mod:`dms_ray.data.masks`): a left
pixel ``x`` with disparity ``d`` lands at ``x - d`` in the right view; it counts as *not
visible* in the right view when it is out of frame (``x - d`` outside ``[0, W-1]``) or fails
the left-right check ``|d_l(x) - d_r(x - d_l(x))| >= threshold`` (1 px by default: the right
view sees something else there, in practice a nearer surface with a larger disparity). The
fraction is taken over the pixels with a finite left disparity.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from dms_ray.data.layouts_base import SampleRef
from dms_ray.data.masks import occlusion_mask, out_of_frame_mask
from dms_ray.data.shards import StereoSample

# the paper's FlyingThings3D rule; other datasets keep every pair unless asked
DEFAULT_MAX_OCCLUSION: dict[str, float] = {"flyingthings3d": 0.8}
OCCLUSION_OFF = 1.0  # a fraction never exceeds 1: max_occlusion >= 1 keeps every pair


class RuleError(ValueError):
    """A preparation rule asked of data it cannot apply to."""


def occlusion_fraction(disp_left: np.ndarray, disp_right: np.ndarray,
                       threshold_px: float = 1.0) -> float:
    """Share of the left pixels with ground truth that the right view does not see
    (occluded or out of frame), in ``[0, 1]``. Raises ``RuleError`` if no pixel has GT."""
    valid = np.isfinite(disp_left)
    n = int(valid.sum())
    if n == 0:
        raise RuleError("no finite left disparity: the occlusion fraction is undefined")
    hidden = occlusion_mask(disp_left, disp_right, threshold_px) | out_of_frame_mask(disp_left)
    return float((hidden & valid).sum()) / n


_TEST_WORDS = frozenset({"test", "testing"})


def is_test_pair(sample: StereoSample | SampleRef) -> bool:
    """Whether a pair belongs to a test set: its ``split`` (a layout subset such as ``TEST`` /
    ``testing``, or a split file's stem such as ``sceneflow_test``, ``MPI_Test``) or a folder
    of its ``sample_id`` (``flyingthings3d/TEST/...``) is a test word."""
    words = set(re.split(r"[^a-z0-9]+", str(sample.split).lower()))
    folders = {p.lower() for p in str(sample.sample_id).split("/")[1:-1]}
    return bool((words | folders) & _TEST_WORDS)


def effective_max_occlusion(dataset: str, max_occlusion: float | None) -> float | None:
    """The threshold in force: the dataset's default where ``max_occlusion`` is None; None
    (off) when it is >= 1."""
    value = DEFAULT_MAX_OCCLUSION.get(dataset) if max_occlusion is None else max_occlusion
    if value is None or value >= OCCLUSION_OFF:
        return None
    return float(value)


@dataclass(frozen=True)
class OcclusionFilter:
    """Drops a pair whose :func:`occlusion_fraction` exceeds ``max_fraction``."""

    max_fraction: float
    threshold_px: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.max_fraction <= 1.0:
            raise ValueError(f"max_occlusion must be in [0, 1], got {self.max_fraction}")
        if self.threshold_px <= 0:
            raise ValueError(f"occlusion_threshold_px must be > 0, got {self.threshold_px}")

    def fraction(self, sample: StereoSample) -> float:
        if sample.disp_left is None or sample.disp_right is None:
            missing = "disp_left" if sample.disp_left is None else "disp_right"
            raise RuleError(f"{sample.sample_id}: max_occlusion needs left and right ground-truth "
                            f"disparity, {missing} is missing (set max_occlusion=1 to turn the "
                            f"filter off)")
        try:
            return occlusion_fraction(sample.disp_left, sample.disp_right, self.threshold_px)
        except RuleError as exc:
            raise RuleError(f"{sample.sample_id}: {exc}") from exc

    def drops(self, sample: StereoSample) -> tuple[bool, float]:
        """(drop?, the fraction); a test pair (:func:`is_test_pair`) is never dropped (its
        fraction is not computed: NaN)."""
        if is_test_pair(sample):
            return False, math.nan
        f = self.fraction(sample)
        return f > self.max_fraction, f
