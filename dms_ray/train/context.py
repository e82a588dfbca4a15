"""Where a training loop runs, for both jobs: the context protocol, the local store of committed
checkpoints and the local (one-process) context.

A loop (``dms_ray.generator.loop.train_loop``, ``dms_ray.depth.loop.fit``) is plain Python: it
asks its :class:`TrainContext` for its rank, world size and device, how to wrap the model, and
hands it metrics and, on rank 0, a checkpoint folder freshly written in ``staging_root``. Here,
:class:`LocalContext` commits that folder into a :class:`LocalCheckpoints` store; on Ray Train
the contexts of ``dms_ray.distributed`` hand it to ``ray.train.report``.

A store's root may be an object-store URI (``s3://…``): checkpoints are then staged in a local
folder (:func:`dms_ray.train.staging.staging_root`) and committed as whole objects, one write
per file, the marker last, under the step's own name (``checkpoint_NNNNNNNN``): a commit
retried after a failure overwrites the same objects, and a folder without its marker is never
taken for a checkpoint.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import torch

from dms_ray.data import storage
from dms_ray.data.storage import Location
from dms_ray.train.checkpoints import checkpoint_folders
from dms_ray.train.staging import commit_folder, staging_root


class ReportFn(Protocol):
    """``report(metrics, checkpoint_dir)``: called on every rank at each evaluation /
    checkpoint step (the same steps everywhere); rank 0 passes a freshly written checkpoint
    folder (or None) and the callee owns it afterwards."""

    def __call__(self, metrics: dict[str, float], checkpoint: Location | None, /) -> None: ...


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
    """Committed checkpoints ``ROOT/checkpoint_NNNNNNNN`` (the last ``keep``) of a run in this
    process: complete ones hold ``marker``; ``step`` reads the global step a folder was
    written at. ``ROOT`` is a local folder or an object-store URI (module docstring)."""

    def __init__(self, root: Location, keep: int, marker: str,
                 step: Callable[[Location], int]) -> None:
        self.root = storage.location(root)
        self.keep = keep
        self.marker = marker
        self.step = step

    @property
    def staging_root(self) -> Path:
        """Where checkpoints are written before :meth:`commit` (a local folder)."""
        return staging_root(self.root)

    def all(self) -> list[Location]:
        return checkpoint_folders(self.root, self.marker)

    def latest(self) -> Location | None:
        found = self.all()
        return found[-1] if found else None

    def commit(self, staged: Path) -> Location:
        """Put a written checkpoint folder in place, whole or not at all (locally a rename; on
        an object store one write per file, the marker last, then the staged folder goes);
        prune old ones (the marker first: a half-pruned folder is no checkpoint)."""
        final = storage.join(self.root, f"checkpoint_{self.step(staged):08d}")
        if storage.is_uri(final):
            storage.put_folder(staged, final, last=self.marker)
            shutil.rmtree(staged, ignore_errors=True)
        else:
            commit_folder(staged, final)
        for old in self.all()[: -self.keep]:
            storage.delete(storage.join(old, self.marker))
            storage.delete_tree(old)
        return final


class LocalContext:
    """This process, one worker: checkpoints committed to a :class:`LocalCheckpoints` store,
    then handed to an optional ``report(metrics, committed_folder)``."""

    rank = 0
    world_size = 1

    def __init__(self, store: LocalCheckpoints, device: torch.device,
                 report: ReportFn | None = None) -> None:
        self.store = store
        self.staging_root = store.staging_root  # local: beside the checkpoints (a rename)
        self.device = device
        self._report = report

    def prepare_model(self, model: torch.nn.Module) -> torch.nn.Module:
        return model.to(self.device)

    def report(self, metrics: dict[str, float], checkpoint_dir: Path | None) -> None:
        path = self.store.commit(checkpoint_dir) if checkpoint_dir is not None else None
        if self._report is not None:
            self._report(metrics, path)
