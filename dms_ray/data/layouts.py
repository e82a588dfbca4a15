"""Stereo datasets read directly from their published folder structures.

Two steps, so a Ray job can list cheaply on the driver and decode in tasks:

1. ``layout.list_refs() -> list[SampleRef]`` only lists folders (no image is opened). A
   :class:`SampleRef` is a small frozen, picklable record: ``sample_id``, file paths, the
   disparity PNG kind and named extra files (masks, calibration).
2. :func:`load_ref` (a module-level function: ship it to workers) decodes one reference into a
   :class:`~dms_ray.data.shards.StereoSample`, raising :class:`SampleError` /
   :class:`~dms_ray.data.formats.FormatError` (both ``ValueError``) naming the file and the
   problem: a missing, truncated or non-image file, left/right sizes that differ, a disparity of
   the wrong shape. ``layout.iter_samples(on_error=callback)`` does both and lets the caller
   record and skip bad samples.

A file the layout expects but cannot find (say a right image missing for a left one) is not an
error at listing time: the reference names the expected path and :func:`load_ref` fails on it,
so one bad sample never stops a listing. The other way round, where pairs are matched by name
(generic, KITTI, KITTI raw, FlyingThings3D, Sintel): a right image without a left one is logged
(a warning naming the files) and listed as a reference whose left is the expected path, so
:func:`load_ref` reports it (``no left image``) and the jobs record it as a bad sample
(``errors.csv`` of ``jobs/make_shards.py``, the error rows of ``jobs/generate.py``).

Layouts (``LAYOUTS`` / :func:`open_layout`; ``split`` is a subset name or a split-file path):

- ``kitti2012``: ``{training,testing}/colored_0|colored_1/NNNNNN_10.png``, GT
  ``training/disp_occ|disp_noc/NNNNNN_10.png``. Split ``training`` (default), ``testing``, or a
  file of frame ids (``000010`` or ``000010_10``, read from ``training``).
- ``kitti2015``: the same with ``image_2|image_3`` and GT ``disp_occ_0|disp_noc_0``.
- ``kitti_raw``: ``DATE/DATE_drive_XXXX_sync/image_02|image_03/data/NNNNNNNNNN.{png,jpg}``, no
  GT. Split ``all`` (default) or a Monodepth2 split file (``DATE/DRIVE FRAME SIDE`` lines).
- ``flyingthings3d``: ``frames_finalpass/{TRAIN,TEST}/{A,B,C}/NNNN/left|right/NNNN.png``, GT
  ``disparity/{TRAIN,TEST}/.../left|right/NNNN.pfm`` (left and right). Split ``TRAIN``/``TEST``;
  ``render_pass="cleanpass"`` for the clean pass.
- ``sintel``: ``training/final_left|final_right/SCENE/frame_NNNN.png``, GT
  ``training/disparities/SCENE/frame_NNNN.png`` (left only, dense), masks ``occlusions/`` and
  ``outofframe/``. ``render_pass="clean"`` for the clean pass.
- ``middlebury2014``: ``SCENE-perfect/im0.png, im1.png, disp0.pfm, disp1.pfm, calib.txt``.
  Split ``perfect`` (default) or ``imperfect``.
- ``generic``: ``left/NAME.*`` + ``right/NAME.*`` (any image suffix), optional
  ``disp_left/NAME.{pfm,npy,png}`` and ``disp_right/...`` (PNG kind detected). Split ``all`` or
  a file of NAMEs; ``dataset=`` sets the sample-id prefix (default ``generic``).

Sample ids are ``DATASET/...`` paths built from the folder names (``kitti2015/training/
000010_10``, ``sintel/final/alley_1/frame_0001``), so they are stable across runs and machines.

Notes on ground truth:

- KITTI 2015 ``disp_occ_1`` is *not* the right view's disparity: the devkit defines it as the
  disparity of the second frame (t+1) mapped into the first frame, for scene flow. The KITTI
  layouts therefore give ``disp_left`` only (``gt="occ"`` default, or ``gt="noc"``).
- Sintel occlusion / out-of-frame masks are not fields of ``StereoSample`` (the shard schema
  has none): they travel as ``SampleRef.masks`` paths and load with :func:`load_masks` (or
  ``SintelLayout.masks(ref)``) as bool (H, W) arrays.
- Middlebury calibration: ``MiddleburyLayout.calib(ref)`` / :func:`read_middlebury_calib`.
  Middlebury ``disp0`` correspondence is L(x) <-> R(x - d), the project's convention.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from dms_ray.data.disparity_io import read_disparity
from dms_ray.data.formats import IMAGE_SUFFIXES, FormatError, read_image, read_mask
from dms_ray.data.shards import StereoSample

log = logging.getLogger(__name__)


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
                        ref.dataset, ref.split)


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


def read_middlebury_calib(path: str | Path) -> dict[str, Any]:
    """Middlebury 2014 ``calib.txt`` -> dict: ``cam0``/``cam1`` as 3x3 float arrays, numbers
    (``doffs``, ``baseline`` in mm, ``width``, ``height``, ``ndisp``, ``vmin``, ``vmax``, ...)
    as int/float."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise FormatError(f"{path}: cannot read calibration: {exc}") from exc
    out: dict[str, Any] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise FormatError(f"{path}:{lineno}: expected KEY=VALUE, got {line!r}")
        key, value = key.strip(), value.strip()
        try:
            if value.startswith("["):
                rows = [r.split() for r in value.strip("[]").split(";")]
                out[key] = np.array(rows, dtype=np.float64)
            elif re.fullmatch(r"[-+]?\d+", value):
                out[key] = int(value)
            else:
                out[key] = float(value)
        except ValueError as exc:
            raise FormatError(f"{path}:{lineno}: bad value for {key}: {value!r}") from exc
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


