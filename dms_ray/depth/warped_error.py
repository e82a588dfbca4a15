"""Every view warped by every disparity map and scored against the left image, in one stacked
pass: the machinery under :func:`dms_ray.depth.losses.min_reprojection_losses`.

The photometric error is Monodepth2's (Godard et al., ICCV 2019: ``alpha · (1 - SSIM) / 2 +
(1 - alpha) · L1`` on a 3×3 window after reflection padding); the views are sampled at ``x - s·d``
with :func:`dms_ray.depth.geometry.warp_by_disparity`'s linear interpolation (DMS, ICCV 2025:
each view at its baseline position s). Two implementations of the same arithmetic:

- torch (:class:`WarpedPhotometricError`, any device): one ``gather`` for every view and map,
  one SSIM over the stack, the SSIM gradient written out;
- numba (:class:`CompiledWarpedPhotometricError`, float32 on a CPU): the kernels of
  :mod:`dms_ray.depth.photometric_kernels`, image by image in one pass each way.

``kernel="auto"`` picks numba where it can run (:func:`use_compiled`).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F

from dms_ray.depth.geometry import SSIM_C1, SSIM_C2
from dms_ray.torch_utils import runs_numba


class LossInputError(ValueError):
    """Tensors of the wrong shape handed to a loss function."""


def check_image(x: torch.Tensor, name: str, where: str) -> None:
    if x.ndim != 4:
        raise LossInputError(f"{where}: {name} must be [B, C, H, W], got {tuple(x.shape)}")
    if x.shape[-1] < 2 or x.shape[-2] < 2:
        raise LossInputError(f"{where}: {name} must be at least 2x2, got {tuple(x.shape)}")


def at_least_fp32(t: torch.Tensor) -> torch.Tensor:
    """fp16/bf16 → float32: SSIM's E[x²] − μ² cancels badly in half precision (AMP)."""
    return t.float() if t.dtype in (torch.float16, torch.bfloat16) else t


def stack_views(left: torch.Tensor, views: Mapping[float, torch.Tensor], where: str
                 ) -> tuple[torch.Tensor, torch.Tensor, list[float]]:
    """Views as one ``[V, B, C, H, W]`` tensor (at least float32), positions ``[V]``, their list."""
    check_image(left, "left", where)
    if not views:
        raise LossInputError(f"{where}: views is empty")
    for s, image in views.items():
        if image.shape != left.shape:
            raise LossInputError(
                f"{where}: view at s={s} has shape {tuple(image.shape)}, left has {tuple(left.shape)}"
            )
    dtype = at_least_fp32(left).dtype
    for image in views.values():
        dtype = torch.promote_types(dtype, at_least_fp32(image).dtype)
    stacked = torch.stack([image.to(dtype) for image in views.values()])  # [V, B, C, H, W]
    positions = [float(s) for s in views]
    return stacked, torch.tensor(positions, dtype=dtype, device=left.device), positions


def padded_stats(target: torch.Tensor) -> dict[str, torch.Tensor]:
    """The target's share of :func:`ssim`, computed once for every view and disparity map."""
    yp = F.pad(target, (1, 1, 1, 1), mode="reflect")
    mu_y = _box3(yp)
    sigma_y = _box3(yp * yp) - mu_y * mu_y
    return {"yp": yp, "y": target, "two_mu_y": 2 * mu_y, "mu_y2_c1": mu_y * mu_y + SSIM_C1,
            "mu_y": mu_y, "sigma_y_c2": sigma_y + SSIM_C2}


def _box3(t: torch.Tensor) -> torch.Tensor:
    """3×3 mean over ``[..., H+2, W+2]`` → ``[..., H, W]`` (``avg_pool2d(t, 3, 1)`` as two
    separable sums of shifted slices: torch's CPU ``avg_pool2d`` is several times slower)."""
    r = t[..., :-2, :] + t[..., 1:-1, :]
    r += t[..., 2:, :]
    out = r[..., :-2] + r[..., 1:-1]
    out += r[..., 2:]
    return out.mul_(1.0 / 9.0)


def _box3_transpose(g: torch.Tensor) -> torch.Tensor:
    """Adjoint of :func:`_box3`: ``[..., H, W]`` → ``[..., H+2, W+2]``."""
    return _box3(F.pad(g, (2, 2, 2, 2)))


