"""Depth backbones: registry, plug-ins, the output contract, building blocks, and training.

Everything runs at 64x128 (or smaller) with the registered tiny configurations on one thread.
"""

from __future__ import annotations

import importlib
import math
import textwrap

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from dms_ray.depth.backbones import (
    BACKBONES,
    BackboneError,
    BackboneOutputError,
    InputSizeError,
    PluginError,
    UnknownBackboneError,
    build_backbone,
    clamp_output,
    disp_output,
    is_stereo,
    list_backbones,
    register,
    run_backbone,
    tiny_kwargs,
    upsample_disp,
    validate_output,
)
from dms_ray.depth.backbones.common import build_volume, group_correlation, soft_argmin
from dms_ray.depth.backbones.pasmnet import (
    attention_disparity,
    attention_valid_mask,
    disparity_band_mask,
    fill_invalid,
)
from dms_ray.depth.backbones.raft_stereo import CorrPyramid1D, convex_upsample

H, W = 64, 128
EXPECTED = {"cfnet", "gwcnet", "igev_stereo", "monodepth2", "pasmnet", "raft_stereo",
            "stereonet"}


def make_net(name: str, **overrides) -> nn.Module:
    """Tiny network with a fixed initialisation (local RNG state, no global seed left behind)."""
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return build_backbone(name, **{**tiny_kwargs(name), **overrides})


def calibrate_batch_norm(net: nn.Module, left: torch.Tensor, right: torch.Tensor) -> None:
    """Set every batch norm's running statistics to this batch's, then switch to eval mode."""
    for m in net.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()
            m.momentum = None  # cumulative average: after one pass, exactly the batch's
    net.train()
    with torch.no_grad():
        run_backbone(net, left, right)
    net.eval()