def read_split_file(path: str | Path) -> list[list[str]]:
    """Whitespace-split fields of each non-empty, non-``#`` line of a split file."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise LayoutError(f"{path}: cannot read split file: {exc}") from exc
    return [ln.split() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]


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
            candidate = Path(split)
            if not candidate.is_file() and (self.root / split).is_file():
                candidate = self.root / split
            if self.accepts_split_file and candidate.is_file():
                self.split_file = candidate
            else:
                known = ", ".join(self.splits) or "none"
                more = " or a split file" if self.accepts_split_file else ""
                raise LayoutError(
                    f"{self.name}: unknown split {split!r} (known: {known}{more})"
                )
        self.split = split

    @property
    def split_name(self) -> str:
        """The value of the ``split`` column: the subset name, or the split file's stem."""
        if self.split_file is not None:
            return self.split_file.stem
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


class _KittiBenchmark(Layout):
    """KITTI stereo benchmarks: ``{training,testing}/LEFT/NNNNNN_10.png`` (+ right, + GT)."""

    splits = ("training", "testing")
    default_split = "training"
    accepts_split_file = True  # a text file of frame ids (``000010`` or ``000010_10``)
    left_dir: ClassVar[str] = ""
    right_dir: ClassVar[str] = ""
    gt_dirs: ClassVar[Mapping[str, str]] = {}

    def __init__(self, root: str | Path, split: str | None = None, gt: str = "occ") -> None:
        super().__init__(root, split)
        if gt not in self.gt_dirs:
            raise LayoutError(f"{self.name}: gt must be one of {sorted(self.gt_dirs)}, got {gt!r}")
        self.gt = gt

    def _refs(self) -> Iterator[SampleRef]:
        subset = "training" if self.split_file is not None else str(self.split)
        base = self._require_dir(self.root / subset)
        left_dir = self._require_dir(base / self.left_dir)
        right_dir = base / self.right_dir
        disp_dir = base / self.gt_dirs[self.gt]
        has_gt = disp_dir.is_dir()
        if self.split_file is not None:
            frames = []
            for fields in read_split_file(self.split_file):
                fid = fields[0].removesuffix(".png")
                frames.append(fid if "_" in fid else f"{fid}_10")
        else:
            frames = [s for s in _stems(left_dir, (".png",)) if s.endswith("_10")]
            frames += _orphan_rights(frames, [s for s in _stems(right_dir, (".png",))
                                              if s.endswith("_10")], right_dir)
        for fid in frames:
            yield SampleRef(
                sample_id=f"{self.name}/{subset}/{fid}",
                dataset=self.name,
                split=self.split_name,
                left=str(left_dir / f"{fid}.png"),
                right=str(right_dir / f"{fid}.png"),
                disp_left=str(disp_dir / f"{fid}.png") if has_gt else None,
                disp_kind="kitti",
            )


