"""The generation job's settings and plan, decided before anything is generated (no Ray).

- :class:`GenerateConfig`: ``jobs/generate.py``'s settings (``conf/generate/*.yaml``); the view
  list is parsed once, here, into :class:`~dms_ray.views.ViewSpec` s (``cfg.specs``).
- :func:`params_key`: the identity of one view's recipe (same key = same pixels), the resume key.
- :func:`plan_work`: per sample, the views still missing from ``OUTPUT/views``; a folder holding
  the same views made with other parameters is refused unless ``overwrite``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Literal

from dms_ray.cli import OUTPUT, TRACKING_URI, Flag
from dms_ray.data.shards import ShardError
from dms_ray.generator.conventions import DMS_RAY, Conventions, check_pad_to
from dms_ray.generator.conventions import resolve as resolve_conventions
from dms_ray.generator.fast import SamplerOptions
from dms_ray.generator.schedulers import SchedulerKind
from dms_ray.tracking import TrackingConfig
from dms_ray.views import ViewSpec, parse_views


@dataclass(frozen=True)
class GenerateConfig:
    """``jobs/generate.py`` settings (conf/generate/*.yaml)."""

    input: str = ""  # stereo shards folder, or a dataset folder (see ``dataset``)
    dataset: str = "auto"  # "auto", "shards", "sample", or a layout name from dms_ray.data.layouts
    split: str | None = None  # layout split filter (e.g. "training")
    output: str = ""
    # "tiny" (bundled), a DMS model folder, or a Stable Diffusion folder with ``unet``
    model: str = "tiny"
    # a DMS UNet folder used with ``model``'s other components (the authors' released weights:
    # PATH, PATH/unet or PATH/unet/unet holds its config.json); "" = the model's own UNet
    unet: str = ""
    widen: bool = False  # sample from a plain SD folder's widened (untrained) UNet: tests only
    # auto: what the model records (dms.json), else the authors' (dms_ray/generator/
    # conventions.py); authors / dms-ray force one set
    conventions: Literal["auto", "authors", "dms-ray"] = "auto"
    # the authors' padded size [H, W] (KITTI 384x1248, SceneFlow 576x960, Sintel 440x1024);
    # empty = the next multiple of the model's latent multiple (64 for SD2). authors only
    pad_to: tuple[int, ...] = ()
    views: tuple[str, ...] = ("ll", "rr", "c")
    # The bundled model's fastest setting within 0.3 dB of DDIM / DDPM at the paper's 32 steps
    # (benchmarks/solver_study.py; its model card). kitti / sceneflow / sintel.yaml keep the
    # paper's DDPM recipes for SD2 checkpoints, which that study does not cover.
    steps: int = 28
    scheduler: SchedulerKind = "unipc"
    seed: int = 0
    batch_size: int = 4  # samples per work unit: one Ray block, one actor call, one Parquet part
    unet_batch: int = 16  # max views per UNet forward
    actors: Literal["auto"] | int = "auto"  # auto: one per GPU, else what the CPUs allow
    # CPUs of each actor. auto: 1 beside a GPU; on a CPU-only cluster with actors=auto, a node's
    # CPUs less decode_cpus shared by one 1-thread actor per core (fewer, with more threads,
    # for few work units or when the node's memory holds fewer models); with actors=N, 1 each
    cpus_per_actor: Literal["auto"] | float = "auto"
    decode_cpus: float = 0.5  # CPU of each decode task (kept free beside the actors)
    threads: int = 0  # torch threads of each actor (0 = its CPUs, rounded up)
    # early: start the actors (their model load inside) once the input is listed, while the
    # driver scans OUTPUT and plans; after_plan: only once the plan has work (a re-run with
    # nothing left to do then starts no actor and holds no GPU)
    start_actors: Literal["early", "after_plan"] = "early"
    limit: int = 0  # 0 = all samples
    png_tree: bool = False  # also write OUTPUT/png/<view>/<sample_id>.png
    pictures: int = 4  # contact sheets for the first N samples (0 = none)
    strict: bool = False
    overwrite: bool = False
    tracking: TrackingConfig = field(default_factory=lambda: TrackingConfig(experiment="dms-generate"))
    # the sampler's fast path (precision, channels-last, compile, tiled VAE); defaults = reference
    sampler: SamplerOptions = field(default_factory=SamplerOptions)

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError("steps must be >= 1")
        if self.batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        if self.actors != "auto" and self.actors < 0:
            raise ValueError("actors must be 'auto' or >= 1")
        if (self.cpus_per_actor != "auto" and self.cpus_per_actor < 0) or not 0 < self.decode_cpus <= 1:
            raise ValueError("cpus_per_actor must be 'auto' or >= 0 and decode_cpus in (0, 1]")
        if self.threads < 0:
            raise ValueError("threads must be >= 0 (0 = the actor's CPUs)")
        check_pad_to(self.pad_to)
        if self.unet and self.model == "tiny":
            raise ValueError("unet: give --model the Stable Diffusion folder the UNet goes with")
        real = [v.name for v in self.specs.values() if not v.is_generated]  # parses: a bad name fails here
        if real:
            raise ValueError(f"views {real} are real views, not generated ones")

    @cached_property
    def specs(self) -> dict[str, ViewSpec]:
        """The requested views by name, in the order given (parsed once)."""
        return {v.name: v for v in parse_views(self.views)}


def params_key(generator_id: str, spec: ViewSpec, steps: int, scheduler: str, seed: int,
               sampler: str = "", conventions: str = "") -> str:
    """Identity of one generated view's recipe: same key = same pixels (up to float rounding).

    ``sampler``: ``SamplerOptions.pixel_key()`` (reduced precision, tiled VAE), so a resumed
    run never mixes bf16 and fp32 views of one recipe; "" (fp32, whole images) adds nothing.
    ``conventions``: :func:`conventions_key` ("" for dms-ray's, whose keys predate it)."""
    recipe = [generator_id, spec.source, spec.prompt, round(spec.rescale, 9), steps, scheduler,
              seed]
    extra = [sampler] if sampler else []
    if conventions:
        extra = [sampler, conventions]
    text = json.dumps(recipe + extra)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_conventions(cfg: GenerateConfig) -> Conventions:
    """The conventions the run samples with, from config files only (the actors' model gets
    the same: :func:`dms_ray.generator.conventions.resolve` of what the model records)."""
    from dms_ray.generator.folders import recorded_conventions

    folder = model_folder(cfg.model)
    return resolve_conventions(cfg.conventions, recorded_conventions(folder, unet_folder(cfg.unet)))


def conventions_key(conv: Conventions, pad_to: tuple[int, ...]) -> str:
    """The conventions' part of :func:`params_key`: "" for dms-ray's (so the keys of views made
    before conventions existed still match), else the name and the padded size."""
    if conv.name == DMS_RAY:
        return ""
    return f"{conv.name}:{'x'.join(str(v) for v in pad_to) or 'multiple'}"


def view_keys(cfg: GenerateConfig, gen_id: str, conv: Conventions | None = None
              ) -> dict[str, str]:
    """View name -> :func:`params_key` for every requested view."""
    sampler = cfg.sampler.pixel_key()
    ckey = conventions_key(conv or run_conventions(cfg), cfg.pad_to)
    return {n: params_key(gen_id, s, cfg.steps, cfg.scheduler, cfg.seed, sampler, ckey)
            for n, s in cfg.specs.items()}


def model_folder(name: str) -> Path:
    """The folder of generator ``name``: the bundled model for ``tiny``, else the path (a URI:
    its local copy, :func:`dms_ray.data.storage.local_copy`)."""
    from dms_ray.data import storage
    from dms_ray.generator.folders import ASSETS

    return ASSETS / "tiny" if name == "tiny" else storage.local_copy(name)


def unet_folder(unet: str) -> str | None:
    """A separate UNet folder as a local path (a URI: its local copy); None when there is none."""
    from dms_ray.data import storage

    return str(storage.local_copy(unet)) if unet else None


def model_bytes(name: str, unet: str = "") -> float:
    """Memory one actor's model takes, estimated without loading it: twice its weight files
    (fp16 files load as fp32; fp32 files leave the same again for activations), counting every
    component it loads (a linked folder, a base model's, a separate ``unet``)."""
    from dms_ray.generator.folders import weight_bytes

    return 2.0 * weight_bytes(model_folder(name), unet_folder(unet))


def generator_id(name: str, unet_path: str = "") -> str:
    """A stable id for a generator checkpoint, from its UNet files (names, sizes, first MiB),
    without loading the weights: "tiny-<digest>" or "<folder name>-<digest>" (with a separate
    ``unet_path``: that UNet's files and its folder's name)."""
    from dms_ray.data import storage

    folder = model_folder(name)
    label = "tiny" if name == "tiny" else storage.name(name)  # a URI's own name, not its copy's
    unet = folder / "unet"
    if unet_path:
        from dms_ray.generator.folders import ModelLoadError, unet_dir

        copy = storage.local_copy(unet_path)  # the path itself, or a URI's copy (one fetch)
        try:
            unet = unet_dir(copy)
        except ModelLoadError as exc:
            raise FileNotFoundError(str(exc)) from exc
        folder = copy.expanduser().resolve()
        label = storage.name(unet_path) if storage.is_uri(unet_path) else folder.name
    elif not (unet / "config.json").is_file() and (unet / "unet" / "config.json").is_file():
        unet = unet / "unet"
    if not unet.is_dir():
        raise FileNotFoundError(f"{folder}: no unet/ folder (not a DMS checkpoint)")
    h = hashlib.sha256()
    for f in sorted(unet.iterdir()):
        if f.is_file():
            h.update(f.name.encode())
            h.update(str(f.stat().st_size).encode())
            with f.open("rb") as fh:
                h.update(fh.read(1 << 20))
    return f"{label}-{h.hexdigest()[:12]}"


def existing_views(views_dir: Path | str) -> dict[tuple[str, str], str]:
    """(sample_id, view) -> params_key of what ``views_dir`` already holds."""
    from dms_ray.generate.outputs import views_on_disk

    return {pair: keys[0] for pair, keys in views_on_disk(views_dir).items()}


def work_units(sample_ids: list[str], batch_size: int,
               pixels: Mapping[str, int] | None = None) -> list[list[str]]:
    """The samples to do in units: each unit is one Ray block, one actor call and one Parquet
    part, so every actor gets work and a failure re-runs one unit only.

    Without ``pixels``: ``batch_size`` samples per unit, in input order. With ``pixels``
    (``H x W`` per sample, from the shard rows), units are sized by cost: at most
    ``batch_size`` samples and at most ``batch_size`` times the median sample's pixels (a
    sample larger than that is a unit of its own), and the units are handed out largest
    first, so a large sample does not start last and leave the other actors idle behind it.
    """
    if not pixels:
        return [sample_ids[i:i + batch_size] for i in range(0, len(sample_ids), batch_size)]
    sizes = sorted(pixels[s] for s in sample_ids) or [1]
    budget = batch_size * max(1, sizes[len(sizes) // 2])
    units: list[list[str]] = []
    cost: list[int] = []
    for sid in sample_ids:
        p = pixels[sid]
        if not units or len(units[-1]) >= batch_size or cost[-1] + p > budget:
            units.append([])
            cost.append(0)
        units[-1].append(sid)
        cost[-1] += p
    order = sorted(range(len(units)), key=lambda i: -cost[i])  # stable: ties keep input order
    return [units[i] for i in order]


@dataclass
class Plan:
    """What the run will do, decided on the driver before anything is generated."""

    todo: dict[str, list[str]]  # sample_id -> names of views still to generate
    skipped: list[str]  # samples whose requested views are all written
    errors: list[dict[str, str]]  # problems found while listing (unreadable shard files, …)
    inputs: int


def plan_work(sample_ids: list[str], keys: dict[str, str], have: dict[tuple[str, str], str],
              overwrite: bool, output: Path) -> Plan:
    """Decide per sample which views are missing; refuse to mix recipes without ``overwrite``."""
    todo: dict[str, list[str]] = {}
    skipped: list[str] = []
    conflicts = []
    for sid in sample_ids:
        missing = []
        for name, key in keys.items():
            old = have.get((sid, name))
            if old is None:
                missing.append(name)
            elif old != key:
                conflicts.append((sid, name))
        if missing:
            todo[sid] = missing
        else:
            skipped.append(sid)
    if conflicts and not overwrite:
        sid, name = conflicts[0]
        raise ShardError(
            f"{output}/views already holds {len(conflicts)} view(s) made with other parameters "
            f"(e.g. {name!r} of {sid!r}); use another --output, or --overwrite to replace them"
        )
    return Plan(todo, skipped, [], len(sample_ids))


# Command-line flags of the job, each next to the config key it sets (dms_ray.cli).
FLAGS = (
    Flag("input", "stereo shards folder, a dataset folder (with --dataset), or a bundled sample "
         "name: default, motorcycle, synthetic"),
    Flag("dataset", "auto (shards, a sample name, or left/ + right/ folders), shards, sample, or a "
         "layout: generic, kitti2012, kitti2015, kitti_raw, flyingthings3d, sintel, middlebury2014"),
    OUTPUT, TRACKING_URI,
    Flag("model", "'tiny' (bundled), a DMS model folder, or a Stable Diffusion 2 folder with "
         "--unet"),
    Flag("unet", "a DMS UNet folder (the authors' released weights; PATH, PATH/unet or "
         "PATH/unet/unet) used with --model's VAE, text encoder, tokenizer and scheduler",
         metavar="PATH"),
    Flag("widen", "allow a plain Stable Diffusion --model without --unet: its UNet widened, "
         "untrained (for tests)", switch=True),
    Flag("conventions", "auto (the model's recorded ones, else the authors'), authors or "
         "dms-ray: prompt tokens, padding, rescale order, uint8 rounding"),
    Flag("pad_to", "authors' conventions: pad every frame with zeros to H,W (KITTI 384,1248; "
         "SceneFlow 576,960; Sintel 440,1024); default the next multiple of 64", metavar="H,W"),
    Flag("views", "comma-separated views: names ll,rr,c,t13,t23,ll*,rr* (ll*/rr*: X = 0.5, "
         "s = -2 / 3), positions 0.75 / p-3, or recipes SOURCE SIGN xX: l+x2 (= c: left, to "
         "right, X = 2), r+x0.5 (= rr*), l-x0.5 (= ll*), any X > 0"),
    Flag("steps", "sampling steps (paper: 32 KITTI, 50 SceneFlow / Sintel)"),
    Flag("scheduler", "ddim, ddpm (the paper's), dpmpp (DPM-Solver++ 2M) or unipc (UniPC); "
         "see the model card for the tiny model's solver study"),
    Flag("seed", "base seed; each (sample, view) derives its own"), Flag("limit", "only the first N samples"),
    Flag("start_actors", "early (start the actors and their model load while the driver plans) "
         "or after_plan (only once the plan has work)"),
    Flag("png_tree", "also write OUTPUT/png/<view>/<sample_id>.png", switch=True),
    Flag("strict", "exit 1 when any sample failed", switch=True),
    Flag("overwrite", "replace earlier outputs", switch=True),
    Flag("sampler.precision", "UNet / VAE precision: fp32 (reference), bf16 or fp16 (GPU); "
         "latents and scheduler step stay fp32"),
    Flag("sampler.channels_last", "UNet / VAE in channels-last memory format", switch=True),
    Flag("sampler.compile", "torch.compile the UNet (the first batch of each size compiles)",
         switch=True),
    Flag("sampler.vae_tile", "VAE encode / decode in tiles of this many pixels, blended over "
         "sampler.vae_tile_overlap (0 = whole images; e.g. 512 for KITTI's x2 centre view)"),
)
