"""Typed config of the generator fine-tuning job (``conf/generator/*.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from dms_ray.cli import OUTPUT, TRACKING_URI, Flag
from dms_ray.generator.schedulers import SchedulerKind
from dms_ray.tracking import TrackingConfig
from dms_ray.train.scaling import ScalingConfig

# ``model.pretrained`` values that build a fresh model instead of loading a folder
NEW_TINY = "new:tiny"


@dataclass(frozen=True)
class ModelConfig:
    """pretrained: ``new:tiny`` (fresh tiny preset), ``tiny`` (the bundled model) or an
    SD-family / DMS folder (e.g. ``/models/stable-diffusion-2``, or a URI such as
    ``s3://models/sd2``: read from its local copy on each machine)."""

    pretrained: str = NEW_TINY
    prediction_type: str | None = None  # None = read from the scheduler config
    widen_mode: Literal["copy_half", "zero_cond"] = "copy_half"
    tiny_seed: int = 0
    gradient_checkpointing: bool = False
    # how prompts are tokenised in training (and recorded in dms.json for sampling): auto = the
    # model's own (authors' for a Stable Diffusion folder, dms-ray's for the tiny preset);
    # authors / dms-ray (dms_ray/generator/conventions.py)
    conventions: Literal["auto", "authors", "dms-ray"] = "auto"


@dataclass(frozen=True)
class DataConfig:
    """shards: stereo shard folders (``--data``; several allowed).

    crop: training crop (H, W) in pixels; ``full_frame`` trains on whole frames padded to the
    model's multiple instead (all frames must then share one size).
    """

    shards: tuple[str, ...] = ()
    crop: tuple[int, int] = (64, 128)
    full_frame: bool = False
    mirror_swap: bool = True
    train_split: str = "train"
    val_split: str = "val"
    shuffle_buffer: int = 256


@dataclass(frozen=True)
class TrainConfig:
    """batch_size is per worker and micro-batch; the effective (global) batch is
    ``workers x batch_size x grad_accum`` pairs (each pair gives both directions).

    init_from: start the UNet from another DMS generator (a checkpoint or exported model
    folder, a run's output folder = its newest checkpoint, or a UNet weights file): weights
    only, with a fresh optimiser, EMA and step 0, validated once at step 0. The VAE, text
    encoder and scheduler still come from ``model.pretrained`` (the SD2 folder the source was
    fine-tuned from). Ignored (logged) when the output already holds a checkpoint of the run:
    it resumes. ``model.pretrained`` may itself be a DMS folder (the whole model from it)."""

    max_steps: int = 1000
    batch_size: int = 16
    grad_accum: int = 1
    effective_batch: int | None = None  # if set, checked against the product above
    lr: float = 4e-4
    warmup_steps: int = 50
    lr_decay_start: int | None = None  # linear decay to lr_final at max_steps (None: constant)
    lr_final: float = 0.0
    mixed_precision: Literal["auto", "no", "bf16", "fp16"] = "auto"  # auto: no on CPU, bf16 GPU
    max_grad_norm: float = 1.0
    ema_decay: float = 0.995
    seed: int = 0
    num_threads: int = 2
    log_every: int = 10
    init_from: str = ""  # "" = the UNet of model.pretrained


@dataclass(frozen=True)
class CheckpointConfig:
    every_steps: int = 200
    keep: int = 3
    save_frozen: Literal["auto", "yes", "no"] = "auto"  # auto: VAE/text encoder only for tiny


@dataclass(frozen=True)
class ValConfig:
    every_steps: int = 200
    max_samples: int = 8
    steps: int = 20
    scheduler: SchedulerKind = "ddim"
    seed: int = 0
    views: tuple[str, ...] = ("r_hat", "l_hat", "ll", "rr", "c")


@dataclass(frozen=True)
class GeneratorJobConfig:
    """The whole job. ``name`` + ``output`` identify the run: re-running resumes it."""

    name: str = "dms-generator"
    output: str = ""
    backend: Literal["ray", "local"] = "ray"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    scaling: ScalingConfig = field(default_factory=ScalingConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    val: ValConfig = field(default_factory=ValConfig)
    # tracking_uri None: a SQLite store under ``output``
    tracking: TrackingConfig = field(
        default_factory=lambda: TrackingConfig(experiment="dms-generator"))

    def __post_init__(self) -> None:
        t = self.train
        if t.batch_size < 1 or t.grad_accum < 1 or self.scaling.workers < 1:
            raise ValueError("train.batch_size, train.grad_accum, scaling.workers must be >= 1")
        eff = self.scaling.workers * t.batch_size * t.grad_accum
        if t.effective_batch is not None and t.effective_batch != eff:
            raise ValueError(
                f"train.effective_batch is {t.effective_batch} but scaling.workers "
                f"({self.scaling.workers}) x train.batch_size ({t.batch_size}) x "
                f"train.grad_accum ({t.grad_accum}) = {eff}"
            )

    @property
    def global_batch(self) -> int:
        return self.scaling.workers * self.train.batch_size * self.train.grad_accum


# Command-line flags of the job, each next to the config key it sets (dms_ray.cli).
FLAGS = (Flag("data.shards", "stereo shard folder(s), comma-separated", name="data"), OUTPUT,
         TRACKING_URI, Flag("train.max_steps", "train until this global step"),
         Flag("model.pretrained", "Stable Diffusion 2 folder (or a DMS model folder) the "
              "model is built from: VAE, text encoder, UNet; new:tiny / tiny for the tiny "
              "preset", name="pretrained", metavar="PATH"),
         Flag("train.init_from", "start the UNet from this generator checkpoint / model / "
              "run folder or weights file: weights only, step 0, fresh optimiser and EMA (a "
              "re-run with a checkpoint in --output resumes instead)", metavar="PATH"),
         Flag("backend", "ray (Ray Train) or local (this process)"),
         Flag("scaling.workers", "Ray Train workers"))
