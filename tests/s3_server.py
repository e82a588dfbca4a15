"""An S3-compatible server for the object-storage tests (``tests/test_s3*.py``): moto's server
mode on 127.0.0.1, a thread of the test process (jobs and Ray workers reach it over TCP), with
the standard ``AWS_*`` variables pointing at it while it runs. The ``s3_env`` fixture
(``tests/conftest.py``) starts one per test module."""

from __future__ import annotations

import os
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pyarrow.fs as pafs
import pytest
from local_cluster import free_port

from dms_ray.data import storage

BUCKET = "dms-test"


@contextmanager
def moto_s3(bucket: str = BUCKET) -> Iterator[dict[str, str]]:
    """Serve S3 on a free loopback port with one ``bucket``; yields the AWS_* settings (also
    set in ``os.environ`` until the block ends, then restored). Skips without moto."""
    moto_server = pytest.importorskip("moto.server")
    port = free_port()
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    # moto keeps its buckets in this process, shared by every server it starts: empty them, so
    # one test module never sees another's objects
    urllib.request.urlopen(urllib.request.Request(
        f"http://127.0.0.1:{port}/moto-api/reset", method="POST"), timeout=30).close()
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "testing",
           "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        pafs.S3FileSystem(endpoint_override=env["AWS_ENDPOINT_URL"],
                          allow_bucket_creation=True).create_dir(bucket)
        yield env
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()


def all_keys(prefix: str) -> list[str]:
    """Every object under ``prefix`` (recursively), as paths within the filesystem."""
    fs, path = storage.resolve(prefix)
    return [i.path for i in fs.get_file_info(pafs.FileSelector(path, recursive=True,
                                                               allow_not_found=True))
            if i.type == pafs.FileType.File]


def upload(local: Path, uri: str) -> str:
    """A local folder copied under ``uri``, one object per file."""
    return str(storage.put_folder(local, uri))
