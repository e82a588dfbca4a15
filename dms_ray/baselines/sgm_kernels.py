"""Compiled (numba) CPU kernels of SGM: census costs, the 8/4-path aggregation, the winner search.

The torch code of :mod:`dms_ray.baselines.sgm` and :mod:`dms_ray.baselines.sgm_cost` steps a whole row
or column of paths per tensor op; on a CPU each of those ~10 small ops per step costs more in
dispatch and memory traffic than the arithmetic. These kernels run the same recurrences pixel by
pixel with the disparity axis innermost and contiguous (``[H, W, D]``), as Hirschmüller's
(TPAMI 2008) and OpenCV's StereoSGBM implementations do: one forward sweep (top-left to
bottom-right) carries the paths whose predecessor was already visited (↓, ↘, ↙, →) and one
backward sweep the four opposite ones, each keeping only the previous row of path costs.

The arithmetic is the torch code's, in float32 and in the same order per path, so integer
costs (census, constant penalties) give bit-identical aggregated volumes; numba compiles each
kernel on first use (``cache=True`` keeps the machine code on disk for the next process).
"""

from __future__ import annotations

import numpy as np

try:  # numba is a dependency; the torch code stays as the fallback (and the GPU path)
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    numba = None
    HAVE_NUMBA = False

# Path order of the per-path P2 arrays: (dy, dx) with the predecessor of (y, x) at (y-dy, x-dx).
FORWARD_PATHS = ((1, 0), (1, 1), (1, -1), (0, 1))
BACKWARD_PATHS = ((-1, 0), (-1, 1), (-1, -1), (0, -1))


def _jit(fn=None, *, inline: bool = False):
    """numba.njit with the disk cache; no reassociation (the sums stay in the torch code's
    order), and no NaNs or infinities ever occur in the costs."""
    if fn is None:
        return lambda f: _jit(f, inline=inline)
    if not HAVE_NUMBA:
        return fn
    return numba.njit(cache=True, nogil=True, fastmath={"nnan", "ninf", "nsz"},
                      inline="always" if inline else "never")(fn)


@_jit(inline=True)
def _min8(a):  # pragma: no cover - compiled
    """``min(a)`` with eight independent accumulators: LLVM vectorises this (a plain running
    minimum stays scalar, and inside the path loop it keeps that loop scalar too)."""
    n = a.shape[0]
    if n < 8:
        m = a[0]
        for d in range(1, n):
            m = min(m, a[d])
        return m
    m0, m1, m2, m3, m4, m5, m6, m7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    e = 8
    while e + 8 <= n:
        m0 = min(m0, a[e])
        m1 = min(m1, a[e + 1])
        m2 = min(m2, a[e + 2])
        m3 = min(m3, a[e + 3])
        m4 = min(m4, a[e + 4])
        m5 = min(m5, a[e + 5])
        m6 = min(m6, a[e + 6])
        m7 = min(m7, a[e + 7])
        e += 8
    while e < n:
        m0 = min(m0, a[e])
        e += 1
    return min(min(min(m0, m1), min(m2, m3)), min(min(m4, m5), min(m6, m7)))


# Sentinel at both ends of the padded path-cost buffers: ``min(BIG, L(d±1)) + P1`` equals the
# one-sided term at d = 0 and d = D-1, so one branch-free loop covers every d.
_BIG = 1e30


@_jit(inline=True)
def _path_update(c, prev, m, p1, p2, out):  # pragma: no cover - compiled
    """``out[1 + d] = c[d] + min(prev[1 + d], prev[d] + p1, prev[2 + d] + p1, m + p2) - m``.

    ``prev`` and ``out`` are ``[D + 2]`` with ``_BIG`` sentinels at both ends; returns the
    minimum of the new path costs. ``min(prev[d] + p1, prev[d+2] + p1) == min(prev[d],
    prev[d+2]) + p1`` exactly (rounding is monotone): the torch code's values, bit for bit.
    """
    n = c.shape[0]
    mp2 = m + p2
    for d in range(n):
        v = min(min(prev[d + 1], mp2), min(prev[d], prev[d + 2]) + p1)
        out[d + 1] = c[d] + v - m
    return _min8(out[1 : n + 1])


@_jit(inline=True)
def _start(c, out):  # pragma: no cover - compiled
    """A path without predecessor: ``L = C`` into padded ``out``; returns ``min_d C``."""
    for d in range(c.shape[0]):
        out[d + 1] = c[d]
    return _min8(c)


