"""Where a training loop runs, for both jobs: the context protocol, the local store of committed
checkpoints and the local (one-process) context.

A loop (``dms_ray.generator.loop.train_loop``, ``dms_ray.depth.loop.fit``) is plain Python: it
asks its :class:`TrainContext` for its rank, world size and device, how to wrap the model, and
hands it metrics and, on rank 0, a checkpoint folder freshly written in ``staging_root``. Here,
:class:`LocalContext` commits that folder into a :class:`LocalCheckpoints` store; on Ray Train
the contexts of ``dms_ray.distributed`` hand it to ``ray.train.report``.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import torch

from dms_ray.train.checkpoints import checkpoint_folders
from dms_ray.train.staging import commit_folder


class ReportFn(Protocol):
    """``report(metrics, checkpoint_dir)``: called on every rank at each evaluation /
    checkpoint step (the same steps everywhere); rank 0 passes a freshly written checkpoint
    folder (or None) and the callee owns it afterwards."""

    def __call__(self, metrics: dict[str, float], checkpoint: Path | None, /) -> None: ...


class TrainContext(Protocol):
    """Where a training loop runs: its rank, device, model wrapping and where reports go."""

    rank: int
    world_size: int
    device: torch.device
    staging_root: Path  # rank 0 writes checkpoints in ``staging_root/.staging-<uuid>`` first

    def prepare_model(self, model: torch.nn.Module) -> torch.nn.Module:
        """The model on this worker's device as trained: DDP-wrapped when there are several
        workers."""
        ...

    def report(self, metrics: dict[str, float], checkpoint_dir: Path | None) -> None:
        """See :class:`ReportFn` (on Ray Train this call is the workers' barrier). Rank 0's
        ``checkpoint_dir`` is a staging folder inside the output: move it away or copy it
        during the call; what is left of it afterwards is removed."""
        ...


class LocalCheckpoints:
    """Committed checkpoints ``ROOT/checkpoint_NNNNNNNN`` (the last ``keep``): complete ones
    hold ``marker``; ``step`` reads the global step a folder was written at."""

    def __init__(self, root: Path, keep: int, marker: str, step: Callable[[Path], int]) -> None:
        self.root = Path(root)
        self.keep = keep
        self.marker = marker
        self.step = step

    def all(self) -> list[Path]:
        return checkpoint_folders(self.root, self.marker)

    def latest(self) -> Path | None:
        found = self.all()
        return found[-1] if found else None

    def commit(self, staged: Path) -> Path:
        """Move a written checkpoint folder into place atomically; prune old ones."""
        final = commit_folder(staged, self.root / f"checkpoint_{self.step(staged):08d}")
        for old in self.all()[: -self.keep]:
            shutil.rmtree(old)
        return final


class LocalContext:
    """This process, one worker: checkpoints committed to a :class:`LocalCheckpoints` store,
    then handed to an optional ``report(metrics, committed_folder)``."""

    rank = 0
    world_size = 1

    def __init__(self, store: LocalCheckpoints, device: torch.device,
                 report: ReportFn | None = None) -> None:
        self.store = store
        self.staging_root = store.root  # beside the checkpoints: committing is a rename
        self.device = device
        self._report = report

    def prepare_model(self, model: torch.nn.Module) -> torch.nn.Module:
        return model.to(self.device)

    def report(self, metrics: dict[str, float], checkpoint_dir: Path | None) -> None:
        path = self.store.commit(checkpoint_dir) if checkpoint_dir is not None else None
        if self._report is not None:
            self._report(metrics, path)
