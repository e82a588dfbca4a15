"""Ray Tune sweeps of stage 2: rows and search space, views checked before any trial, resources,
one MLflow run per trial, failures that do not stop the sweep, and the compare table."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dms_ray.config import load_config, replace
from dms_ray.data.shards import read_table
from dms_ray.data.synthetic_set import write_synthetic_shards
from dms_ray.data.views_io import MissingViewError, write_oracle_views
from dms_ray.sweep import (
    ATTEMPTS_FILE,
    BestCheckpoint,
    MlflowTrainCallback,
    SpaceConfig,
    SweepConfig,
    SweepError,
    Variant,
    asha_scheduler,
    base_depth_config,
    check_params,
    check_views,
    evaluations_per_trial,
    max_concurrent,
    needed_views,
    param_space,
    run_sweep,
    trial_footprint,
    trial_settings,
    variants,
)
from dms_ray.views import get_view, view_at

CONF = Path(__file__).resolve().parent.parent / "conf" / "sweep"


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    """8 synthetic scenes at 64x128: 6 train, 2 val, rendered ll/t13/c/t23/rr columns."""
    path = tmp_path_factory.mktemp("sweep") / "shards"
    write_synthetic_shards(path, 8, 64, 128, seed=5, val_fraction=0.25)
    return path


def debug_cfg(tmp_path: Path, *overrides: str) -> SweepConfig:
    return load_config(SweepConfig, CONF / "debug.yaml", [f"output={tmp_path / 'out'}", *overrides])


def with_uri(cfg: SweepConfig, uri: str) -> SweepConfig:
    return replace(cfg, **{"tracking.tracking_uri": uri})


# --------------------------------------------------------------------------------------------
# rows, search space, trial settings (no Ray)
# --------------------------------------------------------------------------------------------


def test_rows_labels_orders_and_x_rows():
    space = SpaceConfig(views=(("r",), ("r", "ll", "rr"), Variant(("r", "c"), "center", 7.0)),
                        x=(1.5, 2.0, 3.0))
    rows = variants(space)
    assert [r.label for r in rows] == ["r", "r+ll+rr", "center", "X=1.5", "X=2", "X=3", "X=all"]
    assert [r.order for r in rows][:3] == [0.0, 1.0, 7.0]
    # X rows: r plus the view at s = 1/X (t23 = 2/3, c = 1/2, t13 = 1/3), then all of them
    assert [r.use for r in rows[3:]] == [("r", "t23"), ("r", "c"), ("r", "t13"),
                                         ("r", "t23", "c", "t13")]
    assert [round(s.position, 6) for s in needed_views(rows)] == [-1.0, 2.0, 0.5, 0.666667,
                                                                  0.333333]
    assert variants(SpaceConfig(), ("r", "c"))[0].label == "r+c"  # no rows: the depth config's
    with pytest.raises(SweepError, match="repeated row label"):
        variants(SpaceConfig(views=(("r", "c"), ("r", "c"))))
    with pytest.raises(SweepError, match="'l'"):
        variants(SpaceConfig(views=(("l", "r"),)))
    with pytest.raises(SweepError, match=r"space.views\[0\].*unknown view"):
        variants(SpaceConfig(views=(("r", "zz"),)))


def test_every_shipped_sweep_config_loads_and_resolves():
    for path in sorted(CONF.glob("*.yaml")):
        cfg = load_config(SweepConfig, path)
        base = base_depth_config(cfg)
        assert variants(cfg.space, base.data.use), path
    cfg = load_config(SweepConfig, CONF / "ablation_synthetic.yaml")
    assert [r.label for r in variants(cfg.space)] == ["r", "r+ll+rr", "r+c", "r+ll+rr+c"]
    cfg = load_config(SweepConfig, CONF / "scale_x.yaml")
    assert [r.label for r in variants(cfg.space)] == ["r", "X=0.5", "X=1", "X=1.5", "X=2", "X=3",
                                                      "X=all"]


def test_param_space_grid_random_and_params_check(tmp_path):
    from ray import tune

    cfg = debug_cfg(tmp_path, "space.lr=[1.0e-3, 1.0e-4]", "space.params={loss.smoothness: [0.001, 0.01]}")
    rows = variants(cfg.space)
    grid = param_space(cfg, rows, ["stereonet", "pasmnet"])
    assert grid["views"] == {"grid_search": ["r", "r+ll+rr+c"]}
    assert grid["lr"] == {"grid_search": [1e-3, 1e-4]}
    assert grid["params"]["loss.smoothness"] == {"grid_search": [0.001, 0.01]}
    rnd = param_space(debug_cfg(tmp_path, "search=random", "space.lr_range=[1.0e-5, 1.0e-3]"), rows,
                      ["stereonet"])
    assert rnd["backbone"] == "stereonet"  # one value: a constant
    assert isinstance(rnd["views"], tune.search.sample.Categorical)
    assert isinstance(rnd["lr"], tune.search.sample.Float)
    base = base_depth_config(cfg)
    check_params(base, cfg.space)
    with pytest.raises(SweepError, match="space.params.loss.smoothnes"):
        check_params(base, SpaceConfig(params={"loss.smoothnes": (0.1,)}))
    with pytest.raises(SweepError, match="loss.alpha"):
        check_params(base, SpaceConfig(params={"loss.alpha": (2.0,)}))  # outside [0, 1]


def test_trial_settings_resolve_the_depth_config_and_params(tmp_path):
    from dms_ray.config import to_dict

    cfg = debug_cfg(tmp_path, "space.lr=[1.0e-3, 1.0e-4]")
    base = base_depth_config(cfg)
    rows = variants(SpaceConfig(views=(("r", "c"),), x=(3.0,)))
    ctx = {"depth": to_dict(base), "variants": {r.label: {"use": list(r.use), "order": r.order}
                                                for r in rows},
           "varying": ["lr"], "mode": "inprocess", "threads": 1, "view_source": "oracle",
           "generators": {"t13": "oracle", "c": "oracle"}, "git_revision": "abc",
           "name": "debug"}
    config = {"backbone": "pasmnet", "views": "X=3", "lr": 1e-4, "seed": 3,
              "params": {"loss.smoothness": 0.01}}
    s = trial_settings(config, ctx, tmp_path / "trial")
    assert (s.cfg.model.backbone, s.cfg.train.lr, s.cfg.train.seed) == ("pasmnet", 1e-4, 3)
    assert s.cfg.data.use == ("r", "t13") and s.cfg.loss.smoothness == 0.01
    assert s.cfg.output == str(tmp_path / "trial")
    assert not s.cfg.tracking.enabled  # the trial wrapper logs the one run
    assert s.cfg.train.checkpoint_every == s.cfg.train.eval_every == 3
    assert (s.cfg.train.num_threads, s.cfg.scaling.use_gpu) == (1, "no")
    assert s.label == "X=3 lr=0.0001" and s.order == 103.0
    assert {k: s.params[k] for k in ("backbone", "views", "positions", "X", "lr", "generator")
            } == {"backbone": "pasmnet", "views": "r,t13", "positions": "1,0.333333", "X": "3",
                  "lr": "0.0001", "generator": "oracle"}


def test_resources_and_concurrency():
    from dms_ray.depth.config import ScalingConfig
    from dms_ray.sweep import ResourcesConfig

    res = ResourcesConfig()
    req, cpus, gpus = trial_footprint("inprocess", res, ScalingConfig(), False)
    assert (req, cpus, gpus) == ({"cpu": 1.0}, 1.0, 0.0)
    assert max_concurrent({"CPU": 2.0}, cpus, gpus, res.reserve_cpus) == 1  # one core for Ray
    assert max_concurrent({"CPU": 16.0}, cpus, gpus, res.reserve_cpus) == 15
    # a TorchTrainer trial: a small driver share, its workers counted for the cluster
    req, cpus, gpus = trial_footprint("train", res, ScalingConfig(workers=2, cpus_per_worker=4), True)
    assert req == {"cpu": 0.01} and cpus == pytest.approx(8.01) and gpus == 2.0
    assert max_concurrent({"CPU": 64.0, "GPU": 8.0}, cpus, gpus, 2) == 4  # GPU-bound
    assert max_concurrent({"CPU": 20.0, "GPU": 8.0}, cpus, gpus, 2) == 2  # CPU-bound
    assert max_concurrent({"CPU": 2.0}, 1.0, 0.0, 1, requested=3) == 3
    with pytest.raises(SweepError, match="needs 8.01 CPUs"):
        max_concurrent({"CPU": 4.0}, cpus, gpus, 1)
    with pytest.raises(ValueError, match="0.01 works"):
        ResourcesConfig(cpus_per_trial=0)


def test_asha_scheduler_counts_evaluations(tmp_path):
    cfg = debug_cfg(tmp_path, "scheduler.asha=true", "scheduler.grace_period=1")
    base = base_depth_config(cfg)  # 6 steps, an evaluation every 3
    assert evaluations_per_trial(base) == 2
    assert evaluations_per_trial(replace(base, **{"train.max_steps": 7})) == 3  # 3, 6, 7
    assert evaluations_per_trial(replace(base, **{"train.eval_every": 0})) == 1  # the end only
    epochs = replace(base, **{"train.max_steps": 0, "train.epochs": 3})  # 9 rows, batch 2: 4/epoch
    assert evaluations_per_trial(epochs, num_train=9) == 4  # 12 steps, every 3
    assert asha_scheduler(cfg.scheduler, base) is not None
    with pytest.raises(SweepError, match="grace_period 5 > max_t 2"):
        asha_scheduler(debug_cfg(tmp_path, "scheduler.grace_period=5").scheduler, base)


# --------------------------------------------------------------------------------------------
# views
# --------------------------------------------------------------------------------------------


def test_check_views_oracle_and_generated(shards, tmp_path):
    need = [get_view(n) for n in ("ll", "c", "t13")]
    assert check_views(shards, "oracle", need) == []
    assert [s.name for s in check_views(shards, "oracle", [get_view("0.25")])] == ["p0.2500"]
    folder = write_oracle_views(shards, tmp_path / "gen" / "views", ("ll", "rr"))
    assert [s.name for s in check_views(shards, str(folder), need)] == ["c", "t13"]
    # a view present for only some training samples counts as missing
    part = write_oracle_views(shards, tmp_path / "part" / "views", ("ll", "c"), limit=3)
    assert [s.name for s in check_views(shards, str(part), need[:2])] == ["ll", "c"]
    # matched by position when named differently
    assert check_views(shards, str(folder), [view_at(-1.0, name="left_left")]) == []


def test_missing_view_is_reported_before_any_trial(shards, tmp_path, mlflow_uri):
    folder = write_oracle_views(shards, tmp_path / "gen" / "views", ("ll", "rr"))
    cfg = debug_cfg(tmp_path, f"data.path={shards}", f"data.views={folder}")
    with pytest.raises(MissingViewError) as err:
        run_sweep(with_uri(cfg, mlflow_uri))
    msg = str(err.value)
    assert str(folder) in msg and "c (s=0.5)" in msg and "--generate-missing" in msg
    assert not list((tmp_path / "out").glob("debug_*"))  # no trial, no Tune folder
    import mlflow

    assert mlflow.MlflowClient(mlflow_uri).get_experiment_by_name("dms-sweep-debug") is None
    # the job: a one-line error, exit code 2
    from jobs.sweep import main

    assert main(["--config", str(CONF / "debug.yaml"), "--tracking-uri", mlflow_uri,
                 "--output", str(tmp_path / "out"), f"data.path={shards}",
                 f"data.views={folder}"]) == 2


def test_sweep_tracking_is_the_shared_tracking_config(tmp_path):
    from dms_ray.config import ConfigError
    from dms_ray.tracking import TrackingConfig

    cfg = SweepConfig()
    assert isinstance(cfg.tracking, TrackingConfig) and cfg.tracking.experiment == "dms-sweep"
    assert debug_cfg(tmp_path).tracking.experiment == "dms-sweep-debug"
    with pytest.raises(ConfigError, match="tracking.enabled=false"):
        debug_cfg(tmp_path, "tracking.enabled=false")


def test_job_flags_and_exit_status(tmp_path, monkeypatch, capsys):
    """--tracking-uri / --output set config keys; any failed trial makes the exit status 1 and
    is named on stderr; only finished (or early-stopped) trials give 0."""
    import jobs.sweep as job
    from dms_ray.sweep import SweepResult, TrialOutcome

    seen = {}
    outcomes: list[TrialOutcome] = []

    def fake_run(cfg, generate_missing=False, compare=None):
        seen.update(cfg=cfg, generate_missing=generate_missing, compare=compare)
        return SweepResult("debug", "dms-sweep-debug", "sqlite:///x.db", "p", str(tmp_path),
                           list(outcomes), 1.0)

    monkeypatch.setattr(job, "run_sweep", fake_run)
    outcomes[:] = [TrialOutcome("t1", "stereonet", "r", "finished"),
                   TrialOutcome("t2", "stereonet", "r+c", "early_stopped")]
    argv = ["--tracking-uri", "sqlite:////abs/m.db", "--output", str(tmp_path / "o"),
            "--generate-missing", "--no-compare", "space.backbone=[stereonet]"]
    assert job.main(argv) == 0
    cfg = seen["cfg"]
    assert cfg.tracking.tracking_uri == "sqlite:////abs/m.db" and cfg.output == str(tmp_path / "o")
    assert cfg.space.backbone == ("stereonet",)
    assert seen["generate_missing"] is True and seen["compare"] is False
    assert job.main([]) == 0 and seen["compare"] is None  # the config's compare decides
    outcomes.append(TrialOutcome("t3", "no_such_pkg.mod:make", "r", "failed", error="ImportError"))
    capsys.readouterr()
    assert job.main([]) == 1
    out, err = capsys.readouterr()
    assert "failed trials:" in out and "t3 no_such_pkg.mod:make r: ImportError" in out
    assert "sweep: 1 trial(s) failed: t3 (no_such_pkg.mod:make r)" in err


# --------------------------------------------------------------------------------------------
# checkpoints and the TorchTrainer trial's MLflow callback
# --------------------------------------------------------------------------------------------


def test_best_checkpoint_keeps_the_lowest_and_survives_a_retry(tmp_path):
    def ckpt(tag: str):
        def write(dest: Path) -> None:
            dest.mkdir(parents=True)
            (dest / "state.pt").write_text(tag)
        return write

    best = BestCheckpoint(tmp_path / "best", "epe_all", "min")
    assert best.update({"epe_all": 3.0, "global_step": 2}, ckpt("a"))
    assert not best.update({"epe_all": 4.0, "global_step": 4}, ckpt("b"))
    assert best.update({"epe_all": 2.5, "global_step": 6}, ckpt("c"))
    assert not best.update({"loss": 0.1}, ckpt("d"))  # no metric: not a candidate
    assert (tmp_path / "best" / "state.pt").read_text() == "c"
    assert json.loads((tmp_path / "best" / "best.json").read_text())["step"] == 6
    again = BestCheckpoint(tmp_path / "best", "epe_all", "min")  # a retried trial
    assert again.value == 2.5 and not again.update({"epe_all": 2.6}, ckpt("e"))


def test_train_callback_logs_rank0_metrics_with_step(tmp_path, mlflow_uri):
    import mlflow
    from ray.train import Checkpoint

    from dms_ray import tracking

    with tracking.start_run("cb", "trial", tracking_uri=mlflow_uri) as run:
        run_id = run.info.run_id
    src = tmp_path / "ckpt"
    src.mkdir()
    (src / "meta.json").write_text("{}")
    cb = MlflowTrainCallback(mlflow_uri, run_id, str(tmp_path / "best"), "epe_all", "min")
    cb.after_report(None, [{"global_step": 5, "epe_all": 1.5, "n_all": 9, "loss": 0.2}, {}],
                    Checkpoint.from_directory(str(src)))
    cb.after_report(None, [{"global_step": 10, "epe_all": 1.25}, {}], None)
    client = mlflow.MlflowClient(mlflow_uri)
    hist = [(m.step, m.value) for m in client.get_metric_history(run_id, "epe_all")]
    assert sorted(hist) == [(5, 1.5), (10, 1.25)]
    assert "n_all" not in client.get_run(run_id).data.metrics  # counts are not metrics
    assert (tmp_path / "best" / "meta.json").is_file()  # step 5 had a checkpoint


# --------------------------------------------------------------------------------------------
# the debug sweep on a local Ray cluster
# --------------------------------------------------------------------------------------------


@pytest.mark.ray
def test_debug_sweep_runs_records_failures_and_compares(tmp_path, ray_cluster, mlflow_uri,
                                                        capsys):
    import mlflow

    cfg = debug_cfg(tmp_path, "space.backbone=[stereonet, 'no_such_module:build']",
                    "data.synthetic.num=8", "depth.train.max_steps=4", "depth.train.eval_every=2")
    result = run_sweep(with_uri(cfg, mlflow_uri))
    # 2 backbones x 2 rows; the plug-in that cannot be imported fails in 2 trials, not retried
    assert len(result.trials) == 4
    assert sorted((t.backbone, t.label) for t in result.finished) == [
        ("stereonet", "r"), ("stereonet", "r+ll+rr+c")]
    assert len(result.failures) == 2
    for t in result.failures:
        assert t.backbone == "no_such_module:build" and "no_such_module" in t.error
        assert t.retries == 0
        assert len((Path(result.output) / "trials" / t.trial_id / ATTEMPTS_FILE).read_text()
                   .splitlines()) == 1
    report = result.report()
    assert "failed trials:" in report and "no_such_module" in report
    assert f"mlflow ui --backend-store-uri {mlflow_uri}" in report
    assert f"python jobs/compare.py --experiment dms-sweep-debug --tracking-uri {mlflow_uri}" \
        in report

    client = mlflow.MlflowClient(mlflow_uri)
    exp = client.get_experiment_by_name("dms-sweep-debug")
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.params.get("sweep.role") == "parent"]
    assert len(parents) == 1 and parents[0].info.run_id == result.parent_run_id
    nested = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == result.parent_run_id]
    assert len(nested) == 4  # one run per trial, no duplicate from the depth job itself
    finished = [r for r in nested if r.info.status == "FINISHED"]
    assert len(finished) == 2
    assert {r.data.params["backbone"] for r in nested if r.info.status == "FAILED"} == {
        "no_such_module:build"}
    for r in finished:
        p = r.data.params
        assert p["views"] in ("r", "r,ll,rr,c") and p["view_source"] == "oracle"
        assert p["positions"] == {"r": "1", "r,ll,rr,c": "1,-1,2,0.5"}[p["views"]]
        assert p["X"] == {"r": "none", "r,ll,rr,c": "1,1,2"}[p["views"]]
        assert p["generator"] == {"r": "none", "r,ll,rr,c": "oracle"}[p["views"]]
        assert p["lr"] == "0.001" and p["git_revision"]
        assert Path(p["data"]).is_dir() and p["model.backbone"] == "stereonet"
        hist = client.get_metric_history(r.info.run_id, "epe_all")
        assert sorted(m.step for m in hist) == [2, 4]  # one point per evaluation
        for key in ("epe_occ", "epe_oof", "px3_all", "px3_occ", "px3_oof", "d1_all"):
            assert key in r.data.metrics
        arts = {a.path for a in client.list_artifacts(r.info.run_id, "checkpoint")}
        assert {"checkpoint/state.pt", "checkpoint/best.json"} <= arts
        assert client.list_artifacts(r.info.run_id, "pictures")

    # compare: one row per finished configuration, also logged to the parent run
    assert result.compare_markdown.count("| r |") == 1
    assert result.compare_markdown.count("| r+ll+rr+c |") == 1
    from jobs.compare import main as compare_main

    capsys.readouterr()
    assert compare_main(["--experiment", "dms-sweep-debug", "--tracking-uri", mlflow_uri,
                         "--output", str(tmp_path / "cmp")]) == 0
    csv_rows = (tmp_path / "cmp" / "ablation.csv").read_text().strip().splitlines()
    assert csv_rows[0].startswith("backbone,views,n,epe_all")
    assert sorted(row.split(",")[1] for row in csv_rows[1:]) == ["r", "r+ll+rr+c"]
    assert {a.path for a in client.list_artifacts(result.parent_run_id, "compare")} >= {
        "compare/ablation.md", "compare/ablation.csv", "compare/ablation.png"}


@pytest.mark.ray
def test_generate_missing_runs_the_pipeline_once_for_the_missing_view(shards, tmp_path,
                                                                       ray_cluster, mlflow_uri):
    import mlflow

    folder = write_oracle_views(shards, tmp_path / "gen" / "views", ("ll", "rr"))
    before = read_table(folder, columns=["view"]).num_rows
    cfg = debug_cfg(tmp_path, f"data.path={shards}", f"data.views={folder}",
                    "space.backbone=[stereonet]", "space.views=[[r, c], [r, ll, c]]",
                    "generate.steps=1", "depth.train.max_steps=2", "depth.train.eval_every=2")
    result = run_sweep(with_uri(cfg, mlflow_uri), generate_missing=True, compare=False)
    views = read_table(folder, columns=["view", "generator"])
    names = views.column("view").to_pylist()
    assert views.num_rows == before + 8  # c for the 8 samples, nothing else regenerated
    assert names.count("c") == 8 and names.count("ll") == 8
    gen = {g for v, g in zip(names, views.column("generator").to_pylist()) if v == "c"}
    assert len(gen) == 1 and next(iter(gen)).startswith("tiny-")
    assert len(result.finished) == 2
    client = mlflow.MlflowClient(mlflow_uri)
    for t in result.finished:
        p = client.get_run(t.run_id).data.params
        assert p["view_source"] == "generated" and p["views_dir"] == str(folder)
        tiny = next(iter(gen))
        expected = {"r,c": tiny, "r,ll,c": ",".join(sorted(["oracle", tiny]))}
        assert p["generator"] == expected[p["views"]]


@pytest.mark.ray
def test_asha_stops_weak_trials_early_and_closes_their_runs(tmp_path, ray_cluster, mlflow_uri):
    """ASHA ranks trials by the learning rate each evaluation reports (a deterministic metric),
    so which trials it cuts at the first rung (step 3 of 6) is known: with one trial at a time
    and reduction factor 2, every trial worse than the median of those before it."""
    import mlflow

    cfg = debug_cfg(tmp_path, "scheduler.asha=true", "scheduler.reduction_factor=2",
                    "scheduler.metric=lr", "space.backbone=[stereonet]", "space.views=[[r]]",
                    "space.lr=[1.0e-4, 1.0e-3, 1.0e-2]", "data.synthetic.num=8")
    result = run_sweep(with_uri(cfg, mlflow_uri))
    status = {t.label: t.status for t in result.trials}
    assert status == {"r lr=0.0001": "finished", "r lr=0.001": "early_stopped",
                      "r lr=0.01": "early_stopped"}
    client = mlflow.MlflowClient(mlflow_uri)
    for t in result.trials:
        run = client.get_run(t.run_id)
        steps = [m.step for m in client.get_metric_history(t.run_id, "epe_all")]
        assert run.data.tags["sweep.status"] == t.status
        if t.status == "finished":  # Tune stops a trial at max_t too: still FINISHED, logged
            assert run.info.status == "FINISHED" and steps == [3, 6]
            assert client.list_artifacts(t.run_id, "checkpoint")
        else:
            assert run.info.status == "KILLED" and steps == [3]
    assert result.compare_markdown.count("| r lr=") == 1  # compare reads finished runs only


@pytest.mark.ray
@pytest.mark.slow
def test_torchtrainer_trials_report_through_tune(tmp_path, ray_cluster, mlflow_uri):
    """Two DDP workers per trial: a TorchTrainer inside the Tune trial (TuneReportCallback),
    its MLflow metrics logged by the Train controller's callback."""
    import mlflow

    cfg = debug_cfg(tmp_path, "space.backbone=[stereonet]", "space.views=[[r, c]]",
                    "data.synthetic.num=8", "depth.scaling.workers=2", "resources.reserve_cpus=0.5",
                    "depth.train.max_steps=4", "depth.train.eval_every=2")
    result = run_sweep(with_uri(cfg, mlflow_uri), compare=False)
    assert [t.status for t in result.trials] == ["finished"]
    client = mlflow.MlflowClient(mlflow_uri)
    run = client.get_run(result.trials[0].run_id)
    assert run.data.params["sweep.trial_mode"] == "train"
    assert [m.step for m in client.get_metric_history(run.info.run_id, "epe_all")] == [2, 4]
    assert {a.path for a in client.list_artifacts(run.info.run_id, "checkpoint")} >= {
        "checkpoint/state.pt", "checkpoint/best.json"}


