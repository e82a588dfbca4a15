"""What each decode task of the generation pipeline receives: its own unit's samples, not the
whole dataset's sources (at 10^6 samples that closure pickled to 137 MB, for every task)."""

from __future__ import annotations

import pickle

import ray.cloudpickle as cloudpickle

from dms_ray.generate.plan import work_units
from dms_ray.generate.stages import PrepareUnits, unit_rows


def test_a_decode_task_carries_only_its_own_unit_over_1e5_samples():
    n, batch = 100_000, 4
    ids = [f"kitti_raw/2011_09_26_drive_{i // 1000:04d}_sync/{i:010d}" for i in range(n)]
    sources = {sid: f"/data/shards/kitti_raw/part-{i // 5000:05d}.parquet"
               for i, sid in enumerate(ids)}
    todo = {sid: ["ll", "rr", "c"] for sid in ids}
    units = work_units(ids, batch)
    rows = unit_rows(units, todo, sources)
    assert len(rows) == len(units) == n // batch
    fn_bytes = len(cloudpickle.dumps(PrepareUnits()))  # what every task deserialises
    biggest_row = max(len(pickle.dumps(r)) for r in rows)  # what one task receives besides
    whole = len(pickle.dumps((units, todo, sources)))  # what the old closure carried
    assert fn_bytes < 4_000, fn_bytes
    assert biggest_row < 1_500, biggest_row  # 4 samples' ids, views and shard paths
    assert whole > 500 * (fn_bytes + biggest_row)  # the old per-task payload, for scale
    # every sample is in exactly one row, with its own views and source
    seen = [w for r in rows for w in pickle.loads(r["work"])]
    assert [sid for sid, _, _ in seen] == ids
    assert all(views == todo[sid] and src == sources[sid] for sid, views, src in seen)
