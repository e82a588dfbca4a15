"""The generation job's decisions without a cluster: actor planning, work units, part names,
duplicate removal and the account from disk."""

from __future__ import annotations

import pyarrow.parquet as pq
import pytest

from dms_ray.config import load_config
from dms_ray.data.shards import read_table
from dms_ray.distributed.generate import ResourceError, actor_threads, plan_actors
from dms_ray.generate.outputs import part_name, remove_duplicate_views, views_on_disk, write_part
from dms_ray.generate.plan import GenerateConfig, work_units


def cfg(**kw) -> GenerateConfig:
    return load_config(GenerateConfig, None, [f"{k}={v}" for k, v in kw.items()])


def cpu_nodes(*cpus: float) -> list[dict[str, float]]:
    return [{"CPU": c, "GPU": 0.0} for c in cpus]


def test_auto_actors_on_cpus_leave_room_for_the_decode_tasks():
    # cpus_per_actor=auto: a node's CPUs less the decode share, one 1-thread actor per core
    assert plan_actors(cfg(), cpu_nodes(2), units=10) == (2, {"num_cpus": 0.75})
    assert plan_actors(cfg(), cpu_nodes(4, 4), units=10) == (8, {"num_cpus": 0.875})
    assert plan_actors(cfg(), cpu_nodes(3), units=10) == (3, {"num_cpus": 2.5 / 3})
    # ... fewer actors with more threads each for few work units: never an idle core
    assert plan_actors(cfg(), cpu_nodes(2), units=1) == (1, {"num_cpus": 1.5})
    assert plan_actors(cfg(), cpu_nodes(4, 4), units=4) == (4, {"num_cpus": 1.75})
    assert plan_actors(cfg(), cpu_nodes(1), units=4) == (1, {"num_cpus": 0.5})
    assert plan_actors(cfg(actors=2), cpu_nodes(4), units=10) == (2, {"num_cpus": 1.0})
    c1 = cfg(cpus_per_actor=1)
    assert plan_actors(c1, cpu_nodes(4, 4), units=10)[0] == 7  # 8 CPUs, 0.5 kept for decoding
    assert plan_actors(c1, cpu_nodes(4, 4), units=3)[0] == 3  # never more actors than units
    assert plan_actors(cfg(cpus_per_actor=0.5), cpu_nodes(1, 1), units=8)[0] == 3


def test_few_units_go_one_per_actor():
    """With at most two units per actor an actor takes one at a time, so the first actor ready
    cannot take two and leave another idle; with more, two (sampling overlaps the writes)."""
    from dms_ray.distributed.generate import calls_per_actor

    assert calls_per_actor(2, 2) == 1 and calls_per_actor(4, 2) == 1 and calls_per_actor(1, 1) == 1
    assert calls_per_actor(5, 2) == 2 and calls_per_actor(64, 2) == 2 and calls_per_actor(3, 1) == 2


def test_auto_cpu_actors_are_capped_by_node_memory():
    """No more actors per node than half its memory holds copies of the model."""
    node = [{"CPU": 16.0, "GPU": 0.0, "memory": 64e9}]
    assert plan_actors(cfg(), node, units=100)[0] == 16  # no model size given: one per core
    n, res = plan_actors(cfg(), node, units=100, actor_bytes=10e9)  # 32 GB / 10 GB: 3
    assert n == 3 and res["num_cpus"] == 15.5 / 3
    assert actor_threads(cfg(), res) == 6
    assert plan_actors(cfg(), node, units=100, actor_bytes=100e9)[0] == 1


def test_model_bytes_counts_the_weight_files(tmp_path):
    from dms_ray.distributed.generate import model_bytes

    (tmp_path / "unet").mkdir()
    (tmp_path / "unet" / "diffusion_pytorch_model.safetensors").write_bytes(b"x" * 1000)
    (tmp_path / "vae").mkdir()
    (tmp_path / "vae" / "diffusion_pytorch_model.bin").write_bytes(b"x" * 500)
    (tmp_path / "unet" / "config.json").write_text("{}")
    assert model_bytes(str(tmp_path)) == 3000.0
    assert 10e6 < model_bytes("tiny") < 100e6  # the bundled model: 11 MB UNet in fp16


def test_an_actor_samples_on_the_cpus_it_was_given():
    assert actor_threads(cfg(), {"num_cpus": 1.5}) == 2  # Ray's OMP_NUM_THREADS would say 1
    assert actor_threads(cfg(), {"num_cpus": 0.5}) == 1
    assert actor_threads(cfg(), {"num_cpus": 3.0, "num_gpus": 1}) == 3
    assert actor_threads(cfg(threads=1), {"num_cpus": 1.5}) == 1
    assert actor_threads(cfg(), {"num_cpus": 1.5}, pinned=1) == 1  # OMP_NUM_THREADS set on purpose
    assert actor_threads(cfg(threads=3), {"num_cpus": 1.5}, pinned=1) == 3


