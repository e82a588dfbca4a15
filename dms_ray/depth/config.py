"""The stage-2 (depth) job's config: :class:`DepthConfig` and its sections (``conf/depth/*.yaml``).

Plain frozen dataclasses (no torch, no Ray), loaded with :func:`dms_ray.config.load_config`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from dms_ray.cli import OUTPUT, TRACKING_URI, Flag
from dms_ray.tracking import TrackingConfig
from dms_ray.train.scaling import ScalingConfig
from dms_ray.views import ViewSpec, parse_views

ORACLE = "oracle"


@dataclass(frozen=True)
class DataConfig:
    """path: stereo shards (folder or ``.parquet``); views: a generated-view folder, or
    ``oracle`` (the synthetic set's rendered columns); use: the views in the loss (names or
    positions, ``r`` = the real right image); crop: training crop (h, w), ``null`` = full
    frames; max_val: validation frames (0 = all); val_path: validation shards from another
    folder (e.g. ``kitti_eigen`` shards of the Eigen test split), "" = ``path``."""

    path: str = ""
    views: str = ORACLE
    use: tuple[str | float, ...] = ("r",)
    train_split: str = "train"
    val_split: str = "val"
    crop: tuple[int, int] | None = (64, 128)
    max_val: int = 16
    shuffle_buffer: int = 64
    val_path: str = ""

    def __post_init__(self) -> None:
        specs = tuple(parse_views([str(u) for u in self.use]))
        if any(s.name == "l" for s in specs):
            raise ValueError("data.use: 'l' (the left image itself) cannot supervise disparity")
        if self.crop is not None and min(self.crop) < 8:
            raise ValueError(f"data.crop {self.crop}: need at least 8x8")
        # parsed once; an attribute, not a field (to_dict / YAML / MLflow params never see it)
        object.__setattr__(self, "_specs", specs)

    @property
    def specs(self) -> tuple[ViewSpec, ...]:
        """``use`` parsed into view specs (in the order given)."""
        return self._specs  # type: ignore[attr-defined]


@dataclass(frozen=True)
class ModelConfig:
    """backbone: a registered name or ``package.module:callable``; tiny: start from the
    backbone's tiny preset (CPU tests, debug); kwargs: builder arguments (override the preset);
    max_disp: px at input resolution (paper 192), given to registered builders; init_weights: a
    local state dict (.pt / .pth / .safetensors; torchvision ResNet-18 keys for monodepth2's
    encoder) to start from, "" = random init. Nothing is downloaded."""

    backbone: str = "stereonet"
    tiny: bool = False
    kwargs: dict[str, Any] = field(default_factory=dict)
    max_disp: float = 192.0
    init_weights: str = ""

    def __post_init__(self) -> None:
        if "max_disp" in self.kwargs:
            raise ValueError("model.kwargs.max_disp: set model.max_disp instead")
        if self.max_disp <= 0:
            raise ValueError(f"model.max_disp must be > 0, got {self.max_disp}")


@dataclass(frozen=True)
class TrainConfig:
    """batch_size is per worker (global = batch_size x workers). max_steps 0 = epochs x steps
    per epoch. eval_every / checkpoint_every in steps (0 = only at the end). amp: auto (fp16 +
    GradScaler on CUDA, off on CPU), fp16, bf16, no.

    init_from: start from another run's whole network (a checkpoint folder of this job, a
    run's output folder = its newest checkpoint, or a weights file): weights only, with a
    fresh optimiser and schedule at step 0, validated once at step 0. Ignored (logged) when
    the output already holds a checkpoint: the run resumes. Not ``model.init_weights``, which
    is a backbone's pretrained weights (e.g. ImageNet ResNet-18 for monodepth2's encoder)."""

    batch_size: int = 8
    lr: float = 1e-4
    min_lr_ratio: float = 0.0
    warmup_steps: int = 0
    weight_decay: float = 0.0
    max_steps: int = 0
    epochs: int = 0
    grad_clip: float = 1.0
    amp: str = "auto"
    seed: int = 0
    eval_every: int = 0
    checkpoint_every: int = 0
    keep_last: int = 2
    log_every: int = 10
    num_threads: int = 0  # torch threads per worker; 0 = leave as is
    init_from: str = ""  # "" = start from model.init_weights / random init

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.lr <= 0 or self.keep_last < 1:
            raise ValueError("train.batch_size >= 1, train.lr > 0 and train.keep_last >= 1")
        if self.max_steps < 0 or self.epochs < 0:
            raise ValueError("train.max_steps and train.epochs must be >= 0")
        if self.amp not in ("auto", "fp16", "bf16", "no"):
            raise ValueError(f"train.amp must be auto, fp16, bf16 or no, got {self.amp!r}")


@dataclass(frozen=True)
class DepthEvalOptions:
    """How depth is scored (Monodepth2's ``evaluate_depth.py``): eigen_crop, the Garg crop of
    the Eigen evaluation; min_depth / max_depth, valid ground truth and the clip of the
    prediction (1e-3, 80 m); median_scaling, each prediction scaled by median(gt) /
    median(pred) (off: a stereo-trained network predicts metric depth; Monodepth2 scales only
    its monocular-trained models)."""

    eigen_crop: bool = True
    min_depth: float = 1e-3
    max_depth: float = 80.0
    median_scaling: bool = False

    def __post_init__(self) -> None:
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError(f"depth metrics (eval.min_depth / eval.max_depth): need 0 < "
                             f"min_depth < max_depth, got {self.min_depth}, {self.max_depth}")


@dataclass(frozen=True)
class EvalConfig(DepthEvalOptions):
    """pictures: validation frames drawn per evaluation; the depth scoring options are
    :class:`DepthEvalOptions` (its fields are this section's too: ``eval.eigen_crop``, …).

    Depth (the monocular protocol, Table 7 of the DMS paper): frames with ``depth_gt`` (the
    ``kitti_eigen`` layout: Velodyne ground truth) always get the depth metrics; ``depth`` also
    turns the disparity ground truth of other frames into depth. Predicted depth = f·B /
    predicted disparity, with f·B the frame's own ``focal_baseline`` (from its calibration),
    else ``focal_baseline`` here (px·m, KITTI about 721 px x 0.54 m).
    """

    pictures: int = 1
    depth: bool = False
    focal_baseline: float = 389.34

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.focal_baseline > 0:
            raise ValueError(f"eval.focal_baseline must be > 0, got {self.focal_baseline}")


@dataclass(frozen=True)
class LossConfig:
    """Self-supervised loss (DMS Eq. 3 + Monodepth2).

    alpha: SSIM weight of the photometric error (0.85).
    smoothness: weight of the edge-aware smoothness at scale 0 (Monodepth2: 1e-3).
    automask: Monodepth2 identity auto-masking.
    scales: how many of the backbone's ``disp_scales`` enter the loss (1 = full resolution only).
    sequence_gamma: backbones with several iterates (RAFT-Stereo's GRU steps, GwcNet's
        hourglasses in training mode) add ``gamma**(N-1-i)``-weighted full-resolution losses of
        the earlier iterates (RAFT-Stereo's sequence loss); 0 = only the final output.
    scale_weighting: ``equal`` (Monodepth2: the scales are averaged) or ``halving`` (scale i
        weighted 0.5**i).
    kind: ``dms_min`` (the DMS per-pixel minimum over the views used) or ``pasmnet`` (PASMnet's
        own published losses — photometric with the valid mask, smoothness, PAM photometric /
        cycle / smoothness — where, when the batch has further views, the DMS minimum over all
        of them replaces the photometric term, so r counts once); ``pasmnet`` needs the
        pasmnet backbone and ``r`` among the views.
    clamp_disp: pass the network's outputs through a straight-through clamp to
        ``[0, model.max_disp]`` (each scale at its own resolution) before the loss. The networks
        return their published, unclamped output; the clamp is a training-time choice that
        keeps the warping loss inside the image band (on by default, as dms-ray has always
        trained). Evaluation and exported networks see the unclamped output.
    """

    alpha: float = 0.85
    smoothness: float = 1e-3
    automask: bool = False
    scales: int = 4
    sequence_gamma: float = 0.9
    scale_weighting: Literal["equal", "halving"] = "equal"
    kind: Literal["dms_min", "pasmnet"] = "dms_min"
    clamp_disp: bool = True

    def __post_init__(self) -> None:
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"loss.alpha must be in [0, 1], got {self.alpha}")
        if self.scales < 1:
            raise ValueError(f"loss.scales must be >= 1, got {self.scales}")
        if self.smoothness < 0 or not 0.0 <= self.sequence_gamma <= 1.0:
            raise ValueError("loss.smoothness must be >= 0 and loss.sequence_gamma in [0, 1]")


@dataclass(frozen=True)
class AugmentConfig:
    """Monodepth2 colour augmentation: with probability ``prob`` per sample, brightness,
    contrast and saturation factors in ``[1 - x, 1 + x]`` and a hue rotation of up to ``hue``
    turns, identical for every image of the sample.

    target: ``"network"`` (Monodepth2: only the network's inputs are jittered, the photometric
    loss compares the originals) or ``"all"`` (every image, loss included).
    """

    prob: float = 0.5
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.1
    target: str = "network"

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"augment.prob must be in [0, 1], got {self.prob}")
        if self.target not in ("network", "all"):
            raise ValueError(f"augment.target must be 'network' or 'all', got {self.target!r}")
        if min(self.brightness, self.contrast, self.saturation, self.hue) < 0:
            raise ValueError("augment factors must be >= 0")


@dataclass(frozen=True)
class DepthConfig:
    """``jobs/train_depth.py`` settings (``conf/depth/*.yaml``)."""

    name: str = "depth"
    output: str = ""
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    scaling: ScalingConfig = field(default_factory=ScalingConfig)
    tracking: TrackingConfig = field(default_factory=lambda: TrackingConfig(experiment="dms-depth"))

    @property
    def view_specs(self) -> tuple[ViewSpec, ...]:
        """The views in the loss (``data.use``, parsed once by :class:`DataConfig`)."""
        return self.data.specs


__all__ = [
    "ORACLE", "AugmentConfig", "DataConfig", "DepthConfig", "EvalConfig", "LossConfig",
    "ModelConfig", "ScalingConfig", "TrackingConfig", "TrainConfig",
]


# Command-line flags of the job, each next to the config key it sets (dms_ray.cli).
FLAGS = (Flag("data.path", "stereo shards folder (train/val splits)", name="data"),
         Flag("data.views", "generated-view folder (OUTPUT/views of generate.py) or 'oracle'", name="views"),
         Flag("data.use", "views in the loss, e.g. r,ll,rr,c or positions (r = right)", name="use"),
         Flag("model.backbone", "stereonet, pasmnet, raft_stereo, gwcnet, monodepth2, or pkg.mod:fn"),
         OUTPUT, TRACKING_URI, Flag("train.max_steps", "training steps (0 = from train.epochs)"),
         Flag("train.init_from", "start from this run's checkpoint folder / output folder / "
              "weights file: weights only, step 0, fresh optimiser (a re-run with a checkpoint "
              "in --output resumes instead); model.init_weights is a backbone's pretrained "
              "weights", metavar="PATH"),
         Flag("scaling.workers", "Ray Train workers"))

# the evaluation's flags (the eval section)
EVAL_FLAGS = (Flag("data.val_path", "validation shards from another folder (default: --data), "
                   "e.g. kitti_eigen shards of the Eigen test split", name="val-data"),
              Flag("eval.eigen_crop", "depth metrics inside the Garg crop of the Eigen "
                   "evaluation (true/false)", name="eval-crop"),
              Flag("eval.max_depth", "depth cap in metres (Eigen protocol: 80)", name="eval-max-depth"),
              Flag("eval.median_scaling", "scale each predicted depth by median(gt)/median(pred)",
                   name="median-scaling", switch=True))
FLAGS = FLAGS + EVAL_FLAGS