def shifted_pair(gen: torch.Generator, batch: int = 2, max_shift: int = 24
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A textured stereo pair with exact disparity: each band of 8 rows is shifted by its own
    integer disparity in [2, max_shift), so ``left(x, y) = right(x - d(y), y)`` holds exactly
    (rows are independent, nothing is occluded). Returns left, right ``[B, 3, H, W]`` in [0, 1]
    and disparity ``[B, 1, H, W]`` px."""
    wide = W + max_shift
    tex = torch.rand(batch, 3, H // 4, wide // 4, generator=gen)
    tex = F.interpolate(tex, size=(H, wide), mode="bilinear", align_corners=False)
    tex = (tex + 0.3 * torch.rand(batch, 3, H, wide, generator=gen)).clamp(0, 1)
    d_band = torch.randint(2, max_shift, (batch, 1, H // 8, 1), generator=gen)
    d_row = d_band.repeat_interleave(8, dim=2)  # [B, 1, H, 1]
    idx = torch.arange(W).view(1, 1, 1, W) + d_row  # right(x) = tex(x + d)
    left = tex[..., :W]
    right = torch.gather(tex, 3, idx.expand(batch, 3, H, W))
    return left, right, d_row.float().expand(batch, 1, H, W)


def test_shifted_pair_follows_the_convention():
    left, right, disp = shifted_pair(torch.Generator().manual_seed(0))
    y, x = 5, 60
    d = int(disp[0, 0, y, x])
    assert torch.equal(left[0, :, y, x], right[0, :, y, x - d])


# ---------------------------------------------------------------------------------------------
# registry and plug-ins
# ---------------------------------------------------------------------------------------------


def test_registry_has_the_networks_with_tiny_configs():
    assert EXPECTED <= set(list_backbones())
    assert list_backbones() == sorted(BACKBONES)
    for name in list_backbones():
        kwargs = tiny_kwargs(name)
        assert kwargs["width"] <= 16 and "max_disp" in kwargs
    assert not is_stereo(make_net("monodepth2"))
    assert all(is_stereo(make_net(n)) for n in EXPECTED - {"monodepth2"})


def test_unknown_name_lists_the_registered_ones():
    with pytest.raises(UnknownBackboneError, match="stereonet") as err:
        build_backbone("stereonett")
    assert isinstance(err.value, ValueError)
    with pytest.raises(UnknownBackboneError):
        tiny_kwargs("nope")


def test_bad_arguments_and_duplicate_names_are_refused():
    with pytest.raises(BackboneError, match="rejected its arguments"):
        build_backbone("stereonet", widht=8)
    with pytest.raises(BackboneError, match="max_disp"):
        build_backbone("pasmnet", max_disp=0)
    with pytest.raises(BackboneError, match="divisible"):
        build_backbone("gwcnet", width=5)
    with pytest.raises(BackboneError, match="already registered"):
        register("stereonet")(lambda **kw: nn.Identity())
    with pytest.raises(BackboneError, match="':'"):
        register("a:b")


PLUGIN_SOURCE = '''
import torch
from torch import nn

class Const(nn.Module):
    """Stereo plug-in returning a bare tensor: disparity = value everywhere."""
    def __init__(self, value=3.0):
        super().__init__()
        self.value = nn.Parameter(torch.tensor(float(value)))
    def forward(self, left, right):
        return self.value.expand(left.shape[0], 1, *left.shape[2:])

class Mono(Const):
    is_stereo = False
    def forward(self, left):
        return {"disp": self.value.expand(left.shape[0], 1, *left.shape[2:])}

def build(value=3.0):
    return Const(value)

class Factory:
    @staticmethod
    def mono(value=1.0):
        return Mono(value)

def not_a_module():
    return "hello"

NOT_CALLABLE = 5
'''


@pytest.fixture
def plugin_module(tmp_path, monkeypatch) -> str:
    """A throw-away module on sys.path (removed again by monkeypatch)."""
    name = f"dms_plugin_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(PLUGIN_SOURCE))
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    return name


def test_plugin_builds_and_runs(plugin_module):
    net = build_backbone(f"{plugin_module}:build", value=2.5)
    left = torch.rand(1, 3, 32, 64)
    out = run_backbone(net, left, left)
    validate_output(out, 32, 64, max_disp=4)
    assert torch.allclose(out["disp"], torch.full((1, 1, 32, 64), 2.5))
    mono = build_backbone(f"{plugin_module}:Factory.mono")
    assert not is_stereo(mono)
    out = run_backbone(mono, left)
    assert out["disp_iters"][-1] is out["disp"] and float(out["disp"].detach().mean()) == 1.0


def test_plugin_errors_name_the_problem(plugin_module):
    with pytest.raises(PluginError, match="not a torch.nn.Module"):
        build_backbone(f"{plugin_module}:not_a_module")
    with pytest.raises(PluginError, match="no attribute 'missing'"):
        build_backbone(f"{plugin_module}:missing")
    with pytest.raises(PluginError, match="not callable"):
        build_backbone(f"{plugin_module}:NOT_CALLABLE")
    with pytest.raises(PluginError, match="cannot import module 'no_such_pkg_xyz.mod'"):
        build_backbone("no_such_pkg_xyz.mod:build")
    for bad in (f"{plugin_module}:", ":build"):
        with pytest.raises(PluginError, match="package.module:callable"):
            build_backbone(bad)
    with pytest.raises(BackboneError, match="rejected its arguments"):
        build_backbone(f"{plugin_module}:build", colour="red")


def test_run_backbone_needs_right_for_stereo_and_checks_tensor_outputs(plugin_module):
    net = build_backbone(f"{plugin_module}:build")
    with pytest.raises(BackboneError, match="stereo"):
        run_backbone(net, torch.rand(1, 3, 32, 32))

    class Bad(nn.Module):
        def forward(self, left, right):
            return left  # [B, 3, H, W] is not a disparity map

    with pytest.raises(BackboneOutputError, match=r"\[B, 1, H, W\]"):
        run_backbone(Bad(), torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32))


# ---------------------------------------------------------------------------------------------
# the output contract on every registered network
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_output_contract(name):
    net = make_net(name)
    max_disp = tiny_kwargs(name)["max_disp"]
    gen = torch.Generator().manual_seed(1)
    left, right, _ = shifted_pair(gen, batch=3)
    out = run_backbone(net, left, right)  # training mode: the published, unclamped output
    validate_output(out, H, W, None, name)
    validate_output(clamp_output(out, max_disp), H, W, max_disp, name)  # the training clamp
    assert out["disp"].dtype == torch.float32
    assert out["disp_scales"][0] is out["disp"] and out["disp_iters"][-1] is out["disp"]
    for d in out["disp_scales"]:  # each scale halves (or keeps) the resolution
        assert W % d.shape[3] == 0 and d.shape[3] * H == d.shape[2] * W
    if is_stereo(net):  # the right view matters
        with torch.no_grad():
            other = run_backbone(net, left, torch.roll(right, 7, dims=3))
        assert not torch.allclose(other["disp"], out["disp"])
    # eval mode (batch-norm statistics set to those of this batch, so the output is not the
    # degenerate one of fresh running statistics): samples are independent of their batch
    calibrate_batch_norm(net, left, right)
    with torch.no_grad():
        full = run_backbone(net, left, right)
        validate_output(full, H, W, None, name)
        solo = run_backbone(net, left[1:2], right[1:2])
    assert float(full["disp"][1].std()) > 1e-3
    # PASMnet thresholds the attention mass (valid mask): rounding differences between batch
    # sizes can flip a pixel of it, which moves the refined output near it a little
    atol = 1e-2 if name == "pasmnet" else 1e-4
    torch.testing.assert_close(solo["disp"], full["disp"][1:2], rtol=1e-4, atol=atol)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_smallest_input_and_extreme_max_disp(name):
    """32x32 (one multiple of 32; Monodepth2's 1/32 level is 1x1) with max_disp 8 and 192."""
    image = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(6))
    for max_disp in (8, 192):
        out = run_backbone(make_net(name, max_disp=max_disp), image, image.flip(3))
        validate_output(clamp_output(out, max_disp), 32, 32, max_disp, name)


def test_architecture_options():
    left, right, _ = shifted_pair(torch.Generator().manual_seed(2), batch=1)
    flat = make_net("stereonet", hierarchical=False)(left, right)
    assert [d.shape[3] for d in flat["disp_scales"]] == [W, W // 8]
    raft = make_net("raft_stereo")
    assert len(raft(left, right, iters=5)["disp_iters"]) == 5
    gwc = make_net("gwcnet", num_hourglass=2)
    assert len(gwc(left, right)["disp_iters"]) == 3  # deep supervision while training
    gwc.eval()
    assert len(gwc(left, right)["disp_iters"]) == 1
    mono = make_net("monodepth2", num_scales=2)(left)
    assert [d.shape[3] for d in mono["disp_scales"]] == [W, W // 2]


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_input_checks(name):
    net = make_net(name)
    good = torch.rand(1, 3, H, W)
    call = (lambda a, b: net(a, b)) if is_stereo(net) else (lambda a, b: net(a))
    with pytest.raises(InputSizeError, match=r"60x128.*multiples of 32"):
        call(torch.rand(1, 3, 60, 128), torch.rand(1, 3, 60, 128))
    with pytest.raises(InputSizeError, match=r"\[B, 3, H, W\]"):
        call(torch.rand(1, 1, H, W), good)
    if is_stereo(net):
        with pytest.raises(InputSizeError, match="differ in shape"):
            net(good, torch.rand(1, 3, H, 2 * W))


# (the newer networks have their own self-supervised learning tests in test_backbones_train.py)
@pytest.mark.parametrize("name", ["gwcnet", "monodepth2", "pasmnet", "raft_stereo", "stereonet"])
def test_a_few_adam_steps_lower_the_supervised_loss(name):
    """15 steps on one fixed pair with exact disparity: the L1 over all outputs must fall.

    A monocular net cannot see disparity in a random texture: it can only move towards the best
    constant per image (L1 ~ 4.7 px here, from ~7.4 px at initialisation), hence its looser bound.
    """
    net = make_net(name)
    left, right, gt = shifted_pair(torch.Generator().manual_seed(3))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(15):
        out = run_backbone(net, left, right)
        preds = out["disp_scales"] + out["disp_iters"][:-1]
        loss = sum((upsample_disp(d, (H, W)) - gt).abs().mean() for d in preds) / len(preds)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    bound = 0.6 if is_stereo(net) else 0.8
    assert min(losses[-3:]) < bound * losses[0], losses


# ---------------------------------------------------------------------------------------------
# building blocks with known answers
# ---------------------------------------------------------------------------------------------


def test_build_volume_pairs_x_with_x_minus_d():
    fl = torch.arange(6.0).view(1, 1, 1, 6)
    fr = 10 * torch.arange(6.0).view(1, 1, 1, 6)
    vol = build_volume(fl, fr, 3, torch.sub)  # [1, 1, 3, 1, 6]
    for d in range(3):
        for x in range(6):
            want = x - 10 * (x - d) if x >= d else 0.0
            assert vol[0, 0, d, 0, x] == want


def test_group_correlation_means_per_group():
    fl = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 4, 1, 1)
    fr = torch.tensor([1.0, 1.0, 2.0, 0.0]).view(1, 4, 1, 1)
    assert group_correlation(fl, fr, 2).flatten().tolist() == [1.5, 3.0]


def test_soft_argmin_of_a_peak_is_its_index():
    score = torch.full((1, 5, 2, 2), -50.0)
    score[0, 3, 0, 0] = score[0, 1, 1, 1] = 50.0
    score[0, 2, 0, 1] = score[0, 4, 1, 0] = 50.0
    assert soft_argmin(score)[0, 0].tolist() == [[3.0, 2.0], [4.0, 1.0]]


def test_upsample_disp_rescales_values():
    d = torch.full((1, 1, 8, 16), 2.0)
    up = upsample_disp(d, (32, 64))
    assert up.shape == (1, 1, 32, 64) and torch.allclose(up, torch.full_like(up, 8.0))
    assert upsample_disp(d, (8, 16)) is d


def test_parallax_attention_regression_and_valid_mask():
    w, d_true = 8, 2
    band = disparity_band_mask(w, 4, torch.device("cpu"))
    assert band[5, 5] and band[5, 2] and not band[5, 1] and not band[5, 6]
    # one-hot attention at x' = max(x - 2, 0)
    att = torch.zeros(1, 1, w, w)
    for x in range(w):
        att[0, 0, x, max(x - d_true, 0)] = 1.0
    assert attention_disparity(att)[0, 0, 0].tolist() == [0, 1, 2, 2, 2, 2, 2, 2]
    # right pixel x' attends left x' + 2: the two leftmost left pixels are never attended
    att_l2r = torch.zeros(1, 1, w, w)
    for xr in range(w - d_true):
        att_l2r[0, 0, xr, xr + d_true] = 1.0
    v = attention_valid_mask(att_l2r, morphology=False)[0, 0, 0]
    assert v.tolist() == [0.0, 0.0] + [1.0] * (w - 2)


def test_invalid_pixels_take_the_nearest_valid_value_of_their_row():
    disp = torch.tensor([[5.0, 1.0, 2.0, 3.0, 4.0, 6.0], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]])
    valid = torch.tensor([[0.0, 1, 0, 0, 1, 0], [0.0, 0, 0, 0, 0, 0]])
    out = fill_invalid(disp.view(1, 1, 2, 6), valid.view(1, 1, 2, 6), eps=0.0)[0, 0]
    assert out[0].tolist() == [1.0, 1.0, 1.0, 1.0, 4.0, 4.0]  # left neighbour, else right
    assert out[1].tolist() == [0.0] * 6  # no valid pixel in the row


def test_valid_mask_morphology_drops_specks_and_fills_holes():
    from dms_ray.depth.backbones.pasmnet_attention import clean_valid_mask

    valid = torch.ones(1, 1, 24, 24, dtype=torch.bool)
    valid[0, 0, 2, 2] = False  # an invalid speck (< 20 px): removed
    valid[0, 0, 10:20, 10:20] = False  # an invalid block (100 px): kept ...
    valid[0, 0, 14, 14] = True  # ... with a one-pixel valid hole: filled
    out = clean_valid_mask(valid)[0, 0]
    assert out[2, 2] == 1 and out[14, 14] == 0
    assert out[10:20, 10:20].sum() == 0 and out[:, :8].sum() == 24 * 8


def test_corr_pyramid_lookup_matches_direct_dot_products():
    gen = torch.Generator().manual_seed(4)
    fl = torch.randn(1, 4, 2, 8, generator=gen)
    fr = torch.randn(1, 4, 2, 8, generator=gen)
    pyr = CorrPyramid1D(fl, fr, num_levels=2, radius=1)
    disp = torch.full((1, 1, 2, 8), 2.0)
    corr = pyr.lookup(disp)  # [1, 2 * 3, 2, 8]
    y, x = 1, 5
    for k, r in enumerate((-1, 0, 1)):  # level 0: right pixel x - 2 + r
        want = (fl[0, :, y, x] * fr[0, :, y, x - 2 + r]).sum() / 2.0
        torch.testing.assert_close(corr[0, k, y, x], want)
    # level 1 (pairs averaged) is read at (x - d) / 2 = 1.5, as the published code does:
    # halfway between cell 1 (px 2, 3) and cell 2 (px 4, 5)
    full = torch.einsum("c,cv->v", fl[0, :, y, x], fr[0, :, y]) / 2.0
    cells = full.view(4, 2).mean(1)
    torch.testing.assert_close(corr[0, 4, y, x], 0.5 * cells[1] + 0.5 * cells[2])
    half = torch.full((1, 1, 2, 8), 2.5)  # level 0 at a half pixel: mean of neighbours
    want = (fl[0, :, y, x] * (fr[0, :, y, 2] + fr[0, :, y, 3]) / 2).sum() / 2.0
    torch.testing.assert_close(pyr.lookup(half)[0, 1, y, x], want)


def test_convex_upsample_keeps_a_constant_field():
    d = torch.full((1, 1, 3, 4), 1.5)
    mask = torch.randn(1, 9 * 16, 3, 4, generator=torch.Generator().manual_seed(5))
    up = convex_upsample(d, mask, 4)
    assert up.shape == (1, 1, 12, 16)
    torch.testing.assert_close(up[..., 4:8, 4:12], torch.full((1, 1, 4, 8), 6.0))


def test_clamp_output_clamps_every_scale_straight_through():
    d = torch.tensor([-2.0, 3.0, 12.0]).view(1, 1, 1, 3).expand(1, 1, 2, 3).clone()
    d.requires_grad_(True)
    coarse = d[..., :1, :1] * 1.0  # 1/3 of the width: its limit is max_disp / 3
    out = clamp_output(disp_output(d, [d, coarse], [d * 2, d]), 9.0)
    assert out["disp"][0, 0, 0].tolist() == [0.0, 3.0, 9.0]
    assert out["disp_scales"][0] is out["disp"] and out["disp_iters"][-1] is out["disp"]
    assert out["disp_iters"][0][0, 0, 0].tolist() == [0.0, 6.0, 9.0]
    assert float(out["disp_scales"][1].max()) == 0.0  # -2 clamped into [0, 3]
    out["disp"].sum().backward()  # straight through: clamped pixels keep their gradient
    assert torch.all(d.grad == 1.0)


def test_validate_output_rejects_broken_dicts():
    d = torch.full((1, 1, 32, 64), 4.0)
    validate_output(disp_output(d, [d, d[..., ::2, ::2] / 2]), 32, 64, max_disp=8)
    with pytest.raises(BackboneOutputError, match="lacks keys"):
        validate_output({"disp": d}, 32, 64)
    with pytest.raises(BackboneOutputError, match="outside"):
        validate_output(disp_output(d), 32, 64, max_disp=3)
    with pytest.raises(BackboneOutputError, match="outside"):
        validate_output(disp_output(-d), 32, 64, max_disp=8)
    validate_output(disp_output(-d), 32, 64)  # unclamped network outputs: only finite
    with pytest.raises(BackboneOutputError, match="disp_scales\\[1\\]"):  # coarse in px
        validate_output(disp_output(d, [d, d[..., ::2, ::2]]), 32, 64, max_disp=6)
    with pytest.raises(BackboneOutputError, match="disp must be"):
        validate_output(disp_output(d), 32, 32)
    with pytest.raises(BackboneOutputError, match="non-finite"):
        validate_output(disp_output(d * float("nan")), 32, 64)


# ---------------------------------------------------------------------------------------------
# default (full, published) builds and presets
# ---------------------------------------------------------------------------------------------

#: Parameter counts (millions) of the default builds: published size +- ~10 %.
PARAM_RANGES = {"cfnet": (20.0, 25.0), "gwcnet": (6.2, 7.6), "igev_stereo": (11.3, 13.9),
                "monodepth2": (13.0, 15.6), "pasmnet": (7.0, 8.6), "raft_stereo": (10.0, 12.2),
                "stereonet": (0.3, 0.7)}


@pytest.mark.parametrize("name", sorted(PARAM_RANGES))
def test_default_build_has_the_published_size_and_answers_at_64x128(name):
    with torch.random.fork_rng():
        torch.manual_seed(0)
        net = build_backbone(name)
    params = sum(p.numel() for p in net.parameters()) / 1e6
    lo, hi = PARAM_RANGES[name]
    assert lo <= params <= hi, f"{name}: {params:.2f} M parameters"
    image = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        out = run_backbone(net.eval(), image, torch.roll(image, -5, dims=3))
    validate_output(out, H, W, None, name)  # the published, unclamped output


def test_presets_tiny_and_realtime():
    from dms_ray.depth.backbones import list_presets, preset_kwargs

    for name in EXPECTED:
        assert "tiny" in list_presets(name) and preset_kwargs(name, "tiny") == tiny_kwargs(name)
    net = build_backbone("raft_stereo", preset="tiny", max_disp=16)  # kwargs override
    assert net.max_disp == 16 and net.width == tiny_kwargs("raft_stereo")["width"]
    rt = build_backbone("raft_stereo", preset="realtime", width=8)
    assert rt.shared_backbone and rt.slow_fast and rt.n_gru_layers == 2 and rt.factor == 8
    assert rt.test_iters == 7 and not hasattr(rt, "fnet")
    left, right, _ = shifted_pair(torch.Generator().manual_seed(8), batch=1)
    validate_output(rt(left, right, iters=2), H, W, None, "raft_stereo")  # unclamped
    with pytest.raises(BackboneError, match="no preset 'fast'.*realtime"):
        build_backbone("raft_stereo", preset="fast")
    with pytest.raises(PluginError, match="presets exist only"):
        build_backbone("os.path:join", preset="tiny")


def test_iteration_counts_and_deep_supervision_outputs():
    left, right, _ = shifted_pair(torch.Generator().manual_seed(9), batch=1)
    raft = make_net("raft_stereo", iters=4, test_iters=2)
    assert len(raft(left, right)["disp_iters"]) == 4
    assert len(raft.eval()(left, right)["disp_iters"]) == 1  # eval: only the last iterate
    igev = make_net("igev_stereo", iters=3)
    out = igev(left, right)
    assert len(out["disp_iters"]) == 4  # initial disparity + 3 iterates
    assert len(igev.eval()(left, right, iters=5)["disp_iters"]) == 1
    cfnet = make_net("cfnet")
    out = cfnet(left, right)
    assert len(out["disp_iters"]) == 9 and [d.shape[3] for d in out["disp_scales"]] == \
        [W, W // 4, W // 8]
    assert len(cfnet.eval()(left, right)["disp_iters"]) == 1
    pasm = make_net("pasmnet")
    out = pasm(left, right)
    assert [d.shape[3] for d in out["disp_scales"]] == [W, W // 4, W // 8, W // 16]
    assert set(out["pam"]) == {"att", "att_cycle", "valid"}
    att_r2l, att_l2r = out["pam"]["att"][-1]  # 1/4: rows sum to 1, x' in (x - D/4, x]
    torch.testing.assert_close(att_r2l.sum(-1), torch.ones_like(att_r2l.sum(-1)))
    assert float(att_r2l.detach().triu(1).abs().max()) == 0
    assert float(att_l2r.detach().tril(-1).abs().max()) == 0
    assert "pam" not in pasm.eval()(left, right)


# ---------------------------------------------------------------------------------------------
# known answers of the newer networks' pieces
# ---------------------------------------------------------------------------------------------


def test_cfnet_sampled_volume_pairs_x_with_x_minus_d():
    from dms_ray.depth.backbones.cfnet_parts import disparity_samples, search_range, warp_samples

    right = torch.arange(8.0).view(1, 1, 1, 8)
    samples = torch.tensor([0.0, 1.5, 3.0]).view(1, 3, 1, 1).expand(1, 3, 1, 8)
    warped = warp_samples(right, samples)[0, 0, :, 0]  # [N, w]: right(x - d), 0 outside
    assert warped[0].tolist() == list(range(8))
    assert warped[1].tolist() == [0, 0, 0, 1, 2, 3, 4, 5]  # published: integer column (x - d).long()
    assert warped[2].tolist() == [0, 0, 0, 0, 1, 2, 3, 4]
    s = disparity_samples(torch.full((1, 1, 1, 1), 2.0), torch.full((1, 1, 1, 1), 8.0), 2)
    assert s.flatten().tolist() == [2.0, 4.0, 6.0, 8.0]
    # a confident coarse estimate (sigma 0) is widened to the minimum width, then clamped
    zero = torch.zeros(1)
    lo, hi = search_range(torch.full((1, 1, 2, 2), 1.0), torch.zeros(1, 1, 2, 2), zero, zero,
                          (4, 4), 6.0, 10.0)
    assert torch.all(lo == 0) and torch.all(hi == 5)  # 2 -/+ 3, clamped at 0


def test_igev_context_upsample_keeps_a_constant_field():
    from dms_ray.depth.backbones.igev_stereo import context_upsample

    weights = torch.softmax(torch.randn(1, 9, 12, 16, generator=torch.Generator().manual_seed(3)),
                            1)
    up = context_upsample(torch.full((1, 1, 3, 4), 6.0), weights)
    assert up.shape == (1, 1, 12, 16)
    torch.testing.assert_close(up[..., 4:8, 4:12], torch.full((1, 1, 4, 8), 6.0))


def test_mobilenet_pyramid_scales():
    from dms_ray.depth.backbones.mobilenet import MobileNetV2Pyramid

    net = MobileNetV2Pyramid(1.0)
    feats = net(torch.rand(1, 3, 64, 128))
    assert [tuple(f.shape[1:]) for f in feats] == [(48, 16, 32), (64, 8, 16), (192, 4, 8),
                                                   (160, 2, 4)]
    assert net.channels == (48, 64, 192, 160)
