"""The generation stages called directly (no Ray): the actor's threads, one sampling at a time
while another unit encodes and writes, and the timings the job's breakdown is made of."""

from __future__ import annotations

import threading
import time

import pytest
import torch

from dms_ray.config import load_config
from dms_ray.data.shards import SYNTHETIC_VIEW_COLUMNS, read_table, write_stereo_shards
from dms_ray.data.synthetic import SceneConfig, render_scene
from dms_ray.data.synthetic_set import to_stereo_sample
from dms_ray.generate.inputs import list_shard_input
from dms_ray.generate.outputs import TIMING_FIELDS, stage_seconds
from dms_ray.generate.plan import GenerateConfig, work_units
from dms_ray.generate.stages import ACTOR_FIELDS, STATUS_SCHEMA, PrepareUnits, ViewWriter, unit_rows


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    from dms_ray.generator.tiny import build_tiny

    folder = tmp_path_factory.mktemp("model") / "tiny-random"
    build_tiny(seed=0, block_out_channels=(32, 32), text_dim=32, text_layers=1).save(folder)
    return str(folder)


def test_stage_seconds_sums_the_shares_and_averages_per_actor():
    def row(worker, sample_s, ready_at):
        return {"worker": worker, "sample_s": sample_s, "decode_s": 0.25, "encode_s": 0.1,
                "load_s": 2.0, "ready_at": ready_at}

    rows = [row("a", 3.0, 105.0), row("a", 3.0, 105.0), row("b", 4.0, 103.0),
            {"sample_id": "lost", "worker": ""}]
    st = stage_seconds(rows, started=100.0, ended=120.0)
    assert st["sample_s"] == 10.0 and st["decode_s"] == 0.75 and st["encode_s"] == pytest.approx(0.3)
    assert st["actors"] == 2 and st["pipeline_s"] == 20.0 and st["model_load_s"] == 2.0
    assert st["actor_start_s"] == 4.0  # (5 + 3) / 2
    assert st["sampler_idle_s"] == pytest.approx(((15 - 6) + (17 - 4)) / 2)
    assert set(TIMING_FIELDS) <= set(st)


def test_writer_sets_its_threads_and_never_samples_two_units_at_once(small_model, tmp_path):
    samples = [to_stereo_sample(render_scene(0, SceneConfig(height=24, width=40), i), f"s{i}")
               for i in range(4)]
    write_stereo_shards(samples, tmp_path / "in", extra_views=SYNTHETIC_VIEW_COLUMNS)
    sources, ids, _ = list_shard_input(tmp_path / "in")
    cfg = load_config(GenerateConfig, None, [f"output={tmp_path / 'out'}", f"model={small_model}",
                                             "views=[ll,rr]", "steps=1", "pictures=0"])
    todo = {sid: ["ll", "rr"] for sid in ids}
    units = work_units(ids, 2)
    prepare = PrepareUnits()
    batches = [prepare({"unit": [r["unit"]], "work": [r["work"]]})
               for r in unit_rows(units, todo, sources)]
    assert all(b.column("decode_s").to_pylist()[0] > 0 for b in batches)

    writer = ViewWriter(cfg, frozenset(), "cpu", None, threads=3)
    assert torch.get_num_threads() == 3 and writer.load_s > 0
    torch.set_num_threads(1)  # two shared cores: sample on one (the fixture restores it)
    spans: list[tuple[float, float]] = []
    real = writer.generator.generate_batch

    def recorded(*a, **kw):
        t0 = time.perf_counter()
        time.sleep(0.05)  # widen the window in which a second sampling would overlap
        out = real(*a, **kw)
        spans.append((t0, time.perf_counter()))
        return out

    writer.generator.generate_batch = recorded
    results: list = [None, None]
    threads = [threading.Thread(target=lambda i=i: results.__setitem__(i, writer(batches[i])))
               for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    (a0, a1), (b0, b1) = sorted(spans)
    assert a1 <= b0, "two units sampled at the same time"
    rows = [r for table in results for r in table.to_pylist()]
    assert results[0].schema == STATUS_SCHEMA
    assert sorted(r["sample_id"] for r in rows) == ids and {r["status"] for r in rows} == {"written"}
    assert all(r["sample_s"] > 0 and r["decode_s"] > 0 for r in rows)
    assert all(r[f] is not None for r in rows for f in (*TIMING_FIELDS, *ACTOR_FIELDS))
    assert max(r["wait_s"] for r in rows) > 0  # the second unit waited for the first's sampling
    assert read_table(tmp_path / "out" / "views").num_rows == 8
