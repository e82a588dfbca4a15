"""Training state of both jobs: what a resume restores (weights, optimiser, EMA), checkpoints that
are staged inside the output and never unpickle code, data sets smaller than one batch, how the
MLflow run ends, and DDP's update equal to one worker's on the same global batch."""

from __future__ import annotations

import logging
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dms_ray import tracking
from dms_ray.config import load_config, replace
from dms_ray.data.shards import read_table
from dms_ray.data.synthetic_set import write_synthetic_shards
from dms_ray.train.staging import STAGING_PREFIX, commit_folder, staging_folder

CONF = Path(__file__).resolve().parent.parent / "conf"


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    """10 synthetic scenes at 64x128: 8 train, 2 val."""
    path = tmp_path_factory.mktemp("state") / "shards"
    write_synthetic_shards(path, 10, 64, 128, seed=3, val_fraction=0.2)
    return path


def n_train(shards: Path) -> int:
    return read_table(shards, columns=["split"]).column("split").to_pylist().count("train")


def gen_config(shards: Path, output: Path, *items: str):
    from dms_ray.generator.config import GeneratorJobConfig

    base = [f"data.shards=[{shards}]", f"output={output}", "backend=local",
            "train.batch_size=2", "train.effective_batch=2", "train.max_steps=2",
            "train.warmup_steps=1", "train.num_threads=1", "data.crop=[32, 64]",
            "checkpoint.every_steps=2", "val.every_steps=0", "tracking.enabled=false",
            "train.log_every=1"]
    return load_config(GeneratorJobConfig, CONF / "generator" / "tiny.yaml", [*base, *items])


def depth_config(shards: Path, output: Path, *items: str):
    from dms_ray.depth.config import DepthConfig

    base = [f"data.path={shards}", f"output={output}", "tracking.enabled=false",
            "train.num_threads=1", "augment.prob=0.0", "train.eval_every=0"]
    return load_config(DepthConfig, CONF / "depth" / "debug.yaml", [*base, *items])


def clone_tree(obj):
    """A deep copy of a state dict (tensors cloned)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().clone()
    if isinstance(obj, dict):
        return {k: clone_tree(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(clone_tree(v) for v in obj)
    return obj


def assert_same_tree(a, b, where: str = "") -> int:
    """Equal structure, equal plain values, ``torch.equal`` tensors; returns the tensor count."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype, where
        assert torch.equal(a, b), f"{where}: tensors differ"
        return 1
    if isinstance(a, dict):
        assert set(a) == set(b), f"{where}: keys {set(a) ^ set(b)}"
        return sum(assert_same_tree(a[k], b[k], f"{where}.{k}") for k in a)
    if isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        return sum(assert_same_tree(x, y, f"{where}[{i}]") for i, (x, y) in enumerate(zip(a, b)))
    assert a == b, f"{where}: {a!r} != {b!r}"
    return 0


# --------------------------------------------------------------------------------------------
# resume restores the state, not just the step counter
# --------------------------------------------------------------------------------------------


def test_generator_resume_restores_unet_optimizer_and_ema(shards, tmp_path, monkeypatch):
    from safetensors.torch import load_file

    import dms_ray.generator.loop as loop

    saved: dict[int, dict] = {}
    restored: dict = {}
    real_write, real_restore = loop.write_checkpoint, loop.restore_checkpoint

    def snapshot(unet, state) -> dict:
        return {"unet": clone_tree(unet.state_dict()),
                "optimizer": clone_tree(state.optimizer.state_dict()),
                "ema": clone_tree(state.ema.shadow), "ema_updates": state.ema.num_updates}

    def write(folder, model, infer_unet, state, cfg, trainer_state):
        saved[state.global_step] = snapshot(model.unet, state)  # the live state, as trained
        return real_write(folder, model, infer_unet, state, cfg, trainer_state)

    def restore(folder, unet, state):
        restored["fresh"] = clone_tree(unet.state_dict())
        out = real_restore(folder, unet, state)
        restored.update(snapshot(unet, state), step=state.global_step, folder=folder)
        return out

    monkeypatch.setattr(loop, "write_checkpoint", write)
    monkeypatch.setattr(loop, "restore_checkpoint", restore)
    out = tmp_path / "gen"
    assert loop.run_local(gen_config(shards, out))["global_step"] == 2
    assert loop.run_local(gen_config(shards, out, "train.max_steps=3"))["global_step"] == 3
    assert restored["step"] == 2 and restored["folder"].name == "checkpoint_00000002"
    at_save = saved[2]
    n = assert_same_tree(at_save["unet"], restored["unet"], "unet")
    n += assert_same_tree(at_save["optimizer"], restored["optimizer"], "optimizer")
    n += assert_same_tree(at_save["ema"], restored["ema"], "ema")
    assert restored["ema_updates"] == at_save["ema_updates"] == 2
    assert at_save["optimizer"]["state"] and n > 2 * len(at_save["ema"])  # all compared
    # the resume really loaded something: trained weights differ from the fresh init
    assert any(not torch.equal(restored["fresh"][k], v) for k, v in restored["unet"].items())
    # the checkpoint's inference UNet (unet/) holds the EMA weights
    inference = load_file(restored["folder"] / "unet" / "diffusion_pytorch_model.safetensors")
    assert all(torch.equal(inference[k], v) for k, v in at_save["ema"].items())


