"""Convert a dataset layout into Parquet stereo shards (``jobs/make_shards.py``).

Bad samples (unreadable, truncated, mismatched sizes, wrong disparity shape) are skipped and
recorded in ``OUTPUT/errors.csv`` (columns ``sample_id``, ``message``; always written, header
only when nothing failed). An output folder that already holds shards is refused unless
``overwrite`` is set. ``sample_id`` comes from the layout, so it is stable across runs.

The paper's preparation rules (:mod:`dms_ray.data.prep_rules`) drop samples on purpose; each
dropped sample is a row of ``OUTPUT/dropped.csv`` (``sample_id``, ``rule``, ``detail``; always
written) and each rule's count is in the printed summary and in ``OUTPUT/summary.json``:

- ``kitti_exclusion`` (``exclude_mapping``, ``exclude_window``, ``exclude_drives``; kitti_raw
  only): raw frames near the KITTI 2012 / 2015 training frames of the devkit mapping files.
- ``max_occlusion`` (``max_occlusion``, ``occlusion_threshold_px``): pairs whose occluded +
  out-of-frame share exceeds the limit (FlyingThings3D: 0.8 by default, as the paper).

``limit`` cuts the layout's listing before any rule: listed = written + dropped + bad.
"""

from __future__ import annotations

import csv
import io
import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from dms_ray.cli import OUTPUT, Flag
from dms_ray.data.kitti_mapping import DEFAULT_WINDOW, FrameExclusion, MappingError
from dms_ray.data.layouts import LAYOUTS, LayoutError, SampleRef, load_ref, open_layout
from dms_ray.data.layouts_kitti import KittiRawLayout, kitti_raw_frame
from dms_ray.data.prep_rules import OcclusionFilter, RuleError, effective_max_occlusion
from dms_ray.data.shards import ShardWriter, atomic_write_bytes, encode_sample, stereo_schema

log = logging.getLogger(__name__)

ERRORS_FILE = "errors.csv"
DROPPED_FILE = "dropped.csv"
SUMMARY_FILE = "summary.json"


@dataclass(frozen=True)
class MakeShardsConfig:
    """``jobs/make_shards.py`` settings (flags or ``--config`` / ``KEY=VALUE``)."""

    dataset: str = ""  # a key of dms_ray.data.layouts.LAYOUTS
    root: str = ""  # dataset root folder
    output: str = ""  # shard folder to write
    split: str | None = None  # subset name or split file; None = the layout's default
    rows_per_file: int = 64
    overwrite: bool = False
    limit: int | None = None  # convert only the first N references of the listing
    progress: bool = True  # tqdm bar on stderr
    # KITTI-raw exclusion: devkit train_mapping.txt files / devkit folders / split files
    exclude_mapping: tuple[str, ...] = ()
    exclude_window: int = DEFAULT_WINDOW  # +- raw frames around each mapped frame
    exclude_drives: bool = False  # drop whole drives holding a mapped frame instead
    # occlusion filter: None = the dataset's default (0.8 flyingthings3d, else off); >= 1 = off
    max_occlusion: float | None = None
    occlusion_threshold_px: float = 1.0

    def __post_init__(self) -> None:
        if self.rows_per_file < 1:
            raise ValueError(f"rows_per_file must be >= 1, got {self.rows_per_file}")
        if self.limit is not None and self.limit < 0:
            raise ValueError(f"limit must be >= 0, got {self.limit}")
        if self.exclude_window < 0:
            raise ValueError(f"exclude_window must be >= 0, got {self.exclude_window}")
        if self.max_occlusion is not None and self.max_occlusion < 0:
            raise ValueError(f"max_occlusion must be >= 0, got {self.max_occlusion}")
        if self.occlusion_threshold_px <= 0:
            raise ValueError(f"occlusion_threshold_px must be > 0, got "
                             f"{self.occlusion_threshold_px}")