class Kitti2012Layout(_KittiBenchmark):
    name = "kitti2012"
    left_dir = "colored_0"
    right_dir = "colored_1"
    gt_dirs = {"occ": "disp_occ", "noc": "disp_noc"}


class Kitti2015Layout(_KittiBenchmark):
    name = "kitti2015"
    left_dir = "image_2"
    right_dir = "image_3"
    gt_dirs = {"occ": "disp_occ_0", "noc": "disp_noc_0"}


_KITTI_RAW_DRIVE = re.compile(r"^\d{4}_\d{2}_\d{2}_drive_\d{4}_sync$")


class KittiRawLayout(Layout):
    """KITTI raw: ``DATE/DATE_drive_XXXX_sync/image_02/data/NNNNNNNNNN.png`` + ``image_03``.

    Split files are Monodepth2's (``splits/eigen_zhou/train_files.txt``): lines
    ``DATE/DRIVE FRAME SIDE``. A stereo pair does not depend on the side, so a frame listed with
    both ``l`` and ``r`` gives one sample (first occurrence kept, file order otherwise kept).
    Images may be ``.png`` (raw download) or ``.jpg`` (Monodepth2's converted copy). No GT.
    """

    name = "kitti_raw"
    splits = ("all",)
    default_split = "all"
    accepts_split_file = True

    def __init__(self, root: str | Path, split: str | None = None) -> None:
        super().__init__(root, split)
        self._dir_cache: dict[Path, dict[str, str]] = {}

    def _frame_ref(self, drive_rel: str, frame: str) -> SampleRef:
        drive = self.root / drive_rel
        paths = []
        for cam in ("image_02", "image_03"):
            d = drive / cam / "data"
            if d not in self._dir_cache:
                self._dir_cache[d] = _stems(d, (".png", ".jpg", ".jpeg"))
            paths.append(str(d / self._dir_cache[d].get(frame, f"{frame}.png")))
        return SampleRef(
            sample_id=f"{self.name}/{drive_rel}/{frame}",
            dataset=self.name,
            split=self.split_name,
            left=paths[0],
            right=paths[1],
        )

    def _refs(self) -> Iterator[SampleRef]:
        if self.split_file is not None:
            seen: set[tuple[str, str]] = set()
            for lineno, fields in enumerate(read_split_file(self.split_file), 1):
                if len(fields) < 2 or not fields[1].isdigit():
                    raise LayoutError(f"{self.split_file}:{lineno}: expected 'DATE/DRIVE FRAME "
                                      f"[l|r]', got {' '.join(fields)!r}")
                key = (fields[0].strip("/"), f"{int(fields[1]):010d}")
                if key not in seen:
                    seen.add(key)
                    yield self._frame_ref(*key)
            return
        dates = [d for d in _subdirs(self.root) if re.fullmatch(r"\d{4}_\d{2}_\d{2}", d)]
        if not dates:
            raise LayoutError(f"{self.root}: no DATE folders (YYYY_MM_DD); not a {self.name} root")
        for date in dates:
            for drive in _subdirs(self.root / date):
                if not _KITTI_RAW_DRIVE.match(drive):
                    continue
                left_dir = self.root / date / drive / "image_02" / "data"
                right_dir = self.root / date / drive / "image_03" / "data"
                frames = list(_stems(left_dir, (".png", ".jpg", ".jpeg")))
                frames += _orphan_rights(frames, _stems(right_dir, (".png", ".jpg", ".jpeg")),
                                         right_dir)
                for frame in frames:
                    yield self._frame_ref(f"{date}/{drive}", frame)