@_jit
def _sweep(vol, p1, p2, forward, diagonals, total, horizontal):  # pragma: no cover - compiled
    """One sweep's 4 (or 2) paths.

    ``p2`` ``[4, H, W]``: P2 of each path at each pixel, in the order of ``FORWARD_PATHS`` /
    ``BACKWARD_PATHS``: three paths from the previous row (dx = 0, 1, -1; only dx = 0 without
    diagonals), then the horizontal one from the previous pixel of the same row. Where a path
    has no predecessor, ``L = C``. The sums follow the torch code's order, ``((rows ↓ + rows ↑)
    + →) + ←`` (``←`` first right of the middle column): the forward sweep writes its row paths'
    sum into ``total`` and its horizontal path into ``horizontal`` ``[H, W, D + 2]`` (padded);
    the backward sweep adds its row paths and both horizontal paths.
    """
    h, w, nd = vol.shape
    big = np.float32(_BIG)
    prev = np.full((3, w, nd + 2), big, np.float32)
    cur = np.full((3, w, nd + 2), big, np.float32)
    prev_min = np.zeros((3, w), np.float32)
    cur_min = np.zeros((3, w), np.float32)
    hrow = np.full(nd + 2, big, np.float32)
    hnew = np.full(nd + 2, big, np.float32)
    n_vert = 3 if diagonals else 1
    for yi in range(h):
        y = yi if forward else h - 1 - yi
        h_min = np.float32(0.0)
        for xi in range(w):
            x = xi if forward else w - 1 - xi
            c = vol[y, x]
            for k in range(n_vert):
                dx = 0 if k == 0 else (1 if k == 1 else -1)
                px = x - dx
                out = cur[k, x]
                if yi == 0 or px < 0 or px >= w:
                    cur_min[k, x] = _start(c, out)
                else:
                    cur_min[k, x] = _path_update(c, prev[k, px], prev_min[k, px], p1,
                                                 p2[k, y, x], out)
            # the horizontal path: forward it lives in ``horizontal``, backward in a row buffer
            if forward:
                hout = horizontal[y, x]
                hout[0] = big
                hout[nd + 1] = big
            else:
                hout = hnew
            if xi == 0:
                h_min = _start(c, hout)
            else:
                h_min = _path_update(c, hrow, h_min, p1, p2[3, y, x], hout)
            tot = total[y, x]
            r0, r1, r2 = cur[0, x, 1:], cur[1, x, 1:], cur[2, x, 1:]
            if forward:
                if diagonals:
                    for d in range(nd):
                        tot[d] = r0[d] + r1[d] + r2[d]
                else:
                    for d in range(nd):
                        tot[d] = r0[d]
                hrow = hout
            else:
                # the torch column scan adds → first left of the middle column, ← first right
                hf = horizontal[y, x, 1:]
                hb = hnew[1:]
                h1 = hf if x <= w - 1 - x else hb
                h2 = hb if x <= w - 1 - x else hf
                if diagonals:
                    for d in range(nd):
                        tot[d] = tot[d] + (r0[d] + r1[d] + r2[d]) + h1[d] + h2[d]
                else:
                    for d in range(nd):
                        tot[d] = tot[d] + r0[d] + h1[d] + h2[d]
                hrow, hnew = hnew, hrow
        prev, cur = cur, prev
        prev_min, cur_min = cur_min, prev_min


def aggregate_hwd(vol: np.ndarray, p1: float, p2: np.ndarray, paths: int = 8) -> np.ndarray:
    """Sum of the 8 (or 4) SGM path costs of a ``[H, W, D]`` float32 cost volume.

    Args:
        vol: ``[H, W, D]`` float32, C-contiguous.
        p1: penalty of a disparity change of 1.
        p2: ``[8, H, W]`` float32 penalty of larger changes per path and pixel, paths in the order
            ``FORWARD_PATHS + BACKWARD_PATHS`` (a constant P2 is a filled array).
        paths: 8 or 4 (4: the vertical and horizontal paths only).
    Returns:
        ``[H, W, D]`` float32.
    """
    vol = np.ascontiguousarray(vol, dtype=np.float32)
    p2 = np.ascontiguousarray(p2, dtype=np.float32)
    total = np.empty_like(vol)
    horizontal = np.empty((*vol.shape[:2], vol.shape[2] + 2), np.float32)
    diagonals = paths == 8
    _sweep(vol, np.float32(p1), p2[:4], True, diagonals, total, horizontal)
    _sweep(vol, np.float32(p1), p2[4:], False, diagonals, total, horizontal)
    return total


