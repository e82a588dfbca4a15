"""One job per output folder: a lease file ``OUTPUT/.dms-ray-lease.json``.

A job takes the lease before it touches the folder (``--overwrite``, the start-up sweep of
temporary files, duplicate clean-up, the manifest) and holds it until it ends:

* the file says who holds it (``host``, ``pid``, ``job_id``, the command), since when
  (``started``) and ``heartbeat``, rewritten every ``stale_after / 4`` seconds by a thread;
* it is created whole, without replacing (a hard link from a written temporary file, else
  ``O_CREAT | O_EXCL``), so of two jobs starting together one wins;
* a second job finds a live holder and is refused (:class:`LeaseHeldError`, naming it);
* a dead holder's lease is taken over: the holder is dead when it ran on this host and its
  process is gone (or its pid now belongs to a process started later), or, on another host,
  when its heartbeat is older than ``stale_after``. The takeover holds a lock file
  (``O_EXCL``) while it checks the holder again and replaces the lease, so of several takers
  exactly one succeeds;
* whatever temporary files are in the folder once the lease is held belong to dead jobs (or
  to this one), so the start-up sweep may remove dms-ray's own temporary files, and only those.

**On an object store** (``OUTPUT`` is ``s3://…``, :mod:`dms_ray.data.storage`) there is no
``O_EXCL`` and pyarrow exposes no conditional PUT (S3's ``If-None-Match: *``), so the rule is:

* the lease object ``OUTPUT/.dms-ray-lease.json`` (the same JSON) is written only after a read
  found none, or found a dead holder's; then the job waits :data:`SETTLE` seconds and reads it
  back: the job named there holds the lease, any other starter sees a live holder and is
  refused. Two jobs that both read "absent" before either PUT is visible would both write;
  the read-back after the settle time catches every such pair whose PUTs land within it (S3 is
  strongly consistent: read-after-write), so the window left is two starts within a few
  milliseconds of each other *and* a PUT delayed past the settle time. It is not a lock: do not
  start two jobs on one object-store output on purpose;
* the heartbeat is rewritten every ``stale_after / 4`` seconds after checking that the object
  still names this job; a job whose lease was overwritten finds out at its next heartbeat
  (:class:`LeaseLostError`, logged);
* a holder is dead by the same rule as on a filesystem: its pid on its own host, otherwise a
  heartbeat older than ``stale_after`` (a pid means nothing on another host). A killed driver on
  another machine therefore blocks its output for up to ``stale_after`` (60 s);
* there are no temporary files to sweep (each object is one PUT), and no takeover lock file:
  the takeover is the same check-then-put with read-back.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import sys
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

from dms_ray.data import storage
from dms_ray.data.storage import Location

log = logging.getLogger(__name__)

LEASE_FILE = ".dms-ray-lease.json"
#: Seconds without a heartbeat after which a holder on another host counts as dead.
STALE_AFTER = 60.0
#: Object stores: seconds between writing the lease object and reading it back.
SETTLE = 1.0


class LeaseHeldError(RuntimeError):
    """Another live job holds the output folder."""


class LeaseLostError(RuntimeError):
    """This job's lease was taken over (it was thought dead): it must stop writing."""


def _start_time(pid: int) -> float | None:
    """When process ``pid`` started (seconds since boot, Linux ``/proc``), else None."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[19]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's
        return True
    return True


@dataclass
class Holder:
    """What the lease file records."""

    job_id: str
    host: str
    pid: int
    command: str
    started: float
    heartbeat: float
    pid_started: float | None = None

    def describe(self, now: float | None = None) -> str:
        now = time.time() if now is None else now
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.started))
        return (f"job {self.job_id} (pid {self.pid} on {self.host}, since {since}, last "
                f"heartbeat {now - self.heartbeat:.0f} s ago: {self.command})")

    def is_dead(self, stale_after: float, now: float | None = None) -> bool:
        now = time.time() if now is None else now
        if self.host == socket.gethostname():
            if not _alive(self.pid):
                return True
            started = _start_time(self.pid)  # the pid was reused by a later process
            return (started is not None and self.pid_started is not None
                    and abs(started - self.pid_started) > 1.0)
        return now - self.heartbeat > stale_after


@dataclass
class Lease:
    """A held lease; :meth:`release` (or the context manager) gives it back."""

    path: Location
    holder: Holder
    stale_after: float = STALE_AFTER
    _stop: threading.Event = field(default_factory=threading.Event, repr=False)
    _thread: threading.Thread | None = field(default=None, repr=False)
    lost: bool = False

    @property
    def job_id(self) -> str:
        return self.holder.job_id

    def heartbeat(self) -> None:
        """Rewrite the heartbeat (atomically), after checking the lease is still ours."""
        current = read_holder(self.path)
        if current is None or current.job_id != self.job_id:
            self.lost = True
            raise LeaseLostError(f"{storage.parent(self.path)}: the lease of job {self.job_id} "
                                 f"was taken over by {current.describe() if current else 'nobody'}")
        self.holder.heartbeat = time.time()
        if storage.is_uri(self.path):  # one PUT
            storage.write_bytes(self.path, json.dumps(asdict(self.holder)).encode())
            return
        tmp = self.path.with_name(f"{self.path.name}.{self.job_id}.beat")
        tmp.write_text(json.dumps(asdict(self.holder)))
        os.replace(tmp, self.path)

    def check(self) -> None:
        """Raise :class:`LeaseLostError` if the lease is no longer this job's."""
        current = read_holder(self.path)
        if self.lost or current is None or current.job_id != self.job_id:
            raise LeaseLostError(f"{storage.parent(self.path)}: job {self.job_id} no longer "
                                 f"holds the output folder")

    def _beat(self) -> None:
        while not self._stop.wait(self.stale_after / 4):
            try:
                self.heartbeat()
            except LeaseLostError as exc:
                log.error("%s", exc)
                return
            except OSError as exc:  # a full disk, a network filesystem hiccup: try again
                log.warning("lease heartbeat of %s failed: %s", self.path, exc)

    def release(self) -> None:
        """Stop the heartbeat and remove the lease file if it is still this job's."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        current = read_holder(self.path)
        if current is not None and current.job_id == self.job_id:
            storage.delete(self.path)

    def __enter__(self) -> Lease:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def read_holder(path: Location) -> Holder | None:
    """The holder a lease file (or object) names; None when there is none. An unreadable file
    (a half-written one from another tool) counts as a dead holder's."""
    try:
        data = json.loads(storage.read_bytes(path).decode())
        return Holder(**data)
    except FileNotFoundError:
        return None
    except (OSError, ValueError, TypeError):
        return Holder("unreadable", "?", -1, "?", 0.0, 0.0)


