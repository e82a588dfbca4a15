"""The paper's dataset-preparation rules of jobs/make_shards.py, on small files in the datasets'
real formats: KITTI devkit mapping files + a KITTI-raw tree, FlyingThings3D PFM pairs, and the
split files shipped in conf/splits/."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dms_ray.data.disparity_io import write_pfm
from dms_ray.data.formats import write_image
from dms_ray.data.kitti_mapping import (
    FrameExclusion,
    MappingError,
    RawFrame,
    benchmark_frames,
    read_exclusion_file,
    read_train_rand,
)
from dms_ray.data.layouts import LayoutError, open_layout
from dms_ray.data.layouts_base import SPLITS_DIR, read_split_file
from dms_ray.data.layouts_kitti import kitti_raw_frame
from dms_ray.data.make_shards import FLAGS, MakeShardsConfig, make_shards
from dms_ray.data.prep_rules import OcclusionFilter, RuleError, occlusion_fraction
from dms_ray.data.shards import read_stereo_shards

REPO = Path(__file__).resolve().parent.parent
JOB = REPO / "jobs" / "make_shards.py"
D5 = "2011_09_26_drive_0005_sync"
D9 = "2011_09_26_drive_0009_sync"


# --------------------------------------------------------------------------------------------
# fixtures in the real formats
# --------------------------------------------------------------------------------------------


def make_raw_tree(root: Path, drives: dict[str, int]) -> None:
    """KITTI raw: DATE/DRIVE/image_02|image_03/data/NNNNNNNNNN.png, tiny images."""
    rng = np.random.default_rng(0)
    for drive, n in drives.items():
        for cam in ("image_02", "image_03"):
            for f in range(n):
                write_image(root / drive[:10] / drive / cam / "data" / f"{f:010d}.png",
                            rng.integers(0, 256, (4, 6, 3), np.uint8))


def kitti2015_devkit(base: Path) -> Path:
    """KITTI 2015 devkit/mapping/train_mapping.txt: image i = line i; image 1 is not from raw."""
    mapping = base / "devkit" / "mapping" / "train_mapping.txt"
    mapping.parent.mkdir(parents=True)
    mapping.write_text(f"2011_09_26 {D5} 0000000015\n\n2011_09_26 {D5} 0000000003\n")
    return base


def kitti2012_devkit(base: Path) -> Path:
    """KITTI 2012-style mapping/ with train_rand.txt: image i -> line rand[i] (1-based)."""
    mapping = base / "devkit" / "mapping"
    mapping.mkdir(parents=True)
    (mapping / "train_mapping.txt").write_text(
        f"2011_09_26 {D9} 0000000004\n2011_09_26 {D5} 0000000018\n")
    (mapping / "train_rand.txt").write_text("2,1\n")
    return base


# --------------------------------------------------------------------------------------------
# KITTI-raw exclusion
# --------------------------------------------------------------------------------------------


def test_mapping_formats_known_answers(tmp_path: Path) -> None:
    k15 = kitti2015_devkit(tmp_path / "k15") / "devkit" / "mapping" / "train_mapping.txt"
    assert benchmark_frames(k15) == [RawFrame("2011_09_26_drive_0005", 15), None,
                                     RawFrame("2011_09_26_drive_0005", 3)]
    k12 = kitti2012_devkit(tmp_path / "k12") / "devkit" / "mapping"
    # image 0 -> line 2, image 1 -> line 1
    assert benchmark_frames(k12 / "train_mapping.txt", k12 / "train_rand.txt") == [
        RawFrame("2011_09_26_drive_0005", 18), RawFrame("2011_09_26_drive_0009", 4)]
    # a devkit folder finds mapping/train_mapping.txt and the train_rand.txt beside it
    assert sorted(read_exclusion_file(tmp_path / "k12")) == [
        RawFrame("2011_09_26_drive_0005", 18), RawFrame("2011_09_26_drive_0009", 4)]
    # a Monodepth2 split file lists frames too
    split = tmp_path / "split.txt"
    split.write_text(f"2011_09_26/{D9} 0000000001 l\n2011_09_26/{D9} 7 r\n")
    assert read_exclusion_file(split) == [RawFrame("2011_09_26_drive_0009", 1),
                                          RawFrame("2011_09_26_drive_0009", 7)]
    # and a list of benchmark images with the raw file each matches (\\ or / separated)
    images = tmp_path / "kitti_training_2012.txt"
    images.write_text(f"000000_10 {D9}\\2011_09_26\\{D9}\\image_00\\data\\0000000810.png\n"
                      f"000000_11 2011_09_26/{D5}/image_02/data/0000000011.png\n")
    assert read_exclusion_file(images) == [RawFrame("2011_09_26_drive_0009", 810),
                                           RawFrame("2011_09_26_drive_0005", 11)]
    images.write_text("000000_10 2011_09_26/no_drive_here/0000000011.png\n")
    with pytest.raises(MappingError, match=rf"{images}:1: expected .*image list"):
        read_exclusion_file(images)


def test_bad_mapping_files_name_file_and_line(tmp_path: Path) -> None:
    bad = tmp_path / "train_mapping.txt"
    bad.write_text(f"2011_09_26 {D5} 0000000015\n2011_09_26 {D5}\n")
    with pytest.raises(MappingError, match=rf"{bad}:2: expected 'DATE DRIVE FRAME'"):
        read_exclusion_file(bad)
    bad.write_text(f"2011_09_26 {D5} 0000000015\n2011_09_28 {D5} 0000000001\n")  # date mismatch
    with pytest.raises(MappingError, match=rf"{bad}:2: expected"):
        read_exclusion_file(bad)
    bad.write_text(f"2011_09_26 {D5} 0000000015\n2011_09_26 {D5} 0000000016\n")
    rand = tmp_path / "train_rand.txt"
    for text, problem in (("1,3", "entry 2 is 3, outside the 2 line"),
                          ("1,1", "entry 2 repeats line 1"), ("1,x", "entry 2 is 'x'")):
        rand.write_text(text)
        with pytest.raises(MappingError, match=rf"{rand}:1: {problem}"):
            read_train_rand(rand, 2)
        with pytest.raises(MappingError, match=str(rand)):
            read_exclusion_file(bad)  # the permutation beside the mapping is read
    with pytest.raises(MappingError, match="exclusion file not found"):
        read_exclusion_file(tmp_path / "nope.txt")
    empty = tmp_path / "empty_dir"
    empty.mkdir()
    with pytest.raises(MappingError, match="folder holds no train_mapping.txt"):
        read_exclusion_file(empty)


def test_frame_exclusion_window_and_drives() -> None:
    ex = FrameExclusion((RawFrame("2011_09_26_drive_0005", 15),), window=2)
    assert [f for f in range(30) if ex.excludes(D5, f)] == [13, 14, 15, 16, 17]
    assert not ex.excludes(D9, 15)
    default = FrameExclusion((RawFrame("2011_09_26_drive_0005", 15),))  # +-10: frames 5..25
    assert sum(default.excludes(D5, f) for f in range(40)) == 21
    whole = FrameExclusion((RawFrame("2011_09_26_drive_0005", 15),), whole_drives=True)
    assert all(whole.excludes(D5, f) for f in range(40)) and not whole.excludes(D9, 0)
    with pytest.raises(ValueError, match="window must be >= 0"):
        FrameExclusion((), window=-1)


def test_make_shards_excludes_mapped_raw_frames(tmp_path: Path) -> None:
    raw = tmp_path / "raw"
    make_raw_tree(raw, {D5: 20, D9: 6})
    k15, k12 = kitti2015_devkit(tmp_path / "k15"), kitti2012_devkit(tmp_path / "k12")
    ref = open_layout("kitti_raw", raw).list_refs()[3]
    assert kitti_raw_frame(ref) == RawFrame("2011_09_26_drive_0005", 3)
    with pytest.raises(LayoutError, match="not a kitti_raw frame"):
        kitti_raw_frame(dataclasses.replace(ref, dataset="generic"))
    out = tmp_path / "shards"
    report = make_shards(MakeShardsConfig(
        dataset="kitti_raw", root=str(raw), output=str(out), progress=False,
        exclude_mapping=(str(k15 / "devkit"), str(k12)), exclude_window=1))
    # drive 5: 15 +- 1, 3 +- 1, 18 +- 1 -> 9 frames; drive 9: 4 +- 1 -> 3 frames
    gone5 = [2, 3, 4, 14, 15, 16, 17, 18, 19]
    gone9 = [3, 4, 5]
    assert report.dropped_counts() == {"kitti_exclusion": 12}
    assert (report.num_listed, report.num_written) == (26, 14)
    kept = {s.sample_id for s in read_stereo_shards(out)}
    assert kept == ({f"kitti_raw/2011_09_26/{D5}/{f:010d}" for f in range(20) if f not in gone5}
                    | {f"kitti_raw/2011_09_26/{D9}/{f:010d}" for f in range(6) if f not in gone9})
    with open(out / "dropped.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["sample_id", "rule", "detail"] and len(rows) == 13
    assert rows[1] == [f"kitti_raw/2011_09_26/{D5}/0000000002", "kitti_exclusion",
                       "2011_09_26_drive_0005 2"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["dropped"] == {"kitti_exclusion": 12}
    assert summary["rules"]["kitti_exclusion"]["mapped_frames"] == 4
    assert "dropped 12 by kitti_exclusion" in report.summary()
    # whole drives: both drives hold a mapped frame
    whole = make_shards(MakeShardsConfig(
        dataset="kitti_raw", root=str(raw), output=str(tmp_path / "w"), progress=False,
        exclude_mapping=(str(k12),), exclude_drives=True))
    assert (whole.num_written, whole.dropped_counts()["kitti_exclusion"]) == (0, 26)
    with pytest.raises(LayoutError, match="exclude_mapping applies to kitti_raw only"):
        make_shards(MakeShardsConfig(dataset="generic", root=str(raw), output=str(tmp_path / "g"),
                                     exclude_mapping=(str(k12),), progress=False))


# --------------------------------------------------------------------------------------------
# FlyingThings3D occlusion filter
# --------------------------------------------------------------------------------------------

# one row, W = 8: background at d = 1, a foreground at left x = 4, 5 (d = 3) seen at right
# x = 1, 2. Left x = 0 leaves the frame (0 - 1 < 0); left x = 2, 3 land on right x = 1, 2 where
# the right disparity is 3, not 1: occluded. Hidden: 3 of 8.
ROW_L = [1, 1, 1, 1, 3, 3, 1, 1]
ROW_R = [1, 3, 3, 1, 1, 1, 1, 1]


def occlusion_pair() -> tuple[np.ndarray, np.ndarray]:
    dl = np.array([ROW_L, ROW_L], np.float32)
    dr = np.array([ROW_R, ROW_R], np.float32)
    dl[1, 7] = np.nan  # no ground truth: not counted -> 6 hidden of 15 with GT
    return dl, dr


def test_occlusion_fraction_known_answer() -> None:
    dl, dr = occlusion_pair()
    assert occlusion_fraction(dl[:1], dr[:1]) == pytest.approx(3 / 8)
    assert occlusion_fraction(dl, dr) == pytest.approx(6 / 15)
    # a threshold above the 2 px difference sees no occlusion, only the out-of-frame pixel
    assert occlusion_fraction(dl, dr, threshold_px=2.5) == pytest.approx(2 / 15)
    with pytest.raises(RuleError, match="no finite left disparity"):
        occlusion_fraction(np.full((2, 3), np.nan, np.float32), np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match=r"max_occlusion must be in \[0, 1\]"):
        OcclusionFilter(1.5)


def make_flyingthings(root: Path, split: str = "TRAIN") -> None:
    """frames_finalpass/SPLIT/A/0000/left|right/000N.png + disparity/.../000N.pfm: pair 6 is
    40 % hidden, pair 7 entirely out of frame (d = 10 on a width of 8)."""
    rng = np.random.default_rng(1)
    dl, dr = occlusion_pair()
    far = np.full((2, 8), 10.0, np.float32)
    for stem, (left, right) in (("0006", (dl, dr)), ("0007", (far, far))):
        for side, disp in (("left", left), ("right", right)):
            write_image(root / f"frames_finalpass/{split}/A/0000" / side / f"{stem}.png",
                        rng.integers(0, 256, (2, 8, 3), np.uint8))
            write_pfm(root / f"disparity/{split}/A/0000" / side / f"{stem}.pfm", disp)


def test_occlusion_filter_never_drops_test_pairs(tmp_path: Path) -> None:
    """The paper's > 80 % occlusion rule is for training data: FlyingThings3D TEST keeps the
    fully hidden pair, with the default and with an explicit limit; TRAIN drops it."""
    from dms_ray.data.prep_rules import is_test_pair

    data = tmp_path / "ft3d"
    make_flyingthings(data, "TEST")
    base = {"dataset": "flyingthings3d", "root": str(data), "split": "TEST", "progress": False}
    for i, limit in enumerate((None, 0.3)):
        report = make_shards(MakeShardsConfig(output=str(tmp_path / f"t{i}"),
                                              max_occlusion=limit, **base))
        assert report.num_written == 2 and report.dropped == []
    make_flyingthings(data, "TRAIN")
    train = make_shards(MakeShardsConfig(output=str(tmp_path / "train"),
                                         **{**base, "split": "TRAIN"}))
    assert train.num_written == 1
    for split, sid, test in (("TEST", "flyingthings3d/TEST/A/0000/0006", True),
                             ("sceneflow_test", "flyingthings3d/TEST/A/0000/0006", True),
                             ("MPI_Test", "sintel/final/alley_1/frame_0001", True),
                             ("testing", "kitti2015/testing/000001_10", True),
                             ("TRAIN", "flyingthings3d/TRAIN/A/0000/0006", False),
                             ("sceneflow_training", "flyingthings3d/TRAIN/A/0000/0006", False),
                             ("contest", "generic/contest", False)):
        ref = dataclasses.replace(open_layout("flyingthings3d", data).list_refs()[0],
                                  split=split, sample_id=sid)
        assert is_test_pair(ref) is test, split


def test_make_shards_drops_occluded_flyingthings_pairs(tmp_path: Path) -> None:
    data = tmp_path / "ft3d"
    make_flyingthings(data)
    base = {"dataset": "flyingthings3d", "root": str(data), "progress": False}
    # default for FlyingThings3D: 0.8 (the paper)
    report = make_shards(MakeShardsConfig(output=str(tmp_path / "a"), **base))
    assert [s.sample_id for s in read_stereo_shards(tmp_path / "a")] == [
        "flyingthings3d/TRAIN/A/0000/0006"]
    assert report.dropped == [("flyingthings3d/TRAIN/A/0000/0007", "max_occlusion", "1.0000")]
    assert report.rules["max_occlusion"] == {"max_fraction": 0.8, "threshold_px": 1.0}
    # a stricter limit drops the 40 % pair too; 1 turns the filter off
    strict = make_shards(MakeShardsConfig(output=str(tmp_path / "b"), max_occlusion=0.3, **base))
    assert strict.num_written == 0 and strict.dropped[0][2] == "0.4000"
    off = make_shards(MakeShardsConfig(output=str(tmp_path / "c"), max_occlusion=1.0, **base))
    assert (off.num_written, off.dropped_counts()) == (2, {})
    assert json.loads((tmp_path / "c" / "summary.json").read_text())["dropped"] == {}
    # asked of a dataset without right-view GT: refused before anything is written
    generic = tmp_path / "generic"
    write_image(generic / "left" / "a.png", np.zeros((2, 8, 3), np.uint8))
    write_image(generic / "right" / "a.png", np.zeros((2, 8, 3), np.uint8))
    with pytest.raises(RuleError, match="needs left and right ground-truth disparity"):
        make_shards(MakeShardsConfig(dataset="generic", root=str(generic), output=str(tmp_path / "d"),
                                     max_occlusion=0.8, progress=False))
    assert not (tmp_path / "d").exists()


# --------------------------------------------------------------------------------------------
# shipped split files
# --------------------------------------------------------------------------------------------


def test_shipped_split_files_parse_count_and_are_disjoint(tmp_path: Path) -> None:
    lines = read_split_file(SPLITS_DIR / "kitti2015" / "train160_val40.txt")
    train = [f[0] for f in lines if f[1:] == ["train"]]
    val = [f[0] for f in lines if f[1:] == ["val"]]
    assert (len(lines), len(train), len(val)) == (200, 160, 40)
    assert not set(train) & set(val)
    # the DMS authors' rule (conf/splits/dms/kitti_2015_val.txt): val = every 5th frame
    assert val == [f"{i:06d}_10" for i in range(0, 200, 5)]
    assert sorted(train + val) == [f"{i:06d}_10" for i in range(200)]
    (tmp_path / "training" / "image_2").mkdir(parents=True)
    refs = open_layout("kitti2015", tmp_path, "kitti2015/train160_val40").list_refs()  # by name
    assert [(r.sample_id, r.split) for r in refs[:2]] == [
        ("kitti2015/training/000000_10", "val"), ("kitti2015/training/000001_10", "train")]
    # a split file without labels names its rows by its stem; a third field is refused
    own = tmp_path / "mine.txt"
    own.write_text("000003\n000004_10 val\n")
    assert [r.split for r in open_layout("kitti2015", tmp_path, str(own)).list_refs()] == [
        "mine", "val"]
    own.write_text("000003 val extra\n")
    with pytest.raises(LayoutError, match=rf"{own}:1: expected 'FRAME_ID \[SPLIT\]'"):
        open_layout("kitti2015", tmp_path, str(own)).list_refs()

    eigen = read_split_file(SPLITS_DIR / "eigen" / "test_files.txt")
    assert len(eigen) == 697 and {f[2] for f in eigen} == {"l"}
    assert len({(f[0], f[1]) for f in eigen}) == 697
    assert len({f[0] for f in eigen}) == 28  # the Eigen test split's 28 drives
    assert eigen[0] == ["2011_09_26/2011_09_26_drive_0002_sync", "0000000069", "l"]
    refs = open_layout("kitti_raw", tmp_path, "eigen/test_files").list_refs()
    assert len(refs) == 697 and refs[-1].sample_id == (
        "kitti_raw/2011_10_03/2011_10_03_drive_0047_sync/0000000768")
    # the Eigen test frames as an exclusion list
    ex = FrameExclusion.from_files([SPLITS_DIR / "eigen" / "test_files.txt"], window=0)
    assert len(ex.drives) == 28 and ex.excludes("2011_09_26_drive_0002_sync", 69)
    assert not ex.excludes("2011_09_26_drive_0002_sync", 70)


# --------------------------------------------------------------------------------------------
# the job: --help documents every option; a bad mapping file is a one-line usage error
# --------------------------------------------------------------------------------------------


def test_job_help_and_bad_mapping(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = importlib.util.spec_from_file_location("make_shards_job", JOB)
    assert spec is not None and spec.loader is not None
    job = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(job)
    with pytest.raises(SystemExit) as exit_info:
        job.main(["--help"])
    assert exit_info.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for flag in FLAGS:
        assert f"{flag.option} " in help_text, flag.option
        assert " ".join(flag.help.split()) in help_text, flag.option
    for name in ("kitti_exclusion", "max_occlusion", "dropped.csv", "summary.json"):
        assert name in help_text, name
    raw = tmp_path / "raw"
    make_raw_tree(raw, {D5: 1})
    bad = tmp_path / "train_mapping.txt"
    bad.write_text(f"2011_09_26 {D5} 0000000015\nnot a mapping line\n")
    res = subprocess.run([sys.executable, str(JOB), "--dataset", "kitti_raw", "--root", str(raw),
                          "--output", str(tmp_path / "o"), "--exclude-mapping", str(bad)],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert res.returncode == 2 and res.stderr.strip().count("\n") == 0
    assert f"make_shards: error: {bad}:2: expected" in res.stderr
