"""Compiled (numba) CPU kernels of the warped photometric error and its gradient.

:func:`dms_ray.depth.losses.min_reprojection_losses` scores every view warped by every disparity
map against the left image with Monodepth2's photometric error (Godard et al., ICCV 2019:
``alpha · (1 - SSIM) / 2 + (1 - alpha) · L1``, 3×3 SSIM after reflection padding). In torch that
is some thirty whole-tensor passes forward and as many backward, each reading and writing
``[N, V, B, C, H+2, W+2]`` floats: on a CPU the loss of a 4-view step cost about as much as the
network (tiny stereonet at 64×128: 13.7 s of a 26.7 s profile). These kernels do the same
arithmetic image by image, pixel by pixel, in one pass each way, sampling the views straight
from their rows (no warped copies in memory) and recomputing the forward terms in the backward
pass instead of saving them. The 3×3 means are separable sums fused with the SSIM arithmetic:
one horizontal pass writes the sums of x, x² and x·y, and the vertical sums are taken where
each output pixel is computed, so no per-channel temporaries are allocated.

The arithmetic is the torch code's (``warped_error.pe_forward`` and ``WarpedPhotometricError``,
which stay as the reference and the GPU path), in float32 like it (float32 inputs only); results
agree with it to float32 rounding. numba compiles on first use (``cache=True`` keeps the machine
code on disk). Each image is computed by one thread, so any split over threads gives the same
bits.
"""

from __future__ import annotations

import numpy as np

try:  # numba is a dependency; the torch code stays as the fallback (and the GPU path)
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    numba = None
    HAVE_NUMBA = False

from dms_ray.depth.geometry import SSIM_C1, SSIM_C2


def _jit(fn):
    """numba.njit with the disk cache, serial and without the GIL: :func:`run_split` gives each
    thread a contiguous range of images (a ``parallel=True`` / ``prange`` version of these loops
    aborted with a double free here, cause not found). ``error_model="numpy"``: a division by
    zero gives inf / nan instead of raising, so numba inserts no check before each division and
    LLVM vectorises the SSIM loops (measured: forward and backward both about 2× faster, the
    same bits)."""
    if not HAVE_NUMBA:
        return fn
    return numba.njit(cache=True, nogil=True, error_model="numpy",
                      fastmath={"nnan", "ninf", "nsz"})(fn)


@_jit
def _sample(src, xs, out, dv):  # pragma: no cover - compiled
    """Linear interpolation of ``src`` ``[C, H+2, W]`` (rows reflect-padded) at the clamped
    coordinates ``xs`` ``[H+2, W+2]`` → ``out`` and ``dv = v1 - v0`` ``[C, H+2, W+2]``
    (``geometry.warp_by_disparity``'s interpolation; ``d out / d xs = dv``)."""
    c_n, hp, w = src.shape
    wp = xs.shape[1]
    for i in range(hp):
        for j in range(wp):
            x = xs[i, j]
            i0 = int(x)  # = floor: the coordinates are clamped to [0, W-1]
            f = x - np.float32(i0)
            i1 = min(i0 + 1, w - 1)
            for c in range(c_n):
                a = src[c, i, i0]
                d = src[c, i, i1] - a
                out[c, i, j] = a + f * d
                dv[c, i, j] = d


@_jit
def _row_sums(xc, yc, r):  # pragma: no cover - compiled
    """Horizontal 3-sums of ``x``, ``x²`` and ``x·y`` in one pass: ``xc`` / ``yc`` ``[H+2, W+2]``
    → ``r`` ``[3, H+2, W]`` (the first half of a separable 3×3 mean, without the product
    planes as temporaries)."""
    hp, w = r.shape[1], r.shape[2]
    for i in range(hp):
        for j in range(w):
            a, b, c = xc[i, j], xc[i, j + 1], xc[i, j + 2]
            r[0, i, j] = a + b + c
            r[1, i, j] = a * a + b * b + c * c
            r[2, i, j] = a * yc[i, j] + b * yc[i, j + 1] + c * yc[i, j + 2]


@_jit
def _ssim_terms(r, i, j, my, sig_y_c2):  # pragma: no cover - compiled
    """SSIM's terms at output pixel (i, j) from :func:`_row_sums`' planes: mu_x, a1, a2, b1,
    b2, s (the names of ``warped_error.pe_forward``)."""
    one = np.float32
    ninth = one(1.0 / 9.0)
    mx = (r[0, i, j] + r[0, i + 1, j] + r[0, i + 2, j]) * ninth
    exx = (r[1, i, j] + r[1, i + 1, j] + r[1, i + 2, j]) * ninth
    exy = (r[2, i, j] + r[2, i + 1, j] + r[2, i + 2, j]) * ninth
    mx2 = mx * mx
    a1 = one(2.0) * mx * my + one(SSIM_C1)
    a2 = one(2.0) * (exy - mx * my) + one(SSIM_C2)
    b1 = mx2 + my * my + one(SSIM_C1)
    b2 = exx - mx2 + sig_y_c2
    return mx, a1, a2, b1, b2, a1 * a2 / (b1 * b2)


