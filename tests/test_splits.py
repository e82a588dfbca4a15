"""The DMS authors' split lists (conf/splits/dms/): counts and rules, the layouts reading
their format (gzipped too), entries kept inside the dataset root, the configs' split keys, and
an empty split as an error naming the split and the splits the data has."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from dms_ray.data.formats import write_image
from dms_ray.data.layouts import LayoutError, open_layout
from dms_ray.data.layouts_base import SPLITS_DIR, find_split_file, read_split_file

DMS = SPLITS_DIR / "dms"
REPO = Path(__file__).resolve().parent.parent


def _ids(name: str) -> list[str]:
    return [Path(f[0]).stem for f in read_split_file(find_split_file(f"dms/{name}", Path(".")))]


def test_authors_lists_counts_rules_and_size() -> None:
    counts = {"kitti_2015_train": 160, "kitti_2015_val": 40, "kitti_2012_train": 154,
              "kitti_2012_val": 40, "MPI_Train": 958, "MPI_Test": 106,
              "kitti_raw_train": 38143, "kitti_raw_val": 4239, "sceneflow_training": 19984,
              "sceneflow_test": 4370}
    for name, n in counts.items():
        assert len(read_split_file(find_split_file(f"dms/{name}", Path(".")))) == n, name
    assert _ids("kitti_2015_val") == [f"{i:06d}_10" for i in range(0, 200, 5)]
    assert _ids("kitti_2012_val") == [f"{i:06d}_10" for i in range(0, 191, 5)] + ["000193_10"]
    assert not set(_ids("kitti_2015_train")) & set(_ids("kitti_2015_val"))
    sintel = [f[0] for name in ("MPI_Train", "MPI_Test")
              for f in read_split_file(DMS / f"{name}.txt")]
    assert len(set(sintel)) == 1064  # the 9:1 split covers Sintel's 1 064 training frames once
    assert sum(p.stat().st_size for p in DMS.iterdir()) < 1_000_000  # the big ones gzipped
    assert (DMS / "README.md").is_file() and "Magicboomliu/DMS" in (DMS / "README.md").read_text()
    # the combined KITTI files derive from the authors' lists
    for combined, stem in (("kitti2015/train160_val40.txt", "kitti_2015"),
                           ("kitti2012/train154_val40.txt", "kitti_2012")):
        rows = read_split_file(SPLITS_DIR / combined)
        for label in ("train", "val"):
            assert sorted(f[0] for f in rows if f[1] == label) == sorted(_ids(f"{stem}_{label}"))


def _kitti2015_tree(root: Path, frames: range) -> None:
    rng = np.random.default_rng(0)
    for f in frames:
        for d in ("image_2", "image_3"):
            write_image(root / "training" / d / f"{f:06d}_10.png",
                        rng.integers(0, 256, (4, 6, 3), np.uint8))


def test_layouts_read_the_authors_format(tmp_path: Path) -> None:
    # KITTI 2015: LEFT RIGHT DISP under the root; the ids of the folder listing
    _kitti2015_tree(tmp_path / "k15", range(6))
    refs = open_layout("kitti2015", tmp_path / "k15", "dms/kitti_2015_val").list_refs()
    assert len(refs) == 40 and refs[1].sample_id == "kitti2015/training/000005_10"
    assert refs[1].split == "kitti_2015_val"
    assert refs[1].right == str(tmp_path / "k15/training/image_3/000005_10.png")
    assert refs[1].disp_left == str(tmp_path / "k15/training/disp_occ_0/000005_10.png")
    assert open_layout("kitti2015", tmp_path / "k15").list_refs()[5].sample_id == refs[1].sample_id
    # KITTI raw: one image_02 path per line (gzipped list)
    raw = open_layout("kitti_raw", tmp_path, "dms/kitti_raw_val").list_refs()
    assert len(raw) == 4239 and raw[0].sample_id == (
        "kitti_raw/2011_09_26/2011_09_26_drive_0084_sync/0000000180")
    assert raw[0].right.endswith("2011_09_26_drive_0084_sync/image_03/data/0000000180.png")
    # Sintel: SCENE/frame_NNNN.png
    (tmp_path / "sintel/training/final_left").mkdir(parents=True)
    sintel = open_layout("sintel", tmp_path / "sintel", "dms/MPI_Test").list_refs()
    assert len(sintel) == 106 and sintel[0].sample_id == "sintel/final/alley_1/frame_0002"
    assert sintel[0].split == "MPI_Test"
    # FlyingThings3D: the authors' paths read from this layout's folders
    (tmp_path / "ft").mkdir()
    ft = open_layout("flyingthings3d", tmp_path / "ft", "dms/sceneflow_test",
                     render_pass="cleanpass").list_refs()
    assert len(ft) == 4370 and ft[0].sample_id == "flyingthings3d/TEST/A/0000/0006"
    assert ft[0].left == str(tmp_path / "ft/frames_cleanpass/TEST/A/0000/left/0006.png")
    assert ft[0].split == "sceneflow_test"


def test_split_entries_must_stay_inside_the_root(tmp_path: Path) -> None:
    _kitti2015_tree(tmp_path, range(2))
    bad = tmp_path / "bad.txt.gz"
    with gzip.open(bad, "wt") as f:  # a later field (the right image) escaping
        f.write("training/image_2/000000_10.png ../../etc/passwd training/disp_occ_0/x.png\n")
    with pytest.raises(LayoutError, match="leaves the dataset root"):
        open_layout("kitti2015", tmp_path, str(bad)).list_refs()
    (tmp_path / "wrong.txt").write_text("training/image_3/000000_10.png\n")
    with pytest.raises(LayoutError, match="wrong.txt:1: .* is not training|testing/image_2"):
        open_layout("kitti2015", tmp_path, str(tmp_path / "wrong.txt")).list_refs()


def test_configs_select_splits_the_documented_shards_have() -> None:
    """conf/generator/sd2_kitti.yaml validated on split 'training', which KITTI 2015 shards
    made with kitti2015/train160_val40 (docs/PROTOCOLS.md) do not have: no rows, silently."""
    from dms_ray.config import load_config
    from dms_ray.depth.config import DepthConfig
    from dms_ray.generator.config import GeneratorJobConfig

    kitti15 = {f[1] for f in read_split_file(SPLITS_DIR / "kitti2015/train160_val40.txt")}
    kitti = load_config(GeneratorJobConfig, REPO / "conf/generator/sd2_kitti.yaml")
    assert kitti.data.train_split == "all" and kitti.data.val_split in kitti15
    sintel = load_config(GeneratorJobConfig, REPO / "conf/generator/sd2_sintel.yaml")
    assert (sintel.data.train_split, sintel.data.val_split) == ("MPI_Train", "MPI_Test")
    assert find_split_file("dms/MPI_Train", REPO) and find_split_file("dms/MPI_Test", REPO)
    for name in ("kitti_pasmnet.yaml", "kitti_raft.yaml", "kitti_gwcnet.yaml"):
        cfg = load_config(DepthConfig, REPO / "conf/depth" / name)
        assert {cfg.data.train_split, cfg.data.val_split} <= kitti15, name


def test_empty_split_is_an_error_naming_it_and_the_splits_there(tmp_path: Path) -> None:
    from dms_ray.config import load_config
    from dms_ray.data.synthetic_set import write_synthetic_shards
    from dms_ray.depth.config import DepthConfig
    from dms_ray.depth.data import DepthDataError, load_tables

    write_synthetic_shards(tmp_path / "s", 4, 16, 32, seed=1, val_fraction=0.5)
    cfg = load_config(DepthConfig, REPO / "conf/depth/synthetic_tiny.yaml",
                      [f"data.path={tmp_path / 's'}", "data.use=[r]", "data.val_split=training"])
    with pytest.raises(DepthDataError, match=r"no rows in split 'training' \(data.val_split; "
                                             r"the shards hold 'train', 'val'\)"):
        load_tables(cfg)
    cfg = load_config(DepthConfig, REPO / "conf/depth/synthetic_tiny.yaml",
                      [f"data.path={tmp_path / 's'}", "data.use=[r]", "data.train_split=TRAIN"])
    with pytest.raises(DepthDataError, match=r"'TRAIN' \(data.train_split"):
        load_tables(cfg)
