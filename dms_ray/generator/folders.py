"""Model folders read from their config files only (no torch, no weights): which folder holds
each component, the UNet's channels, the conventions a model records, and its weight bytes.

Layouts accepted (docs/DESIGN.md, "Generator model folders"):

- a DMS folder written by dms-ray: ``dms.json`` beside ``unet/`` and, unless it names a
  ``base_model`` (absolute, or relative to the folder holding ``dms.json``), the other
  components;
- a Stable Diffusion folder (``unet/ vae/ text_encoder/ tokenizer/ scheduler/``) plus a separate
  DMS UNet folder (``unet=``): the authors' released weights are a diffusers UNet folder used
  with Stable Diffusion 2 (Magicboomliu/DMS loads them with ``subfolder="unet"``, so a download
  may hold ``unet/`` or ``unet/unet/``: both are found);
- a Stable Diffusion folder alone: its UNet has ``C`` input channels, not ``2C``; loading it
  for sampling is an error unless widening is asked for (an untrained widened UNet makes noise).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from dms_ray.generator import conventions as conv

COMPONENTS: tuple[str, ...] = ("unet", "vae", "text_encoder", "tokenizer", "scheduler")
DMS_FILE = "dms.json"
DMS_FORMAT = "dms-ray-generator"
WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt")
#: The bundled assets (``ASSETS / "tiny"``: the tiny generator). Here, not in ``model``: the job's
#: driver finds the bundled model without importing torch and diffusers (5 s on 2 cores).
ASSETS = Path(__file__).resolve().parent.parent / "assets"


class ModelLoadError(ValueError):
    """A model folder that cannot be loaded as an SD-family or DMS generator."""


def read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelLoadError(f"{path}: unreadable JSON: {exc}") from exc


def _marker(name: str) -> str:
    return {"tokenizer": "tokenizer_config.json", "scheduler": "scheduler_config.json"}.get(
        name, "config.json")


def _candidates(root: Path, name: str) -> tuple[Path, ...]:
    # a UNet downloaded for ``from_pretrained(path, subfolder="unet")`` may sit one level deeper
    return (root / name, root / name / name) if name == "unet" else (root / name,)


def component_dir(folder: Path, name: str, base: Path | None) -> Path:
    """``folder/name`` or, for a DMS checkpoint that omits it, ``base/name``."""
    for root in (folder, base):
        if root is None:
            continue
        for cand in _candidates(root, name):
            if (cand / _marker(name)).is_file():
                return cand
    where = f"{folder}" + (f" (nor its base model {base})" if base else "")
    raise ModelLoadError(
        f"{where}: missing model component {name!r} (expected {name}/{_marker(name)}); an "
        f"SD-family folder needs {', '.join(COMPONENTS)}"
    )


def unet_dir(path: str | Path) -> Path:
    """The UNet folder ``path`` names: itself, ``path/unet`` or ``path/unet/unet`` (the first
    holding a ``config.json`` of a UNet)."""
    p = Path(path).expanduser()
    if not p.is_dir():
        raise ModelLoadError(f"unet {str(path)!r}: no such folder")
    for cand in (p, p / "unet", p / "unet" / "unet"):
        cfg = cand / "config.json"
        if cfg.is_file() and read_json(cfg).get("_class_name", "UNet2DConditionModel").startswith(
                "UNet"):
            return cand
    raise ModelLoadError(f"unet {str(path)!r}: no UNet config.json in it, in unet/ or in "
                         f"unet/unet/ (a diffusers UNet2DConditionModel folder)")


def base_model_dir(info: dict[str, Any], dms_folder: Path) -> Path | None:
    """``dms.json``'s ``base_model``, relative to the folder holding ``dms.json``."""
    if not info.get("base_model"):
        return None
    base = Path(str(info["base_model"])).expanduser()
    if not base.is_absolute():
        base = dms_folder / base
    return base if base.is_dir() else None


def _latent_channels(vae_cfg: dict[str, Any]) -> int:
    if vae_cfg.get("_class_name") == "PixelUnshuffleVAE":
        return int(vae_cfg.get("in_channels", 3)) * int(vae_cfg.get("factor", 4)) ** 2
    return int(vae_cfg.get("latent_channels", 4))


def inspect_model_folder(folder: str | Path, unet: str | Path | None = None
                         ) -> tuple[dict[str, Any], dict[str, Path], int, int]:
    """Check a model folder from its config files only (cheap: no weights are read).

    ``unet``: a separate UNet folder (the authors' released weights) used instead of the
    folder's own. Returns ``(the DMS record or {}, component paths, latent channels, UNet
    in_channels)``; raises :class:`ModelLoadError` naming a missing component or a wrong
    channel count. The record is the ``dms.json`` of the model folder, or with ``unet`` the
    one beside that UNet folder (a dms-ray model's ``unet/``), else ``{}``.
    """
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise ModelLoadError(f"{folder}: no such model folder")
    dms_path = folder / DMS_FILE
    info = read_json(dms_path) if dms_path.is_file() else {}
    base = base_model_dir(info, folder)
    paths = {name: component_dir(folder, name, base) for name in COMPONENTS if name != "unet"}
    if unet:
        paths["unet"] = unet_dir(unet)
        beside = paths["unet"].parent / DMS_FILE
        info = read_json(beside) if beside.is_file() else {}
    else:
        paths["unet"] = component_dir(folder, "unet", base)
    paths = {name: paths[name] for name in COMPONENTS}
    c = _latent_channels(read_json(paths["vae"] / "config.json"))
    c_in = int(read_json(paths["unet"] / "config.json").get("in_channels", -1))
    if (info or unet) and c_in != 2 * c:
        what = "DMS checkpoint UNet" if info else "unet"
        raise ModelLoadError(
            f"{paths['unet']}: {what} has {c_in} input channels, expected {2 * c} "
            f"(2 x {c} latent channels: cat(z_ref, z_t))"
        )
    if not info and c_in not in (c, 2 * c):
        raise ModelLoadError(
            f"{paths['unet']}: UNet has {c_in} input channels; an SD-family UNet has {c} "
            f"(the VAE's latent channels), a DMS UNet {2 * c}"
        )
    return info, paths, c, c_in


def recorded_conventions(folder: str | Path, unet: str | Path | None = None) -> str | None:
    """The conventions the model (its UNet's folder) records, from config files only."""
    return conv.recorded(inspect_model_folder(folder, unet)[0])


def weight_bytes(folder: str | Path, unet: str | Path | None = None) -> int:
    """Bytes of the weight files of every component the model loads: linked folders and the
    components a DMS checkpoint takes from its base model included (each folder once). A
    folder that does not inspect as a model counts the weight files under it (links
    followed); loading it fails later, with its reason."""
    try:
        roots = list(inspect_model_folder(folder, unet)[1].values())
    except ModelLoadError:
        roots = [Path(folder), *([Path(unet)] if unet else [])]
    total, seen = 0, set()
    for path in roots:
        real = os.path.realpath(path)
        if real in seen:
            continue
        seen.add(real)
        for root, _dirs, files in os.walk(real, followlinks=True):
            for f in files:
                if f.endswith(WEIGHT_SUFFIXES):
                    p = os.path.join(root, f)
                    if os.path.isfile(p):
                        total += os.path.getsize(p)
    return total
