"""Photometric losses: SSIM/pe known values, minimum over views, auto-masking, smoothness."""

from __future__ import annotations

import math

import pytest
import torch

from dms_ray.depth.geometry import warp_by_disparity
from dms_ray.depth.losses import (
    SSIM_C1,
    LossInputError,
    min_reprojection_loss,
    min_reprojection_losses,
    multiscale_loss,
    photometric_error,
    scale_weights,
    smoothness_loss,
    ssim,
    upsample_disparity,
)
from dms_ray.depth.photometric_kernels import HAVE_NUMBA

H, W = 12, 32


def _texture(seed: int, shape: tuple[int, ...] = (1, 3, H, W)) -> torch.Tensor:
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed))


def _smooth_scene(d_px: float, position: float, h: int = H, w: int = W) -> torch.Tensor:
    """Analytic texture seen from ``position``: view(u) = f(u + s·d) (docs/DESIGN.md convention)."""
    u = torch.arange(w, dtype=torch.float64).view(1, 1, 1, w) + position * d_px
    y = torch.arange(h, dtype=torch.float64).view(1, 1, h, 1)
    periods = ((19, 3), (29, 5), (37, 2))
    chans = [0.5 + 0.2 * torch.sin(2 * math.pi * u / p + 0.7 * y / q) for p, q in periods]
    return torch.cat([c.expand(1, 1, h, w) for c in chans], 1).float()  # [1, 3, H, W]


def test_identical_images_give_zero_error() -> None:
    x = _texture(0)
    torch.testing.assert_close(ssim(x, x), torch.ones_like(x))
    pe = photometric_error(x, x)
    assert pe.shape == (1, 1, H, W)
    assert pe.abs().max().item() < 1e-6


def test_photometric_error_of_constant_images_matches_hand_value() -> None:
    a, b = 0.2, 0.6
    x = torch.full((1, 3, 4, 5), a, dtype=torch.float64)
    y = torch.full((1, 3, 4, 5), b, dtype=torch.float64)
    # constant patches: sigmas vanish, SSIM = (2ab + C1) / (a² + b² + C1)
    s = (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1)
    expected = 0.85 / 2 * (1 - s) + 0.15 * abs(a - b)
    full = torch.full((1, 1, 4, 5), expected, dtype=torch.float64)
    torch.testing.assert_close(photometric_error(x, y), full)
    torch.testing.assert_close(photometric_error(x, y, alpha=0.0), torch.full_like(full, 0.4))


def test_minimum_picks_the_view_that_is_right_per_half() -> None:
    left = _texture(1)
    d = 2.0
    disp = torch.full((1, 1, H, W), d)
    right_true = torch.roll(left, shifts=-2, dims=3)  # right(u) = left(u + d)
    ll_true = torch.roll(left, shifts=2, dims=3)  # ll(u) = left(u - d)
    noise = _texture(2)
    half = W // 2
    # view A (s = 1) is right on the left half only; view B (s = -1) on the right half only
    view_a = torch.where(torch.arange(W) < half - 4, right_true, noise)
    view_b = torch.where(torch.arange(W) >= half + 4, ll_true, noise)
    loss, extras = min_reprojection_loss(left, {1.0: view_a, -1.0: view_b}, disp)
    argmin, positions = extras["argmin"][0, 0], extras["positions"]
    assert positions == [1.0, -1.0]
    a_zone = slice(4, half - 8)  # x - 2 lands where A is right, SSIM window included
    b_zone = slice(half + 8, W - 4)
    assert (argmin[1:-1, a_zone] == 0).all()
    assert (argmin[1:-1, b_zone] == 1).all()
    err = extras["min_error"][0, 0]
    assert err[1:-1, a_zone].max() < 1e-5 and err[1:-1, b_zone].max() < 1e-5
    single, _ = min_reprojection_loss(left, {1.0: view_a}, disp)
    assert loss < single


def test_in_frame_view_wins_over_out_of_frame_one() -> None:
    left = _texture(3)
    disp = torch.full((1, 1, H, W), 3.0)
    right = torch.roll(left, shifts=-3, dims=3)
    # x < 3: the right sample is out of frame; make its border sample look perfect anyway
    right_cheat = right.clone()
    right_cheat[..., 0] = left[..., 0]
    ll = torch.roll(left, shifts=3, dims=3) + 0.05
    _, extras = min_reprojection_loss(left, {1.0: right_cheat, -1.0: ll}, disp)
    assert (extras["argmin"][0, 0, :, :3] == 1).all()  # ll is in frame there
    assert extras["in_frame_any"].all()
    _, only_r = min_reprojection_loss(left, {1.0: right}, disp)
    assert not only_r["in_frame_any"][..., :3].any() and only_r["in_frame_any"][..., 3:].all()