@_jit
def pe_forward(views_rp, xs_p, yp, mu_y, sig_y_c2, alpha, num_views, batch, out, k0, k1
               ):  # pragma: no cover - compiled
    """Photometric error of every view warped by every map, images ``k0 .. k1 - 1``.

    views_rp ``[V·B, C, H+2, W]`` (rows reflect-padded), xs_p ``[K, H+2, W+2]`` clamped sample
    coordinates with ``K = N·V·B`` in (map, view, batch) order, yp ``[B, C, H+2, W+2]`` the
    padded target, mu_y / sig_y_c2 ``[B, C, H, W]`` its 3×3 mean and variance + C2; writes
    ``out`` ``[K, H, W]``."""
    _, hp, wp = xs_p.shape
    c_n = views_rp.shape[1]
    h, w = hp - 2, wp - 2
    dt = np.float32
    one = np.float32
    w_ssim, w_l1 = one(alpha / (2.0 * c_n)), one((1.0 - alpha) / c_n)
    xp = np.empty((c_n, hp, wp), dtype=dt)
    dv = np.empty((c_n, hp, wp), dtype=dt)
    r = np.empty((3, hp, w), dtype=dt)
    for k in range(k0, k1):
        b = k % batch
        _sample(views_rp[(k // batch) % num_views * batch + b], xs_p[k], xp, dv)
        acc = out[k]
        acc[:] = 0
        for c in range(c_n):
            xc, yc, myc, syc = xp[c], yp[b, c], mu_y[b, c], sig_y_c2[b, c]
            _row_sums(xc, yc, r)
            for i in range(h):
                for j in range(w):
                    s = _ssim_terms(r, i, j, myc[i, j], syc[i, j])[5]
                    sc = min(one(1.0), max(one(-1.0), s))
                    acc[i, j] += w_ssim * (one(1.0) - sc) + w_l1 * abs(
                        xc[i + 1, j + 1] - yc[i + 1, j + 1])


@_jit
def pe_backward(views_rp, xs_p, yp, mu_y, sig_y_c2, alpha, num_views, batch, grad, out, k0, k1
                ):  # pragma: no cover - compiled
    """Gradient of ``sum(grad · pe_forward(...))`` with respect to ``xs_p``, images
    ``k0 .. k1 - 1``: writes ``out`` ``[K, H+2, W+2]``."""
    _, hp, wp = xs_p.shape
    c_n = views_rp.shape[1]
    h, w = hp - 2, wp - 2
    dt = np.float32
    one = np.float32
    ninth = one(1.0 / 9.0)
    g_ssim, w_l1 = one(-alpha / (2.0 * c_n)), one((1.0 - alpha) / c_n)
    xp = np.empty((c_n, hp, wp), dtype=dt)
    dv = np.empty((c_n, hp, wp), dtype=dt)
    r = np.empty((3, hp, w), dtype=dt)
    # d loss / d (mu_x, E[x²], E[xy]) per output pixel, zero-padded by 2: the adjoint of the
    # 3×3 mean is a 3×3 mean over these (r3: its horizontal sums)
    g3 = np.zeros((3, h + 4, w + 4), dtype=dt)
    r3 = np.empty((3, h + 4, wp), dtype=dt)
    for k in range(k0, k1):
        b = k % batch
        _sample(views_rp[(k // batch) % num_views * batch + b], xs_p[k], xp, dv)
        g = grad[k]
        acc = out[k]
        acc[:] = 0
        for c in range(c_n):
            xc, yc, dvc, myc, syc = xp[c], yp[b, c], dv[c], mu_y[b, c], sig_y_c2[b, c]
            _row_sums(xc, yc, r)
            for i in range(h):
                for j in range(w):
                    mx, a1, a2, b1, b2, s = _ssim_terms(r, i, j, myc[i, j], syc[i, j])
                    # the clamp passes the gradient inside [-1, 1], bounds included
                    inside = (s >= one(-1.0)) and (s <= one(1.0))
                    g_s = g[i, j] * g_ssim if inside else one(0.0)
                    inv = g_s / (b1 * b2)
                    g3[0, i + 2, j + 2] = one(2.0) * (myc[i, j] * (a2 - a1)
                                                      - mx * s * (b2 - b1)) * inv
                    g3[1, i + 2, j + 2] = -(s / b2) * g_s
                    g3[2, i + 2, j + 2] = one(2.0) * a1 * inv
            for m in range(3):
                for i in range(h + 4):
                    for j in range(wp):
                        r3[m, i, j] = g3[m, i, j] + g3[m, i, j + 1] + g3[m, i, j + 2]
            for i in range(hp):
                for j in range(wp):
                    t0 = (r3[0, i, j] + r3[0, i + 1, j] + r3[0, i + 2, j]) * ninth
                    t1 = (r3[1, i, j] + r3[1, i + 1, j] + r3[1, i + 2, j]) * ninth
                    t2 = (r3[2, i, j] + r3[2, i + 1, j] + r3[2, i + 2, j]) * ninth
                    acc[i, j] += (t0 + one(2.0) * xc[i, j] * t1 + yc[i, j] * t2) * dvc[i, j]
            for i in range(h):  # L1 at the centre pixels; torch.sign(0) = 0
                for j in range(w):
                    diff = xc[i + 1, j + 1] - yc[i + 1, j + 1]
                    if diff != 0:
                        sg = w_l1 * g[i, j] if diff > 0 else -w_l1 * g[i, j]
                        acc[i + 1, j + 1] += sg * dvc[i + 1, j + 1]


def _split(k: int, threads: int) -> list[tuple[int, int]]:
    n = max(1, min(threads, k))
    bounds = [k * t // n for t in range(n + 1)]
    return [(bounds[t], bounds[t + 1]) for t in range(n)]


def run_split(kernel, args: tuple, k: int, threads: int) -> None:
    """``kernel(*args, k0, k1)`` over ``0 .. k`` in ``threads`` contiguous parts, in parallel
    (the kernels release the GIL)."""
    parts = _split(k, threads)
    if len(parts) == 1:
        kernel(*args, 0, k)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(len(parts)) as pool:
        for fut in [pool.submit(kernel, *args, k0, k1) for k0, k1 in parts]:
            fut.result()


