"""Reproduce the DMS paper's claims at small scale, in one command, and write the results page.

Everything runs on held-out synthetic multi-baseline scenes with exact ground truth
(:func:`dms_ray.data.sample.held_out_synthetic`: the "val" scenes of the default synthetic set,
which the bundled tiny generator never trained on) and, for section 5, the real Middlebury pair:

1. generated-view quality (the paper's Table 2 and its CARLA table): PSNR/SSIM of r̂, l̂, ll,
   c, rr, ⅓, ⅔ next to copying the source and to forward-warping it with SGM disparity
   (:mod:`dms_ray.baselines.warp`), plus the warp with exact disparity for orientation; and the
   same split by region (:mod:`~dms_ray.reproduce.holes`): the pixels the source sees and the
   holes it cannot (occluded or out of frame), where a warp has nothing to copy;
2. the view ablation (Table 5): r / + ll + rr / + c / + ll + rr + c in the per-pixel minimum
   loss, per backbone, once with oracle views (the rendered columns) and once with views the
   generator made for the training scenes (DMSGenerator called directly, written as
   generated-view shards and read back by stage 2 as any generated-view folder); every row
   trained with several seeds (mean ± std; each claim paired per seed, the rows of a seed
   sharing initial weights and batch order: paired t interval and its minimum detectable
   effect, :mod:`~dms_ray.reproduce.stats`, :mod:`~dms_ray.reproduce.verdicts`) and the
   r-only runs' training curves;
3. the rescale-X ablation (supplementary): r + views at s = 1/X, X ∈ {0.5, 1, 1.5, 2, 3}
   (X ≤ 1: the outer pair, e.g. ll*, rr* at −2 and 3);
4. SGM vs SGM + DMS (Table 6 idea): 2 views vs the extra views {ll, rr, c}, oracle and
   generated, combined by the paper's per-pixel minimum and by this project's visible_mean;
5. this project's SGM next to OpenCV StereoSGBM on the half-resolution Middlebury pair.

The paper's published figures (:mod:`~dms_ray.reproduce.paper`) stand beside each section's
table as relative changes against the same baseline, so trends compare at a glance.
The page (``OUTPUT/RESULTS.md``), its plots (``OUTPUT/results/*.png``) and every number in
``OUTPUT/results/results.json`` come from the run; verdicts on the paper's trends are computed.
Independent pieces (generation chunks, training runs) go to a pool of ``workers`` processes,
each with one torch thread (many small ops: one thread per process is fastest on a busy CPU).

Modules: :mod:`~dms_ray.reproduce.config` (settings, presets, the paper's figures),
:mod:`~dms_ray.reproduce.scenes` (held-out scenes with exact masks),
:mod:`~dms_ray.reproduce.generation` (views from the generator),
:mod:`~dms_ray.reproduce.views_section` (section 1), :mod:`~dms_ray.reproduce.ablation`
(sections 2 and 3), :mod:`~dms_ray.reproduce.sgm_middlebury` (sections 4 and 5),
:mod:`~dms_ray.reproduce.tables` (tables and claims), :mod:`~dms_ray.reproduce.page`
(RESULTS.md), :mod:`~dms_ray.reproduce.plots`
and :mod:`~dms_ray.reproduce.driver` (the process pool, the run, the command line).
"""

from __future__ import annotations

from dms_ray.reproduce.ablation import (
    TrainJob,
    depth_overrides,
    evaluate_network,
    job_for,
    train_and_evaluate,
    training_jobs,
)
from dms_ray.reproduce.config import (
    ABLATION_ROWS,
    EVAL_VIEWS,
    EXPERIMENT,
    METRICS,
    PRESETS,
    RESCALE_ROWS,
    SECTIONS,
    SGM_EXTRA,
    TRAIN_VIEWS,
    WORK_MARKER,
    ReproduceConfig,
    ReproduceError,
    make_config,
)
from dms_ray.reproduce.driver import (
    InlineExecutor,
    build_parser,
    main,
    make_executor,
    prepare_work,
    run_reproduce,
)
from dms_ray.reproduce.generation import (
    generate_chunk,
    generation_tasks,
    merge_chunks,
    write_view_shards,
)
from dms_ray.reproduce.holes import (
    RegionScores,
    hole_mask,
    hole_sheet,
    region_quality,
    source_visibility,
)
from dms_ray.reproduce.page import (
    RunRecord,
    Sections,
    hardware,
    middlebury_claim,
    render_page,
    views_claims,
)
from dms_ray.reproduce.plots import (
    contact_sheet,
    disparity_sheet,
    plot_curves,
    plot_rows,
    plot_view_psnr,
    save_png,
)
from dms_ray.reproduce.scenes import (
    EvalScene,
    held_out_scenes,
)
from dms_ray.reproduce.sgm_middlebury import (
    middlebury_section,
    sgm_section,
)
from dms_ray.reproduce.stats import (
    Difference,
    Summary,
    difference,
    lower_verdict,
    paired_difference,
    summarize,
    t_quantile,
    verdict,
)
from dms_ray.reproduce.verdicts import readme_summary
from dms_ray.reproduce.views_section import (
    view_quality,
    warp_baselines,
)

__all__ = [
    "ABLATION_ROWS", "Difference", "EVAL_VIEWS", "EXPERIMENT", "EvalScene", "InlineExecutor",
    "METRICS", "PRESETS", "RESCALE_ROWS", "RegionScores", "ReproduceConfig", "ReproduceError",
    "RunRecord", "SECTIONS", "SGM_EXTRA", "Sections", "Summary", "TRAIN_VIEWS", "TrainJob",
    "WORK_MARKER", "build_parser", "contact_sheet", "depth_overrides", "difference",
    "disparity_sheet", "evaluate_network", "generate_chunk", "generation_tasks", "hardware",
    "held_out_scenes", "hole_mask", "hole_sheet", "job_for", "lower_verdict", "main",
    "make_config", "make_executor", "merge_chunks", "middlebury_claim", "middlebury_section",
    "paired_difference", "plot_curves", "plot_rows", "plot_view_psnr", "prepare_work",
    "readme_summary", "region_quality", "render_page", "run_reproduce", "save_png",
    "sgm_section", "source_visibility", "summarize", "t_quantile", "train_and_evaluate",
    "training_jobs", "verdict", "view_quality", "views_claims", "warp_baselines",
    "write_view_shards",
]
