"""The fast ODE solvers (DPM-Solver++, UniPC) beside DDPM / DDIM: configuration, known answers on
an analytic denoiser, and sampling with the bundled tiny generator."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dms_ray.data.sample import held_out_synthetic
from dms_ray.generator.model import load
from dms_ray.generator.sampler import DMSGenerator, StereoInput
from dms_ray.generator.schedulers import SCHEDULER_KINDS, scheduler_from_config
from dms_ray.generator.tiny import tiny_scheduler_config
from dms_ray.views import STANDARD

SD2_V = {  # the SD 2 (768-v) scheduler config, as published
    "_class_name": "DDIMScheduler", "num_train_timesteps": 1000, "beta_schedule": "scaled_linear",
    "beta_start": 0.00085, "beta_end": 0.012, "clip_sample": False, "set_alpha_to_one": False,
    "skip_prk_steps": True, "steps_offset": 1, "prediction_type": "v_prediction",
    "trained_betas": None,
}


@pytest.fixture(scope="module")
def gen():
    return DMSGenerator(load("tiny"), max_batch=8)


@pytest.fixture(scope="module")
def pair():
    s = held_out_synthetic(1)[0]
    return StereoInput(s.left[:32, :64], s.right[:32, :64], "scene")


def test_every_kind_is_offered_by_sampler_and_job():
    from dms_ray.generate.plan import FLAGS, GenerateConfig

    assert set(SCHEDULER_KINDS) == {"ddpm", "ddim", "dpmpp", "unipc"}
    for kind in SCHEDULER_KINDS:
        assert GenerateConfig(scheduler=kind).scheduler == kind
    help_text = next(f.help for f in FLAGS if f.key == "scheduler")
    assert all(k in help_text for k in SCHEDULER_KINDS)


@pytest.mark.parametrize("config", [tiny_scheduler_config(), SD2_V], ids=["tiny", "sd2"])
@pytest.mark.parametrize("kind", ["dpmpp", "unipc"])
def test_fast_solvers_keep_the_models_noise_schedule(config, kind):
    ddpm = scheduler_from_config(config, "ddpm")
    s = scheduler_from_config(config, kind)
    torch.testing.assert_close(s.alphas_cumprod, ddpm.alphas_cumprod, rtol=0, atol=0)
    assert s.config.prediction_type == config["prediction_type"]
    assert s.config.thresholding == bool(config["clip_sample"])
    s.set_timesteps(4)
    # trailing: the first step at the last training timestep, where pure noise belongs
    assert [int(t) for t in s.timesteps] == [999, 749, 499, 249]
    if kind == "dpmpp":
        assert s.config.algorithm_type == "dpmsolver++" and s.config.solver_order == 2


@pytest.mark.parametrize("kind", ["dpmpp", "unipc"])
def test_clip_sample_becomes_a_clip_of_the_x0_prediction(kind):
    """One step to sigma 0 returns the (thresholded) x0 prediction: with the tiny config's
    clip range of 1 that must be exactly DDIM's clip to [-1, 1]."""
    s = scheduler_from_config(tiny_scheduler_config(), kind)
    s.set_timesteps(1)
    x0 = torch.linspace(-3, 3, 2 * 4 * 4 * 4).reshape(2, 4, 4, 4)
    noisy = torch.randn(2, 4, 4, 4, generator=torch.Generator().manual_seed(0))
    out = s.step(x0, s.timesteps[0], noisy).prev_sample
    torch.testing.assert_close(out, x0.clamp(-1, 1), rtol=0, atol=1e-5)


