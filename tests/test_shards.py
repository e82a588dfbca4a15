from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from dms_ray.data import views_io
from dms_ray.data.codec import DecodeError, decode_png, disp_from_bytes, disp_to_bytes, encode_png
from dms_ray.data.shards import (
    VIEW_SCHEMA,
    ShardError,
    ShardWriter,
    StereoSample,
    read_stereo_shards,
    read_table,
    write_stereo_shards,
)
from dms_ray.views import parse_views


def _sample(i: int, h: int = 6, w: int = 9, views: bool = False) -> StereoSample:
    rng = np.random.default_rng(i)
    img = lambda: rng.integers(0, 256, (h, w, 3), dtype=np.uint8)  # noqa: E731
    disp = rng.uniform(0, 3, (h, w)).astype(np.float32)
    disp[0, 0] = np.nan
    extra = {"ll": img(), "c": img()} if views else None
    return StereoSample(f"s{i:03d}", img(), img(), disp, None, "unit", "train", extra)


def test_png_and_disp_codecs_round_trip():
    img = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    assert np.array_equal(decode_png(encode_png(img)), img)
    d = np.array([[1.5, np.nan], [0.0, 255.25]], np.float32)
    back = disp_from_bytes(disp_to_bytes(d), 2, 2)
    assert np.array_equal(np.isnan(back), np.isnan(d)) and back[1, 1] == 255.25
    with pytest.raises(DecodeError, match="12 bytes, expected 16 for float32 2x2"):
        disp_from_bytes(b"\0" * 12, 2, 2)
    with pytest.raises(DecodeError, match="left: bytes are not a decodable image"):
        decode_png(b"not a png", "left")


def test_stereo_shards_round_trip_bounded_files(tmp_path):
    samples = [_sample(i, views=True) for i in range(5)]
    writer = write_stereo_shards(samples, tmp_path / "s", rows_per_file=2, extra_views=["ll", "c"])
    assert writer.num_rows == 5 and [p.name for p in writer.files] == [
        "part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    back = list(read_stereo_shards(tmp_path / "s"))
    assert [b.sample_id for b in back] == [s.sample_id for s in samples]
    for a, b in zip(samples, back):
        assert np.array_equal(a.left, b.left) and np.array_equal(a.views["c"], b.views["c"])
        assert np.array_equal(a.disp_left, b.disp_left, equal_nan=True) and b.disp_right is None
    assert not list((tmp_path / "s").glob(".*tmp"))  # no temporaries left behind


def test_writer_refuses_overwrite_and_rejects_duplicates(tmp_path):
    write_stereo_shards([_sample(0)], tmp_path / "s")
    with pytest.raises(ShardError, match="already holds 1 shard file.*--overwrite"):
        write_stereo_shards([_sample(1)], tmp_path / "s")
    write_stereo_shards([_sample(1)], tmp_path / "s", overwrite=True)
    assert [s.sample_id for s in read_stereo_shards(tmp_path / "s")] == ["s001"]
    with pytest.raises(ShardError, match="duplicate sample_id 's002'"):
        write_stereo_shards([_sample(2), _sample(2)], tmp_path / "d")
    with pytest.raises(ShardError, match=r"views \['c'\] are not in extra_views"):
        write_stereo_shards([_sample(3, views=True)], tmp_path / "e", extra_views=["ll"])


def test_sample_validation_names_the_problem():
    a = _sample(0)
    with pytest.raises(ValueError, match="differ in size"):
        StereoSample("x", a.left, a.right[:, :-1])
    with pytest.raises(ValueError, match="disp_left is"):
        StereoSample("x", a.left, a.right, a.disp_left[:-1])


def test_unreadable_shard_is_named(tmp_path):
    (tmp_path / "part-00000.parquet").write_bytes(b"garbage")
    with pytest.raises(ShardError, match="part-00000.parquet: unreadable Parquet"):
        read_table(tmp_path)
    with pytest.raises(ShardError, match="no such shard folder"):
        read_table(tmp_path / "nope")


def _view_rows(ids, views):
    img = encode_png(np.zeros((2, 2, 3), np.uint8))
    return [dict(sample_id=s, view=v, position=p, image=img, height=2, width=2, generator="g",
                 steps=2, scheduler="ddim", seed=0, params_key="k")
            for s in ids for v, p in views]


def test_wide_views_and_join(tmp_path):
    with ShardWriter(tmp_path / "v", VIEW_SCHEMA, rows_per_file=3) as w:
        for row in _view_rows(["a", "b"], [("ll", -1.0), ("mid", 0.5), ("rr", 2.0)]):
            w.write(row)
    # a view written as "mid" is matched to "c" by its position
    wide = views_io.wide_views(tmp_path / "v", parse_views("r,ll,c"))
    assert sorted(wide.column_names) == ["c", "ll", "sample_id"] and wide.num_rows == 2
    stereo = pa.table({"sample_id": ["b", "a"], "left": [b"x", b"y"]})
    joined = views_io.join_views(stereo, wide)
    assert joined.num_rows == 2 and "ll" in joined.column_names
    with pytest.raises(views_io.MissingViewError, match=r"missing: t13 \(s=0.333333\)"):
        views_io.wide_views(tmp_path / "v", parse_views("t13"))
    with pytest.raises(views_io.MissingViewError, match="1 sample\\(s\\) have no generated"):
        views_io.join_views(pa.table({"sample_id": ["a", "zz"]}), wide)
    assert views_io.available_positions(tmp_path / "v") == {"ll": -1.0, "mid": 0.5, "rr": 2.0}


def test_oracle_columns_check():
    table = pa.table({"sample_id": ["a"], "ll": [b""], "rr": [b""]})
    views_io.check_oracle_columns(table, parse_views("r,ll,rr"))
    with pytest.raises(views_io.MissingViewError, match="view\\(s\\) p0.7500"):
        views_io.check_oracle_columns(table, parse_views("r,ll,0.75"))


def test_the_temp_sweep_removes_only_dms_rays_own_temporary_files(tmp_path):
    from dms_ray.data.shards import remove_stale_temp_files, temp_path

    ours = temp_path(tmp_path / "views" / "part-1.parquet")
    ours.parent.mkdir()
    ours.write_bytes(b"half")
    theirs = [tmp_path / ".upload.tmp", tmp_path / "views" / ".notes.md.swp.tmp",
              tmp_path / ".x.0123abcg.tmp"]  # not 8 hex digits
    for p in theirs:
        p.write_bytes(b"another tool's")
    assert remove_stale_temp_files(tmp_path) == [ours]
    assert all(p.exists() for p in theirs) and not ours.exists()