def test_automask_masks_static_pixels() -> None:
    left = _texture(4)
    disp = torch.full((1, 1, H, W), 2.0)
    right = torch.roll(left, shifts=-2, dims=3)
    right[:, :, H // 2 :] = left[:, :, H // 2 :]  # bottom half static (moves with the camera)
    loss_masked, extras = min_reprojection_loss(left, {1.0: right}, disp, automask=True)
    mask = extras["mask"][0, 0]
    assert mask[1 : H // 2 - 1, 3:-1].all()  # moving, correctly warped: kept
    assert not mask[H // 2 + 1 :].any()  # static: identity error 0 is never beaten
    loss_plain, _ = min_reprojection_loss(left, {1.0: right}, disp)
    assert loss_masked < loss_plain


@pytest.fixture
def one_thread():
    """Tiny ops in a loop: one torch thread (two threads on busy shared cores wait on each other)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_true_disparity_beats_wrong_and_gradient_descent_finds_it(one_thread) -> None:
    d_true = 2.5
    left, right, ll = (_smooth_scene(d_true, s) for s in (0.0, 1.0, -1.0))
    views = {1.0: right, -1.0: ll}

    def loss_at(d: float) -> float:
        return min_reprojection_loss(left, views, torch.full((1, 1, H, W), d))[0].item()

    assert loss_at(d_true) < 1e-3  # linear interpolation of the sinusoids at half a pixel
    assert loss_at(d_true) < loss_at(d_true - 1.0) and loss_at(d_true) < loss_at(d_true + 0.5)
    d = torch.tensor(1.5, requires_grad=True)
    opt = torch.optim.Adam([d], lr=0.1)
    for _ in range(60):
        opt.zero_grad()
        loss, _ = min_reprojection_loss(left, views, d.expand(1, 1, H, W))
        loss.backward()
        opt.step()
    assert abs(d.item() - d_true) < 0.1


def test_smoothness() -> None:
    image = _texture(5)
    assert smoothness_loss(torch.full((1, 1, H, W), 7.0), image).item() == 0.0
    step = torch.ones(1, 1, H, W)
    step[..., W // 2 :] = 3.0
    flat = torch.full((1, 3, H, W), 0.5)
    edge = flat.clone()
    edge[..., W // 2 :] = 1.0  # an image edge exactly where the disparity steps
    on_flat, on_edge = smoothness_loss(step, flat).item(), smoothness_loss(step, edge).item()
    # |Δd*| = 2 / mean(d) = 1 on one column of W - 1: flat image -> 1/(W-1); edge -> × e^{-0.5}
    assert on_flat == pytest.approx(1 / (W - 1), rel=1e-5)
    assert on_edge == pytest.approx(math.exp(-0.5) / (W - 1), rel=1e-5)
    assert smoothness_loss(5 * step, flat).item() == pytest.approx(on_flat, rel=1e-5)  # scale-free


def test_upsample_disparity_scales_values() -> None:
    disp = torch.full((2, 1, 4, 8), 1.5)
    up = upsample_disparity(disp, (8, 16))
    assert up.shape == (2, 1, 8, 16)
    torch.testing.assert_close(up, torch.full_like(up, 3.0))


def test_multiscale_loss_true_disparity_and_weights() -> None:
    d_true = 2.0
    left, right, ll = (_smooth_scene(d_true, s, 16, 32) for s in (0.0, 1.0, -1.0))
    views = {1.0: right, -1.0: ll}  # ll covers the right view's out-of-frame band
    assert scale_weights(3) == [1.0, 0.5, 0.25]

    def pyramid(d: float) -> list[torch.Tensor]:  # disparity in each scale's own pixels
        return [torch.full((1, 1, 16 // 2**i, 32 // 2**i), d / 2**i) for i in range(3)]

    good, extras = multiscale_loss(left, views, pyramid(d_true))
    bad, _ = multiscale_loss(left, views, pyramid(d_true + 1.0))
    assert good.item() < 1e-4 < bad.item()
    assert extras["photometric"].shape == (3,) and extras["smoothness"].shape == (3,)
    assert extras["min_error"].shape == (1, 1, 16, 32)
    # only the full scale weighted: equals the single-scale loss
    single, _ = min_reprojection_loss(left, {1.0: right}, torch.full((1, 1, 16, 32), 3.0))
    only_full, _ = multiscale_loss(left, {1.0: right}, pyramid(3.0), weights=[1, 0, 0])
    assert only_full.item() == pytest.approx(single.item(), rel=1e-6)
    with pytest.raises(LossInputError, match="weights"):
        multiscale_loss(left, {1.0: right}, pyramid(2.0), weights=[1.0])


def test_gradient_reaches_disp_and_shapes_are_checked() -> None:
    left, right = _texture(6), _texture(7)
    disp = torch.full((1, 1, H, W), 1.3, requires_grad=True)
    loss, _ = min_reprojection_loss(left, {1.0: right, 0.5: _texture(8)}, disp, automask=True)
    loss.backward()
    assert disp.grad is not None and torch.isfinite(disp.grad).all() and disp.grad.abs().sum() > 0
    with pytest.raises(LossInputError, match="disp must be"):
        min_reprojection_loss(left, {1.0: right}, torch.zeros(1, 1, H, W - 1))
    with pytest.raises(LossInputError, match="view at s=1.0"):
        min_reprojection_loss(left, {1.0: right[..., :-1]}, torch.zeros(1, 1, H, W))
    with pytest.raises(LossInputError, match="empty"):
        min_reprojection_loss(left, {}, torch.zeros(1, 1, H, W))
    with pytest.raises(LossInputError, match="shapes differ"):
        photometric_error(left, right[..., :-1])


def test_single_view_loss_equals_monodepth2_style_stereo_loss() -> None:
    left, right = _texture(11), _texture(9)
    disp = 4.0 * _texture(10, (1, 1, H, W))
    warped, _ = warp_by_disparity(right, disp, 1.0)
    loss, _ = min_reprojection_loss(left, {1.0: right}, disp)
    assert loss.item() == pytest.approx(photometric_error(warped, left).mean().item(), rel=1e-6)


# --- the per-view computation the stacked loss replaced, kept here as the reference -----------

def _reference_min_reprojection(left, views, disp, automask=False, alpha=0.85):
    """One ``warp_by_disparity`` and one SSIM per view, minimum over ``torch.cat`` (the old loss)."""
    errors, ranks = [], []
    for s, image in views.items():
        warped, in_frame = warp_by_disparity(image, disp, float(s))
        pe = photometric_error(warped, left, alpha)
        errors.append(pe)
        ranks.append(pe.detach() + 1e4 * (~in_frame).to(pe.dtype))
    err, rank = torch.cat(errors, 1), torch.cat(ranks, 1)
    argmin = rank.argmin(1, keepdim=True)
    min_error = err.gather(1, argmin)
    if automask:
        with torch.no_grad():
            identity = torch.cat([photometric_error(v, left, alpha) for v in views.values()],
                                 1).amin(1, keepdim=True)
        mask = min_error.detach() < identity
        return (min_error * mask).sum() / mask.sum().clamp(min=1), min_error, argmin, mask
    return min_error.mean(), min_error, argmin, torch.ones_like(min_error, dtype=torch.bool)


def _reference_multiscale(left, views, disps, iterates, weights, smoothness_weight, automask):
    total = left.new_zeros(())
    size = tuple(left.shape[-2:])
    for i, (d, w) in enumerate(zip(disps, weights, strict=True)):
        pe = _reference_min_reprojection(left, views, upsample_disparity(d, size), automask)[0]
        image = left if tuple(d.shape[-2:]) == size else torch.nn.functional.interpolate(
            left, size=d.shape[-2:], mode="area")
        total = total + w * (pe + smoothness_weight / 2**i * smoothness_loss(d, image))
    for d, g in iterates:
        total = total + g * _reference_min_reprojection(left, views, d, automask)[0]
    return total


# positions beyond [-1, 2] included (views extrapolated further out)
POSITIONS = (1.0, -1.0, 2.0, 0.5, 1 / 3, -2.5, 3.25)


KERNELS = ["torch", pytest.param("numba", marks=pytest.mark.skipif(
    not HAVE_NUMBA, reason="numba not installed"))]


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("automask", [False, True])
def test_stacked_loss_equals_per_view_reference_with_gradients(one_thread, automask,
                                                               kernel) -> None:
    b, h, w = 2, 10, 24
    left = _texture(20, (b, 3, h, w))
    views = {s: _texture(21 + i, (b, 3, h, w)) for i, s in enumerate(POSITIONS)}
    disp = (6.0 * _texture(30, (b, 1, h, w))).requires_grad_()
    loss, extras = min_reprojection_loss(left, views, disp, automask=automask, kernel=kernel)
    (grad,) = torch.autograd.grad(loss, disp)
    ref, ref_min, ref_argmin, ref_mask = _reference_min_reprojection(left, views, disp, automask)
    (ref_grad,) = torch.autograd.grad(ref, disp)
    assert abs(loss.item() - ref.item()) < 1e-6
    torch.testing.assert_close(grad, ref_grad, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(extras["min_error"], ref_min, atol=1e-6, rtol=1e-5)
    assert torch.equal(extras["argmin"], ref_argmin) and torch.equal(extras["mask"], ref_mask)
    assert extras["positions"] == list(POSITIONS)
    # disparities pushing samples out of frame on both sides, for every view
    far = (40.0 * _texture(31, (b, 1, h, w))).requires_grad_()
    got, ex = min_reprojection_loss(left, views, far, automask=automask, kernel=kernel)
    want, _, want_argmin, _ = _reference_min_reprojection(left, views, far, automask)
    assert abs(got.item() - want.item()) < 1e-6 and torch.equal(ex["argmin"], want_argmin)


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("automask", [False, True])
def test_stacked_multiscale_and_iterates_equal_reference(one_thread, automask, kernel) -> None:
    b, h, w = 1, 16, 32
    left = _texture(40, (b, 3, h, w))
    views = {s: _texture(41 + i, (b, 3, h, w)) for i, s in enumerate(POSITIONS[:4])}
    scales = [(8.0 / 2**i * _texture(50 + i, (b, 1, h // 2**i, w // 2**i))).requires_grad_()
              for i in range(4)]
    iters = [(6.0 * _texture(60 + i, (b, 1, h, w))).requires_grad_() for i in range(3)]
    pairs = [(d, 0.9 ** (3 - i)) for i, d in enumerate(iters)]
    weights = [0.25] * 4
    loss, extras = multiscale_loss(left, views, scales, weights=weights, automask=automask,
                                   iterates=pairs, kernel=kernel)
    ref = _reference_multiscale(left, views, scales, pairs, weights, 1e-3, automask)
    assert abs(loss.item() - ref.item()) < 1e-6
    grads = torch.autograd.grad(loss, scales + iters)
    ref_grads = torch.autograd.grad(ref, scales + iters)
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r, atol=1e-6, rtol=1e-5)
    assert extras["photometric"].shape == (4,)


def test_stacked_loss_chunks_disparity_maps(monkeypatch) -> None:
    import dms_ray.depth.losses as losses

    left = _texture(70)
    views = {1.0: _texture(71), -1.0: _texture(72)}
    disps = [4.0 * _texture(73 + i, (1, 1, H, W)) for i in range(5)]
    whole, _ = losses.min_reprojection_losses(left, views, disps)
    monkeypatch.setattr(losses, "_MAX_STACK_ELEMENTS", 1)  # one map per chunk
    chunked, _ = losses.min_reprojection_losses(left, views, disps)
    torch.testing.assert_close(whole, chunked, atol=1e-7, rtol=0)
    singles = torch.stack([min_reprojection_loss(left, views, d)[0] for d in disps])
    torch.testing.assert_close(whole, singles, atol=1e-7, rtol=0)


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")
def test_compiled_kernel_split_over_threads_equals_one_thread() -> None:
    """The numba kernels split the images over torch's threads: any split gives the same
    values and gradients as one thread (each image is computed by one thread alone)."""
    left = _texture(80, (2, 3, 12, 40))
    views = {s: _texture(81 + i, (2, 3, 12, 40)) for i, s in enumerate(POSITIONS[:3])}
    disps = [(5.0 * _texture(90 + i, (2, 1, 12, 40))).requires_grad_() for i in range(3)]
    results = []
    before = torch.get_num_threads()
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            losses, _ = min_reprojection_losses(left, views, disps, kernel="numba")
            results.append((losses.detach(), torch.autograd.grad(losses.sum(), disps)))
    finally:
        torch.set_num_threads(before)
    for losses, grads in results[1:]:
        assert torch.equal(losses, results[0][0])
        assert all(torch.equal(g, r) for g, r in zip(grads, results[0][1], strict=True))


def test_loss_kernel_choice_is_checked() -> None:
    left = _texture(100)
    views = {1.0: _texture(101)}
    disp = 3.0 * _texture(102, (1, 1, H, W))
    with pytest.raises(LossInputError, match="choose one of"):
        min_reprojection_loss(left, views, disp, kernel="fast")
    with pytest.raises(LossInputError, match="float32 images on a CPU"):
        min_reprojection_loss(left.double(), {1.0: views[1.0].double()}, disp.double(),
                              kernel="numba")
    # float64 falls back to the torch code under "auto" and equals it
    auto, _ = min_reprojection_loss(left.double(), {1.0: views[1.0].double()}, disp.double())
    ref, _ = min_reprojection_loss(left.double(), {1.0: views[1.0].double()}, disp.double(),
                                   kernel="torch")
    assert auto.item() == ref.item()


# ---------------------------------------------------------------------------------------------
# PASMnet's own objective with DMS views: the minimum replaces L_P (issue 28)
# ---------------------------------------------------------------------------------------------


def _fake_pasmnet_out(disp: torch.Tensor, valid: torch.Tensor) -> dict:
    """A training-mode PASMnet output with uniform attention maps at one 1/4 scale."""
    b, _, h, w = disp.shape
    att = torch.full((b, h // 4, w // 4, w // 4), 4.0 / w)
    ones = torch.ones(b, 1, h // 4, w // 4)
    return {"disp": disp, "valid_mask": valid,
            "pam": {"att": [(att, att)] * 3, "att_cycle": [(att, att)] * 3,
                    "valid": [(ones, ones)] * 3}}


def test_pasmnet_dms_minimum_replaces_its_photometric_term():
    """With r alone the minimum is PASMnet's L_P; with views it stands in L_P's place: the
    total is the r-only total minus L_P plus the minimum (the old code added the minimum on
    top of L_P, so r counted twice)."""
    from dms_ray.depth.backbones.pasmnet_losses import (
        min_photometric_loss,
        pasmnet_loss,
        photometric_loss,
    )

    d = 2.0
    left, right, ll = (_smooth_scene(d, s, 16, 32) for s in (0.0, 1.0, -1.0))
    disp = torch.full((1, 1, 16, 32), d)
    valid = torch.ones(1, 1, 16, 32)
    valid[..., :3] = 0  # the right view does not see the first columns
    l_p = photometric_loss(left, right, disp, valid)
    torch.testing.assert_close(min_photometric_loss(left, {1.0: right}, disp, valid), l_p)
    out = _fake_pasmnet_out(disp, valid)
    r_only, logs_r = pasmnet_loss(out, left, right)
    with_views, logs_v = pasmnet_loss(out, left, right, views={1.0: right, -1.0: ll})
    l_min = min_photometric_loss(left, {1.0: right, -1.0: ll}, disp, valid)
    torch.testing.assert_close(with_views, r_only - l_p + l_min)
    assert logs_v["photometric"] == pytest.approx(float(l_min)) == logs_v["dms_min"]
    assert "dms_min" not in logs_r
    # the masked-out columns of r are covered by ll (exact there): never above r's masked L_P
    assert float(l_min) <= float(l_p) + 1e-7
    with pytest.raises(ValueError, match="right view"):
        pasmnet_loss(out, left, right, views={-1.0: ll, 2.0: ll})


def test_train_step_pasmnet_kind_counts_r_once():
    """depth_loss with loss.kind=pasmnet and DMS views: the photometric term is the minimum
    alone (not L_P + minimum)."""
    from dms_ray.depth.backbones.pasmnet_losses import min_photometric_loss, pasmnet_loss
    from dms_ray.depth.config import LossConfig
    from dms_ray.depth.step import _pasmnet_loss

    d = 2.0
    left, right, rr = (_smooth_scene(d, s, 16, 32) for s in (0.0, 1.0, 2.0))
    disp = torch.full((1, 1, 16, 32), d)
    valid = torch.ones(1, 1, 16, 32)
    out = _fake_pasmnet_out(disp, valid)
    total, logs = _pasmnet_loss(out, left, {1.0: right, 2.0: rr}, LossConfig(kind="pasmnet"))
    r_only, logs_r = pasmnet_loss(out, left, right)
    l_min = min_photometric_loss(left, {1.0: right, 2.0: rr}, disp, valid)
    torch.testing.assert_close(total, r_only - logs_r["photometric"] + l_min)
    assert logs["loss"] == pytest.approx(float(total))
