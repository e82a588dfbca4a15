"""Object storage for stage 2 and the sweep (issue 27): stereo shards (``data.path``) and a
generation job's view folder (``data.views``) read from ``s3://``, a run's output (config,
result, pictures, checkpoints) written there as whole objects, resume and ``train.init_from``
read back from it, a sweep whose data and views are URIs passing them to its trials
untouched, Ray Train keeping its checkpoints in the bucket and a sweep whose ``--output`` is
the bucket (its run folder, Tune's experiment and the trials' folders there); against moto's S3 server on
loopback (``tests/s3_server.py``). The same runs on the
local copy are the reference: the URI changes where bytes come from, nothing else."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from s3_server import BUCKET, all_keys, upload

from dms_ray.config import load_config, replace, to_dict
from dms_ray.data import storage
from dms_ray.data.synthetic_set import write_synthetic_shards
from dms_ray.data.views_io import write_oracle_views
from dms_ray.depth.checkpoints import init_from, read_checkpoint
from dms_ray.depth.config import DepthConfig
from dms_ray.depth.data import load_tables
from dms_ray.depth.loop import build_model, prepare, train_depth_inprocess
from dms_ray.depth.step import StepState
from dms_ray.train.checkpoints import load_state_file
from dms_ray.train.staging import STAGING_PREFIX, staging_root

pytest.importorskip("moto.server")

ROOT = Path(__file__).resolve().parent.parent
USE = ["r", "ll", "rr", "c"]
S3 = f"s3://{BUCKET}"
CKPT_2 = "checkpoints/checkpoint_00000002"


@pytest.fixture(scope="module")
def data(s3_env, tmp_path_factory) -> dict[str, str]:
    """8 synthetic scenes (6 train, 2 val) and their ll/rr/c views as a generation job's output
    folder (``views/`` parts + ``manifest.json``), locally and the same bytes in the bucket."""
    root = tmp_path_factory.mktemp("s3_stage2")
    write_synthetic_shards(root / "shards", 8, 64, 128, seed=3, val_fraction=0.25, rows_per_file=3)
    write_oracle_views(root / "shards", root / "gen" / "views", ("ll", "rr", "c"))
    (root / "gen" / "manifest.json").write_text(json.dumps({"views": ["ll", "rr", "c"]}))
    return {"shards": str(root / "shards"), "gen": str(root / "gen"), "root": str(root),
            "s3_shards": upload(root / "shards", f"{S3}/shards"),
            "s3_gen": upload(root / "gen", f"{S3}/gen")}


def depth_cfg(shards: str, views: str, output: str, *overrides: str) -> DepthConfig:
    """The debug run (tiny stereonet), generated views r+ll+rr+c, 2 steps, no augmentation."""
    return load_config(DepthConfig, ROOT / "conf" / "depth" / "debug.yaml", [
        f"data.path={shards}", f"data.views={views}", f"output={output}",
        f"data.use=[{', '.join(USE)}]", "train.max_steps=2", "tracking.enabled=false",
        "train.num_threads=1", "augment.prob=0.0", *overrides])


@pytest.fixture(scope="module")
def runs(data) -> dict[str, tuple[DepthConfig, dict]]:
    """The same 2-step run from the local copy into a local folder and from the bucket into
    the bucket: ``{"local": (cfg, result), "s3": (cfg, result)}``."""
    local = depth_cfg(data["shards"], data["gen"], str(Path(data["root"]) / "out"))
    remote = depth_cfg(data["s3_shards"], data["s3_gen"], f"{S3}/runs/a")
    return {"local": (local, train_depth_inprocess(local)),
            "s3": (remote, train_depth_inprocess(remote))}


def state_dicts_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_stage2_reads_shards_and_views_from_s3_and_trains_as_on_the_local_copy(data, runs):
    local_cfg, local = runs["local"]
    s3_cfg, remote = runs["s3"]
    # the inputs: the same rows, the same view columns, in the same order
    t_local, v_local, cols = load_tables(local_cfg)
    t_s3, v_s3, cols_s3 = load_tables(s3_cfg)
    assert cols == cols_s3 and t_s3.num_rows == 6 and v_s3.num_rows == 2
    assert t_s3.equals(t_local) and v_s3.equals(v_local)
    # the training: bit for bit the same loss and validation
    assert remote["global_step"] == local["global_step"] == 2
    assert remote["loss"] == local["loss"] and remote["epe_all"] == local["epe_all"]
    # the outputs: objects under the URI, nothing staged left behind, nothing on local disk
    out = s3_cfg.output
    assert out == f"{S3}/runs/a" and remote["checkpoint"] == f"{out}/{CKPT_2}"
    keys = {k.removeprefix(f"{BUCKET}/runs/a/") for k in all_keys(out)}
    assert {"config.yaml", "result.json", f"{CKPT_2}/state.pt", f"{CKPT_2}/meta.json",
            "pictures/step_00000002_0.png"} <= keys
    assert not [k for k in keys if STAGING_PREFIX in k or k.endswith(".tmp")]
    assert json.loads(storage.read_bytes(f"{out}/result.json"))["checkpoint"] == remote["checkpoint"]
    assert not list(staging_root(f"{out}/checkpoints").glob(f"{STAGING_PREFIX}*"))
    assert not Path("s3:").exists()  # no URI was taken for a relative local path


def test_checkpoints_round_trip_through_s3_resume_and_init_from(runs):
    local_cfg, _ = runs["local"]
    s3_cfg, remote = runs["s3"]
    saved = load_state_file(f"{remote['checkpoint']}/state.pt")
    local_saved = load_state_file(Path(local_cfg.output).resolve() / CKPT_2 / "state.pt")
    assert state_dicts_equal(saved["model"], local_saved["model"])
    # train.init_from: a run's output URI -> its newest checkpoint, weights only
    net = build_model(s3_cfg)
    info = init_from(net, replace(s3_cfg, **{"train.init_from": s3_cfg.output}))
    assert info["init_from.file"] == f"{remote['checkpoint']}/state.pt"
    assert info["init_from.step"] == 2
    assert state_dicts_equal(net.state_dict(), saved["model"])
    # resume: the same command with one more step continues from the object store's checkpoint
    # exactly as the local run continues from its folder (weights and optimiser state)
    more = {"train.max_steps": 3, "train.keep_last": 1}
    again_local = train_depth_inprocess(replace(local_cfg, **more))
    again = train_depth_inprocess(replace(s3_cfg, **more))
    assert (again["start_step"], again["global_step"]) == (again_local["start_step"], 3) == (2, 3)
    assert again["loss"] == again_local["loss"]
    assert again["checkpoint"] == f"{s3_cfg.output}/checkpoints/checkpoint_00000003"
    resumed = load_state_file(f"{again['checkpoint']}/state.pt")
    assert state_dicts_equal(resumed["model"],
                             load_state_file(Path(again_local["checkpoint"]) / "state.pt")["model"])
    assert not [k for k in all_keys(s3_cfg.output) if "checkpoint_00000002" in k]  # keep_last 1
    # read_checkpoint from the URI gives back what was saved, the step and the optimiser too
    core = build_model(s3_cfg)
    state = StepState(torch.optim.Adam(core.parameters(), lr=1e-3))
    read_checkpoint(again["checkpoint"], core, state)
    assert state.global_step == 3 and state_dicts_equal(core.state_dict(), resumed["model"])
    assert {int(s["step"]) for s in state.optimizer.state_dict()["state"].values()} == {3}

def test_sweep_keeps_s3_data_and_views_uris_through_to_its_trials(data, tmp_path):
    from dms_ray.sweep import (
        SweepConfig,
        base_depth_config,
        check_views,
        generator_by_view,
        needed_views,
        prepare_data,
        trial_settings,
        variants,
    )
    from dms_ray.views import parse_views

    views_uri = f"{data['s3_gen']}/views"
    cfg = load_config(SweepConfig, ROOT / "conf" / "sweep" / "debug.yaml", [
        f"output={tmp_path / 'sweep'}", f"data.path={data['s3_shards']}",
        f"data.views={views_uri}/"])
    base = base_depth_config(cfg)
    stereo, views = prepare_data(cfg, base, tmp_path / "sweep")
    assert (stereo, views) == (data["s3_shards"], views_uri)  # not resolved as local paths
    rows = variants(cfg.space, base.data.use)
    needed = needed_views(rows)
    assert [s.name for s in needed] == ["ll", "rr", "c"]
    assert check_views(stereo, views, needed) == []
    assert check_views(stereo, views, parse_views(["0.25"])) != []  # really looked
    assert generator_by_view(views, needed) == {"ll": "oracle", "rr": "oracle", "c": "oracle"}
    # the trial's depth config as the driver builds it, then as the trial prepares it
    base = replace(base, **{"data.path": str(stereo), "data.views": views,
                            "tracking.enabled": False})
    ctx = {"depth": to_dict(base), "variants": {r.label: {"use": list(r.use), "order": r.order}
                                                for r in rows},
           "varying": [], "mode": "inprocess", "threads": 1, "view_source": "generated",
           "generators": generator_by_view(views, needed), "git_revision": "abc", "name": "debug"}
    trial = trial_settings({"backbone": "stereonet", "views": "r+ll+rr+c"}, ctx, tmp_path / "t")
    assert (trial.cfg.data.path, trial.cfg.data.views) == (stereo, views)
    assert (trial.params["data"], trial.params["views_dir"]) == (stereo, views)
    ready = prepare(trial.cfg, 6, 1)
    assert (ready.data.path, ready.data.views) == (stereo, views)
    train, _, cols = load_tables(ready)
    assert train.num_rows == 6 and {"ll", "rr", "c"} <= set(train.column_names)
    assert cols == {"right": 1.0, "ll": -1.0, "rr": 2.0, "c": 0.5}


def test_sweep_output_uri_refuses_what_cannot_work_before_anything_runs(data):
    """A sweep output in a missing bucket, or the synthetic set (rendered locally only) with
    an output URI: a SweepError naming the output, before Ray or MLflow start."""
    from dms_ray.sweep import SweepConfig, SweepError, run_sweep

    def sweep(*overrides: str) -> None:
        run_sweep(load_config(SweepConfig, ROOT / "conf" / "sweep" / "debug.yaml", overrides))

    with pytest.raises(SweepError, match="bucket s3://no-such-bucket not found"):
        sweep("output=s3://no-such-bucket/sweeps", f"data.path={data['s3_shards']}")
    with pytest.raises(SweepError, match=f"output {S3}/sweeps: the synthetic set"):
        sweep(f"output={S3}/sweeps")


@pytest.mark.ray
def test_ray_train_keeps_its_checkpoints_in_the_bucket_and_a_sweep_trains_from_it(
        data, s3_env, tmp_path):
    """``jobs/train_depth.py`` on a local Ray cluster (1 node, 2 CPUs) whose nodes have the
    S3 settings: Ray Train's storage is the output's bucket (``storage_filesystem``), and the
    same command with one more step resumes from the checkpoint Ray Train stored there. Then
    ``jobs/sweep.py`` on the same cluster: a Tune trial trains from the bucket's shards and
    views (one trial, r+ll+rr+c) and records the URIs it read; the sweep's ``--output`` is the
    bucket too (run folder, Tune's experiment state, the trial's stage-2 output), found again
    by listing it."""
    import mlflow
    from local_cluster import LocalCluster

    from dms_ray.sweep import SweepConfig
    from dms_ray.sweep.driver import unfinished_sweep

    out = f"{S3}/runs/ray"
    args = ["jobs/train_depth.py", "--config", "conf/depth/debug.yaml", "--data",
            data["s3_shards"], "--views", data["s3_gen"], "--use", ",".join(USE), "--output", out,
            "train.num_threads=1", "augment.prob=0.0", "tracking.enabled=false",
            "scaling.workers=1", "train.eval_every=0"]
    cluster = LocalCluster([2])
    cluster.env.update(s3_env)
    cluster.start()
    try:
        results = []
        for steps in (2, 3):
            job = cluster.run_job([*args, "--max-steps", str(steps)])
            log, _ = job.communicate(timeout=300)
            assert job.returncode == 0, log
            results.append(json.loads(storage.read_bytes(f"{out}/result.json")))
        mlflow_uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
        sweep = cluster.run_job([
            "jobs/sweep.py", "--config", "conf/sweep/debug.yaml", "--output", f"{S3}/sweeps",
            "--tracking-uri", mlflow_uri, "--no-compare", f"data.path={data['s3_shards']}",
            f"data.views={data['s3_gen']}", "space.backbone=[stereonet]",
            "space.views=[[r, ll, rr, c]]", "depth.train.max_steps=2",
            "depth.train.eval_every=2"])
        log, _ = sweep.communicate(timeout=300)
        assert sweep.returncode == 0, log
    finally:
        cluster.stop()
    (run_dir,) = storage.find_dirs(f"{S3}/sweeps", "debug_*")
    (trial,) = json.loads(storage.read_bytes(f"{run_dir}/summary.json"))["trials"]
    assert trial["status"] == "finished"
    sweep_keys = {k.removeprefix(f"{run_dir.removeprefix('s3://')}/") for k in all_keys(run_dir)}
    tid = trial["trial_id"]
    assert {"sweep.yaml", "parent_run_id", "summary.json", "tune/debug/tuner.pkl",
            f"trials/{tid}/config.yaml", f"trials/{tid}/result.json",
            f"trials/{tid}/best_checkpoint/best.json", f"trials/{tid}/mlflow_run_id"} <= sweep_keys
    assert any(k.startswith("tune/debug/experiment_state") for k in sweep_keys), sweep_keys
    assert not Path("s3:").exists() and not list(tmp_path.glob("**/debug_*"))
    # a re-run finds the sweep by listing the bucket: finished (summary.json) -> not resumed;
    # without its summary (a killed driver) -> this run folder, its Tune state restorable
    (tmp_path / "sweep.yaml").write_bytes(storage.read_bytes(f"{run_dir}/sweep.yaml"))
    cfg = load_config(SweepConfig, tmp_path / "sweep.yaml")
    assert unfinished_sweep(f"{S3}/sweeps", cfg) is None
    storage.delete(f"{run_dir}/summary.json")
    assert unfinished_sweep(f"{S3}/sweeps", cfg) == run_dir
    client = mlflow.MlflowClient(mlflow_uri)
    params = client.get_run(trial["run_id"]).data.params
    # MLflow logged the trial's outputs from the bucket (copied to a local folder first)
    assert {"checkpoint", "config.yaml", "pictures", "result.json"} <= {
        a.path for a in client.list_artifacts(trial["run_id"])}
    # the generation job's OUTPUT named, its views/ folder used (as stage 2 does)
    assert (params["data"], params["views_dir"]) == (data["s3_shards"], f"{data['s3_gen']}/views")
    assert params["views"] == "r,ll,rr,c"
    first, again = results
    assert (first["start_step"], first["global_step"]) == (0, 2)
    assert (again["start_step"], again["global_step"]) == (2, 3)
    assert again["checkpoint"] == f"{out}/ray/debug/checkpoint_00000003"
    keys = {k.removeprefix(f"{BUCKET}/runs/ray/") for k in all_keys(out)}
    assert {"ray/debug/checkpoint_00000002/state.pt", "ray/debug/checkpoint_00000003/state.pt",
            "ray/debug/checkpoint_00000003/meta.json"} <= keys
    assert not [k for k in keys if STAGING_PREFIX in k]
