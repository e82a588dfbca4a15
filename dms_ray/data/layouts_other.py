"""FlyingThings3D, Sintel and Middlebury 2014 layouts, and Middlebury's ``calib.txt`` reader
(see :mod:`dms_ray.data.layouts`)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import Any, ClassVar

import numpy as np

from dms_ray.data.formats import FormatError
from dms_ray.data.layouts_base import (
    Layout,
    LayoutError,
    SampleError,
    SampleRef,
    _orphan_rights,
    _stems,
    _subdirs,
    load_masks,
    read_split_file,
)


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


class FlyingThings3DLayout(Layout):
    """SceneFlow FlyingThings3D: ``frames_{finalpass,cleanpass}/SPLIT/{A,B,C}/NNNN/left|right/
    NNNN.png`` with ``disparity/SPLIT/.../left|right/NNNN.pfm`` (left and right GT)."""

    name = "flyingthings3d"
    splits = ("TRAIN", "TEST")
    default_split = "TRAIN"
    # the DMS authors' SceneFlow lists (conf/splits/dms/sceneflow_*.gz): a left image path per
    # line, ``.../{TRAIN,TEST}/L/SEQ/left/NNNN.png`` (their root adds ``sceneflow/`` and
    # ``flythings3d/``; read from this layout's folders and ``render_pass``), further fields
    # (right, disparities, occlusion) ignored: they name the same frame
    accepts_split_file = True

    def __init__(self, root: str | Path, split: str | None = None,
                 render_pass: str = "finalpass") -> None:
        if split is not None and split.upper() in self.splits:
            split = split.upper()
        super().__init__(root, split)
        if render_pass not in ("finalpass", "cleanpass"):
            raise LayoutError(f"{self.name}: render_pass must be finalpass or cleanpass, "
                              f"got {render_pass!r}")
        self.render_pass = render_pass

    def _frame_ref(self, split: str, letter: str, seq: str, stem: str) -> SampleRef:
        seq_dir = self.root / f"frames_{self.render_pass}" / split / letter / seq
        disp = self.root / "disparity" / split / letter / seq
        has_gt = (self.root / "disparity" / split).is_dir()
        return SampleRef(
            sample_id=f"{self.name}/{split}/{letter}/{seq}/{stem}",
            dataset=self.name,
            split=self.split_name,
            left=str(seq_dir / "left" / f"{stem}.png"),
            right=str(seq_dir / "right" / f"{stem}.png"),
            disp_left=str(disp / "left" / f"{stem}.pfm") if has_gt else None,
            disp_right=str(disp / "right" / f"{stem}.pfm") if has_gt else None,
        )

    def _listed_refs(self) -> Iterator[SampleRef]:
        for lineno, fields in enumerate(read_split_file(self.split_file), 1):  # type: ignore[arg-type]
            parts = PurePosixPath(fields[0]).parts
            at = [i for i, p in enumerate(parts) if p in self.splits]
            if not at or len(parts) != at[-1] + 5 or parts[-2] != "left":
                raise LayoutError(f"{self.split_file}:{lineno}: expected a left image path "
                                  f"'.../TRAIN|TEST/L/SEQ/left/NNNN.png', got {fields[0]!r}")
            i = at[-1]
            yield self._frame_ref(parts[i], parts[i + 1], parts[i + 2],
                                  PurePosixPath(parts[-1]).stem)

    def _refs(self) -> Iterator[SampleRef]:
        if self.split_file is not None:
            yield from self._listed_refs()
            return
        frames = self._require_dir(self.root / f"frames_{self.render_pass}" / str(self.split))
        for letter in _subdirs(frames):
            for seq in _subdirs(frames / letter):
                seq_dir = frames / letter / seq
                stems = list(_stems(seq_dir / "left", (".png",)))
                stems += _orphan_rights(stems, _stems(seq_dir / "right", (".png",)),
                                        seq_dir / "right")
                for stem in stems:
                    yield self._frame_ref(str(self.split), letter, seq, stem)


class SintelLayout(Layout):
    """MPI-Sintel stereo: ``training/{final,clean}_left|_right/SCENE/frame_NNNN.png``,
    ``training/disparities/SCENE/frame_NNNN.png`` (Sintel RGB encoding, dense, left only) and
    the masks ``occlusions/`` and ``outofframe/`` (as ``SampleRef.masks``)."""

    name = "sintel"
    splits = ("training",)  # the stereo release has training data only
    default_split = "training"
    # a list of ``SCENE/frame_NNNN.png`` lines (the DMS authors' conf/splits/dms/MPI_Train.txt,
    # MPI_Test.txt: their 9:1 split of the training frames), read from ``training/``
    accepts_split_file = True
    mask_dirs: ClassVar[tuple[str, ...]] = ("occlusions", "outofframe")

    def __init__(self, root: str | Path, split: str | None = None,
                 render_pass: str = "final") -> None:
        super().__init__(root, split)
        if render_pass not in ("final", "clean"):
            raise LayoutError(f"{self.name}: render_pass must be final or clean, "
                              f"got {render_pass!r}")
        self.render_pass = render_pass

    def _refs(self) -> Iterator[SampleRef]:
        base = self._require_dir(self.root / "training")
        left_root = self._require_dir(base / f"{self.render_pass}_left")
        right_root = base / f"{self.render_pass}_right"
        disp_root = base / "disparities"
        mask_roots = [(m, base / m) for m in self.mask_dirs if (base / m).is_dir()]
        if self.split_file is not None:
            listed: list[tuple[str, str]] = []
            for lineno, fields in enumerate(read_split_file(self.split_file), 1):
                parts = PurePosixPath(fields[0]).parts
                if len(parts) < 2 or not parts[-1].endswith(".png"):
                    raise LayoutError(f"{self.split_file}:{lineno}: expected "
                                      f"'SCENE/frame_NNNN.png', got {fields[0]!r}")
                listed.append((parts[-2], PurePosixPath(parts[-1]).stem))
        else:
            scenes = _subdirs(left_root)
            listed = []
            for scene in scenes + [s for s in _subdirs(right_root) if s not in scenes]:
                stems = list(_stems(left_root / scene, (".png",)))
                stems += _orphan_rights(stems, _stems(right_root / scene, (".png",)),
                                        right_root / scene)
                listed += [(scene, stem) for stem in stems]
        for scene, stem in listed:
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
