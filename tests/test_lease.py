"""The output-folder lease: one live job per folder, a dead holder taken over exactly once."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import subprocess
import sys
import time

import pytest

from dms_ray.generate.lease import (
    LEASE_FILE,
    LeaseHeldError,
    LeaseLostError,
    acquire,
    read_holder,
)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _write_holder(folder, **fields):
    now = time.time()
    data = {"job_id": "oldjob", "host": os.uname().nodename, "pid": os.getpid(),
            "command": "jobs/generate.py", "started": now - 100, "heartbeat": now,
            "pid_started": None, **fields}
    (folder / LEASE_FILE).write_text(json.dumps(data))


def test_a_second_job_is_refused_with_the_holder_named(tmp_path):
    with acquire(tmp_path, heartbeat=False) as lease:
        with pytest.raises(LeaseHeldError, match=rf"job {lease.job_id} \(pid {os.getpid()} on "):
            acquire(tmp_path, heartbeat=False)
    assert not (tmp_path / LEASE_FILE).exists()  # released
    acquire(tmp_path, heartbeat=False).release()


@pytest.mark.parametrize("case", ["dead_pid", "reused_pid", "stale_other_host", "unreadable"])
def test_a_dead_holders_lease_is_taken_over(tmp_path, case, caplog):
    if case == "dead_pid":
        _write_holder(tmp_path, pid=_dead_pid())
    elif case == "reused_pid":  # our pid, but recorded as a process that started at boot
        _write_holder(tmp_path, pid_started=0.0)
    elif case == "stale_other_host":
        _write_holder(tmp_path, host="other-node", heartbeat=time.time() - 600)
    else:
        (tmp_path / LEASE_FILE).write_text("{not json")
    with caplog.at_level("WARNING"), acquire(tmp_path, heartbeat=False) as lease:
        assert read_holder(tmp_path / LEASE_FILE).job_id == lease.job_id
    assert "took over the lease" in caplog.text


def test_a_live_holder_on_another_host_is_refused(tmp_path):
    _write_holder(tmp_path, host="other-node", heartbeat=time.time() - 5)
    with pytest.raises(LeaseHeldError, match="on other-node"):
        acquire(tmp_path, heartbeat=False, stale_after=60)


def test_heartbeat_and_a_lost_lease(tmp_path):
    lease = acquire(tmp_path, heartbeat=False)
    before = read_holder(tmp_path / LEASE_FILE).heartbeat
    time.sleep(0.01)
    lease.heartbeat()
    assert read_holder(tmp_path / LEASE_FILE).heartbeat > before
    _write_holder(tmp_path, job_id="usurper")  # taken over while this job was thought dead
    with pytest.raises(LeaseLostError, match="taken over by job usurper"):
        lease.heartbeat()
    with pytest.raises(LeaseLostError):
        lease.check()
    lease.release()
    assert read_holder(tmp_path / LEASE_FILE).job_id == "usurper"  # not ours: left alone


def test_the_heartbeat_thread_keeps_the_lease_fresh(tmp_path):
    with acquire(tmp_path, stale_after=0.2) as lease:
        first = read_holder(tmp_path / LEASE_FILE).heartbeat
        time.sleep(0.3)
        assert read_holder(tmp_path / LEASE_FILE).heartbeat > first
        lease.check()


def _race(folder, barrier, results):
    barrier.wait()
    try:
        lease = acquire(folder, heartbeat=False)
        results.put(lease.job_id)
        time.sleep(0.5)  # hold it while the others try
    except LeaseHeldError:
        results.put(None)


@pytest.mark.parametrize("dead_holder", [False, True])
def test_of_jobs_starting_together_exactly_one_wins(tmp_path, dead_holder):
    if dead_holder:  # and of several takers of a dead holder's lease, one
        _write_holder(tmp_path, pid=_dead_pid())
    ctx = mp.get_context("fork")
    barrier, results = ctx.Barrier(6), ctx.Queue()
    procs = [ctx.Process(target=_race, args=(tmp_path, barrier, results)) for _ in range(6)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=60)
    won = [r for r in (results.get(timeout=10) for _ in procs) if r is not None]
    assert len(won) == 1, won
