"""A real multi-node Ray cluster on this machine for fault tests, and the processes to kill.

``ray start --head`` plus one ``ray start --address`` per extra node (each a raylet of its own:
killing its process is a node failure). Every process of the cluster carries this cluster's own
auth token in its environment, which is how :meth:`LocalCluster.stop` finds exactly what it
started (never ``ray stop``: that ends every Ray process on the machine).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parent.parent
RAY = str(Path(sys.executable).with_name("ray"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalCluster:
    def __init__(self, cpus_per_node: Sequence[float] = (2,)) -> None:
        self.cpus = list(cpus_per_node)
        self.temp = Path(tempfile.mkdtemp(prefix="dmsf", dir="/tmp"))  # short: socket paths
        self.port = free_port()
        self.token = secrets.token_hex(16)
        self.env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": self.token,
                    "RAY_ADDRESS": f"127.0.0.1:{self.port}", "OMP_NUM_THREADS": "1",
                    "RAY_DISABLE_USAGE_STATS": "1", "PYTHONPATH": str(REPO)}

    def start(self) -> LocalCluster:
        head = [RAY, "start", "--head", "--port", str(self.port), "--num-cpus", f"{self.cpus[0]:g}",
                "--temp-dir", str(self.temp), "--include-dashboard=false", "--disable-usage-stats"]
        subprocess.run(head, env=self.env, check=True, capture_output=True, timeout=120)
        for i, cpus in enumerate(self.cpus[1:], start=1):
            subprocess.run([RAY, "start", "--address", f"127.0.0.1:{self.port}", "--num-cpus",
                            f"{cpus:g}", "--resources", json.dumps({f"node{i}": 1}),
                            "--disable-usage-stats"], env=self.env, check=True, capture_output=True,
                           timeout=120)
        return self

    def processes(self, name: str = "") -> list[psutil.Process]:
        """This cluster's processes (by token) whose command line contains ``name``."""
        mine = []
        for p in psutil.process_iter(["cmdline"]):
            try:
                if p.environ().get("RAY_AUTH_TOKEN") == self.token and name in " ".join(
                        p.info["cmdline"] or []):
                    mine.append(p)
            except (psutil.Error, OSError):
                continue
        return mine

    def kill(self, name: str) -> int:
        """SIGKILL this cluster's processes matching ``name``; how many were killed."""
        procs = self.processes(name)
        for p in procs:
            try:
                p.send_signal(signal.SIGKILL)
            except psutil.Error:
                pass
        return len(procs)

    def kill_node(self, index: int) -> int:
        """A node failure: SIGKILL the raylet of extra node ``index`` (1, 2, …) and its workers."""
        return self.kill(f"sockets/raylet.{index} ")

    def stop(self) -> None:
        for _ in range(3):
            if not self.kill(""):
                break
            time.sleep(0.5)
        shutil.rmtree(self.temp, ignore_errors=True)

    def run_job(self, args: Sequence[str], **kw) -> subprocess.Popen:
        """A job script (``jobs/...``) as a driver process of this cluster."""
        return subprocess.Popen([sys.executable, *args], cwd=REPO, env=self.env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def wait_for(predicate, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    """Poll ``predicate`` every 0.2 s; fail with ``what`` (and the job's output) on timeout."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if predicate():
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"job ended (rc {proc.returncode}) before {what}:\n{proc.stdout.read()}")
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