def test_auto_actors_on_gpus_take_one_gpu_each():
    nodes = [{"CPU": 8.0, "GPU": 2.0}, {"CPU": 8.0, "GPU": 0.0}]  # a mixed cluster
    n, res = plan_actors(cfg(), nodes, units=10)
    assert (n, res) == (2, {"num_cpus": 1.0, "num_gpus": 1})


def test_more_actors_than_gpus_is_refused():
    with pytest.raises(ResourceError, match="one GPU each; the cluster has 2"):
        plan_actors(cfg(actors=3), [{"CPU": 8.0, "GPU": 2.0}], units=10)


@pytest.mark.parametrize("actors,cpus,hint", [(2, 1.0, "actors=1"), (2, 0.75, "actors=1"),
                                              (1, 1.0, "cpus_per_actor <= 0.5")])
def test_actors_that_starve_the_decode_tasks_are_refused_with_what_fits(actors, cpus, hint):
    nodes = cpu_nodes(1, 1) if actors == 2 else cpu_nodes(1)
    with pytest.raises(ResourceError, match="would wait forever") as err:
        plan_actors(cfg(actors=actors, cpus_per_actor=cpus), nodes, units=8)
    assert f"What fits: {hint}" in str(err.value)


def test_two_half_cpu_actors_fit_two_one_cpu_nodes_packed_or_spread():
    assert plan_actors(cfg(actors=2, cpus_per_actor=0.5), cpu_nodes(1, 1), units=8)[0] == 2


def test_work_units_cover_every_sample_once():
    ids = [f"s{i}" for i in range(11)]
    units = work_units(ids, 4)
    assert [len(u) for u in units] == [4, 4, 3] and sum(units, []) == ids


def _row(sid: str, view: str, key: str = "k") -> dict:
    return {"sample_id": sid, "view": view, "position": -1.0, "image": b"png", "height": 1, "width": 1,
            "generator": "g", "steps": 1, "scheduler": "ddim", "seed": 0, "params_key": key}


def test_a_part_is_named_by_its_content(tmp_path):
    a = write_part(tmp_path, [_row("s1", "ll"), _row("s2", "ll")])
    b = write_part(tmp_path, [_row("s2", "ll"), _row("s1", "ll")])  # the same unit, run again
    assert a == b and len(list(tmp_path.glob("*.parquet"))) == 1
    assert part_name([("s1", "ll", "k")]) != part_name([("s1", "ll", "other")])
    assert not list(tmp_path.glob(".*"))


def test_duplicates_left_by_an_older_run_are_removed_once(tmp_path):
    # two random-named parts holding the same batch, as older versions wrote them
    for name in ("part-a.parquet", "part-b.parquet"):
        write_part(tmp_path, [_row("s1", "ll"), _row("s1", "rr")]).rename(tmp_path / name)
    write_part(tmp_path, [_row("s1", "ll"), _row("s2", "ll")])
    assert remove_duplicate_views(tmp_path) == 3
    pairs = views_on_disk(tmp_path)
    assert sorted(pairs) == [("s1", "ll"), ("s1", "rr"), ("s2", "ll")]
    assert all(len(keys) == 1 for keys in pairs.values())
    assert remove_duplicate_views(tmp_path) == 0
    assert read_table(tmp_path).num_rows == 3
    assert all(pq.read_table(f).num_rows for f in tmp_path.glob("*.parquet"))


def test_reduced_precision_or_tiled_vae_views_are_another_recipe(tmp_path):
    """A resumed run in bf16 (or with a tiled VAE) must not count fp32 views as done, nor mix
    them in; channels-last and compile only reorder float operations and keep the key."""
    from dms_ray.generate.plan import params_key, plan_work, view_keys

    base = cfg(input="x", output="y", views="[ll]")
    keys = view_keys(base, "g")
    # fp32 whole images: the recipe key of views written before the fast options existed
    assert keys["ll"] == params_key("g", base.specs["ll"], base.steps, base.scheduler, base.seed)
    same = [cfg(input="x", output="y", views="[ll]", **{"sampler.channels_last": "true"}),
            cfg(input="x", output="y", views="[ll]", **{"sampler.compile": "true"})]
    other = [cfg(input="x", output="y", views="[ll]", **{"sampler.precision": "bf16"}),
             cfg(input="x", output="y", views="[ll]", **{"sampler.precision": "fp16"}),
             cfg(input="x", output="y", views="[ll]", **{"sampler.vae_tile": "256"})]
    assert all(view_keys(c, "g") == keys for c in same)
    other_keys = [view_keys(c, "g")["ll"] for c in other]
    assert len(set(other_keys) | {keys["ll"]}) == 4
    have = {("s0", "ll"): keys["ll"]}
    with pytest.raises(Exception, match="made with other parameters"):
        plan_work(["s0"], view_keys(other[0], "g"), have, False, tmp_path)
    assert plan_work(["s0"], keys, have, False, tmp_path).skipped == ["s0"]
