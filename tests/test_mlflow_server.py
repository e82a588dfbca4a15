"""The jobs against a real MLflow tracking server with the basic-auth app, set up as
deploy/mlflow/README.md says: admin password and Flask secret from the environment, a jobs user
created through the admin API, the jobs (and every Ray worker) authenticated by
``MLFLOW_TRACKING_USERNAME`` / ``MLFLOW_TRACKING_PASSWORD``. A generate job and a two-trial
sweep log over HTTP; the runs are then checked over the server's REST API."""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from local_cluster import LocalCluster, free_port

from dms_ray.data.synthetic_set import write_synthetic_shards

pytestmark = [pytest.mark.ray, pytest.mark.slow]

ADMIN_PASSWORD = "admin-password-for-tests-only"
JOBS_USER, JOBS_PASSWORD = "dms-jobs", "jobs-password-for-tests"
MLFLOW = str(Path(sys.executable).with_name("mlflow"))


def _request(uri: str, path: str, body: dict | None = None, user: tuple[str, str] | None = None,
             method: str | None = None) -> tuple[int, dict]:
    req = urllib.request.Request(uri + path, data=None if body is None else json.dumps(body).encode(),
                                 method=method or ("POST" if body is not None else "GET"),
                                 headers={"Content-Type": "application/json"})
    if user is not None:
        token = base64.b64encode(f"{user[0]}:{user[1]}".encode()).decode()
        req.add_header("Authorization", f"Basic {token}")
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            text = resp.read().decode()
            return resp.status, json.loads(text) if text.strip().startswith("{") else {}
    except urllib.error.HTTPError as err:
        return err.code, {}
    except (urllib.error.URLError, ConnectionError):  # not listening (yet)
        return 0, {}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """``mlflow server --app-name basic-auth`` on loopback, its own SQLite stores."""
    tmp = tmp_path_factory.mktemp("mlflow_server")
    ini = tmp / "basic_auth.ini"
    ini.write_text(f"[mlflow]\ndefault_permission = READ\ndatabase_uri = sqlite:///{tmp / 'auth.db'}\n"
                   "admin_username = admin\n"
                   "authorization_function = mlflow.server.auth:authenticate_request_basic_auth\n")
    port = free_port()
    env = {**os.environ, "MLFLOW_AUTH_CONFIG_PATH": str(ini),
           "MLFLOW_AUTH_ADMIN_PASSWORD": ADMIN_PASSWORD,
           "MLFLOW_FLASK_SERVER_SECRET_KEY": "flask-secret-for-tests"}
    for key in ("MLFLOW_TRACKING_URI", "MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD"):
        env.pop(key, None)
    proc = subprocess.Popen([MLFLOW, "server", "--app-name", "basic-auth", "--host", "127.0.0.1",
                             "--port", str(port), "--workers", "1",
                             "--backend-store-uri", f"sqlite:///{tmp / 'mlflow.db'}",
                             "--artifacts-destination", str(tmp / "artifacts")],
                            env=env, cwd=tmp, stdout=open(tmp / "server.log", "w"),
                            stderr=subprocess.STDOUT, start_new_session=True)
    uri = f"http://127.0.0.1:{port}"
    try:
        t0 = time.monotonic()
        while _request(uri, "/health")[0] != 200:
            if proc.poll() is not None or time.monotonic() - t0 > 120:
                raise AssertionError("mlflow server did not start:\n" + (tmp / "server.log").read_text())
            time.sleep(0.5)
        status, _ = _request(uri, "/api/2.0/mlflow/users/create",
                             {"username": JOBS_USER, "password": JOBS_PASSWORD},
                             user=("admin", ADMIN_PASSWORD))
        assert status == 200, (tmp / "server.log").read_text()[-3000:]
        yield uri
    finally:  # the server and the workers it started
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)


@pytest.fixture(scope="module")
def cluster():
    """A Ray cluster whose every worker has the jobs user's credentials (as on a real one)."""
    c = LocalCluster([2])
    c.env.update({"MLFLOW_TRACKING_USERNAME": JOBS_USER, "MLFLOW_TRACKING_PASSWORD": JOBS_PASSWORD})
    c.env.pop("MLFLOW_TRACKING_URI", None)
    yield c.start()
    c.stop()


def _runs(uri: str, experiment: str) -> list[dict]:
    user = (JOBS_USER, JOBS_PASSWORD)
    status, exp = _request(uri, f"/api/2.0/mlflow/experiments/get-by-name?experiment_name={experiment}",
                           user=user)
    assert status == 200, experiment
    status, found = _request(uri, "/api/2.0/mlflow/runs/search",
                             {"experiment_ids": [exp["experiment"]["experiment_id"]],
                              "max_results": 100}, user=user)
    assert status == 200
    return found.get("runs", [])


def _tags(run: dict) -> dict[str, str]:
    return {t["key"]: t["value"] for t in run["data"].get("tags", [])}


def test_the_server_refuses_requests_without_credentials(server):
    assert _request(server, "/api/2.0/mlflow/experiments/search", {"max_results": 10})[0] == 401
    assert _request(server, "/api/2.0/mlflow/experiments/search", {"max_results": 10},
                    user=(JOBS_USER, "wrong"))[0] == 401


def test_generate_and_a_sweep_log_to_the_authenticated_server(server, cluster, tmp_path):
    shards = tmp_path / "shards"
    write_synthetic_shards(shards, 3, 48, 96, seed=2)
    gen = cluster.run_job(["jobs/generate.py", "--input", str(shards), "--output", str(tmp_path / "views"),
                           "--views", "ll", "--steps", "2", "--tracking-uri", server,
                           "batch_size=2", "pictures=0", "actors=1", "tracking.experiment=dms-server-gen"])
    log, _ = gen.communicate(timeout=600)
    assert gen.returncode == 0, log
    (run,) = _runs(server, "dms-server-gen")
    assert run["info"]["status"] == "FINISHED"
    metrics = {m["key"]: m["value"] for m in run["data"].get("metrics", [])}
    assert metrics.get("written") == 3, metrics

    sweep = cluster.run_job(["jobs/sweep.py", "--config", "conf/sweep/debug.yaml",
                             "--output", str(tmp_path / "sweep"), "--tracking-uri", server,
                             "--no-compare", "space.backbone=[stereonet]", "data.synthetic.num=6",
                             "depth.train.max_steps=4", "depth.train.eval_every=2",
                             "tracking.experiment=dms-server-sweep"])
    log, _ = sweep.communicate(timeout=900)
    assert sweep.returncode == 0, log
    runs = _runs(server, "dms-server-sweep")
    parents = [r for r in runs if _tags(r).get("sweep.role") == "parent"]
    assert len(parents) == 1 and parents[0]["info"]["status"] == "FINISHED"
    nested = [r for r in runs if _tags(r).get("mlflow.parentRunId") == parents[0]["info"]["run_id"]]
    assert len(nested) == 2 and {r["info"]["status"] for r in nested} == {"FINISHED"}
    for r in nested:  # metrics logged by the trials on the Ray workers, over HTTP
        assert "epe_all" in {m["key"] for m in r["data"].get("metrics", [])}