def _gaussian_ode_error(kind: str, steps: int, prediction_type: str) -> float:
    """Max |error| of a solver on data ~ N(mu, s^2) with the exact denoiser, against the exact
    probability-flow ODE solution: the standardised ``(x_t - a mu) / sqrt(a^2 s^2 + sigma^2)``
    is constant along the flow, so ``x_0 = mu + s * z``."""
    mu, sd = 0.3, 0.5
    cfg = {**tiny_scheduler_config(), "prediction_type": prediction_type, "clip_sample": False}
    sched = scheduler_from_config(cfg, kind)
    sched.set_timesteps(steps)
    ac = sched.alphas_cumprod.double()
    x = torch.randn(1, 4, 8, 8, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    a_T, s_T = ac[int(sched.timesteps[0])].sqrt(), (1 - ac[int(sched.timesteps[0])]).sqrt()
    exact = mu + sd * (x - a_T * mu) / (a_T**2 * sd**2 + s_T**2).sqrt()
    for t in sched.timesteps:
        a, sg = ac[int(t)].sqrt(), (1 - ac[int(t)]).sqrt()
        x0 = mu + a * sd**2 / (a**2 * sd**2 + sg**2) * (x - a * mu)  # E[x0 | x_t]
        eps = (x - a * x0) / sg
        out = {"sample": x0, "epsilon": eps, "v_prediction": a * eps - sg * x0}[prediction_type]
        x = sched.step(out.float(), t, x.float()).prev_sample.double()
    return float((x - exact).abs().max())


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon", "v_prediction"])
def test_second_order_solvers_converge_faster_than_ddim_to_the_exact_ode_solution(prediction_type):
    err = {k: [_gaussian_ode_error(k, n, prediction_type) for n in (10, 40)]
           for k in ("ddim", "dpmpp", "unipc")}
    for k in err:
        assert err[k][1] < err[k][0]  # more steps, closer
    assert err["dpmpp"][1] < 1e-2 and err["unipc"][1] < 2e-2
    assert err["dpmpp"][1] < err["ddim"][1] / 10 and err["unipc"][1] < err["ddim"][1] / 5


@pytest.mark.parametrize("kind", ["dpmpp", "unipc"])
def test_bundled_model_samples_deterministically_on_identical_noise(gen, pair, kind):
    views = [STANDARD["ll"], STANDARD["rr"]]
    a = gen.generate_batch([pair], views, steps=3, seed=5, scheduler=kind)[0]
    b = gen.generate_batch([pair, StereoInput(pair.right, pair.left, "other")], views, steps=3,
                           seed=5, scheduler=kind)[0]  # other items in the batch
    for v in ("ll", "rr"):
        assert a[v].shape == (32, 64, 3) and a[v].dtype == np.uint8 and a[v].std() > 1
        np.testing.assert_allclose(a[v].astype(int), b[v].astype(int), atol=1)
    c = gen.generate_batch([pair], views, steps=3, seed=6, scheduler=kind)[0]
    assert np.abs(c["ll"].astype(int) - a["ll"].astype(int)).mean() > 0.5  # the seed matters


def test_first_order_steps_of_dpm_solver_pp_are_ddim(gen, pair):
    """DPM-Solver++ with 2 steps takes two first-order steps (the first always, the last by
    ``lower_order_final``), and first-order DPM-Solver++ is DDIM (Lu et al. 2022): same noise,
    same timesteps (both trailing), same pixels."""
    views = [STANDARD["ll"]]
    a = gen.generate_batch([pair], views, steps=2, seed=3, scheduler="ddim")[0]["ll"]
    b = gen.generate_batch([pair], views, steps=2, seed=3, scheduler="dpmpp")[0]["ll"]
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1


def test_solver_study_smoke(tmp_path):
    spec = importlib.util.spec_from_file_location(
        "solver_study", Path(__file__).resolve().parents[1] / "benchmarks" / "solver_study.py")
    study = importlib.util.module_from_spec(spec)
    sys.modules["solver_study"] = study  # dataclasses look their module up
    spec.loader.exec_module(study)
    rows = [study.Row("ddim", 32, 38.0, 24.3, 1.0, 1.0), study.Row("ddpm", 32, 29.0, 24.1, 1, 1),
            study.Row("dpmpp", 20, 37.6, 24.5, 0.6, 0.6), study.Row("unipc", 20, 37.8, 24.5, 0.7, 0.7),
            study.Row("ddim", 20, 36.0, 24.5, 0.6, 0.6), study.Row("dpmpp", 8, 33.0, 25.0, 0.2, 0.2)]
    best = study.fastest_within(rows, 32, max_steps=32)
    assert (best.scheduler, best.steps) == ("unipc", 20)  # 37.8 >= 38.0 - 0.3; 37.6 is not
    assert not study.qualifies(rows[1], rows, 32)  # DDPM is never a candidate
    assert study.main(["--num", "1", "--views", "ll", "--steps", "1", "--paper-steps", "2",
                       "--reference-steps", "3", "--threads", "1", "--no-write"]) == 0