@_jit
def _census_costs(ref, other, offsets, cost_max, out):  # pragma: no cover - compiled
    """``out[y, x, k] = popcount(ref[y, x] ^ other[y, x - offsets[k]])``, ``cost_max`` outside."""
    h, w = ref.shape
    nk = offsets.shape[0]
    for y in range(h):
        for x in range(w):
            r = ref[y, x]
            o = out[y, x]
            for k in range(nk):
                xs = x - offsets[k]
                if xs < 0 or xs >= w:
                    o[k] = cost_max
                else:
                    v = r ^ other[y, xs]  # non-negative int64: SWAR popcount, the byte sums'
                    # total lands in the top byte (<= 63, so the sign bit stays 0)
                    v = v - ((v >> 1) & 0x5555555555555555)
                    v = (v & 0x3333333333333333) + ((v >> 2) & 0x3333333333333333)
                    v = (v + (v >> 4)) & 0x0F0F0F0F0F0F0F0F
                    o[k] = np.float32((v * 0x0101010101010101) >> 56)


def census_offset_costs(ref: np.ndarray, other: np.ndarray, offsets: np.ndarray,
                        cost_max: float) -> np.ndarray:
    """Hamming distances of census codes at integer offsets, ``[H, W, K]`` float32 (disparity
    innermost, the layout the aggregation reads).

    ``out[y, x, k] = popcount(ref[y, x] XOR other[y, x - offsets[k]])``; ``cost_max`` where the
    sample leaves the frame. Codes are non-negative int64 (:func:`census_codes`).
    """
    ref = np.ascontiguousarray(ref, dtype=np.int64)
    other = np.ascontiguousarray(other, dtype=np.int64)
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    out = np.empty((*ref.shape, offsets.shape[0]), np.float32)
    _census_costs(ref, other, offsets, np.float32(cost_max), out)
    return out


@_jit
def _census(padded, wh, ww, out):  # pragma: no cover - compiled
    """Census bits over the replicate-padded image, one (dy, dx) bit at a time (vectorises
    over x): bit i = (neighbour i < centre), neighbours in raster order without the centre."""
    h, w = out.shape
    rh, rw = wh // 2, ww // 2
    for y in range(h):
        for x in range(w):
            out[y, x] = 0
    bit = 0
    for dy in range(wh):
        for dx in range(ww):
            if dy == rh and dx == rw:
                continue
            for y in range(h):
                centre = padded[y + rh, rw : rw + w]
                neighbour = padded[y + dy, dx : dx + w]
                row = out[y]
                for x in range(w):
                    if neighbour[x] < centre[x]:
                        row[x] |= np.int64(1) << bit
            bit += 1


def census_codes(gray: np.ndarray, window: tuple[int, int]) -> np.ndarray:
    """:func:`dms_ray.baselines.sgm_cost.census_transform` (same bits, replicate border) compiled."""
    out = np.empty(gray.shape, np.int64)
    rh, rw = window[0] // 2, window[1] // 2
    padded = np.pad(np.asarray(gray, dtype=np.float32), ((rh, rh), (rw, rw)), mode="edge")
    _census(padded, window[0], window[1], out)
    return out


@_jit
def _winner(agg, best, c_m, c_0, c_p):  # pragma: no cover - compiled
    h, w, nd = agg.shape
    for y in range(h):
        for x in range(w):
            a = agg[y, x]
            k = 0
            v = a[0]
            for d in range(1, nd):
                if a[d] < v:  # strict: the first minimum, as torch's argmin
                    v = a[d]
                    k = d
            best[y, x] = k
            c_0[y, x] = v
            c_m[y, x] = a[k - 1] if k > 0 else v
            c_p[y, x] = a[k + 1] if k < nd - 1 else v


def winner_hwd(agg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel of ``[H, W, D]``: the first minimising d and the costs at d-1, d, d+1 (the
    costs at the ends repeat ``c(d)``, as the torch code's clamped gather does)."""
    h, w, _ = agg.shape
    best = np.empty((h, w), np.int64)
    c_m, c_0, c_p = (np.empty((h, w), np.float32) for _ in range(3))
    _winner(np.ascontiguousarray(agg, dtype=np.float32), best, c_m, c_0, c_p)
    return best, c_m, c_0, c_p