def test_depth_resume_restores_network_optimizer_and_schedule(shards, tmp_path, monkeypatch):
    import dms_ray.depth.loop as loop
    from dms_ray.torch_utils import unwrap

    saved: dict[int, dict] = {}
    restored: dict = {}
    real_write, real_read = loop.write_checkpoint, loop.read_checkpoint

    def snapshot(model, state) -> dict:
        return {"model": clone_tree(unwrap(model).state_dict()),
                "optimizer": clone_tree(state.optimizer.state_dict()),
                "scheduler": clone_tree(state.scheduler.state_dict())}

    def write(folder, model, state, cfg):
        saved[state.global_step] = snapshot(model, state)
        return real_write(folder, model, state, cfg)

    def read(folder, model, state):
        real_read(folder, model, state)
        restored.update(snapshot(model, state), step=state.global_step)

    monkeypatch.setattr(loop, "write_checkpoint", write)
    monkeypatch.setattr(loop, "read_checkpoint", read)
    out = tmp_path / "depth"
    cfg = depth_config(shards, out, "train.max_steps=2", "train.checkpoint_every=2")
    assert loop.train_depth_inprocess(cfg)["global_step"] == 2
    again = loop.train_depth_inprocess(replace(cfg, **{"train.max_steps": 3}))
    assert again["start_step"] == 2 and again["global_step"] == 3 and restored["step"] == 2
    n = assert_same_tree(saved[2]["model"], restored["model"], "model")  # BN buffers included
    n += assert_same_tree(saved[2]["optimizer"], restored["optimizer"], "optimizer")
    assert_same_tree(saved[2]["scheduler"], restored["scheduler"], "scheduler")
    assert n > len(saved[2]["model"]) and saved[2]["optimizer"]["state"]
    # (stage 2 keeps no EMA of its weights: nothing else to compare)


# --------------------------------------------------------------------------------------------
# checkpoints: never unpickle code; staged inside the output; swept at the next start
# --------------------------------------------------------------------------------------------