def acquire(output: str | os.PathLike, stale_after: float = STALE_AFTER,
            heartbeat: bool = True, wait: float = 10.0) -> Lease:
    """Take the lease of ``output`` (created if missing), or raise :class:`LeaseHeldError`
    naming the live holder. A dead holder's lease is taken over (logged) under a takeover lock
    (``O_EXCL``), so of several takers exactly one gets it; ``wait``: seconds to wait for
    another taker's lock. On an object store: the check-then-put rule of the module docstring."""
    now = time.time()
    me = Holder(uuid.uuid4().hex[:12], socket.gethostname(), os.getpid(),
                " ".join(sys.argv)[:300] or "python", now, now, _start_time(os.getpid()))
    if storage.is_uri(output):
        return _acquire_object(storage.join(output, LEASE_FILE), me, stale_after, heartbeat)
    folder = Path(output)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LEASE_FILE
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline:
        try:
            _create_whole(path, json.dumps(asdict(me)))
        except FileExistsError:
            if _take_over(path, me, stale_after):
                return _held(path, me, stale_after, heartbeat)
            continue
        return _held(path, me, stale_after, heartbeat)
    raise LeaseHeldError(f"{folder}: could not take the lease ({path}) in {wait:.0f} s: other "
                         f"jobs are starting on this folder")


def _create_whole(path: Path, text: str) -> None:
    """Create ``path`` holding ``text``, or raise ``FileExistsError``: written to a temporary
    name, then hard-linked into place (``link`` fails when the name exists), so no other job
    ever reads it empty (an ``O_EXCL`` file is visible before it is written: a racing taker
    read it as an unreadable, dead holder's and took it over too). Where the filesystem has no
    hard links: ``O_CREAT | O_EXCL``, then the write."""
    tmp = path.with_name(f"{path.name}.{uuid.uuid4().hex[:12]}.new")
    tmp.write_text(text)
    try:
        os.link(tmp, path)
        return
    except FileExistsError:
        raise
    except OSError:  # no hard links here (EPERM, ENOTSUP, …)
        pass
    finally:
        tmp.unlink(missing_ok=True)
    fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def _take_over(path: Path, me: Holder, stale_after: float) -> bool:
    """Under the takeover lock: raise :class:`LeaseHeldError` for a live holder, replace a dead
    one's lease by ``me`` (True), or False to try again (the lock is busy, the lease gone)."""
    lock = path.with_name(f"{path.name}.takeover")
    try:
        os.close(os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
    except FileExistsError:
        try:
            if time.time() - lock.stat().st_mtime > 30:  # a taker died holding it
                lock.unlink(missing_ok=True)
        except FileNotFoundError:
            pass
        time.sleep(0.02)
        return False
    try:
        holder = read_holder(path)  # again, under the lock
        if holder is None:
            return False  # released meanwhile: create it afresh
        if not holder.is_dead(stale_after):
            raise LeaseHeldError(f"{path.parent}: another job is writing this output folder: "
                                 f"{holder.describe()}; wait for it, or use another --output")
        tmp = path.with_name(f"{path.name}.{me.job_id}.new")
        tmp.write_text(json.dumps(asdict(me)))
        os.replace(tmp, path)
        log.warning("%s: took over the lease of %s, which is dead", path.parent,
                    holder.describe())
        return True
    finally:
        lock.unlink(missing_ok=True)


def _acquire_object(path: str, me: Holder, stale_after: float, heartbeat: bool,
                    settle: float | None = None) -> Lease:
    """The object-store lease: read; a live holder is refused; absent or dead, write ``me`` in
    one PUT, wait ``settle`` seconds and read it back (the last writer of a race holds it)."""
    holder = read_holder(path)
    if holder is not None and not holder.is_dead(stale_after):
        raise LeaseHeldError(f"{storage.parent(path)}: another job is writing this output folder: "
                             f"{holder.describe()}; wait for it, or use another --output")
    storage.write_bytes(path, json.dumps(asdict(me)).encode())
    time.sleep(SETTLE if settle is None else settle)
    current = read_holder(path)
    if current is None or current.job_id != me.job_id:
        raise LeaseHeldError(f"{storage.parent(path)}: another job took the lease while this one "
                             f"started: {current.describe() if current else 'nobody (released)'}")
    if holder is not None:
        log.warning("%s: took over the lease of %s, which is dead", storage.parent(path),
                    holder.describe())
    return _held(path, me, stale_after, heartbeat)


def _held(path: Location, me: Holder, stale_after: float, heartbeat: bool) -> Lease:
    lease = Lease(path, me, stale_after)
    if heartbeat:
        lease._thread = threading.Thread(target=lease._beat, name="dms-ray-lease", daemon=True)
        lease._thread.start()
    return lease
