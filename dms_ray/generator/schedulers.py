"""The sampling schedulers, in one place: their names (:data:`SchedulerKind`), the spacing rule
(:data:`TRAILING_KINDS`) and how each is built from a model's DDPM-style config. Importing it
does not import diffusers (:func:`scheduler_from_config` does, when called)."""

from __future__ import annotations

from typing import Any, Literal, get_args

#: Scheduler kinds: ancestral DDPM, deterministic DDIM (eta 0), and two fast multistep ODE
#: solvers: DPM-Solver++(2M) (Lu et al. 2022, "DPM-Solver++", data-prediction form, order 2)
#: and UniPC-bh2 (Zhao et al., NeurIPS 2023, order 2 predictor-corrector).
SchedulerKind = Literal["ddpm", "ddim", "dpmpp", "unipc"]
SCHEDULER_KINDS: tuple[str, ...] = get_args(SchedulerKind)
#: Kinds that sample on "trailing" timesteps (the first step at the last training timestep,
#: where the sampler's pure-noise start belongs; Lin et al., WACV 2024, Table 2). DDPM keeps
#: the config's spacing: its ancestral steps are what the model was trained on.
TRAILING_KINDS: tuple[str, ...] = ("ddim", "dpmpp", "unipc")


def scheduler_from_config(config: dict[str, Any], kind: str = "ddpm", **overrides: Any) -> Any:
    """A diffusers scheduler of ``kind`` from a model's (DDPM-style) scheduler config.

    Every kind keeps the config's betas, ``num_train_timesteps``, ``prediction_type`` and
    ``steps_offset``. The kinds of :data:`TRAILING_KINDS` get ``timestep_spacing="trailing"``
    unless ``overrides`` say otherwise. The two multistep solvers also get, for a config with
    ``clip_sample``, diffusers' thresholding with ``sample_max_value = clip_sample_range``: the
    threshold ``s`` is clamped to ``[1, clip_sample_range]``, so for a range of 1.0 (the tiny
    model) it is exactly DDPM / DDIM's clipping of the predicted x0 to [-1, 1].
    """
    from diffusers import (
        DDIMScheduler,
        DDPMScheduler,
        DPMSolverMultistepScheduler,
        UniPCMultistepScheduler,
    )

    classes = {"ddpm": DDPMScheduler, "ddim": DDIMScheduler,
               "dpmpp": DPMSolverMultistepScheduler, "unipc": UniPCMultistepScheduler}
    if kind not in SCHEDULER_KINDS:
        raise ValueError(f"unknown scheduler {kind!r}: use one of {SCHEDULER_KINDS}")
    cfg = {k: v for k, v in config.items() if not k.startswith("_")}
    if kind in ("dpmpp", "unipc"):
        clip = bool(cfg.pop("clip_sample", False))
        clip_range = float(cfg.pop("clip_sample_range", 1.0))
        for key in ("variance_type", "set_alpha_to_one", "skip_prk_steps"):
            cfg.pop(key, None)  # DDPM / DDIM / PNDM-only keys
        if clip:
            cfg.update(thresholding=True, sample_max_value=clip_range)
        if kind == "dpmpp":
            cfg.update(algorithm_type="dpmsolver++", solver_order=2)
        else:
            cfg.update(solver_type="bh2", solver_order=2, predict_x0=True)
    if kind in TRAILING_KINDS:
        cfg["timestep_spacing"] = "trailing"
    cfg.update(overrides)
    return classes[kind].from_config(cfg)
