"""Reproduction settings: view lists, table rows, page sections, the paper's figures, the
:class:`ReproduceConfig` dataclass with its ``quick`` / ``full`` presets and :func:`make_config`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dms_ray.config import deep_merge, from_dict, parse_overrides, read_yaml

EXPERIMENT = "dms-reproduce"
WORK_MARKER = ".dms-reproduce"
EVAL_VIEWS = ("r_hat", "l_hat", "ll", "c", "rr", "t13", "t23", "ll_star", "rr_star")
TRAIN_VIEWS = ("ll", "rr", "c", "t13", "t23", "ll_star", "rr_star")  # for the training scenes
SGM_EXTRA = {"ll": -1.0, "rr": 2.0, "c": 0.5}  # the paper's extra views for SGM + DMS
# (label, views in the loss) — the paper's Table 5 rows and the supplementary rescale-X rows.
ABLATION_ROWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("r (baseline)", ("r",)), ("+ll+rr", ("r", "ll", "rr")), ("+c", ("r", "c")),
    ("+ll+rr+c", ("r", "ll", "rr", "c")))
RESCALE_ROWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("r (baseline)", ("r",)), ("X=0.5 (s=-2, 3)", ("r", "ll_star", "rr_star")),
    ("X=1 (s=-1, 2)", ("r", "ll", "rr")),
    ("X=1.5 (s=2/3)", ("r", "t23")), ("X=2 (s=1/2)", ("r", "c")),
    ("X=3 (s=1/3)", ("r", "t13")), ("all X", ("r", "ll_star", "rr_star", "ll", "rr", "t23", "c", "t13")))
METRICS = ("epe_all", "epe_occ", "epe_oof", "px3_all", "px3_occ", "px3_oof")
# SGM + DMS: the paper's per-pixel minimum over views and this project's visible_mean
# (``dms_ray.baselines.sgm``), each with oracle and generated extra views.
SGM_RULES = ("min", "visible_mean")

# Section headers of RESULTS.md (tests check that every one is there).
SECTIONS: dict[str, str] = {
    "run": "## How this page was made",
    "verdicts": "## Which of the paper's claims held here",
    "views": "## 1. Generated-view quality (paper Table 2 and its CARLA table)",
    "ablation": "## 2. Views in the loss (paper Table 5)",
    "ceiling": "## 2b. How far EPE All can move when views help only where r cannot see",
    "rescale": "## 3. Rescale X (paper supplementary)",
    "holes": "## 1b. Generated-view quality where the source cannot see (holes)",
    "sgm": "## 4. SGM vs SGM + DMS (paper Table 6 idea)",
    "middlebury": "## 5. Real Middlebury pair: this project's SGM vs OpenCV StereoSGBM",
    "notes": "## How this differs from the paper",
}

class ReproduceError(ValueError):
    """A setting or work folder the reproduction cannot use."""


# --------------------------------------------------------------------------------------------
# settings
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReproduceConfig:
    """What one reproduction runs. Presets: :data:`PRESETS` (``quick`` for CI, ``full``).

    height, width: scene size (the tiny generator was trained at 64x128).
    num_eval: held-out scenes every section is scored on.
    num_train_scenes: scenes rendered for stage-2 training (seed ``scene_seed``; one in ten is
        a "val" row, never trained on).
    model: generator, ``tiny`` or a model folder; gen_*: sampler settings (seeded per item).
    backbones: stage-2 networks for the view ablation; rescale_backbone: the one for section 3
        (default: the first).
    generated_rows: the labels of the rows (of either table, :data:`ABLATION_ROWS` /
        :data:`RESCALE_ROWS`) also trained on generated views; ``all`` = every row. Every row
        is trained on oracle views. Only the views these rows use are generated for training.
    rescale_rows: the rescale-X rows trained (their labels; ``all`` = every row); the r-only
        row always is. Rows with the views of an ablation row share its runs.
    train_steps, batch_size, lr: stage-2 training (other settings from ``depth_config``).
    train_seeds: every stage-2 row is trained once per seed (default 5); within a backbone
        the runs of one seed share their initial weights and batch order, so rows are compared
        seed by seed: a trend "holds" only when the paired t 95 % interval of the per-seed
        differences lies below 0 (:mod:`~dms_ray.reproduce.stats`).
    curve_points: held-out evaluations during each r-only run (its training curve, to show
        whether ``train_steps`` let the baseline converge); 0 = none.
    convergence_factor: the r-only rows are trained again for this many times ``train_steps``
        (same seeds): the baseline has converged when the longer runs are no better beyond the
        seed noise; 0 or 1 = not checked.
    sgm_max_disp: SGM candidates on the synthetic scenes; middlebury_*: section 5.
    workers: processes for generation and training (1 = all in this process).
    """

    mode: str = "full"
    height: int = 64
    width: int = 128
    num_eval: int = 24
    num_train_scenes: int = 120
    scene_seed: int = 0
    model: str = "tiny"
    gen_steps: int = 20
    gen_scheduler: str = "ddim"
    gen_seed: int = 0
    gen_batch: int = 16
    backbones: tuple[str, ...] = ("pasmnet", "stereonet", "gwcnet")
    rescale_backbone: str = ""
    generated_rows: tuple[str, ...] = ("all",)
    rescale_rows: tuple[str, ...] = ("all",)
    depth_config: str = "conf/depth/synthetic_tiny.yaml"
    train_steps: int = 250
    batch_size: int = 4
    lr: float = 1e-3
    train_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    curve_points: int = 5
    convergence_factor: int = 2
    sgm_max_disp: int = 16
    middlebury_scale: float = 0.5
    middlebury_max_disp: int = 64
    middlebury_repeats: int = 3
    workers: int = 2
    sheet_scene: int = 0

    def __post_init__(self) -> None:
        if not self.backbones:
            raise ReproduceError("backbones: name at least one")
        if self.num_eval < 1 or self.num_train_scenes < 10:
            raise ReproduceError("need num_eval >= 1 and num_train_scenes >= 10 "
                                 "(one scene in ten is a val row)")
        if not self.train_seeds or len(set(self.train_seeds)) != len(self.train_seeds):
            raise ReproduceError(f"train_seeds {list(self.train_seeds)}: name distinct seeds")
        if self.curve_points < 0 or self.convergence_factor < 0:
            raise ReproduceError("curve_points and convergence_factor must be >= 0")
        if self.train_steps < 1 or self.gen_steps < 1 or self.workers < 1:
            raise ReproduceError("train_steps, gen_steps and workers must be >= 1")
        labels = {label for label, _ in ABLATION_ROWS + RESCALE_ROWS} | {"all"}
        for name in ("generated_rows", "rescale_rows"):
            if unknown := set(getattr(self, name)) - labels:
                raise ReproduceError(f"{name}: unknown row(s) {sorted(unknown)}; rows are "
                                     f"{sorted(labels)}")
        if not 0 <= self.sheet_scene < self.num_eval:
            raise ReproduceError(f"sheet_scene {self.sheet_scene} outside 0..{self.num_eval - 1}")

    @property
    def x_backbone(self) -> str:
        return self.rescale_backbone or self.backbones[0]

    @property
    def rescale_table(self) -> tuple[tuple[str, tuple[str, ...]], ...]:
        """The rescale-X rows trained: the r-only row and those in ``rescale_rows``."""
        return tuple(r for i, r in enumerate(RESCALE_ROWS)
                     if i == 0 or "all" in self.rescale_rows or r[0] in self.rescale_rows)

    def on_generated(self, label: str) -> bool:
        """Whether the row ``label`` is also trained on generated views."""
        return "all" in self.generated_rows or label in self.generated_rows

    @property
    def generated_train_views(self) -> tuple[str, ...]:
        """The training scenes' views the generated rows use (in :data:`TRAIN_VIEWS` order)."""
        used = {v for label, views in ABLATION_ROWS + self.rescale_table
                if self.on_generated(label) for v in views}
        return tuple(v for v in TRAIN_VIEWS if v in used)

    @property
    def long_steps(self) -> int:
        """Steps of the longer r-only runs (0: none)."""
        return self.convergence_factor * self.train_steps if self.convergence_factor > 1 else 0


