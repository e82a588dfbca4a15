"""One command-line style for every job: ``--config PATH``, flags that each set one config key,
then ``KEY=VALUE`` overrides with dotted keys.

A job declares its flags once, next to the config key they set::

    FLAGS = (Flag("input", "stereo shards folder"), Flag("steps", "sampling steps"), ...)
    parser = job_parser(__doc__, FLAGS, default_config="conf/generate/default.yaml")
    cfg = config_from_args(GenerateConfig, parser.parse_args(argv), FLAGS)

Flag values and overrides are typed by the field they set (``dms_ray.config``), so ``no``,
``on`` and ``1e-4`` mean what the field expects. Every job has ``--config``, ``--log-level`` and,
where its config has them, ``--output`` and ``--tracking-uri``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from dms_ray.config import ConfigError, load_config

T = TypeVar("T")

REPO_ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Flag:
    """``--NAME VALUE`` that sets the config key ``key`` (``--NAME`` alone for a switch)."""

    key: str  # dotted config key, e.g. "data.path"
    help: str
    name: str = ""  # default: the key's last part, "_" -> "-"
    switch: bool = False  # no value: sets the key to ``value``
    metavar: str | None = None
    value: str = "true"  # what a switch sets

    @property
    def option(self) -> str:
        return "--" + (self.name or self.key.rsplit(".", 1)[-1].replace("_", "-"))

    @property
    def dest(self) -> str:
        return "flag__" + self.key.replace(".", "__")


OUTPUT = Flag("output", "output folder")
TRACKING_URI = Flag("tracking.tracking_uri", "MLflow tracking URI: sqlite:////ABS/PATH.db or "
                    "http://HOST:PORT (default: $MLFLOW_TRACKING_URI, else sqlite under ./runs)",
                    name="tracking-uri")
NO_TRACKING = Flag("tracking.enabled", "do not log to MLflow", name="no-tracking", switch=True,
                   value="false")


def job_parser(doc: str, flags: Sequence[Flag] = (), default_config: str | None = None
               ) -> argparse.ArgumentParser:
    """The parser of a job: its docstring as help, the common flags, then ``flags``."""
    lines = (doc or "").strip().splitlines()
    parser = argparse.ArgumentParser(
        description=lines[0] if lines else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join([*lines[1:], "",
                          "Trailing KEY=VALUE arguments override config entries with dotted keys, "
                          "e.g. train.lr=1e-4 data.crop=[64,128] train.mixed_precision=no; each "
                          "value is read as the type of the field it sets."]).strip(),
    )
    parser.add_argument("--config", default=default_config,
                        help=f"YAML config (may name a _base_ file); default: {default_config}")
    parser.add_argument("--log-level", default="INFO", help="logging level (default: INFO)")
    for f in flags:
        if f.switch:
            parser.add_argument(f.option, dest=f.dest, action="store_true", default=None, help=f.help)
        else:
            parser.add_argument(f.option, dest=f.dest, default=None, help=f.help,
                                metavar=f.metavar or f.key.rsplit(".", 1)[-1].upper())
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides")
    return parser


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(
        level=getattr(logging, str(level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )


def flag_overrides(args: argparse.Namespace, flags: Sequence[Flag]) -> list[str]:
    """``KEY=VALUE`` for every flag that was given, in declaration order."""
    out = []
    for f in flags:
        value = getattr(args, f.dest, None)
        if value is not None:
            out.append(f"{f.key}={f.value if f.switch else value}")
    return out


def config_from_args(cls: type[T], args: argparse.Namespace, flags: Sequence[Flag] = ()) -> T:
    """Config from ``--config`` + the given flags + trailing overrides (later wins); sets up
    logging. Exits with status 2 and a one-line message on a config error (a user mistake)."""
    setup_logging(args.log_level)
    path = args.config
    if path is not None and not Path(path).is_absolute() and not Path(path).exists():
        candidate = REPO_ROOT / path
        if candidate.exists():
            path = candidate
    try:
        return load_config(cls, path, [*flag_overrides(args, flags), *args.overrides])
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        raise SystemExit(2) from exc


def fail(job: str, exc: BaseException, code: int = 2) -> int:
    """Print a user error (bad input, missing data) as one line and return its exit code."""
    print(f"{job}: error: {exc}", file=sys.stderr)
    return code
