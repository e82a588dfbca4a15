"""Shared core of the dataset layouts (:mod:`dms_ray.data.layouts` is the public module).

:class:`SampleRef` (the picklable per-sample record), the errors, :func:`load_ref` /
:func:`load_masks` (decode one reference in a worker), the folder-listing and right-without-left
pair-matching helpers, split files, and the :class:`Layout` base class the concrete layouts
(``layouts_kitti``, ``layouts_other``, ``GenericLayout`` in ``layouts``) subclass.
"""

from __future__ import annotations

import gzip
import logging
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import ClassVar

import numpy as np

from dms_ray.data.disparity_io import read_disparity
from dms_ray.data.formats import read_image, read_mask
from dms_ray.data.shards import StereoSample

# one logger for the layout modules, under the public module's name (log configs name it)
log = logging.getLogger("dms_ray.data.layouts")


class LayoutError(ValueError):
    """A dataset root, split or option that does not match the layout asked for."""


class SampleError(ValueError):
    """One sample whose files are readable but inconsistent (sizes, shapes, missing parts)."""


@dataclass(frozen=True)
class SampleRef:
    """Where one stereo sample's files are. Cheap to build, pickle and ship to a worker.

    ``disp_kind`` is the disparity PNG kind (``"kitti"``/``"sintel"``; ``None`` = detect).
    ``masks`` / ``extra`` are ``(name, path)`` pairs: bool mask images (Sintel ``occlusions``,
    ``outofframe``) and other files (Middlebury ``calib``).
    """

    sample_id: str
    dataset: str
    split: str
    left: str
    right: str
    disp_left: str | None = None
    disp_right: str | None = None
    disp_kind: str | None = None
    masks: tuple[tuple[str, str], ...] = ()
    extra: tuple[tuple[str, str], ...] = ()

    @property
    def mask_paths(self) -> dict[str, str]:
        return dict(self.masks)

    @property
    def extra_paths(self) -> dict[str, str]:
        return dict(self.extra)


# --------------------------------------------------------------------------------------------
# loading one reference
# --------------------------------------------------------------------------------------------


def _hw(shape: tuple[int, ...]) -> str:
    return f"{shape[0]}x{shape[1]}"


def load_ref(ref: SampleRef) -> StereoSample:
    """Decode ``ref`` into a :class:`StereoSample`; errors name the file and the problem."""
    if not os.path.exists(ref.left) and os.path.exists(ref.right):
        raise SampleError(f"{ref.sample_id}: no left image for the right image {ref.right} "
                          f"(expected {ref.left})")
    left = read_image(ref.left)  # [H, W, 3] uint8
    right = read_image(ref.right)
    if left.shape != right.shape:
        raise SampleError(
            f"{ref.sample_id}: left/right size mismatch: left {ref.left} is {_hw(left.shape)}, "
            f"right {ref.right} is {_hw(right.shape)}"
        )
    disps: dict[str, np.ndarray | None] = {"disp_left": None, "disp_right": None}
    for name in disps:
        path = getattr(ref, name)
        if path is None:
            continue
        d = read_disparity(path, ref.disp_kind)  # type: ignore[arg-type]
        if d.shape != left.shape[:2]:
            raise SampleError(
                f"{ref.sample_id}: disparity has the wrong shape: {name} {path} is "
                f"{_hw(d.shape)}, the images ({ref.left}) are {_hw(left.shape)}"
            )
        disps[name] = d
    return StereoSample(ref.sample_id, left, right, disps["disp_left"], disps["disp_right"],
                        ref.dataset, ref.split, **evaluation_ground_truth(ref, left.shape[:2]))


# mask names of SampleRef.masks -> StereoSample fields (Sintel's occlusions/, outofframe/)
MASK_FIELDS = {"occlusions": "mask_occ", "outofframe": "mask_oof"}