PRESETS: dict[str, dict[str, Any]] = {
    # CI: the command keeps working; its numbers are not results.
    "quick": {"mode": "quick", "num_eval": 4, "num_train_scenes": 12, "gen_steps": 4,
              "backbones": ["stereonet"], "train_steps": 15, "train_seeds": [0],
              "curve_points": 3, "middlebury_repeats": 1},
    # The page's run, cut to fit the ~100 min asked for on a 2-core machine; it took 65.0 min
    # (RESULTS.md records the time; 6 896 worker-seconds). Measured alone, one thread: 0.23
    # (pasmnet, its own objective), 0.09 (stereonet), 0.14 (gwcnet) s per step. 5 seeds x
    # (4 oracle rows + the generated +ll+rr+c row) x 3 backbones at 400 steps, plus the
    # convergence check's r-only runs at 800: 90 runs. Cut from the full grid (all rows on both
    # view sources, every rescale row: 160 runs, over 3 h): generated views for +ll+rr and +c,
    # and the rescale rows other than X=1 and X=2, which share the +ll+rr and +c runs. 250
    # steps was too short: twice the steps lowered the r-only EPE All by 11.7 % (pasmnet) and
    # 16.4 % (gwcnet) in the run before.
    "full": {"mode": "full", "train_steps": 400, "generated_rows": ["+ll+rr+c"],
             "rescale_rows": ["X=1 (s=-1, 2)", "X=2 (s=1/2)"]},
}


def make_config(quick: bool = False, path: str | Path | None = None,
                overrides: Sequence[str] = ()) -> ReproduceConfig:
    """The preset (``quick`` or ``full``), then an optional YAML file, then ``KEY=VALUE``."""
    data = dict(PRESETS["quick" if quick else "full"])
    if path is not None:
        data = deep_merge(data, read_yaml(path))
    data = deep_merge(data, parse_overrides(overrides))
    return from_dict(ReproduceConfig, data)