@pytest.mark.ray
@pytest.mark.faults
def test_missing_plugin_fails_once_without_retries_and_the_job_exits_1(tmp_path, ray_cluster,
                                                                        mlflow_uri, capsys):
    """A backbone plug-in that cannot be imported fails the same way on every attempt: its trial
    ends failed on the first attempt although ``max_failures`` allows 2 retries, the good trial
    finishes, the job lists the failure and exits 1."""
    import mlflow

    from jobs.sweep import main

    out = tmp_path / "out"
    config = tmp_path / "faults.yaml"  # the debug sweep, smaller: 2 steps, both trials at once
    config.write_text(f"_base_: {CONF / 'debug.yaml'}\n"
                      "depth: {train: {max_steps: 2, eval_every: 2, log_every: 2}}\n"
                      "resources: {cpus_per_trial: 0.5, reserve_cpus: 0.5}\n")
    code = main(["--config", str(config), "--tracking-uri", mlflow_uri,
                 "--output", str(out), "--no-compare", "max_failures=2",
                 "space.backbone=[stereonet, 'no_such_pkg.mod:make']", "space.views=[[r]]",
                 "data.synthetic.num=8"])
    stdout, stderr = capsys.readouterr()
    assert code == 1, stdout + stderr
    (run_dir,) = out.glob("debug_*")
    trials = {t["backbone"]: t for t in json.loads((run_dir / "summary.json").read_text())["trials"]}
    assert trials["stereonet"]["status"] == "finished"
    bad = trials["no_such_pkg.mod:make"]
    assert bad["status"] == "failed" and bad["retries"] == 0
    assert "no_such_pkg" in bad["error"] and "cannot import" in bad["error"]
    for t in trials.values():  # one line per attempt
        attempts = (run_dir / "trials" / t["trial_id"] / ATTEMPTS_FILE).read_text().splitlines()
        assert len(attempts) == 1, (t["backbone"], attempts)
    assert "failed trials:" in stdout and f"{bad['trial_id']} no_such_pkg.mod:make r" in stdout
    assert f"sweep: 1 trial(s) failed: {bad['trial_id']} (no_such_pkg.mod:make r)" in stderr
    run = mlflow.MlflowClient(mlflow_uri).get_run(bad["run_id"])
    assert run.info.status == "FAILED" and run.data.tags["sweep.status"] == "failed"
    assert "no_such_pkg" in run.data.tags["sweep.error"]