def evaluation_ground_truth(ref: SampleRef, shape: tuple[int, int]) -> dict[str, object]:
    """The optional evaluation fields of ``ref`` for :class:`StereoSample`: the masks the
    dataset ships (``mask_occ`` / ``mask_oof``) and, for a reference naming a Velodyne scan and
    its calibration (``kitti_eigen``), ``depth_gt`` and ``focal_baseline``."""
    out: dict[str, object] = {MASK_FIELDS[k]: m for k, m in load_masks(ref, shape).items()
                              if k in MASK_FIELDS}
    extra = ref.extra_paths
    if "velodyne" in extra:
        from dms_ray.data.velodyne import velodyne_ground_truth

        out["depth_gt"], out["focal_baseline"] = velodyne_ground_truth(
            extra["velodyne"], extra["calib_cam_to_cam"], extra["calib_velo_to_cam"], shape)
    return out


def load_masks(ref: SampleRef, shape: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
    """The reference's mask files as bool (H, W) arrays, checked against ``shape`` if given."""
    out: dict[str, np.ndarray] = {}
    for name, path in ref.masks:
        m = read_mask(path)
        if shape is not None and m.shape != tuple(shape):
            raise SampleError(f"{ref.sample_id}: mask {name} {path} is {_hw(m.shape)}, "
                              f"expected {shape[0]}x{shape[1]}")
        out[name] = m
    return out


# --------------------------------------------------------------------------------------------
# listing helpers
# --------------------------------------------------------------------------------------------


def _listdir(path: Path) -> list[str]:
    try:
        return sorted(os.listdir(path))
    except OSError:
        return []


def _subdirs(path: Path) -> list[str]:
    return [n for n in _listdir(path) if (path / n).is_dir()]


def _stems(path: Path, suffixes: tuple[str, ...]) -> dict[str, str]:
    """``{stem: filename}`` of files in ``path`` with one of ``suffixes`` (first suffix wins)."""
    out: dict[str, str] = {}
    for name in _listdir(path):
        stem, suffix = os.path.splitext(name)
        if suffix.lower() not in suffixes or name.startswith("."):
            continue
        prev = out.get(stem)
        if prev is None or suffixes.index(suffix.lower()) < suffixes.index(
            os.path.splitext(prev)[1].lower()
        ):
            out[stem] = name
    return out


def _orphan_rights(lefts: Iterable[str], rights: Iterable[str], right_dir: Path) -> list[str]:
    """Names with a right image but no left one, in ``rights`` order, logged as a warning that
    names the files; the layouts list them (see the module docstring), never drop them."""
    have = set(lefts)
    orphans = [r for r in rights if r not in have]
    if orphans:
        shown = ", ".join(orphans[:10]) + (f" and {len(orphans) - 10} more" if len(orphans) > 10 else "")
        log.warning("%d right image(s) in %s have no left image: %s (listed as bad samples)",
                    len(orphans), right_dir, shown)
    return orphans


# split files shipped with the project (conf/splits/), found by name (``eigen/test_files``)
SPLITS_DIR = Path(__file__).resolve().parents[2] / "conf" / "splits"


# what a shipped split file's name may end with (the authors' lists: .txt, .list; gzipped)
SPLIT_SUFFIXES = ("", ".txt", ".txt.gz", ".list", ".list.gz", ".gz")


def find_split_file(split: str, root: Path) -> Path | None:
    """The split file ``split`` names: a path as given, one under the dataset ``root``, or a
    file shipped in ``conf/splits/`` (``NAME`` plus one of :data:`SPLIT_SUFFIXES`, e.g.
    ``dms/kitti_raw_val`` for ``dms/kitti_raw_val.txt.gz``); ``None`` if none exists."""
    for candidate in (Path(split), root / split,
                      *(SPLITS_DIR / f"{split}{suffix}" for suffix in SPLIT_SUFFIXES)):
        if candidate.is_file():
            return candidate
    return None


def split_stem(path: Path) -> str:
    """A split file's name without ``.gz`` and its suffix: the ``split`` column's value."""
    name = path.name.removesuffix(".gz")
    return PurePosixPath(name).stem


def _inside_root(entry: str) -> bool:
    return not (entry.startswith(("/", "\\")) or ".." in PurePosixPath(entry.replace("\\", "/")).parts
                or not entry.isprintable())


def read_split_file(path: str | Path) -> list[list[str]]:
    """Whitespace-split fields of each non-empty, non-``#`` line of a split file (plain text,
    or gzipped when the name ends with ``.gz``). Every field that names a file must stay
    under the dataset root: an absolute path, ``..`` or a control character is refused."""
    path = Path(path)
    try:
        if path.name.endswith(".gz"):
            with gzip.open(path, "rt", encoding="utf-8") as f:
                text = f.read()
        else:
            text = path.read_text()
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise LayoutError(f"{path}: cannot read split file: {exc}") from exc
    lines = text.splitlines()
    rows = [ln.split() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
    for row in rows:  # an entry names files under the dataset root: it must stay there
        for entry in row:
            if not _inside_root(entry):
                raise LayoutError(f"{path}: split entry {ascii(entry)} leaves the dataset root "
                                  f"(absolute, '..' or a control character): refused")
    return rows


# --------------------------------------------------------------------------------------------
# layouts
# --------------------------------------------------------------------------------------------


class Layout:
    """A dataset folder. Subclasses set ``name``/``splits`` and implement ``_refs``."""

    name: ClassVar[str] = ""
    splits: ClassVar[tuple[str, ...]] = ()
    default_split: ClassVar[str | None] = None
    accepts_split_file: ClassVar[bool] = False

    def __init__(self, root: str | Path, split: str | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise LayoutError(f"{self.root}: dataset root is not a folder ({self.name})")
        self.split_file: Path | None = None
        split = split if split is not None else self.default_split
        if split is not None and split not in self.splits:
            candidate = find_split_file(split, self.root)
            if self.accepts_split_file and candidate is not None:
                self.split_file = candidate
            else:
                known = ", ".join(self.splits) or "none"
                more = (f" or a split file (a path, one under the root, or a name in {SPLITS_DIR})"
                        if self.accepts_split_file else "")
                raise LayoutError(
                    f"{self.name}: unknown split {split!r} (known: {known}{more})"
                )
        self.split = split

    @property
    def split_name(self) -> str:
        """The value of the ``split`` column: the subset name, or the split file's stem."""
        if self.split_file is not None:
            return split_stem(self.split_file)
        return self.split or ""

    def _require_dir(self, path: Path) -> Path:
        if not path.is_dir():
            raise LayoutError(f"{path}: missing folder; not a {self.name} layout at {self.root}")
        return path

    def _refs(self) -> Iterator[SampleRef]:
        raise NotImplementedError

    def list_refs(self) -> list[SampleRef]:
        """All sample references in a stable order (opens no image)."""
        refs = list(self._refs())
        seen: set[str] = set()
        for r in refs:
            if r.sample_id in seen:
                raise LayoutError(f"{self.name}: duplicate sample_id {r.sample_id!r}")
            seen.add(r.sample_id)
        return refs

    def load(self, ref: SampleRef) -> StereoSample:
        return load_ref(ref)

    def iter_samples(
        self,
        on_error: Callable[[SampleRef, Exception], None] | None = None,
        limit: int | None = None,
    ) -> Iterator[StereoSample]:
        """Decode samples lazily. With ``on_error``, a sample that raises a ``ValueError`` /
        ``OSError`` is reported as ``on_error(ref, exc)`` and skipped; without, it raises."""
        refs = self.list_refs()
        for ref in refs if limit is None else refs[:limit]:
            try:
                sample = load_ref(ref)
            except (ValueError, OSError) as exc:
                if on_error is None:
                    raise
                on_error(ref, exc)
                continue
            yield sample

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={str(self.root)!r}, split={self.split!r})"
