"""The generation job end to end on a real local Ray cluster with a small random-weight model."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dms_ray.config import load_config
from dms_ray.data.shards import STEREO_SCHEMA, encode_sample, read_table
from dms_ray.data.synthetic import SceneConfig, render_scene
from dms_ray.data.synthetic_set import to_stereo_sample
from dms_ray.distributed.generate import run_generate
from dms_ray.generate.outputs import INDEX_NAME
from dms_ray.generate.plan import GenerateConfig

pytestmark = pytest.mark.ray


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    from dms_ray.generator.tiny import build_tiny

    folder = tmp_path_factory.mktemp("model") / "tiny-random"
    build_tiny(seed=0, block_out_channels=(32, 32), text_dim=32, text_layers=1).save(folder)
    return str(folder)


def _rows(n: int, h: int = 24, w: int = 40) -> list[dict]:
    cfg = SceneConfig(height=h, width=w, num_shapes=(1, 2))
    return [encode_sample(to_stereo_sample(render_scene(0, cfg, i), f"scene{i}")) for i in range(n)]


@pytest.fixture
def shards(tmp_path):
    """Three good samples, plus a corrupt PNG, a size-mismatched pair and an unreadable file."""
    folder = tmp_path / "shards"
    folder.mkdir()
    rows = [{k: r[k] for k in STEREO_SCHEMA.names} for r in _rows(4)]
    rows[1]["left"] = rows[1]["left"][:40]  # truncated PNG
    small = _rows(1, 16, 24)[0]
    rows[2]["right"] = small["right"]  # right image of another size
    pq.write_table(pa.Table.from_pylist(rows[:2], schema=STEREO_SCHEMA), folder / "part-00000.parquet")
    pq.write_table(pa.Table.from_pylist(rows[2:], schema=STEREO_SCHEMA), folder / "part-00001.parquet")
    (folder / "part-00002.parquet").write_bytes(b"PAR1 not really")
    return folder


def _cfg(inp, out, model, **kw) -> GenerateConfig:
    base = dict(input=str(inp), output=str(out), model=model, views=("ll", "c", "rr"), steps=2,
                batch_size=2, pictures=1, tracking={"enabled": False})
    base.update(kw)
    return load_config(GenerateConfig, None, [f"{k}={json.dumps(v)}" for k, v in base.items()])


def test_pipeline_records_bad_samples_and_resumes(ray_cluster, shards, tmp_path, small_model):
    out = tmp_path / "out"
    s = run_generate(_cfg(shards, out, small_model), progress=False)
    assert (s.inputs, s.written, s.failed, s.skipped, s.views) == (5, 2, 3, 0, 6)
    views = read_table(out / "views")
    assert sorted(zip(views["sample_id"].to_pylist(), views["view"].to_pylist())) == [
        (f"scene{i}", v) for i in (0, 3) for v in ("c", "ll", "rr")]
    assert set(views["position"].to_pylist()) == {-1.0, 0.5, 2.0}
    errors = read_table(out / "errors")
    by_id = dict(zip(errors["sample_id"].to_pylist(), errors["message"].to_pylist()))
    assert "scene1 left: bytes are not a decodable image" in by_id["scene1"]
    assert "differ in size" in by_id["scene2"]
    assert any("part-00002.parquet: unreadable Parquet" in m for m in by_id.values())
    assert list((out / "pictures").glob("*_views.png"))
    # re-run: nothing is generated twice (the bad samples are tried again); after_plan starts
    # the actors only once the plan is done
    again = run_generate(_cfg(shards, out, small_model, start_actors="after_plan"), progress=False)
    assert (again.written, again.skipped, again.failed) == (0, 2, 3)
    st = again.stages
    assert st["actors_ready_s"] - st["model_load_s"] > st["plan_s"], st
    assert read_table(out / "views").num_rows == 6
    # asking for one more view generates only that view
    more = run_generate(_cfg(shards, out, small_model, views=["ll", "c", "rr", "t13"]), progress=False)
    assert (more.written, more.views) == (2, 2)
    # other parameters in the same folder: refused without --overwrite
    with pytest.raises(ValueError, match="made with other parameters"):
        run_generate(_cfg(shards, out, small_model, steps=3), progress=False)


def test_the_actors_start_and_load_the_model_while_the_driver_plans(
        ray_cluster, tmp_path, small_model, monkeypatch):
    import time

    import dms_ray.distributed.generate as job

    folder = tmp_path / "good"
    folder.mkdir()
    pq.write_table(pa.Table.from_pylist([{k: r[k] for k in STEREO_SCHEMA.names} for r in _rows(4)],
                                        schema=STEREO_SCHEMA), folder / "part-00000.parquet")
    real_scan = job.scan_views
    alive: list[float] = []

    def slow_scan(*a, **kw):  # a slow resume scan: it ends once an actor has loaded the model
        if not alive:
            from ray._private import state

            t0 = time.monotonic()
            while time.monotonic() - t0 < 90 and not alive:
                if any("ViewWriter" in act["ActorClassName"] and act["State"] == "ALIVE"
                       for act in state.actors().values()):
                    alive.append(time.monotonic() - t0)
                time.sleep(0.2)
        return real_scan(*a, **kw)

    monkeypatch.setattr(job, "scan_views", slow_scan)
    s = run_generate(_cfg(folder, tmp_path / "out", small_model, pictures=2), progress=False)
    assert (s.written, s.failed, s.views) == (4, 0, 12)
    st = s.stages
    # an actor was ready (its constructor, the model load, done) while the driver planned
    assert alive, "no actor was ready within 90 s of planning"
    assert st["plan_s"] > alive[0], st
    assert st["plan_s"] < st["first_view_s"] < s.seconds
    assert len(list((tmp_path / "out" / "pictures").glob("*_views.png"))) == 2


def test_output_is_deterministic_and_independent_of_batching(ray_cluster, tmp_path, small_model):
    folder = tmp_path / "good"
    folder.mkdir()
    pq.write_table(pa.Table.from_pylist([{k: r[k] for k in STEREO_SCHEMA.names} for r in _rows(3)],
                                        schema=STEREO_SCHEMA), folder / "part-00000.parquet")

    def images(out, **kw):
        run_generate(_cfg(folder, out, small_model, pictures=0, **kw), progress=False)
        t = read_table(out / "views")
        return {(a, b): c for a, b, c in zip(*(t[k].to_pylist() for k in ("sample_id", "view", "image")))}

    a = images(tmp_path / "a", batch_size=1)
    b = images(tmp_path / "b", batch_size=1)
    assert a == b  # identical PNG bytes
    c = images(tmp_path / "c", batch_size=3, unet_batch=9)
    from dms_ray.data.codec import decode_png

    for key in a:
        diff = np.abs(decode_png(a[key]).astype(int) - decode_png(c[key]).astype(int))
        assert diff.max() <= 1, key


def test_job_strict_exit_code(ray_cluster, shards, tmp_path, small_model):
    from jobs.generate import main  # noqa: PLC0415

    args = ["--input", str(shards), "--output", str(tmp_path / "o"), "--model", small_model,
            "--views", "ll", "--steps", "1", "tracking.enabled=false", "pictures=0"]
    assert main(args) == 0
    assert main([*args, "--strict"]) == 1


def test_dataset_folder_input_records_a_zero_byte_file(ray_cluster, tmp_path, small_model):
    """A generic layout folder is read by Ray tasks; a zero-byte image is an error row."""
    from dms_ray.data.formats import write_image

    root = tmp_path / "generic"
    cfg = SceneConfig(height=24, width=40, num_shapes=(1, 2))
    for i in range(3):
        scene = render_scene(1, cfg, i)
        write_image(root / "left" / f"f{i}.png", scene.views["left"])
        write_image(root / "right" / f"f{i}.png", scene.views["right"])
    (root / "left" / "f1.png").write_bytes(b"")
    out = tmp_path / "out"
    s = run_generate(_cfg(root, out, small_model, views=["c"]), progress=False)
    assert (s.inputs, s.written, s.failed) == (3, 2, 1)
    errors = read_table(out / "errors").to_pylist()
    assert len(errors) == 1 and "f1.png" in errors[0]["message"] and "empty file" in errors[0]["message"]
    assert sorted(read_table(out / "views")["view"].to_pylist()) == ["c", "c"]


def test_bundled_generator_output_is_pinned(ray_cluster, tmp_path):
    """A refactor of the job must not move its pixels: the views of a small run of the bundled
    generator stay within ``reference_views.TOLERANCE`` of the stored references (a tolerance,
    not a hash: the last float bits differ between processors)."""
    from reference_views import (
        REFERENCE_RUN,
        assert_matches_references,
        load_references,
        save_references,
        updating,
    )

    from dms_ray.data.codec import decode_png

    run = REFERENCE_RUN
    cfg = load_config(GenerateConfig, None, [
        f"input={run['input']}", f"output={tmp_path / 'out'}", f"views={','.join(run['views'])}",
        f"steps={run['steps']}", f"scheduler={run['scheduler']}", f"seed={run['seed']}",
        f"limit={run['limit']}", "pictures=0", "batch_size=2", "tracking.enabled=no"])
    run_generate(cfg, progress=False)
    got = {f"{r['sample_id']}|{r['view']}": decode_png(r["image"])
           for r in read_table(tmp_path / "out" / "views").to_pylist()}
    if updating():
        save_references(got, "tests/test_generate.py::test_bundled_generator_output_is_pinned")
        pytest.skip("references regenerated")
    assert_matches_references(got, load_references())


@pytest.fixture
def tiny_views_disk(tmp_path):
    """``OUTPUT/views`` on a 160 KiB tmpfs: the disk fills after a few one-sample parts."""
    import subprocess

    views = tmp_path / "out" / "views"
    views.mkdir(parents=True)
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=160k", "tmpfs", str(views)],
                           capture_output=True, text=True)
    if mount.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {mount.stderr.strip()}")
    yield views
    subprocess.run(["umount", str(views)], check=False)


def test_disk_full_becomes_error_rows_and_the_summary_still_adds_up(ray_cluster, tmp_path, small_model,
                                                                    tiny_views_disk):
    folder = tmp_path / "shards"
    folder.mkdir()
    rows = [{k: r[k] for k in STEREO_SCHEMA.names} for r in _rows(10, 48, 96)]
    pq.write_table(pa.Table.from_pylist(rows, schema=STEREO_SCHEMA), folder / "part-0.parquet")
    out = tmp_path / "out"
    s = run_generate(_cfg(folder, out, small_model, pictures=0, batch_size=1), progress=False)
    assert s.failed > 0 and s.written > 0 and s.written + s.failed == s.inputs == 10
    assert not [p for p in tiny_views_disk.glob(".*") if p.name != INDEX_NAME], \
        "a failed write left its temporary file"
    on_disk = read_table(out / "views", columns=["sample_id", "view"])
    assert on_disk.num_rows == s.views == 3 * s.written
    errors = read_table(out / "errors").to_pylist()
    assert len(errors) == s.failed and {e["stage"] for e in errors} == {"write"}
    assert all("No space left" in e["message"] for e in errors)
    assert json.loads((out / "summary.json").read_text())["failed"] == s.failed


def test_a_picture_that_cannot_be_written_is_listed_and_the_views_stay(ray_cluster, shards, tmp_path,
                                                                      small_model):
    out = tmp_path / "out"
    out.mkdir()
    (out / "pictures").write_text("a file where the pictures folder should be")
    s = run_generate(_cfg(shards, out, small_model, pictures=5), progress=False)
    assert (s.written, s.failed) == (2, 3)  # the three bad inputs of the fixture, nothing else
    errors = read_table(out / "errors").to_pylist()
    pictures = [e for e in errors if e["stage"] == "pictures"]
    assert len(pictures) == 2 and all("pictures" in e["message"] for e in pictures)
    assert read_table(out / "views").num_rows == 6