class FlyingThings3DLayout(Layout):
    """SceneFlow FlyingThings3D: ``frames_{finalpass,cleanpass}/SPLIT/{A,B,C}/NNNN/left|right/
    NNNN.png`` with ``disparity/SPLIT/.../left|right/NNNN.pfm`` (left and right GT)."""

    name = "flyingthings3d"
    splits = ("TRAIN", "TEST")
    default_split = "TRAIN"

    def __init__(self, root: str | Path, split: str | None = None,
                 render_pass: str = "finalpass") -> None:
        if split is not None and split.upper() in self.splits:
            split = split.upper()
        super().__init__(root, split)
        if render_pass not in ("finalpass", "cleanpass"):
            raise LayoutError(f"{self.name}: render_pass must be finalpass or cleanpass, "
                              f"got {render_pass!r}")
        self.render_pass = render_pass

    def _refs(self) -> Iterator[SampleRef]:
        frames = self._require_dir(self.root / f"frames_{self.render_pass}" / str(self.split))
        disp_root = self.root / "disparity" / str(self.split)
        has_gt = disp_root.is_dir()
        for letter in _subdirs(frames):
            for seq in _subdirs(frames / letter):
                seq_dir = frames / letter / seq
                stems = list(_stems(seq_dir / "left", (".png",)))
                stems += _orphan_rights(stems, _stems(seq_dir / "right", (".png",)),
                                        seq_dir / "right")
                for stem in stems:
                    disp = disp_root / letter / seq
                    yield SampleRef(
                        sample_id=f"{self.name}/{self.split}/{letter}/{seq}/{stem}",
                        dataset=self.name,
                        split=self.split_name,
                        left=str(seq_dir / "left" / f"{stem}.png"),
                        right=str(seq_dir / "right" / f"{stem}.png"),
                        disp_left=str(disp / "left" / f"{stem}.pfm") if has_gt else None,
                        disp_right=str(disp / "right" / f"{stem}.pfm") if has_gt else None,
                    )


class SintelLayout(Layout):
    """MPI-Sintel stereo: ``training/{final,clean}_left|_right/SCENE/frame_NNNN.png``,
    ``training/disparities/SCENE/frame_NNNN.png`` (Sintel RGB encoding, dense, left only) and
    the masks ``occlusions/`` and ``outofframe/`` (as ``SampleRef.masks``)."""

    name = "sintel"
    splits = ("training",)  # the stereo release has training data only
    default_split = "training"
    mask_dirs: ClassVar[tuple[str, ...]] = ("occlusions", "outofframe")

    def __init__(self, root: str | Path, split: str | None = None,
                 render_pass: str = "final") -> None:
        super().__init__(root, split)
        if render_pass not in ("final", "clean"):
            raise LayoutError(f"{self.name}: render_pass must be final or clean, "
                              f"got {render_pass!r}")
        self.render_pass = render_pass

    def _refs(self) -> Iterator[SampleRef]:
        base = self._require_dir(self.root / str(self.split))
        left_root = self._require_dir(base / f"{self.render_pass}_left")
        right_root = base / f"{self.render_pass}_right"
        disp_root = base / "disparities"
        mask_roots = [(m, base / m) for m in self.mask_dirs if (base / m).is_dir()]
        scenes = _subdirs(left_root)
        for scene in scenes + [s for s in _subdirs(right_root) if s not in scenes]:
            stems = list(_stems(left_root / scene, (".png",)))
            stems += _orphan_rights(stems, _stems(right_root / scene, (".png",)), right_root / scene)
            for stem in stems:
                fname = f"{stem}.png"
                yield SampleRef(
                    sample_id=f"{self.name}/{self.render_pass}/{scene}/{stem}",
                    dataset=self.name,
                    split=self.split_name,
                    left=str(left_root / scene / fname),
                    right=str(right_root / scene / fname),
                    disp_left=str(disp_root / scene / fname) if disp_root.is_dir() else None,
                    disp_kind="sintel",
                    masks=tuple((m, str(root / scene / fname)) for m, root in mask_roots),
                )

    def masks(self, ref: SampleRef) -> dict[str, np.ndarray]:
        """``{"occlusions": bool (H, W), "outofframe": bool (H, W)}`` for ``ref``."""
        return load_masks(ref)


