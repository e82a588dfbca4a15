"""A generator model folder on an object store (``--model s3://…``): read from a local copy
made once and fetched again only when the store's listing changes; it samples exactly as the
same folder on disk (moto's S3 server on loopback, ``tests/s3_server.py``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from s3_server import BUCKET, upload

from dms_ray.data import storage
from dms_ray.generate.plan import generator_id
from dms_ray.generator.model import ASSETS

URI = f"s3://{BUCKET}/models/tiny-copy"


@pytest.fixture(scope="module")
def model_uri(s3_env) -> str:
    return upload(ASSETS / "tiny", URI)


def _files(folder) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.name.startswith(".dms-ray-")}


def test_a_model_uri_is_copied_once_and_again_only_when_the_store_changes(model_uri, tmp_path,
                                                                          monkeypatch):
    monkeypatch.setenv(storage.CACHE_ENV, str(tmp_path))
    copy = storage.local_copy(model_uri)
    assert copy.parent == tmp_path / "models" and copy.name.startswith("tiny-copy-")
    assert _files(copy) == _files(ASSETS / "tiny")
    stamp = (copy / "dms.json").stat().st_mtime_ns
    assert storage.local_copy(model_uri) == copy  # reused: nothing fetched again
    assert (copy / "dms.json").stat().st_mtime_ns == stamp
    storage.write_bytes(f"{model_uri}/NOTES.txt", b"a new file in the store")
    again = storage.local_copy(model_uri)
    assert again == copy and (again / "NOTES.txt").read_bytes() == b"a new file in the store"
    assert not [p for p in (tmp_path / "models").iterdir() if p.name.startswith(".")]
    storage.delete(f"{model_uri}/NOTES.txt")
    # an object key whose part is not a plain name is refused before anything is written
    # (pyarrow already folds "a/../b" when writing, so a backslash part stands in for it here)
    storage.write_bytes(f"s3://{BUCKET}/models/odd/config.json", b"{}")
    storage.write_bytes(f"s3://{BUCKET}/models/odd/..\\..\\escape.txt", b"x")
    with pytest.raises(ValueError, match="not a plain name"):
        storage.local_copy(f"s3://{BUCKET}/models/odd")
    assert not list(tmp_path.rglob("*escape.txt")) and not list((tmp_path / "models").glob("odd-*"))
    with pytest.raises(FileNotFoundError, match="no files"):
        storage.local_copy(f"s3://{BUCKET}/models/nothing-here")


def test_a_model_uri_samples_exactly_as_the_folder_on_disk(model_uri, tmp_path, monkeypatch):
    from dms_ray.generator.sampler import generate_views, load_generator

    monkeypatch.setenv(storage.CACHE_ENV, str(tmp_path))
    # the id hashes the same UNet files and keeps the URI's name (not the copy's folder name)
    assert generator_id(model_uri).split("-")[-1] == generator_id("tiny").split("-")[-1]
    assert generator_id(model_uri).startswith("tiny-copy-")
    rng = np.random.default_rng(0)
    pair = (rng.integers(0, 256, (64, 128, 3), np.uint8), rng.integers(0, 256, (64, 128, 3), np.uint8))
    ours = generate_views(load_generator(model_uri, device="cpu"), [pair], ("ll", "c"), steps=2,
                          scheduler="ddim", sample_ids=["s0"])
    local = generate_views(load_generator("tiny", device="cpu"), [pair], ("ll", "c"), steps=2,
                           scheduler="ddim", sample_ids=["s0"])
    for view in ("ll", "c"):
        np.testing.assert_array_equal(ours[0][view], local[0][view])


def test_a_pretrained_model_uri_for_training_loads_from_its_copy(model_uri, tmp_path, monkeypatch):
    from dms_ray.config import load_config
    from dms_ray.generator.build import build_model, check_model_source, pretrained_folder
    from dms_ray.generator.config import GeneratorJobConfig

    monkeypatch.setenv(storage.CACHE_ENV, str(tmp_path))
    check_model_source(model_uri)  # the driver's early check reads the copy's configs
    folder = pretrained_folder(model_uri)
    assert folder.startswith(str(tmp_path)) and _files(Path(folder)) == _files(ASSETS / "tiny")
    cfg = load_config(GeneratorJobConfig, None, [f"model.pretrained={model_uri}"])
    model = build_model(cfg)
    bundled = build_model(load_config(GeneratorJobConfig, None, ["model.pretrained=tiny"]))
    for (k, a), (_, b) in zip(model.unet.state_dict().items(), bundled.unet.state_dict().items()):
        assert torch.equal(a, b), k
    with pytest.raises(FileNotFoundError):
        pretrained_folder(f"s3://{BUCKET}/models/no-such-model")