# the job's flags, declared beside the config keys they set (docs/DESIGN.md)
FLAGS = (
    Flag("dataset", f"layout: {', '.join(sorted(LAYOUTS))}"),
    Flag("root", "dataset root folder"),
    OUTPUT,
    Flag("split", "subset name, split file, or the name of a split file in conf/splits/ "
         "(layout default if omitted)"),
    Flag("rows_per_file", "rows per Parquet file"),
    Flag("overwrite", "replace shards already in --output", switch=True),
    Flag("limit", "convert only the first N samples of the listing (before the rules)"),
    Flag("exclude_mapping", "kitti_raw only: comma-separated KITTI devkit train_mapping.txt "
         "files (a train_rand.txt beside one is used), devkit folders, or Monodepth2 split "
         "files; raw frames near the frames they list are dropped (rule kitti_exclusion)",
         metavar="PATHS"),
    Flag("exclude_window", f"frames either side of each mapped frame to drop (default "
         f"{DEFAULT_WINDOW}: the KITTI multi-view extension's 21 frames around a pair)",
         metavar="N"),
    Flag("exclude_drives", "drop every frame of a drive that holds a mapped frame instead",
         switch=True),
    Flag("max_occlusion", "drop pairs whose occluded + out-of-frame share of the left pixels "
         "exceeds this (rule max_occlusion; default 0.8 for flyingthings3d as the paper, off "
         "elsewhere; 1 = off); needs left and right GT disparity", metavar="FRACTION"),
    Flag("occlusion_threshold_px", "left-right disparity difference that counts as occluded "
         "(default 1 px)", metavar="PX"),
)


@dataclass
class MakeShardsReport:
    output: Path
    num_listed: int
    num_written: int
    files: list[Path]
    errors: list[tuple[str, str]] = field(default_factory=list)  # (sample_id, message)
    errors_csv: Path | None = None
    dropped: list[tuple[str, str, str]] = field(default_factory=list)  # (sample_id, rule, detail)
    rules: dict[str, dict[str, object]] = field(default_factory=dict)  # rule -> its settings

    def dropped_counts(self) -> dict[str, int]:
        """Dropped samples per rule in force (0 where it dropped none)."""
        counts = {rule: 0 for rule in self.rules}
        for _, rule, _ in self.dropped:
            counts[rule] = counts.get(rule, 0) + 1
        return counts

    def summary(self) -> str:
        line = (f"make_shards: wrote {self.num_written} of {self.num_listed} samples to "
                f"{len(self.files)} file(s) in {self.output}")
        counts = self.dropped_counts()
        if counts:
            line += "; dropped " + ", ".join(f"{n} by {rule}" for rule, n in counts.items())
        if self.errors:
            line += f"; {len(self.errors)} bad sample(s) skipped, see {self.errors_csv}"
        return line

    def to_json(self) -> dict[str, object]:
        return {
            "output": str(self.output),
            "listed": self.num_listed,
            "written": self.num_written,
            "files": [p.name for p in self.files],
            "bad_samples": len(self.errors),
            "dropped": self.dropped_counts(),
            "rules": self.rules,
        }


def write_errors_csv(path: Path, errors: list[tuple[str, str]]) -> None:
    _write_csv(path, ["sample_id", "message"], errors)