class MiddleburyLayout(Layout):
    """Middlebury 2014: ``SCENE-perfect/im0.png, im1.png, disp0.pfm, disp1.pfm, calib.txt``."""

    name = "middlebury2014"
    splits = ("perfect", "imperfect")
    default_split = "perfect"

    def _refs(self) -> Iterator[SampleRef]:
        suffix = f"-{self.split}"
        scenes = [d for d in _subdirs(self.root) if d.endswith(suffix)]
        if not scenes:
            raise LayoutError(f"{self.root}: no SCENE{suffix} folders; not a {self.name} root")
        for scene in scenes:
            d = self.root / scene
            disp0, disp1, calib = d / "disp0.pfm", d / "disp1.pfm", d / "calib.txt"
            yield SampleRef(
                sample_id=f"{self.name}/{scene}",
                dataset=self.name,
                split=self.split_name,
                left=str(d / "im0.png"),
                right=str(d / "im1.png"),
                disp_left=str(disp0) if disp0.exists() else None,
                disp_right=str(disp1) if disp1.exists() else None,
                extra=(("calib", str(calib)),) if calib.exists() else (),
            )

    def calib(self, ref: SampleRef) -> dict[str, Any]:
        path = ref.extra_paths.get("calib")
        if path is None:
            raise SampleError(f"{ref.sample_id}: no calib.txt")
        return read_middlebury_calib(path)


class GenericLayout(Layout):
    """``left/NAME.*`` + ``right/NAME.*`` (any image suffix), optional ``disp_left/NAME.{png,
    pfm,npy}`` and ``disp_right/...``. Split: all, or a text file with one NAME per line.
    ``dataset`` names the prefix of the sample ids and the ``dataset`` column."""

    name = "generic"
    splits = ("all",)
    default_split = "all"
    accepts_split_file = True
    disp_suffixes: ClassVar[tuple[str, ...]] = (".pfm", ".npy", ".png")

    def __init__(self, root: str | Path, split: str | None = None,
                 dataset: str = "generic") -> None:
        super().__init__(root, split)
        self.dataset = dataset

    def _refs(self) -> Iterator[SampleRef]:
        left_dir = self._require_dir(self.root / "left")
        right_dir = self.root / "right"
        lefts = _stems(left_dir, IMAGE_SUFFIXES)
        rights = _stems(right_dir, IMAGE_SUFFIXES)
        disps = {side: _stems(self.root / f"disp_{side}", self.disp_suffixes)
                 for side in ("left", "right")}
        if self.split_file is not None:
            names = [fields[0] for fields in read_split_file(self.split_file)]
        else:
            names = list(lefts) + _orphan_rights(lefts, rights, right_dir)
        for name in names:
            left_name = lefts.get(name) or rights.get(name) or f"{name}.png"
            right_name = rights.get(name, left_name)
            dl, dr = disps["left"].get(name), disps["right"].get(name)
            yield SampleRef(
                sample_id=f"{self.dataset}/{name}",
                dataset=self.dataset,
                split=self.split_name,
                left=str(left_dir / left_name),
                right=str(right_dir / right_name),
                disp_left=str(self.root / "disp_left" / dl) if dl else None,
                disp_right=str(self.root / "disp_right" / dr) if dr else None,
            )


LAYOUTS: dict[str, type[Layout]] = {
    cls.name: cls
    for cls in (Kitti2012Layout, Kitti2015Layout, KittiRawLayout, FlyingThings3DLayout,
                SintelLayout, MiddleburyLayout, GenericLayout)
}


def open_layout(name: str, root: str | Path, split: str | None = None, **options: Any) -> Layout:
    """Open dataset ``name`` (a key of ``LAYOUTS``) at ``root``; ``options`` go to the layout
    (``gt=`` for KITTI, ``render_pass=`` for FlyingThings3D/Sintel, ``dataset=`` for generic)."""
    cls = LAYOUTS.get(name)
    if cls is None:
        raise LayoutError(f"unknown dataset layout {name!r}; known: {', '.join(sorted(LAYOUTS))}")
    try:
        return cls(root, split, **options)
    except TypeError as exc:
        raise LayoutError(f"{name}: bad layout option(s) {sorted(options)}: {exc}") from exc
