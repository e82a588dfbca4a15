"""Shared fixtures. Ray tests start their own small local cluster and stop only that one."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Two cores are shared by the test process and the Ray workers it starts: with 2 torch
    threads each, loops of small ops ran ~100x slower here than with 1 (oversubscription).
    Restored after each test, so a test that changes it cannot leak into the next."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def ray_cluster(tmp_path_factory):
    """A real local Ray cluster for the whole session (started once, stopped at the end)."""
    import ray

    if ray.is_initialized():
        yield ray
        return
    tmp = tmp_path_factory.mktemp("ray")
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        configure_logging=False,
        _temp_dir=str(tmp),
        runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}},
    )
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def s3_env():
    """moto's S3 server on loopback with one bucket (``s3_server.BUCKET``) for the module's
    tests, the standard AWS_* variables pointing at it (``tests/s3_server.py``)."""
    from s3_server import moto_s3

    with moto_s3() as env:
        yield env


@pytest.fixture
def mlflow_uri(tmp_path, monkeypatch):
    """A real SQLite-backed MLflow store in a temporary folder."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("DMS_RUNS_DIR", str(tmp_path))
    return uri


def pytest_collection_modifyitems(config, items):
    """``gpu`` tests need CUDA: skipped (with the reason) where there is none."""
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)
