"""The deploy recipes stay in step with the code: manifests parse, entry points parse their flags."""

from __future__ import annotations

import shlex
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent


def test_rayjob_entrypoint_parses_with_the_generate_job(monkeypatch):
    import jobs.generate as job

    doc = yaml.safe_load((ROOT / "deploy/kuberay/rayjob-generate.yaml").read_text())
    assert doc["kind"] == "RayJob" and doc["spec"]["rayClusterSpec"]["rayVersion"].startswith("2.61")
    argv = shlex.split(doc["spec"]["entrypoint"])
    assert argv[:2] == ["python", "jobs/generate.py"]
    captured = {}

    def parse_only(cfg):  # the job's own parser and config, without running the job
        captured["cfg"] = cfg
        raise SystemExit(0)

    monkeypatch.setattr(job, "run_generate", parse_only)
    with pytest.raises(SystemExit):
        job.main(argv[2:])
    cfg = captured["cfg"]
    assert cfg.steps == 32 and cfg.views == ("ll", "rr", "c") and cfg.model.startswith("/mnt/data")
    assert cfg.tracking.tracking_uri.startswith("http://")
    assert cfg.strict  # a failed sample fails the RayJob (exit 1), it is not SUCCEEDED


def test_gpu_workers_request_gpus():
    doc = yaml.safe_load((ROOT / "deploy/kuberay/rayjob-generate.yaml").read_text())
    worker = doc["spec"]["rayClusterSpec"]["workerGroupSpecs"][0]["template"]["spec"]["containers"][0]
    assert worker["resources"]["limits"]["nvidia.com/gpu"] == "1"


def test_dockerfile_uses_the_pinned_ray_image():
    text = (ROOT / "deploy/Dockerfile").read_text()
    assert "FROM rayproject/ray:2.61.0-py311-gpu" in text
    pins = (ROOT / "pyproject.toml").read_text()
    assert 'ray[default,data,train,tune]==2.61.*' in pins


def test_mlflow_server_manifest():
    kinds = [d["kind"] for d in yaml.safe_load_all((ROOT / "deploy/mlflow/mlflow-server.yaml").read_text())]
    assert kinds == ["Namespace", "ConfigMap", "Deployment", "Service"]


# --------------------------------------------------------------------------------------------
# security: token auth, no dashboard / MLflow server open to the world
# --------------------------------------------------------------------------------------------

ANY_ADDRESS = ("0.0.0.0", "::", "[::]")


def _flag(argv: list[str], name: str) -> str | None:
    """The value of ``--name VALUE`` or ``--name=VALUE`` in argv (the last one wins)."""
    value = None
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(name + "="):
            value = arg.split("=", 1)[1]
    return value


def _env(container: dict) -> dict[str, dict]:
    return {e["name"]: e for e in container.get("env") or []}


def test_ray_cluster_file_passes_rays_own_validation_with_token_auth_and_a_private_dashboard():
    import copy

    from ray.autoscaler._private.util import prepare_config, validate_config

    text = (ROOT / "deploy/ray-cluster.yaml").read_text()
    config = yaml.safe_load(text)
    prepared = prepare_config(copy.deepcopy(config))  # what `ray up` does before launching
    validate_config(prepared)  # ray-schema.json + Ray's own checks
    assert prepared["auth_mode"] == "token"  # ray up: RAY_AUTH_MODE=token on every node
    head = [c for c in prepared["head_start_ray_commands"] if "ray start" in c]
    assert len(head) == 1
    host = _flag(shlex.split(head[0]), "--dashboard-host")
    assert host is not None and host not in ANY_ADDRESS, head[0]  # loopback or private only
    assert host == "127.0.0.1" or "hostname -I" in host or host.startswith(("10.", "192.168."))
    for cmd in prepared["head_start_ray_commands"] + prepared["worker_start_ray_commands"]:
        assert "RAY_AUTH_MODE=disabled" not in cmd and "RAY_AUTH_TOKEN=" not in cmd, cmd
    # the token is shipped by `ray up` from a secret file or env, never written in the file
    assert "~/.ray/auth_token" not in (config.get("file_mounts") or {})
    assert "RAY_AUTH_TOKEN_PATH" in text and "RAY_AUTH_TOKEN=" not in text.replace("$RAY_AUTH_TOKEN", "")
    # Ray's validation refuses what this test relies on being checked
    bad = copy.deepcopy(config)
    bad["auth_mode"] = "tokens"
    with pytest.raises(Exception, match="tokens"):
        validate_config(prepare_config(bad))


