"""KITTI layouts: the stereo benchmarks 2012 / 2015 and KITTI raw (see :mod:`dms_ray.data.layouts`)."""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping
from pathlib import Path, PurePosixPath
from typing import ClassVar

from dms_ray.data.kitti_mapping import RawFrame, drive_key
from dms_ray.data.layouts_base import (
    Layout,
    LayoutError,
    SampleRef,
    _orphan_rights,
    _stems,
    _subdirs,
    read_split_file,
)


class _KittiBenchmark(Layout):
    """KITTI stereo benchmarks: ``{training,testing}/LEFT/NNNNNN_10.png`` (+ right, + GT)."""

    splits = ("training", "testing")
    default_split = "training"
    # a text file of frame ids (``000010`` or ``000010_10``), each optionally followed by the
    # split it belongs to (``000160_10 val``: the ``split`` column; default the file's stem), so
    # one file and one shard folder hold a train / val split (conf/splits/kitti2015/); or the
    # DMS authors' lists (conf/splits/dms/kitti_2015_*.txt): ``LEFT [RIGHT [DISP]]`` paths
    # relative to the dataset root (``training/image_2/000001_10.png ...``)
    accepts_split_file = True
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
        labels: dict[str, str] = {}
        if self.split_file is not None:
            frames = []
            for lineno, fields in enumerate(read_split_file(self.split_file), 1):
                if "/" in fields[0]:  # the authors' format: paths under the root
                    yield self._listed_ref(fields, lineno)
                    continue
                fid = fields[0].removesuffix(".png")
                fid = fid if "_" in fid else f"{fid}_10"
                if len(fields) > 2:
                    raise LayoutError(f"{self.split_file}:{lineno}: expected 'FRAME_ID [SPLIT]' "
                                      f"or 'LEFT [RIGHT [DISP]]', got {' '.join(fields)!r}")
                if len(fields) == 2:
                    labels[fid] = fields[1]
                frames.append(fid)
        else:
            frames = [s for s in _stems(left_dir, (".png",)) if s.endswith("_10")]
            frames += _orphan_rights(frames, [s for s in _stems(right_dir, (".png",))
                                              if s.endswith("_10")], right_dir)
        for fid in frames:
            yield SampleRef(
                sample_id=f"{self.name}/{subset}/{fid}",
                dataset=self.name,
                split=labels.get(fid, self.split_name),
                left=str(left_dir / f"{fid}.png"),
                right=str(right_dir / f"{fid}.png"),
                disp_left=str(disp_dir / f"{fid}.png") if has_gt else None,
                disp_kind="kitti",
            )


    def _listed_ref(self, fields: list[str], lineno: int) -> SampleRef:
        """A line of the authors' lists: ``SUBSET/LEFT_DIR/ID.png [RIGHT [DISP]]`` under the
        root; a missing right image is the left's in the right folder, a missing disparity
        the GT folder's (``gt=``) when the subset has one."""
        if len(fields) > 3:
            raise LayoutError(f"{self.split_file}:{lineno}: expected 'LEFT [RIGHT [DISP]]', "
                              f"got {' '.join(fields)!r}")
        left = Path(fields[0])
        subset, fid = left.parts[0], left.stem
        if len(left.parts) != 3 or subset not in self.splits or left.parts[1] != self.left_dir:
            raise LayoutError(f"{self.split_file}:{lineno}: {fields[0]!r} is not "
                              f"{'|'.join(self.splits)}/{self.left_dir}/FRAME.png of {self.name}")
        base = self.root / subset
        right = self.root / fields[1] if len(fields) > 1 else base / self.right_dir / left.name
        if len(fields) > 2:
            disp: Path | None = self.root / fields[2]
        else:
            gt = base / self.gt_dirs[self.gt]
            disp = gt / left.name if gt.is_dir() else None
        return SampleRef(sample_id=f"{self.name}/{subset}/{fid}", dataset=self.name,
                         split=self.split_name, left=str(self.root / left), right=str(right),
                         disp_left=None if disp is None else str(disp), disp_kind="kitti")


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


def kitti_raw_frame(ref: SampleRef) -> RawFrame:
    """The raw drive and frame number of a ``kitti_raw`` reference, read from its left path
    (``DATE/DRIVE/image_02/data/FRAME.ext``, as :class:`KittiRawLayout` builds it)."""
    left = Path(ref.left)
    drive = left.parents[2].name
    if ref.dataset != KittiRawLayout.name or not _KITTI_RAW_DRIVE.match(drive) \
            or not left.stem.isdigit():
        raise LayoutError(f"{ref.sample_id}: not a kitti_raw frame ({ref.left})")
    return RawFrame(drive_key(drive), int(left.stem))


class KittiRawLayout(Layout):
    """KITTI raw: ``DATE/DATE_drive_XXXX_sync/image_02/data/NNNNNNNNNN.png`` + ``image_03``.

    Split files are Monodepth2's (``splits/eigen_zhou/train_files.txt``): lines
    ``DATE/DRIVE FRAME SIDE``, or the DMS authors' (``conf/splits/dms/kitti_raw_*.txt.gz``):
    one left image path per line, ``DATE/DRIVE/image_02/data/FRAME.png``. A stereo pair does
    not depend on the side, so a frame listed with both ``l`` and ``r`` gives one sample
    (first occurrence kept, file order otherwise kept).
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
                image = PurePosixPath(fields[0])
                if (len(fields) == 1 and len(image.parts) == 5 and image.parts[3] == "data"
                        and image.parts[2] in ("image_02", "image_03") and image.stem.isdigit()):
                    key = ("/".join(image.parts[:2]), f"{int(image.stem):010d}")
                elif len(fields) < 2 or not fields[1].isdigit():
                    raise LayoutError(f"{self.split_file}:{lineno}: expected 'DATE/DRIVE FRAME "
                                      f"[l|r]' or 'DATE/DRIVE/image_02/data/FRAME.png', got "
                                      f"{' '.join(fields)!r}")
                else:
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
