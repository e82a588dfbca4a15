"""A trained stage-2 network written in its official checkpoint format, so the official
evaluation code and benchmark tools can read it (``jobs/export_backbone.py``).

The source is what ``train.init_from`` accepts: a run's output folder (its newest checkpoint), a
checkpoint folder, or its ``state.pt``. The network is rebuilt from the run's ``config.yaml``
(found beside the checkpoint or up to three folders above it, or given), its weights are loaded
strictly, and :func:`~dms_ray.depth.backbones.official.export_official` writes the file (for
Monodepth2 a folder with ``encoder.pth`` and ``depth.pth``) as the network's repository saves one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dms_ray.config import load_config, replace
from dms_ray.depth.backbones.official import OfficialFormatError, export_official, format_of
from dms_ray.depth.checkpoints import DepthInitError, init_source
from dms_ray.depth.config import DepthConfig
from dms_ray.depth.loop import build_model
from dms_ray.train.init_from import load_into, read_weights

CONFIG_FILE = "config.yaml"


@dataclass(frozen=True)
class Exported:
    """What :func:`export_run` wrote, and from what."""

    files: list[Path]
    backbone: str
    step: int | str
    repository: str
    source: Path


def find_config(checkpoint_file: Path, levels: int = 3) -> Path:
    """The run's ``config.yaml``: beside ``checkpoint_file``'s folder or up to ``levels``
    folders above it (``OUTPUT/checkpoints/checkpoint_N/state.pt`` -> ``OUTPUT/config.yaml``;
    a Ray Train checkpoint sits one level deeper)."""
    folder = checkpoint_file.parent
    for candidate in [folder, *folder.parents][: levels + 2]:
        if (candidate / CONFIG_FILE).is_file():
            return candidate / CONFIG_FILE
    raise DepthInitError(f"export: no {CONFIG_FILE} beside {str(checkpoint_file)!r} or above "
                         f"it; pass the run's config with --config")


def export_run(source: str | Path, out: str | Path, config: str | Path | None = None
               ) -> Exported:
    """Rebuild the network of the run at ``source``, load its weights, write ``out`` in the
    official format. Raises :class:`DepthInitError` (a user error) for a missing source or
    config, weights that do not fit, or a network without an official format."""
    file, meta = init_source(source, setting="export source")
    cfg_path = Path(config) if config is not None else find_config(file)
    cfg = load_config(DepthConfig, cfg_path)
    cfg = replace(cfg, **{"model.init_weights": ""})
    net = build_model(cfg)
    try:
        fmt = format_of(net)
    except OfficialFormatError as err:
        raise DepthInitError(f"export: model.backbone={cfg.model.backbone}: {err}") from err
    load_into(net, read_weights(file, key="model"), file, f"model.backbone={cfg.model.backbone}")
    written = export_official(net, out)
    return Exported(written, cfg.model.backbone, meta.get("global_step", "n/a"), fmt.repository,
                    file)