class _CreatesAFile:
    """Unpickling this calls ``open(path, "w")``: a file appears (code ran)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _crafted(path: Path, marker: Path, **plain) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({**plain, "optimizer": _CreatesAFile(marker)}, path)


def test_a_crafted_pickle_in_a_checkpoint_is_refused(shards, tmp_path):
    from dms_ray.depth.checkpoints import read_checkpoint
    from dms_ray.depth.loop import train_depth_inprocess
    from dms_ray.depth.step import StepState
    from dms_ray.generator.checkpoints import TRAIN_STATE, restore_checkpoint
    from dms_ray.generator.training import StepSettings, make_train_state
    from dms_ray.train.checkpoints import UnsafeCheckpointError  # one for both jobs

    marker = tmp_path / "pwned"
    net = torch.nn.Linear(2, 1)
    gen_folder = tmp_path / "gen" / "checkpoint_00000002"
    _crafted(gen_folder / TRAIN_STATE, marker, unet=net.state_dict(), global_step=2)
    (gen_folder / "trainer_state.json").write_text('{"global_step": 2}')
    with pytest.raises(UnsafeCheckpointError) as err:
        restore_checkpoint(gen_folder, net, make_train_state(net, StepSettings()))
    assert str(gen_folder / TRAIN_STATE) in str(err.value) and "refused" in str(err.value)
    assert not marker.exists()
    # stage 2: the function, then the job resuming from such a checkpoint
    depth_folder = tmp_path / "depth" / "checkpoints" / "checkpoint_00000002"
    _crafted(depth_folder / "state.pt", marker, model=net.state_dict())
    (depth_folder / "meta.json").write_text('{"global_step": 2}')
    with pytest.raises(UnsafeCheckpointError, match="refused"):
        read_checkpoint(depth_folder, net, StepState(torch.optim.SGD(net.parameters(), lr=1.0)))
    with pytest.raises(UnsafeCheckpointError) as err:
        train_depth_inprocess(depth_config(shards, tmp_path / "depth", "train.max_steps=3"))
    assert str(depth_folder / "state.pt") in str(err.value)
    assert not marker.exists()
    # the control: the file really runs code when unpickled without weights_only
    torch.load(depth_folder / "state.pt", weights_only=False)
    assert marker.exists()


def test_staging_folders_are_removed_on_failure_and_commit_is_a_rename(tmp_path):
    root = tmp_path / "ckpts"
    with pytest.raises(OSError, match="disk full"), staging_folder(root) as stage:
        (stage / "half.bin").write_bytes(b"x" * 10)
        assert stage.parent == root and stage.name.startswith(STAGING_PREFIX)
        raise OSError("disk full")
    assert list(root.iterdir()) == []
    with staging_folder(root) as stage:
        (stage / "a").write_text("1")
        final = commit_folder(stage, root / "checkpoint_00000001")
    assert final.is_dir() and (final / "a").read_text() == "1" and not stage.exists()
    elsewhere = tmp_path / "elsewhere"  # a folder from another place is moved beside it first
    elsewhere.mkdir()
    (elsewhere / "b").write_text("2")
    commit_folder(elsewhere, root / "checkpoint_00000001")  # replaces the older one
    assert [p.name for p in root.iterdir()] == ["checkpoint_00000001"]
    assert (root / "checkpoint_00000001" / "b").is_file() and not elsewhere.exists()


def test_leftover_staging_folders_are_swept_at_the_next_start(shards, tmp_path, caplog):
    from dms_ray.depth.loop import start_job
    from dms_ray.generator.loop import prepare

    gen_out, depth_out = tmp_path / "gen", tmp_path / "depth"
    planted = [gen_out / "local" / "tiny" / ".staging-0a1b", gen_out / "ray" / "tiny" / ".staging-2c3d",
               gen_out / "local" / "tiny" / ".checkpoint_00000004.tmp",  # what older versions left
               depth_out / "checkpoints" / ".staging-4e5f", depth_out / "ray" / "debug" / ".staging-6a"]
    for p in planted:
        p.mkdir(parents=True)
        (p / "train_state.pt").write_bytes(b"half")
    kept = depth_out / "checkpoints" / "checkpoint_00000002"
    kept.mkdir()
    with caplog.at_level(logging.WARNING, logger="dms_ray.train.staging"):
        prepare(gen_config(shards, gen_out))
        start_job(depth_config(shards, depth_out), 1)
    assert not [p for p in planted if p.exists()]
    assert kept.is_dir()
    assert sum("removing" in r.getMessage() and "killed run" in r.getMessage()
               for r in caplog.records) == len(planted)


def test_a_failed_checkpoint_write_leaves_nothing_and_the_run_ends_failed(
        shards, tmp_path, monkeypatch, mlflow_uri):
    import mlflow

    import dms_ray.depth.loop as loop

    monkeypatch.setattr("tempfile.tempdir", str(tmp_path / "systmp"))
    (tmp_path / "systmp").mkdir()

    def broken(folder, model, state, cfg):
        (folder / "state.pt").write_bytes(b"\0" * 1000)  # half written, then the disk is full
        raise OSError("No space left on device")

    monkeypatch.setattr(loop, "write_checkpoint", broken)
    out = tmp_path / "out"
    cfg = depth_config(shards, out, "train.max_steps=2", "train.checkpoint_every=1",
                       "tracking.enabled=true", f"tracking.tracking_uri={mlflow_uri}")
    with pytest.raises(OSError, match="No space"):
        loop.train_depth_inprocess(cfg)
    assert not list(out.rglob(f"{STAGING_PREFIX}*"))
    assert not list((out / "checkpoints").glob("checkpoint_*"))
    assert not [p for p in (tmp_path / "systmp").iterdir() if p.name.startswith("dms_")]
    mlflow.set_tracking_uri(mlflow_uri)
    runs = mlflow.search_runs(experiment_names=["dms-depth"], output_format="list")
    assert [r.info.status for r in runs] == ["FAILED"]  # mlflow.start_run's own __exit__


def test_sigterm_ends_the_active_run_killed(mlflow_uri):
    import mlflow

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(tracking.Interrupted) as err, tracking.stop_signals():
        with tracking.start_run("dms-signals", "sigterm", tracking_uri=mlflow_uri) as run:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises here
    assert err.value.exit_code == 143
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is gone again
    assert mlflow.MlflowClient(mlflow_uri).get_run(run.info.run_id).info.status == "KILLED"


# --------------------------------------------------------------------------------------------
# a data set smaller than one batch trains (batches filled with repeats)
# --------------------------------------------------------------------------------------------


def test_generator_trains_on_fewer_pairs_than_a_batch(shards, tmp_path, caplog):
    from dms_ray.generator.loop import LocalContext, run_local

    assert n_train(shards) == 8
    cfg = gen_config(shards, tmp_path / "out", "train.batch_size=16", "train.effective_batch=16",
                     "train.max_steps=1", "checkpoint.every_steps=1")
    batch = next(LocalContext(cfg).train_pairs(np.random.default_rng(0)))
    assert len(batch) == 16
    counts = {}
    for left, _ in batch:
        counts[left.tobytes()] = counts.get(left.tobytes(), 0) + 1
    assert sorted(counts.values()) == [2] * 8  # every pair twice
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="dms_ray.generator.loop"):
        assert run_local(cfg)["global_step"] == 1
    warned = [r.getMessage() for r in caplog.records if "fewer than a batch" in r.getMessage()]
    assert len(warned) == 1 and "8 pairs" in warned[0] and "batch of 16" in warned[0]


def test_generator_ray_worker_fills_batches_from_a_small_shard(shards, tmp_path, monkeypatch,
                                                                caplog):
    import ray.train

    from dms_ray.distributed.train_generator import RayContext

    table = read_table(shards, columns=["left", "right"]).slice(0, 3)

    class Shard:  # a worker's Ray Data shard of 3 pairs
        def iter_batches(self, batch_size, batch_format, drop_last, **kw):
            assert batch_format == "numpy" and not drop_last
            yield {c: np.array(table.column(c).to_pylist(), dtype=object) for c in ("left", "right")}

    monkeypatch.setattr(ray.train, "get_dataset_shard", lambda name: Shard())
    ctx = object.__new__(RayContext)  # the worker's context, without a Ray Train run
    ctx.cfg, ctx.rank, ctx._told_small = gen_config(shards, tmp_path), 1, False
    with caplog.at_level(logging.WARNING, logger="dms_ray.distributed.train_generator"):
        it = ctx.train_pairs(np.random.default_rng(0))
        batches = [next(it) for _ in range(3)]
    assert all(len(b) == 2 for b in batches)  # train.batch_size 2 from 3 pairs: full batches
    ctx.cfg = gen_config(shards, tmp_path, "train.batch_size=8", "train.effective_batch=8")
    with caplog.at_level(logging.WARNING, logger="dms_ray.distributed.train_generator"):
        it = ctx.train_pairs(np.random.default_rng(0))
        batches = [next(it) for _ in range(3)]
    assert all(len(b) == 8 for b in batches)
    warned = [r.getMessage() for r in caplog.records if "fewer than a batch" in r.getMessage()]
    assert len(warned) == 1 and "worker 1" in warned[0] and "3 training pairs" in warned[0]


def test_depth_trains_on_fewer_rows_than_a_batch(shards, tmp_path, caplog):
    from dms_ray.depth.loop import train_depth_inprocess
    from dms_ray.distributed.train_depth import ray_batches

    cfg = depth_config(shards, tmp_path / "out", "train.batch_size=16", "train.max_steps=0",
                       "train.epochs=2", "train.checkpoint_every=0")
    with caplog.at_level(logging.WARNING, logger="dms_ray.depth.data"):
        result = train_depth_inprocess(cfg)
    assert result["global_step"] == 2  # an epoch of 8 rows at batch 16: one (filled) step
    warned = [r.getMessage() for r in caplog.records if "fewer than a batch" in r.getMessage()]
    assert len(warned) == 1 and "8 training rows" in warned[0] and "batch of 16" in warned[0]

    class Shard:  # a Ray Data shard of 3 rows
        def iter_batches(self, batch_size, drop_last, **kw):
            import pyarrow as pa

            assert not drop_last
            yield pa.table({"sample_id": ["a", "b", "c"]})

    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="dms_ray.depth.data"):
        it = ray_batches(Shard(), 4, seed=0, shuffle_buffer=0, rank=1)
        batches = [next(it) for _ in range(3)]
    assert all(len(b) == 4 and {r["sample_id"] for r in b} == {"a", "b", "c"} for b in batches)
    assert sum("worker 1" in r.getMessage() for r in caplog.records) == 1  # said once


# --------------------------------------------------------------------------------------------
# DDP: two workers with disjoint halves make the update one worker makes on the whole batch
# --------------------------------------------------------------------------------------------


def _ddp_model() -> torch.nn.Module:
    """Tiny StereoNet with GroupNorm for BatchNorm (batch statistics would differ per worker)."""
    from dms_ray.depth.backbones import build_backbone, tiny_kwargs

    torch.manual_seed(0)
    net = build_backbone("stereonet", **{**tiny_kwargs("stereonet"), "max_disp": 16})
    for module in list(net.modules()):
        for name, child in module.named_children():
            if isinstance(child, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
                setattr(module, name, torch.nn.GroupNorm(1, child.num_features))
    return net


def _global_batch() -> dict:
    g = torch.Generator().manual_seed(1)
    left, right, ll = (torch.rand(4, 3, 32, 64, generator=g) for _ in range(3))
    return {"left": left, "right": right, "views": {1.0: right, -1.0: ll}}


def _part(batch: dict, idx: slice) -> dict:
    return {"left": batch["left"][idx], "right": batch["right"][idx],
            "views": {s: v[idx] for s, v in batch["views"].items()}}


def _one_step(model: torch.nn.Module, batch: dict) -> dict[str, torch.Tensor]:
    from dms_ray.depth.config import LossConfig
    from dms_ray.depth.step import StepState, train_step
    from dms_ray.torch_utils import unwrap

    state = StepState(torch.optim.SGD(model.parameters(), lr=0.5))
    # automask off: its mean runs over the kept pixels of the whole batch (not per sample)
    train_step(model, batch, state, LossConfig(automask=False, scales=2), None, 0.0)
    core = unwrap(model)
    out = {f"param:{k}": p.detach().clone() for k, p in core.named_parameters()}
    out.update({f"grad:{k}": p.grad.detach().clone() for k, p in core.named_parameters()
                if p.grad is not None})
    return out


def _ddp_worker(rank: int, world: int, init_file: str, out_dir: str) -> None:
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank,
                            world_size=world)
    try:
        net = DistributedDataParallel(_ddp_model(), find_unused_parameters=True)
        half = _global_batch()["left"].shape[0] // world
        result = _one_step(net, _part(_global_batch(), slice(rank * half, (rank + 1) * half)))
        torch.save(result, Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_two_ddp_workers_make_the_update_of_one_worker_on_the_global_batch(tmp_path):
    import torch.multiprocessing as mp

    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "rendezvous"), str(tmp_path)), nprocs=2)
    single = _one_step(_ddp_model(), _global_batch())
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    assert set(ranks[0]) == set(single) and any(k.startswith("grad:") for k in single)
    before = {k: v for k, v in _ddp_model().named_parameters()}
    assert any(not torch.allclose(before[k[6:]], v) for k, v in single.items()
               if k.startswith("param:"))  # the step moved the weights
    for key, want in single.items():
        for r in ranks:
            torch.testing.assert_close(r[key], want, atol=1e-6, rtol=1e-5, msg=key)
    for key in ranks[0]:  # and the two workers hold the same weights afterwards
        assert torch.equal(ranks[0][key], ranks[1][key]), key
    # (not true of one worker's half alone: the all-reduce made the difference)
    alone = _one_step(_ddp_model(), _part(_global_batch(), slice(0, 2)))
    assert any(not torch.allclose(alone[k], single[k], atol=1e-5) for k in single)
