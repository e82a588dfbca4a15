"""What a generation job finds in its output folder: foreign or corrupt parts are quarantined
(and their samples generated again), duplicates keep the row of this run's recipe."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq

from dms_ray.generate.outputs import (
    QUARANTINE,
    quarantine_foreign_parts,
    remove_duplicate_views,
    views_on_disk,
    write_part,
)


def _row(sid: str, view: str, key: str = "k") -> dict:
    return {"sample_id": sid, "view": view, "position": -1.0, "image": b"png", "height": 1,
            "width": 1, "generator": "g", "steps": 1, "scheduler": "ddim", "seed": 0,
            "params_key": key}


def test_foreign_and_corrupt_parts_are_quarantined_with_an_error_row_each(tmp_path):
    views = tmp_path / "views"
    good = write_part(views, [_row("s1", "ll")])
    (views / "part-corrupt.parquet").write_bytes(b"PAR1 not really")
    pq.write_table(pa.table({"x": [1, 2]}), views / "part-foreign.parquet")  # another schema
    rows = quarantine_foreign_parts(views)
    assert sorted(r["message"].split(":")[0] for r in rows) == [
        "views/part-corrupt.parquet", "views/part-foreign.parquet"]
    assert all(r["stage"] == "quarantine" and "generated again" in r["message"] for r in rows)
    assert "lacks the columns" in next(r for r in rows if "foreign" in r["message"])["message"]
    assert sorted(p.name for p in (tmp_path / QUARANTINE).iterdir()) == [
        "part-corrupt.parquet", "part-foreign.parquet"]
    assert list(views.glob("*.parquet")) == [good]
    assert views_on_disk(views) == {("s1", "ll"): ["k"]}  # readable again: no ArrowInvalid
    # a second foreign file of the same name does not overwrite the first in quarantine
    (views / "part-corrupt.parquet").write_bytes(b"garbage again")
    assert len(quarantine_foreign_parts(views)) == 1
    assert len(list((tmp_path / QUARANTINE).iterdir())) == 3


def test_duplicate_cleanup_keeps_the_row_of_this_runs_recipe(tmp_path):
    # part names sort "old" first: the old cleanup kept the old recipe's row whatever it was
    write_part(tmp_path, [_row("s1", "ll", "old"), _row("s2", "ll", "old")]).rename(
        tmp_path / "part-0.parquet")
    write_part(tmp_path, [_row("s1", "ll", "new")]).rename(tmp_path / "part-1.parquet")
    assert remove_duplicate_views(tmp_path, keys={"ll": "new"}) == 1
    assert views_on_disk(tmp_path) == {("s1", "ll"): ["new"], ("s2", "ll"): ["old"]}
    # with no row of this recipe, the first is kept as before
    write_part(tmp_path, [_row("s2", "ll", "other")]).rename(tmp_path / "part-2.parquet")
    assert remove_duplicate_views(tmp_path, keys={"ll": "new"}) == 1
    assert views_on_disk(tmp_path)[("s2", "ll")] == ["old"]


def _cfg(tmp_path, *overrides):
    from dms_ray.config import load_config
    from dms_ray.generate.plan import GenerateConfig

    return load_config(GenerateConfig, None, [f"input={tmp_path / 'in'}",
                                              f"output={tmp_path / 'out'}", *overrides])


def test_overwrite_refuses_a_symlinked_views_folder_and_deletes_nothing(tmp_path):
    import pytest

    from dms_ray.distributed.generate import OutputFolderError, _prepare_output

    elsewhere = tmp_path / "precious"
    elsewhere.mkdir()
    (elsewhere / "part-x.parquet").write_bytes(b"someone's views")
    out = tmp_path / "out"
    out.mkdir()
    (out / "views").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(OutputFolderError, match=r"views is a symbolic link .*precious"):
        _prepare_output(_cfg(tmp_path, "overwrite=true"), out)
    assert (elsewhere / "part-x.parquet").read_bytes() == b"someone's views"
    (out / "png").mkdir()  # a real folder is cleared as before
    (out / "views").unlink()
    _prepare_output(_cfg(tmp_path, "overwrite=true"), out)
    assert not (out / "png").exists()


def test_the_planning_scan_quarantines_before_it_counts(tmp_path):
    from dms_ray.generate.outputs import scan_views

    out = tmp_path / "out"
    write_part(out / "views", [_row("s1", "ll", "old"), _row("s2", "ll", "new")])
    write_part(out / "views", [_row("s1", "ll", "new")])
    (out / "views" / "part-bad.parquet").write_bytes(b"not parquet")
    quarantined, removed, have = scan_views(out / "views", {"ll": "new"})
    assert [r["stage"] for r in quarantined] == ["quarantine"]
    assert (out / QUARANTINE / "part-bad.parquet").is_file()
    assert removed == 1 and have == {("s1", "ll"): "new", ("s2", "ll"): "new"}
    assert scan_views(out / "views", {"ll": "new"}) == ([], 0, have)  # one clean scan now


def test_the_key_index_lets_a_scan_read_only_the_parts_written_since(tmp_path, monkeypatch):
    from dms_ray.data import storage
    from dms_ray.generate import outputs
    from dms_ray.generate.outputs import INDEX_NAME, scan_views

    views = tmp_path / "views"
    for i in range(5):
        write_part(views, [_row(f"s{i}", "ll"), _row(f"s{i}", "rr")])
    first = scan_views(views, {"ll": "k", "rr": "k"})
    assert (views / INDEX_NAME).is_file() and len(storage.list_files(views)) == 5  # hidden
    read: list[list[str]] = []
    real = outputs._read_all_keys
    monkeypatch.setattr(outputs, "_read_all_keys",
                        lambda files: read.append([p.name for p in files]) or real(files))
    assert scan_views(views, {"ll": "k", "rr": "k"}) == first and read == [[]]
    new = write_part(views, [_row("s9", "ll")])
    quarantined, removed, have = scan_views(views, {"ll": "k"})
    assert read[-1] == [new.name] and not quarantined and not removed
    assert have == {**first[2], ("s9", "ll"): "k"}
    # a part replaced under its own name (here: other rows) no longer matches its stamp
    pq.write_table(pa.Table.from_pylist([_row("s7", "ll")], schema=pq.read_schema(new)), new)
    assert scan_views(views, {"ll": "k"})[2] == {**first[2], ("s7", "ll"): "k"}
    assert read[-1] == [new.name]
    # a corrupt index is no index: every part is read, the answer is the same
    (views / INDEX_NAME).write_bytes(b"not parquet")
    assert scan_views(views, {"ll": "k"})[2] == {**first[2], ("s7", "ll"): "k"}
    assert len(read[-1]) == 6


def test_the_key_index_follows_the_duplicate_cleanup(tmp_path):
    from dms_ray.generate.outputs import scan_views

    views = tmp_path / "views"
    write_part(views, [_row("s1", "ll", "old"), _row("s2", "ll", "new")])
    write_part(views, [_row("s1", "ll", "new")])
    assert scan_views(views, {"ll": "new"})[1] == 1  # the old s1 row is removed from its part
    # the rewritten part is read again next time, not taken from the index
    assert scan_views(views, {"ll": "new"}) == (
        [], 0, {("s1", "ll"): "new", ("s2", "ll"): "new"})
    assert views_on_disk(views) == {("s1", "ll"): ["new"], ("s2", "ll"): ["new"]}


def test_a_key_index_that_cannot_be_written_costs_nothing_but_the_next_full_read(tmp_path,
                                                                                 monkeypatch):
    from dms_ray.data import storage
    from dms_ray.generate import outputs
    from dms_ray.generate.outputs import INDEX_NAME, scan_views

    views = tmp_path / "views"
    write_part(views, [_row("s1", "ll")])
    real = storage.write_parquet

    def full_disk(table, loc):
        if str(loc).endswith(INDEX_NAME):
            raise OSError(28, "No space left on device")
        real(table, loc)

    monkeypatch.setattr(outputs.storage, "write_parquet", full_disk)
    assert scan_views(views, {"ll": "k"}) == ([], 0, {("s1", "ll"): "k"})
    assert not (views / INDEX_NAME).exists()
