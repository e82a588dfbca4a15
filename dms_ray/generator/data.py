"""The generator job's training data: the Parquet parts of its stereo shard folders."""

from __future__ import annotations

from pathlib import Path

from dms_ray.data.shards import part_files


class TrainDataError(ValueError):
    """Training data that cannot be used (no shards, wrong layout)."""


def shard_files(shards: tuple[str, ...] | list[str]) -> list[Path]:
    """All Parquet parts of the shard folders; a clear error for a folder without any."""
    if not shards:
        raise TrainDataError("no training data: pass --data SHARDS_DIR (stereo Parquet shards)")
    files: list[Path] = []
    for d in shards:
        path = Path(d).expanduser()
        if not path.exists():
            raise TrainDataError(f"{path}: no such shard folder")
        found = part_files(path)
        if not found:
            raise TrainDataError(f"{path}: no .parquet stereo shards in this folder")
        files.extend(found)
    return files
