"""Hostile sample ids and split entries (known answers), and the generation job that meets them:
nothing is written outside the output folder, a bad id is an error row, the rest is generated."""

from __future__ import annotations

import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dms_ray.data.layouts import open_layout
from dms_ray.data.layouts_base import LayoutError, read_split_file
from dms_ray.data.sample_ids import MAX_ID_BYTES, SampleIdError, check_sample_id, id_relpath, inside
from dms_ray.data.shards import STEREO_SCHEMA, encode_sample, read_table
from dms_ray.data.synthetic import SceneConfig, render_scene
from dms_ray.data.synthetic_set import to_stereo_sample

HOSTILE = ["../../../escaped", "/abs/path/escaped", "a/../../escaped", ".", "..", "a//b", "%2E%2E"]


@pytest.mark.parametrize("bad", ["", "x\x00y", "line\nbreak", "é" * 128, 7])
def test_unusable_ids_are_refused_by_name(bad):
    with pytest.raises(SampleIdError):
        check_sample_id(bad, "shard.parquet")
    assert check_sample_id("x" * MAX_ID_BYTES) == "x" * MAX_ID_BYTES


def test_id_paths_never_climb_and_stay_one_to_one(tmp_path):
    assert str(id_relpath("kitti2015/000001_10", ".png")) == "kitti2015/000001_10.png"
    assert str(id_relpath("middlebury2014/motorcycle@0.5")) == "middlebury2014/motorcycle@0.5"
    paths = {}
    for sid in [*HOSTILE, "kitti/1", "kitti%2F1", "a/b"]:
        rel = id_relpath(sid, ".png")
        assert ".." not in rel.parts and not rel.is_absolute() and "" not in rel.parts
        assert inside(tmp_path / "png", rel).is_relative_to(tmp_path / "png")
        paths[str(rel)] = sid
    assert len(paths) == len(HOSTILE) + 3  # no two ids share a file


def test_inside_refuses_a_path_that_leaves_its_root(tmp_path):
    with pytest.raises(ValueError, match="outside the output folder"):
        inside(tmp_path / "out", "../x.png")
    with pytest.raises(ValueError, match="outside the output folder"):
        inside(tmp_path / "out", "/etc/x.png")
    assert inside(tmp_path / "out", "a/b.png") == tmp_path / "out" / "a" / "b.png"


def test_split_entries_must_stay_inside_the_dataset_root(tmp_path):
    split = tmp_path / "split.txt"
    split.write_text("f0\n../../../../etc/hostname\n")
    with pytest.raises(LayoutError, match=r"split entry '\.\./\.\./\.\./\.\./etc/hostname' leaves"):
        read_split_file(split)
    root = tmp_path / "generic"
    (root / "left").mkdir(parents=True)
    (root / "right").mkdir()
    with pytest.raises(LayoutError, match="leaves the dataset root"):
        list(open_layout("generic", root, split=str(split)).list_refs())
    split.write_text("f0\n/etc/hostname\n")
    with pytest.raises(LayoutError, match="leaves the dataset root"):
        read_split_file(split)


def test_the_shard_writer_refuses_an_unusable_id():
    sample = to_stereo_sample(render_scene(0, SceneConfig(height=16, width=24), 0), "bad\x00id")
    with pytest.raises(SampleIdError, match=r"'bad\\x00id' holds a NUL"):
        encode_sample(sample)


@pytest.mark.ray
def test_generation_contains_hostile_ids_and_records_a_nul_id(ray_cluster, tmp_path):
    """Before this check, ``--png-tree`` wrote ``../../../escaped.png`` and ``/abs/path/...``
    outside OUTPUT (atomic_write_bytes made the parents), and a NUL id aborted the whole job."""
    from dms_ray.config import load_config
    from dms_ray.distributed.generate import run_generate
    from dms_ray.generate.plan import GenerateConfig
    from dms_ray.generator.tiny import build_tiny

    model = tmp_path / "model"
    build_tiny(seed=0, block_out_channels=(32, 32), text_dim=32, text_layers=1).save(model)
    good = encode_sample(to_stereo_sample(render_scene(0, SceneConfig(height=24, width=40), 0), "ok"))
    rows = [{**good, "sample_id": sid} for sid in ["ok", "../../../escaped", "/abs/path/escaped",
                                                   "nul\x00id"]]
    shards = tmp_path / "deep" / "er" / "shards"
    shards.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist([{k: r[k] for k in STEREO_SCHEMA.names} for r in rows],
                                        schema=STEREO_SCHEMA), shards / "part-00000.parquet")
    out = tmp_path / "deep" / "er" / "out"
    before = {p for p in tmp_path.rglob("*")}
    cfg = load_config(GenerateConfig, None, [f"{k}={json.dumps(v)}" for k, v in dict(
        input=str(shards), output=str(out), model=str(model), views=["ll"], steps=1,
        png_tree=True, pictures=4, tracking={"enabled": False}).items()])
    s = run_generate(cfg, progress=False)
    assert (s.inputs, s.written, s.failed) == (4, 3, 1), s
    new = {p for p in tmp_path.rglob("*") if p not in before and p.is_file()}
    assert new and all(p.is_relative_to(out) for p in new), sorted(map(str, new - {*out.rglob("*")}))
    assert not list(tmp_path.rglob("escaped.png")) or all(
        p.is_relative_to(out / "png") for p in tmp_path.rglob("escaped.png"))
    assert (out / "png" / "ll" / "%2E%2E" / "%2E%2E" / "%2E%2E" / "escaped.png").is_file()
    assert (out / "png" / "ll" / "%00" / "abs" / "path" / "escaped.png").is_file()
    errors = read_table(out / "errors").to_pylist()
    assert len(errors) == 1 and "NUL" in errors[0]["message"] and errors[0]["sample_id"] == ascii("nul\x00id")
    assert sorted(read_table(out / "views")["sample_id"].to_pylist()) == sorted(
        ["ok", "../../../escaped", "/abs/path/escaped"])
    assert json.loads((out / "summary.json").read_text())["failed"] == 1


def test_a_repeated_id_is_an_error_row_naming_both_shards(tmp_path):
    """Before: the last copy silently won and the summary counted a failure with no error row."""
    from dms_ray.generate.inputs import list_shard_input

    good = encode_sample(to_stereo_sample(render_scene(0, SceneConfig(height=16, width=24), 0), "a"))
    for name, ids in (("part-0.parquet", ["a", "b"]), ("part-1.parquet", ["a", "c"])):
        rows = [{k: {**good, "sample_id": sid}[k] for k in STEREO_SCHEMA.names} for sid in ids]
        pq.write_table(pa.Table.from_pylist(rows, schema=STEREO_SCHEMA), tmp_path / name)
    sources, ids, errors = list_shard_input(tmp_path)
    assert ids == ["a", "b", "c"] and sources["a"].endswith("part-0.parquet")
    assert len(errors) == 1 and errors[0]["sample_id"] == "a"
    assert "part-0.parquet" in errors[0]["message"] and "part-1.parquet" in errors[0]["message"]
    assert len(ids) + len(errors) == 4  # every row is an input, accounted for once