def pe_forward(xp: torch.Tensor, st: dict[str, torch.Tensor], alpha: float
                ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """Photometric error of padded ``xp`` ``[..., B, C, H+2, W+2]`` against ``st``'s target,
    ``[..., B, 1, H, W]``, and the SSIM terms its gradient needs."""
    c = xp.shape[-3]
    mu_x = _box3(xp)
    exx = _box3(xp * xp)
    exy = _box3(xp * st["yp"])
    mu_x2 = mu_x * mu_x
    a1 = (mu_x * st["two_mu_y"]).add_(SSIM_C1)
    a2 = (exy - mu_x * st["mu_y"]).mul_(2.0).add_(SSIM_C2)
    b1 = mu_x2 + st["mu_y2_c1"]
    b2 = (exx - mu_x2).add_(st["sigma_y_c2"])
    den = b1 * b2
    s = a1 * a2 / den
    # sum over channels of (1 - clamp(s)) = C - sum of clamp(s): one channel from here on
    dssim = s.clamp(-1.0, 1.0).sum(-3, keepdim=True).neg_().add_(c)
    diff = xp[..., 1:-1, 1:-1] - st["y"]
    l1 = diff.abs().sum(-3, keepdim=True)
    pe = dssim.mul_(alpha / (2.0 * c)).add_(l1, alpha=(1.0 - alpha) / c)
    return pe, (mu_x, a1, a2, b1, b2, den, s, diff)


class WarpedPhotometricError(torch.autograd.Function):
    """``pe(v0 + frac·dv)``: the warp's linear interpolation and :func:`photometric_error`
    fused, with the SSIM gradient written out (autograd through the pooling and the twenty-odd
    elementwise steps costs several times the forward on CPU). Only ``frac`` gets a gradient."""

    @staticmethod
    def forward(ctx, frac, v0, dv, st, alpha):  # type: ignore[override]
        xp = torch.addcmul(v0, frac, dv)  # [n, V, B, C, H+2, W+2]
        pe, (mu_x, a1, a2, b1, b2, den, s, diff) = pe_forward(xp, st, alpha)
        ctx.save_for_backward(xp, dv, mu_x, a1, a2, b1, b2, den, s, torch.sign(diff))
        ctx.st, ctx.alpha = st, alpha
        return pe

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        xp, dv, mu_x, a1, a2, b1, b2, den, s, sign = ctx.saved_tensors
        st, alpha = ctx.st, ctx.alpha
        c = xp.shape[-3]
        # s = A1·A2 / (B1·B2); d pe / d s = -alpha / (2C) inside the clamp (bounds included;
        # SSIM rarely leaves [-1, 1], so the mask is built only when it does)
        g_s = grad * (-alpha / (2.0 * c))
        if bool(s.abs().amax() > 1.0):
            g_s = g_s * ((s >= -1.0) & (s <= 1.0))
        inv = g_s / den
        g_mu = (st["mu_y"] * (a2 - a1) - mu_x * s * (b2 - b1)).mul_(2.0).mul_(inv)
        g_exy = (a1 * inv).mul_(2.0)
        g_exx = (s / b2).mul_(g_s).neg_()
        gx = _box3_transpose(g_mu)
        gx.addcmul_(xp, _box3_transpose(g_exx), value=2.0)
        gx.addcmul_(st["yp"], _box3_transpose(g_exy))
        gx[..., 1:-1, 1:-1].addcmul_(sign, grad, value=(1.0 - alpha) / c)
        g_frac = (gx * dv).sum(-3, keepdim=True)
        return g_frac, None, None, None, None


def sample_coords(positions: torch.Tensor, disps: torch.Tensor, w: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample coordinates ``x - s·d`` of every view for every disparity map, reflect-padded and
    clamped: ``positions`` ``[V]``, ``disps`` ``[N, B, 1, H, W]`` → ``xs_p`` ``[N, V, B, 1, H+2,
    W+2]`` and ``in_frame`` ``[N, V, B, 1, H, W]``. The coordinate is reflect-padded instead of
    the warped image (the same values, one channel instead of C)."""
    n, b, _, h, _ = disps.shape
    v = positions.shape[0]
    x = torch.arange(w, dtype=disps.dtype, device=disps.device)
    xs = x - positions.view(1, v, 1, 1, 1, 1) * disps[:, None]  # [N, V, B, 1, H, W]
    in_frame = (xs >= 0) & (xs <= w - 1)
    xs_p = F.pad(xs.reshape(n * v * b, 1, h, w), (1, 1, 1, 1), mode="reflect")
    return xs_p.view(n, v, b, 1, h + 2, w + 2).clamp(0, w - 1), in_frame


def gather_padded(images_rp: torch.Tensor, xs_p: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every view sampled at ``xs_p`` (:func:`sample_coords`) in one ``gather``.

    ``images_rp`` ``[V, B, C, H+2, W]`` (rows reflect-padded) → ``frac`` ``[N, V, B, 1, H+2,
    W+2]``, ``v0`` and ``dv = v1 - v0`` ``[N, V, B, C, H+2, W+2]`` with ``v0 + frac·dv =
    reflect_pad(warp_by_disparity(view_v, disp_n, s_v))`` (the interpolation is
    :func:`dms_ray.depth.geometry.warp_by_disparity`'s).
    """
    n, v, b, _, hp, wp = xs_p.shape
    c, w = images_rp.shape[2], images_rp.shape[-1]
    x0 = xs_p.detach().floor()
    frac = xs_p - x0  # carries the gradient with respect to disp
    i0 = x0.long()
    i1 = (i0 + 1).clamp_(max=w - 1)
    full = (n, v, b, c, hp, wp)
    src = images_rp.unsqueeze(0).expand(n, v, b, c, hp, w)
    v0 = src.gather(5, i0.expand(full))
    dv = src.gather(5, i1.expand(full)).sub_(v0)
    return frac, v0, dv


class CompiledWarpedPhotometricError(torch.autograd.Function):
    """:class:`WarpedPhotometricError` from the sample coordinates, by the numba kernels of
    :mod:`dms_ray.depth.photometric_kernels` (CPU; one pass each way, nothing saved but the
    inputs). Only ``xs_p`` gets a gradient."""

    @staticmethod
    def forward(ctx, xs_p, images_rp, st, alpha):  # type: ignore[override]
        from dms_ray.depth import photometric_kernels as pk

        n, v, b, _, hp, wp = xs_p.shape
        keep = (images_rp.detach().reshape(v * b, *images_rp.shape[2:]).contiguous(),
                xs_p.detach().reshape(n * v * b, hp, wp).contiguous(),
                st["yp"].contiguous(), st["mu_y"].contiguous(), st["sigma_y_c2"].contiguous())
        ctx.keep, ctx.alpha, ctx.vb = keep, float(alpha), (v, b)  # tensors own the memory
        pe = torch.empty(n * v * b, hp - 2, wp - 2)
        args = (*[t.numpy() for t in keep], ctx.alpha, v, b, pe.numpy())
        pk.run_split(pk.pe_forward, args, n * v * b, torch.get_num_threads())
        return pe.view(n, v, b, 1, hp - 2, wp - 2)

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        from dms_ray.depth import photometric_kernels as pk

        k, hp, wp = ctx.keep[1].shape
        g = grad.reshape(k, hp - 2, wp - 2).to(torch.float32).contiguous()
        out = torch.empty(k, hp, wp)
        args = (*[t.numpy() for t in ctx.keep], ctx.alpha, *ctx.vb, g.numpy(), out.numpy())
        pk.run_split(pk.pe_backward, args, k, torch.get_num_threads())
        return out.view(grad.shape[:3] + (1, hp, wp)), None, None, None


def use_compiled(kernel: str, image: torch.Tensor) -> bool:
    """Whether the loss runs the numba kernels (``kernel``: ``auto``, ``numba`` or ``torch``):
    float32 images on a CPU with numba installed."""
    from dms_ray.depth.photometric_kernels import HAVE_NUMBA

    usable = HAVE_NUMBA and image.device.type == "cpu" and image.dtype == torch.float32
    return runs_numba(kernel, usable, "loss", "numba and float32 images on a CPU",
                      LossInputError)