def _write_csv(path: Path, header: list[str], rows: Sequence[Sequence[str]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    atomic_write_bytes(path, buf.getvalue().encode("utf-8"))


def _exclusion(cfg: MakeShardsConfig) -> FrameExclusion | None:
    if not cfg.exclude_mapping:
        return None
    if cfg.dataset != KittiRawLayout.name:
        raise LayoutError(f"exclude_mapping applies to kitti_raw only, not {cfg.dataset!r}")
    return FrameExclusion.from_files(cfg.exclude_mapping, cfg.exclude_window, cfg.exclude_drives)


def _occlusion_filter(cfg: MakeShardsConfig, refs: list[SampleRef]) -> OcclusionFilter | None:
    limit = effective_max_occlusion(cfg.dataset, cfg.max_occlusion)
    if limit is None:
        return None
    missing = [r for r in refs if r.disp_left is None or r.disp_right is None]
    if missing:
        raise RuleError(f"max_occlusion={limit} needs left and right ground-truth disparity; "
                        f"{len(missing)} of {len(refs)} sample(s) have none (first: "
                        f"{missing[0].sample_id}); set max_occlusion=1 to turn the filter off")
    return OcclusionFilter(limit, cfg.occlusion_threshold_px)


def make_shards(cfg: MakeShardsConfig) -> MakeShardsReport:
    """List ``cfg.dataset`` at ``cfg.root``, apply the preparation rules, decode each sample,
    write shards to ``cfg.output``.

    Raises ``LayoutError`` (bad root/split/name), ``MappingError`` (a bad mapping file, naming
    it and the line), ``RuleError`` (a rule the data cannot take) and ``ShardError`` (output
    holds shards and ``overwrite`` is off) before anything is written.
    """
    # 1. list references (cheap: no image is opened) and apply the listing rules
    exclusion = _exclusion(cfg)  # reads the mapping files first: a bad one fails fast
    layout = open_layout(cfg.dataset, cfg.root, cfg.split)
    refs: list[SampleRef] = layout.list_refs()
    if cfg.limit is not None:
        refs = refs[: cfg.limit]
    num_listed = len(refs)
    dropped: list[tuple[str, str, str]] = []
    rules: dict[str, dict[str, object]] = {}
    if exclusion is not None:
        rules["kitti_exclusion"] = {"files": list(cfg.exclude_mapping), "window": cfg.exclude_window,
                                    "whole_drives": cfg.exclude_drives,
                                    "mapped_frames": len(exclusion.frames)}
        kept = []
        for ref in refs:
            raw = kitti_raw_frame(ref)
            if exclusion.excludes(raw.drive, raw.frame):
                dropped.append((ref.sample_id, "kitti_exclusion", f"{raw.drive} {raw.frame}"))
            else:
                kept.append(ref)
        refs = kept
    occlusion = _occlusion_filter(cfg, refs)
    if occlusion is not None:
        rules["max_occlusion"] = {"max_fraction": occlusion.max_fraction,
                                  "threshold_px": occlusion.threshold_px}
    # 2. open the writer (refuses an existing shard folder unless overwrite)
    output = Path(cfg.output)
    writer = ShardWriter(output, stereo_schema(), cfg.rows_per_file, overwrite=cfg.overwrite)
    # 3. decode, filter and write, recording bad samples
    errors: list[tuple[str, str]] = []
    bar = tqdm(refs, desc=f"{cfg.dataset} -> shards", unit="pair", disable=not cfg.progress)
    with logging_redirect_tqdm():
        for ref in bar:
            try:
                sample = load_ref(ref)
                if occlusion is not None:
                    drop, fraction = occlusion.drops(sample)
                    if drop:
                        dropped.append((ref.sample_id, "max_occlusion", f"{fraction:.4f}"))
                        continue
                row = encode_sample(sample)
            except (ValueError, OSError) as exc:
                log.warning("skipping %s: %s", ref.sample_id, exc)
                errors.append((ref.sample_id, str(exc)))
                bar.set_postfix(errors=len(errors))
                continue
            writer.write(row)
    writer.close()
    # 4. errors.csv and dropped.csv (always, so a clean run is visibly clean), summary.json
    errors_csv = output / ERRORS_FILE
    write_errors_csv(errors_csv, errors)
    _write_csv(output / DROPPED_FILE, ["sample_id", "rule", "detail"], dropped)
    report = MakeShardsReport(output, num_listed, writer.num_rows, list(writer.files), errors,
                              errors_csv, dropped, rules)
    summary = {"config": asdict(cfg), **report.to_json()}
    atomic_write_bytes(output / SUMMARY_FILE, json.dumps(summary, indent=2).encode("utf-8"))
    return report


__all__ = ["FLAGS", "MakeShardsConfig", "MakeShardsReport", "MappingError", "RuleError", "make_shards"]
