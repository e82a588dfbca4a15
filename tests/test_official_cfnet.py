"""CFNet against the official code (github.com/gallenszl/CFNet): checkpoint keys and file layout
(with the built-but-unused ``combine3`` / ``redir3``), export, wrong files, the published
forward-pass facts (integer disparity samples, per-scale clamps, Mish written out), and a known
answer of the official code.

The full-size network at 64x128 on one thread (the known answer), the tiny preset elsewhere.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from official_weights import official_shapes, random_official_state, shapes_of

from dms_ray.depth.backbones import InitWeightsError, build_backbone, validate_output
from dms_ray.depth.backbones.cfnet_parts import disparity_samples, search_range, warp_samples
from dms_ray.depth.backbones.gwcnet_parts import mish
from dms_ray.depth.backbones.official import export_official, official_state

H, W = 64, 128
OUTPUTS = Path(__file__).parent / "data" / "official_outputs"
UNUSED = ("combine1.combine3.", "combine1.redir3.")


def build(**kwargs) -> torch.nn.Module:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return build_backbone("cfnet", **kwargs)


def official_file(path: Path, state: dict) -> Path:
    """``state`` saved as gallenszl/CFNet's ``main.py`` saves a checkpoint."""
    torch.save({"epoch": 7, "model": {f"module.{k}": v for k, v in state.items()},
                "optimizer": {"state": {}, "param_groups": []}}, path)
    return path


def pair(seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, H, W, generator=gen), torch.rand(1, 3, H, W, generator=gen)


# ---------------------------------------------------------------------------------------------
# checkpoint keys and files
# ---------------------------------------------------------------------------------------------


