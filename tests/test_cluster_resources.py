"""The GPU rule (:func:`dms_ray.distributed.cluster.use_gpus`) and what each of its users asks
Ray for: generation actors (``plan_actors``), Ray Train workers (``worker_resources``, used by
the depth and generator trainers) and sweep trials. First on resource dicts, then on real
clusters with logical GPUs (no CUDA needed): a mixed cluster (a 2-GPU node with 1 CPU and a
CPU-only node) and a CPU-only one, where the chosen resources must actually get scheduled.

The real clusters run in a subprocess (``ray.cluster_utils.Cluster`` with token auth): the
session's ``ray_cluster`` fixture may already be connected in this process.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from dms_ray.distributed.cluster import ResourceError, use_gpus, worker_resources
from dms_ray.distributed.generate import plan_actors
from dms_ray.generate.plan import GenerateConfig

REPO = Path(__file__).resolve().parent.parent
MIXED = [{"CPU": 1.0, "GPU": 2.0}, {"CPU": 2.0, "GPU": 0.0}]
CPU_ONLY = [{"CPU": 2.0, "GPU": 0.0}]


# --------------------------------------------------------------------------------------------
# resource dicts
# --------------------------------------------------------------------------------------------


def test_use_gpus_auto_yes_no():
    assert use_gpus("auto", 2, {"CPU": 8, "GPU": 2}) is True
    assert use_gpus("auto", 1, {"CPU": 8, "GPU": 2}) is True
    assert use_gpus("auto", 3, {"CPU": 8, "GPU": 2}) is False  # not one per worker: CPU
    assert use_gpus("auto", 1, {"CPU": 8}) is False
    assert use_gpus("auto", 1, {"CPU": 8, "GPU": 0.5}) is False  # a fractional GPU is not one
    assert use_gpus("yes", 2, {"GPU": 2}) is True
    assert use_gpus("no", 1, {"GPU": 8}) is False
    with pytest.raises(ValueError, match=r"use_gpu=yes but the cluster has 0 GPU\(s\) for 1 worker"):
        use_gpus("yes", 1, {"CPU": 8})
    with pytest.raises(ValueError, match=r"has 2 GPU\(s\) for 3 worker"):
        use_gpus("yes", 3, {"GPU": 2})
    with pytest.raises(ValueError, match="use_gpu must be auto, yes or no, got 'maybe'"):
        use_gpus("maybe", 1, {})


def test_generation_actors_follow_the_rule():
    # 2 GPUs, 2 actors: one GPU each, on the GPU node (0.5 CPU each fits its 1 CPU)
    assert plan_actors(GenerateConfig(actors=2, cpus_per_actor=0.5), MIXED, 8) == (
        2, {"num_cpus": 0.5, "num_gpus": 1})
    assert plan_actors(GenerateConfig(cpus_per_actor=0.5), MIXED, 8)[0] == 2  # auto: one per GPU
    # no GPU: CPU-only actors, never num_gpus
    n, res = plan_actors(GenerateConfig(), CPU_ONLY, 8)
    assert n >= 1 and "num_gpus" not in res and res["num_cpus"] <= 1.0
    assert plan_actors(GenerateConfig(actors=2), [{"CPU": 4.0, "GPU": 0.0}], 8) == (2, {"num_cpus": 1.0})
    # what would wait forever is refused: 2 x (1 CPU + 1 GPU) on a 1-CPU GPU node; 3 actors, 2 GPUs
    with pytest.raises(ResourceError, match="would wait forever"):
        plan_actors(GenerateConfig(actors=2, cpus_per_actor=1.0), MIXED, 8)
    with pytest.raises(ResourceError, match="the cluster has 2 GPU"):
        plan_actors(GenerateConfig(actors=3, cpus_per_actor=0.25), MIXED, 8)


def test_train_workers_follow_the_rule_and_must_fit_the_nodes():
    assert worker_resources("auto", 2, 0.5, nodes=MIXED) == (True, {"CPU": 0.5, "GPU": 1.0})
    assert worker_resources("yes", 1, 0.5, nodes=MIXED) == (True, {"CPU": 0.5, "GPU": 1.0})
    assert worker_resources("auto", 3, 0.5, nodes=MIXED) == (False, {"CPU": 0.5})  # 3 > 2 GPUs
    assert worker_resources("no", 2, 1.0, nodes=MIXED) == (False, {"CPU": 1.0})
    assert worker_resources("auto", 1, 1.0, nodes=CPU_ONLY) == (False, {"CPU": 1.0})
    # the GPU node has 1 CPU: 2 GPU workers of 1 CPU each would never start
    with pytest.raises(ValueError, match=r"2 Ray Train worker\(s\) x 1 CPU \+ 1 GPU do not fit "
                                         r".* What fits: cpus_per_worker=0.5 or 1 worker"):
        worker_resources("auto", 2, 1.0, nodes=MIXED)
    with pytest.raises(ValueError, match=r"3 Ray Train worker\(s\) x 1 CPU do not fit"):
        worker_resources("auto", 3, 1.0, nodes=CPU_ONLY)
    with pytest.raises(ValueError, match="use_gpu=yes"):
        worker_resources("yes", 1, 1.0, nodes=CPU_ONLY)


def test_train_workers_leave_room_for_the_data_reads():
    """The issue's hang: 2 workers x 1 CPU on a 2-CPU node leave Ray Data's read tasks nothing."""
    with pytest.raises(ResourceError, match=r"2 Ray Train worker\(s\) x 1 CPU do not leave 1 CPU "
                                            r"free on any node .* What fits: cpus_per_worker=0.5 "
                                            r"or 1 worker\(s\)$"):
        worker_resources("auto", 2, 1.0, nodes=CPU_ONLY)
    # auto: as many CPUs as leave one whole CPU free, up to 1
    assert worker_resources("auto", 2, "auto", nodes=CPU_ONLY) == (False, {"CPU": 0.5})
    assert worker_resources("auto", 1, "auto", nodes=CPU_ONLY) == (False, {"CPU": 1.0})
    assert worker_resources("auto", 3, "auto", nodes=CPU_ONLY) == (False, {"CPU": 0.3})
    four = [{"CPU": 4.0, "GPU": 0.0}]
    assert worker_resources("auto", 2, "auto", 2.0, nodes=four) == (False, {"CPU": 1.0})
    assert worker_resources("auto", 4, "auto", 2.0, nodes=four) == (False, {"CPU": 0.5})
    # a GPU node with as many CPUs as GPUs: every worker would take {CPU: 1, GPU: 1}
    gpu_node = [{"CPU": 2.0, "GPU": 2.0}]
    assert worker_resources("auto", 2, "auto", nodes=gpu_node) == (True, {"CPU": 0.5, "GPU": 1.0})
    with pytest.raises(ResourceError, match="do not leave 1 CPU free"):
        worker_resources("auto", 2, 1.0, nodes=gpu_node)
    # two 1-CPU nodes: Ray Train packs 2 x 0.5 on one node and leaves the other free
    assert worker_resources("auto", 2, "auto", nodes=[{"CPU": 1.0, "GPU": 0.0}] * 2) == (
        False, {"CPU": 0.5})
    # more than 1 CPU asked: the hint names the most that fits
    with pytest.raises(ResourceError, match="What fits: cpus_per_worker=3$"):
        worker_resources("auto", 1, 4.0, nodes=[{"CPU": 4.0, "GPU": 1.0}])
    # a Tune trial's driver beside the workers counts too
    assert worker_resources("auto", 2, "auto", nodes=CPU_ONLY, beside_cpus=0.01) == (
        False, {"CPU": 0.45})
    # inside Ray Train, Ray Data is given whole CPUs only: a fraction is refused up front
    with pytest.raises(ValueError, match="data_cpus must be a whole number"):
        worker_resources("auto", 1, "auto", 0.5, nodes=CPU_ONLY)


def test_sweep_trials_follow_the_rule():
    from dms_ray.depth.config import ScalingConfig
    from dms_ray.sweep import ResourcesConfig, SweepError, max_concurrent, trial_footprint, trial_use_gpu

    totals = {"CPU": 3.0, "GPU": 2.0}
    two = ScalingConfig(workers=2, cpus_per_worker=0.5)
    assert trial_use_gpu(two, totals) is True
    request, cpus, gpus = trial_footprint("train", ResourcesConfig(), two, True)
    assert request == {"cpu": 0.01} and cpus == pytest.approx(1.01) and gpus == 2.0
    assert max_concurrent(totals, cpus, gpus, 1.0) == 1  # GPU-bound: one trial at a time
    assert trial_use_gpu(ScalingConfig(workers=2), {"CPU": 4.0}) is False
    assert trial_footprint("inprocess", ResourcesConfig(), ScalingConfig(), False) == (
        {"cpu": 1.0}, 1.0, 0.0)
    with pytest.raises(SweepError, match="scaling.use_gpu=yes .* per trial"):
        trial_use_gpu(ScalingConfig(workers=3, use_gpu="yes"), totals)


# --------------------------------------------------------------------------------------------
# real clusters with logical GPUs (a subprocess)
# --------------------------------------------------------------------------------------------

SCRIPT = r'''
import json, ray
from ray.cluster_utils import Cluster
from dms_ray.depth.config import ScalingConfig
from dms_ray.distributed.cluster import cluster_resources, node_resources, worker_resources
from dms_ray.distributed.generate import plan_actors
from dms_ray.generate.plan import GenerateConfig
from dms_ray.sweep import ResourcesConfig, max_concurrent, trial_footprint, trial_use_gpu

TIMEOUT = 60  # a request the cluster cannot serve would wait forever: fail instead

@ray.remote
class Probe:
    def where(self):
        ctx = ray.get_runtime_context()
        return ctx.get_node_id(), [str(g) for g in ray.get_gpu_ids()]

def schedule(n, res):
    """n actors with the chosen resources, alive at once: (node, GPU ids) of each."""
    actors = [Probe.options(**res).remote() for _ in range(n)]
    out = ray.get([a.where.remote() for a in actors], timeout=TIMEOUT)
    for a in actors:
        ray.kill(a)
    return out

def train_shape(res):  # Ray Train resources_per_worker -> actor options
    return {"num_cpus": res["CPU"], "num_gpus": res.get("GPU", 0)}

out = {}
cluster = Cluster(initialize_head=True, head_node_args={
    "num_cpus": 1, "num_gpus": 2, "include_dashboard": False})
cluster.add_node(num_cpus=2)
cluster.wait_for_nodes()
ray.init(address=cluster.address, log_to_driver=False)
try:
    out["mixed_totals"] = cluster_resources()
    nodes = node_resources()
    out["mixed_nodes"] = sorted(nodes, key=lambda n: -n["GPU"])
    gpu_node = [n["NodeID"] for n in ray.nodes() if n["Alive"] and n["Resources"].get("GPU")][0]
    out["gpu_node"] = gpu_node
    n, res = plan_actors(GenerateConfig(actors=2, cpus_per_actor=0.5), nodes, 8)
    out["gen"] = [n, res, schedule(n, res)]
    gpu, res = worker_resources("auto", 2, 0.5)
    out["train"] = [gpu, res, schedule(2, train_shape(res))]
    scaling = ScalingConfig(workers=2, cpus_per_worker=0.5)
    gpu = trial_use_gpu(scaling, ray.cluster_resources())
    request, cpus, gpus = trial_footprint("train", ResourcesConfig(), scaling, gpu)
    # the trial itself, and its TorchTrainer workers beside it
    trial = ray.get(ray.remote(lambda: "trial").options(num_cpus=request["cpu"]).remote(),
                    timeout=TIMEOUT)
    out["sweep"] = [gpu, request, gpus, max_concurrent(ray.cluster_resources(), cpus, gpus, 1.0),
                    trial, schedule(2, train_shape(worker_resources(scaling.use_gpu, 2, 0.5)[1]))]
    try:
        worker_resources("auto", 2, 1.0)
        out["train_1cpu"] = "accepted"
    except ValueError as exc:
        out["train_1cpu"] = str(exc)
finally:
    ray.shutdown()
    cluster.shutdown()

# a CPU-only cluster: the same users ask for no GPU, and get scheduled
cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2, "include_dashboard": False})
ray.init(address=cluster.address, log_to_driver=False)
try:
    nodes = node_resources()
    n, res = plan_actors(GenerateConfig(), nodes, 8)
    out["cpu_gen"] = [n, res, schedule(n, res)]
    gpu, res = worker_resources("auto", 2, "auto")
    out["cpu_train"] = [gpu, res, schedule(2, train_shape(res))]
    out["cpu_sweep"] = trial_use_gpu(ScalingConfig(workers=2), ray.cluster_resources())
finally:
    ray.shutdown()
    cluster.shutdown()
print("RESULT " + json.dumps(out))
'''


@pytest.fixture(scope="module")
def real() -> Iterator[dict]:
    # A short folder of our own, not pytest's tmp path: Ray's socket paths under it must stay
    # within AF_UNIX's 107 bytes, and pytest's basetemp plus a 5-digit pid exceeds them.
    tmp = tempfile.mkdtemp(prefix="dmsc", dir="/tmp")
    env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16),
           "OMP_NUM_THREADS": "1", "RAY_TMPDIR": tmp}
    try:
        proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=240)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-6000:]
        yield json.loads(lines[-1][len("RESULT "):])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@pytest.mark.ray
def test_mixed_cluster_generation_actors_get_one_gpu_each_and_run(real):
    assert real["mixed_totals"]["GPU"] == 2.0 and real["mixed_totals"]["CPU"] == 3.0
    assert [{k: nd[k] for k in ("CPU", "GPU")} for nd in real["mixed_nodes"]] == MIXED
    n, res, placed = real["gen"]
    assert (n, res) == (2, {"num_cpus": 0.5, "num_gpus": 1})
    assert {node for node, _ in placed} == {real["gpu_node"]}
    assert sorted(g for _, gpus in placed for g in gpus) == ["0", "1"]  # one GPU each


@pytest.mark.ray
def test_mixed_cluster_train_workers_and_sweep_trials_get_gpus_and_run(real):
    gpu, res, placed = real["train"]
    assert gpu is True and res == {"CPU": 0.5, "GPU": 1.0}
    assert sorted(g for _, gpus in placed for g in gpus) == ["0", "1"]
    gpu, request, gpus, concurrent, trial, placed = real["sweep"]
    assert gpu is True and request == {"cpu": 0.01} and gpus == 2.0 and concurrent == 1
    assert trial == "trial" and len(placed) == 2
    # 2 workers x 1 CPU on a 1-CPU GPU node: refused, not a job that waits forever
    assert "do not fit" in real["train_1cpu"]
    assert "What fits: cpus_per_worker=0.5 or 1 worker(s)" in real["train_1cpu"]


@pytest.mark.ray
def test_cpu_only_cluster_users_ask_for_no_gpu_and_run(real):
    n, res, placed = real["cpu_gen"]
    assert n >= 1 and "num_gpus" not in res and len(placed) == n
    assert all(gpus == [] for _, gpus in placed)
    gpu, res, placed = real["cpu_train"]
    assert gpu is False and res == {"CPU": 0.5} and len(placed) == 2
    assert real["cpu_sweep"] is False
