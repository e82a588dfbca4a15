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


def test_units_are_sized_by_pixels_and_handed_out_largest_first():
    # the demo's case: one Middlebury crop ~11x a synthetic sample among 16 small ones
    ids = [f"syn{i}" for i in range(8)] + ["middlebury"] + [f"syn{i}" for i in range(8, 16)]
    pixels = {sid: 64 * 128 for sid in ids}
    pixels["middlebury"] = 11 * 64 * 128
    units = work_units(ids, 4, pixels)
    assert units[0] == ["middlebury"]  # largest first, alone (over 4 x the median)
    assert sorted(sum(units, [])) == sorted(ids) and len(sum(units, [])) == len(ids)
    assert all(len(u) <= 4 for u in units)
    assert [len(u) for u in units[1:]] == [4, 4, 4, 4]  # the small ones keep full units
    assert work_units(ids, 4) == [ids[i:i + 4] for i in range(0, 17, 4)]  # no sizes: as before
    # mixed sizes: no unit exceeds 4 x the median's pixels unless it holds one sample
    sizes = {f"s{i}": (1 + i % 5) * 1000 for i in range(40)}
    mixed = work_units(list(sizes), 4, sizes)
    costs = [sum(sizes[s] for s in u) for u in mixed]
    assert all(c <= 4 * 3000 or len(u) == 1 for c, u in zip(costs, mixed))
    assert costs == sorted(costs, reverse=True)