def test_default_build_has_exactly_the_official_keys_and_shapes():
    net = build()
    official = official_state(net)
    assert shapes_of(official) == official_shapes("cfnet")
    ours = sum(p.numel() for p in net.parameters())
    unused = sum(v.numel() for k, v in official.items() if k.startswith(UNUSED)
                 and not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    assert (ours, unused, ours + unused) == (22_370_948, 680_448, 23_051_396)
    assert not any(k.startswith(UNUSED) for k in net.state_dict())


def test_an_official_checkpoint_loads_bit_for_bit(tmp_path):
    state = random_official_state(official_shapes("cfnet"), seed=3)
    net = build_backbone("cfnet", init_weights=official_file(tmp_path / "ck.ckpt", state))
    got = official_state(net)
    assert set(got) == set(state)
    for key, value in state.items():
        if key.startswith(UNUSED):  # dropped on load, zeros on export
            assert not got[key].any(), key
        else:
            assert torch.equal(got[key], value), key


def test_export_then_load_is_exact_and_has_the_official_layout(tmp_path):
    source = build(preset="tiny")
    with torch.no_grad():
        for key, value in source.state_dict().items():
            if value.is_floating_point():
                value.add_(torch.randn(value.shape, generator=torch.Generator().manual_seed(
                    len(key))) * 0.01)
    (path,) = export_official(source, tmp_path / "cfnet.ckpt")
    raw = torch.load(path, weights_only=True)
    assert set(raw) == {"epoch", "model", "optimizer"}
    assert all(k.startswith("module.") for k in raw["model"])
    assert "module.combine1.combine3.0.0.weight" in raw["model"]  # the official strict load
    again = build_backbone("cfnet", preset="tiny", init_weights=path)
    theirs = again.state_dict()
    for key, value in source.state_dict().items():
        assert torch.equal(theirs[key], value), key
    # the full-size export has exactly the official keys and shapes
    (full,) = export_official(build(), tmp_path / "full.ckpt")
    model = torch.load(full, weights_only=True)["model"]
    assert shapes_of({k.removeprefix("module."): v for k, v in model.items()}) == \
        official_shapes("cfnet")


def test_wrong_files_name_the_official_key(tmp_path):
    good = random_official_state(official_shapes("cfnet"), seed=4)
    bad_shape = {**good, "confidence0_s3.0.0.weight": torch.zeros(32, 64, 3, 3, 3)}
    missing = {k: v for k, v in good.items() if k != "gamma_s2"}
    unknown = {**good, "combine1.combine4.0.0.weight": torch.zeros(1)}
    cases = [(bad_shape, r"confidence0_s3\.0\.0\.weight.*shape \(32, 64, 3, 3, 3\)"),
             (missing, r"lacks 1 .*gamma_s2"),
             (unknown, r"combine1\.combine4\.0\.0\.weight.*is not in")]
    for i, (state, match) in enumerate(cases):
        with pytest.raises(InitWeightsError, match=match):
            build_backbone("cfnet", init_weights=official_file(tmp_path / f"bad{i}.ckpt", state))


# ---------------------------------------------------------------------------------------------
# the published forward pass
# ---------------------------------------------------------------------------------------------


def test_mish_is_written_out():
    x = torch.linspace(-30, 30, 100_001)
    assert torch.equal(mish(x), x * torch.tanh(F.softplus(x)))
    assert not any(isinstance(m, torch.nn.Mish) for m in build(preset="tiny").modules())


def test_disparity_samples_are_integers_floor_truncated_ceil():
    lo, hi = torch.full((1, 1, 1, 1), 0.5), torch.full((1, 1, 1, 1), 7.7)
    # step 7.2 / 3 = 2.4: inner 2.9, 5.3 truncated; floor(0.5), ceil(7.7)
    assert disparity_samples(lo, hi, 2).flatten().tolist() == [0, 2, 5, 8]
    right = torch.arange(8.0).view(1, 1, 1, 8)
    samples = torch.tensor([0.0, 2.0, 9.0]).view(1, 3, 1, 1).expand(1, 3, 1, 8)
    warped = warp_samples(right, samples)[0, 0, :, 0]  # right at column x - d, 0 outside
    assert warped.tolist() == [list(range(8)), [0, 0, 0, 1, 2, 3, 4, 5], [0] * 8]


def test_search_range_is_clamped_to_max_disp_over_stride_minus_one():
    zero = torch.zeros(1)
    centre, sigma = torch.full((1, 1, 2, 2), 20.0), torch.full((1, 1, 2, 2), 1.0)
    lo, hi = search_range(centre, sigma, zero, zero, (4, 4), 15, 192 // 4 - 1)
    # [38, 42] at 1/4, widened to 15 px: [32.5, 47.5], clamped at 47
    assert torch.all(lo == 32.5) and torch.all(hi == 47)


def test_the_cascade_stages_see_integer_samples_inside_their_clamps():
    net = build(preset="tiny").train()  # max_disp 32: 1/4 samples in [0, 7], 1/2 in [0, 15]
    seen = {}
    hooks = [getattr(net, f"confidence0_{t}").register_forward_hook(
        lambda m, args, out, t=t: seen.__setitem__(t, args[0][:, -1].detach()))
        for t in ("s3", "s2")]
    out = net(*pair(5))
    for h in hooks:
        h.remove()
    for tag, top, count in (("s3", 32 // 4 - 1, 6 + 2), ("s2", 32 // 2 - 1, 2 + 2)):
        samples = seen[tag]  # [B, N, h, w]: the volume's last channel
        assert samples.shape[1] == count
        assert torch.equal(samples, samples.round()), tag
        assert float(samples.min()) >= 0 and float(samples.max()) <= top, tag
    assert len(out["disp_iters"]) == 9
    assert [d.shape[-1] for d in out["disp_scales"]] == [W, W // 4, W // 8]
    out["disp"].mean().backward()  # integer samples: no gradient reaches gamma / beta
    assert net.gamma_s2.grad is None and net.beta_s3.grad is None
    net.eval()
    with torch.no_grad():
        validate_output(net(*pair(5)), H, W, None, "cfnet")


def test_known_answer_of_the_official_code(tmp_path):
    """``tests/data/official_outputs/cfnet.pt`` was produced by the official code
    (gallenszl/CFNet at commit 982230dd360583fc35743d0b7ed528982fe5fd38, ``CFNet(192)``, run
    outside the project on CPU, torch 2.13, one thread; its only shim: ``get_device()`` ->
    ``.device``) with the weights ``random_official_state(cfnet.json, seed)`` and the
    ImageNet-normalised pair drawn from ``input_seed``: in eval mode ``disp``, the 1/8 output
    (x 8, full resolution) and the integer samples of both cascade stages; the nine
    training-mode outputs (every 4th pixel). dms-ray matched every one bit for bit there (also
    at 96x160 with another seed, and with two threads).

    The integer samples make the published network discontinuous: float rounding that differs
    between machines or thread counts (1 vs 2 threads moved the official code's own eval
    ``disp`` by 0.21 px on average: 1 of 8192 samples flipped at 1/4, 0.5 % at 1/2, and the
    3D convolutions spread each flip) flips a few samples. So the continuous parts (1/8
    output, training outputs) are compared tightly everywhere, the samples must agree almost
    everywhere, and the final eval ``disp`` tightly where they all agree."""
    ref = torch.load(OUTPUTS / "cfnet.pt", weights_only=True)
    state = random_official_state(official_shapes("cfnet"), ref["seed"])
    net = build_backbone("cfnet", init_weights=official_file(tmp_path / "w.ckpt", state)).eval()
    h, w = ref["size"]
    gen = torch.Generator().manual_seed(ref["input_seed"])
    left, right = torch.rand(1, 3, h, w, generator=gen), torch.rand(1, 3, h, w, generator=gen)
    seen = {}
    hooks = [getattr(net, f"confidence0_{t}").register_forward_hook(
        lambda m, args, out, t=t: seen.__setitem__(t, args[0][:, -1].detach()))
        for t in ("s3", "s2")]
    with torch.no_grad():
        out = net(left, right)
    for hook in hooks:
        hook.remove()
    with torch.no_grad():
        iters = net.train()(left, right)["disp_iters"]
    scale = float(ref["disp"].abs().max())
    tol = 1e-4 * scale
    disp8 = F.interpolate(out["disp_scales"][2] * 8, size=(h, w), mode="bilinear",
                          align_corners=True)
    torch.testing.assert_close(disp8, ref["disp8_x8"], rtol=0, atol=tol)
    k = ref["train_stride"]
    assert len(iters) == len(ref["train_iters"]) == 9
    for i, (got, want) in enumerate(zip(iters, ref["train_iters"], strict=True)):
        torch.testing.assert_close(got[..., ::k, ::k], want, rtol=0, atol=tol,
                                   msg=lambda m, i=i: f"training output {i}: {m}")
    flips = {t: float((seen[t] != ref[f"samples_{t}"].float()).float().mean())
             for t in ("s3", "s2")}
    assert flips["s3"] <= 0.005 and flips["s2"] <= 0.02, flips
    if flips["s3"] == flips["s2"] == 0:  # the same rounding as the machine that made the file
        torch.testing.assert_close(out["disp"], ref["disp"], rtol=0, atol=tol)
    else:
        err = (out["disp"] - ref["disp"]).abs()
        assert float(err.mean()) < 1.0 and float((err < 1).float().mean()) > 0.9, flips