def test_rayjob_has_token_auth_and_no_public_dashboard():
    doc = yaml.safe_load((ROOT / "deploy/kuberay/rayjob-generate.yaml").read_text())
    spec = doc["spec"]["rayClusterSpec"]
    assert spec["authOptions"]["mode"] == "token"  # KubeRay: the token in a Secret, env on pods
    head = spec["headGroupSpec"]
    assert head.get("serviceType", "ClusterIP") == "ClusterIP" and not head.get("enableIngress")
    if head["rayStartParams"].get("dashboard-host") in ANY_ADDRESS:  # the pod's address only:
        assert head["serviceType"] == "ClusterIP"  # reachable in the cluster, with the token
    containers = [head["template"]["spec"]["containers"][0]] + [
        g["template"]["spec"]["containers"][0] for g in spec["workerGroupSpecs"]]
    for c in containers:
        env = _env(c)
        for name in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN"):  # if set by hand: token mode, a Secret
            if name in env:
                assert env[name].get("value", "token") == "token" and "secretKeyRef" in str(env[name])
        for name in ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD"):
            assert "value" not in env[name] and env[name]["valueFrom"]["secretKeyRef"]["name"]


def test_mlflow_server_binds_everywhere_only_with_basic_auth_and_a_secret_password():
    docs = {d["kind"]: d for d in yaml.safe_load_all((ROOT / "deploy/mlflow/mlflow-server.yaml").read_text())}
    container = docs["Deployment"]["spec"]["template"]["spec"]["containers"][0]
    argv = container["command"] + container.get("args", [])
    assert argv[:2] == ["mlflow", "server"]
    host = _flag(argv, "--host") or _flag(argv, "-h") or "127.0.0.1"
    if host != "127.0.0.1":
        assert _flag(argv, "--app-name") == "basic-auth", argv
        env = _env(container)
        for name in ("MLFLOW_AUTH_ADMIN_PASSWORD", "MLFLOW_FLASK_SERVER_SECRET_KEY"):
            assert "value" not in env[name] and env[name]["valueFrom"]["secretKeyRef"]["name"], name
        image = container["image"]  # the basic-auth app needs mlflow[auth] in that image
        assert image.startswith("dms-ray:") and 'mlflow[auth]' in (ROOT / "deploy/Dockerfile").read_text()
        ini = docs["ConfigMap"]["data"]["basic_auth.ini"]
        assert "admin_password" not in ini  # the password lives only in the Secret
        assert env["MLFLOW_AUTH_CONFIG_PATH"]["value"].endswith("basic_auth.ini")
        assert "/mnt/mlflow/" in ini  # users survive a restart (on the PVC)
    allowed = _flag(argv, "--allowed-hosts") or ""
    assert "mlflow.dms.svc.cluster.local:5000" in allowed  # the URI the jobs use
    assert "*" not in allowed.split(",")
    assert docs["Service"]["spec"].get("type", "ClusterIP") == "ClusterIP"


def test_mlflow_readme_commands_never_bind_everywhere_without_auth():
    text = (ROOT / "deploy/mlflow/README.md").read_text().replace("\\\n", " ")
    commands = [ln for ln in text.splitlines() if ln.strip().startswith("mlflow server")]
    assert len(commands) >= 2
    for cmd in commands:
        argv = shlex.split(cmd.split("#")[0])
        host = _flag(argv, "--host") or "127.0.0.1"
        assert host not in ANY_ADDRESS, cmd
        if host != "127.0.0.1":
            assert _flag(argv, "--app-name") == "basic-auth", cmd
    assert "MLFLOW_AUTH_ADMIN_PASSWORD" in text and "ssh -N -L 5000:127.0.0.1:5000" in text
    assert "TLS" in text
