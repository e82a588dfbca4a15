"""Pictures people would rather look at than read: view contact sheets, warps with guide lines,
disparity colour maps, error maps. Pure numpy/OpenCV on uint8 RGB arrays.

Figure references are to the DMS paper: Fig. 4(a) stacks ll / l / c / r / rr; Fig. 4(b) warps each
view to the left with ground-truth disparity and draws horizontal guide lines, so a correct view
lines up with the left image.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

LABEL_HEIGHT = 14


def label(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` with a black caption bar of ``text`` on top."""
    h, w = image.shape[:2]
    bar = np.zeros((LABEL_HEIGHT, w, 3), np.uint8)
    cv2.putText(bar, text, (2, LABEL_HEIGHT - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1,
                cv2.LINE_AA)
    return np.concatenate([bar, image], axis=0)


def _fit(image: np.ndarray, height: int, width: int) -> np.ndarray:
    if image.shape[:2] == (height, width):
        return image
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def stack(panels: Sequence[tuple[str, np.ndarray]], axis: int = 0, gap: int = 2) -> np.ndarray:
    """Labelled panels stacked vertically (``axis=0``) or side by side (``axis=1``), all resized
    to the first panel's size."""
    if not panels:
        raise ValueError("stack needs at least one panel")
    h, w = panels[0][1].shape[:2]
    tiles = [label(_fit(to_rgb(img), h, w), name) for name, img in panels]
    sep_shape = (gap, w + 0, 3) if axis == 0 else (h + LABEL_HEIGHT, gap, 3)
    sep = np.full(sep_shape, 255, np.uint8)
    out: list[np.ndarray] = []
    for i, tile in enumerate(tiles):
        if i:
            out.append(sep)
        out.append(tile)
    return np.concatenate(out, axis=axis)


def grid(rows: Sequence[Sequence[tuple[str, np.ndarray]]], gap: int = 2) -> np.ndarray:
    """Rows of labelled panels (each row ``stack(axis=1)``) stacked vertically."""
    strips = [stack(r, axis=1, gap=gap) for r in rows]
    width = max(s.shape[1] for s in strips)
    strips = [np.pad(s, ((0, 0), (0, width - s.shape[1]), (0, 0)), constant_values=255) for s in strips]
    sep = np.full((gap, width, 3), 255, np.uint8)
    out: list[np.ndarray] = []
    for i, s in enumerate(strips):
        if i:
            out.append(sep)
        out.append(s)
    return np.concatenate(out, axis=0)


def to_rgb(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    return image


def colorize(values: np.ndarray, vmin: float | None = None, vmax: float | None = None,
             cmap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """float (H, W) -> uint8 RGB colour map; NaN drawn black."""
    v = np.asarray(values, np.float32)
    finite = np.isfinite(v)
    lo = float(np.nanmin(v[finite])) if vmin is None and finite.any() else (vmin or 0.0)
    hi = float(np.nanmax(v[finite])) if vmax is None and finite.any() else (vmax or 1.0)
    scaled = np.clip((np.where(finite, v, lo) - lo) / max(hi - lo, 1e-6), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cmap)
    rgb = bgr[:, :, ::-1].copy()
    rgb[~finite] = 0
    return rgb


def error_map(pred: np.ndarray, gt: np.ndarray, max_err_px: float = 5.0) -> np.ndarray:
    """|pred − gt| in px as a colour map saturating at ``max_err_px``; no-GT pixels black."""
    err = np.abs(np.asarray(pred, np.float32) - np.asarray(gt, np.float32))
    return colorize(err, 0.0, max_err_px, cv2.COLORMAP_INFERNO)


def warp_to_left(image: np.ndarray, disp_left_px: np.ndarray, position: float) -> np.ndarray:
    """Fetch, for each left pixel x, the view at ``position`` at x − s·d (docs/DESIGN.md convention);
    bilinear; samples outside the frame and NaN disparity are black."""
    h, w = disp_left_px.shape
    d = np.nan_to_num(disp_left_px.astype(np.float32), nan=0.0)
    xs = np.arange(w, dtype=np.float32)[None, :] - position * d
    ys = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    out = cv2.remap(image, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    bad = (xs < 0) | (xs > w - 1) | ~np.isfinite(disp_left_px)
    out[bad] = 0
    return out


GREEN = (0, 255, 0)


def guide_lines(image: np.ndarray, every_px: int = 16, color: tuple[int, int, int] = GREEN) -> np.ndarray:
    """Horizontal guide lines every ``every_px`` rows (Fig. 4(b))."""
    out = image.copy()
    out[::every_px] = color
    return out


def vertical_guides(image: np.ndarray, every_px: int = 16, color: tuple[int, int, int] = GREEN) -> np.ndarray:
    """Vertical guide lines: horizontal shifts between stacked views become visible."""
    out = image.copy()
    out[:, ::every_px] = color
    return out


def enlarge(image: np.ndarray, min_width: int = 384) -> np.ndarray:
    """Small images scaled up by an integer factor (nearest neighbour, so pixels stay honest)."""
    factor = max(1, -(-min_width // image.shape[1]))
    if factor == 1:
        return image
    return cv2.resize(image, (image.shape[1] * factor, image.shape[0] * factor),
                      interpolation=cv2.INTER_NEAREST)


def view_sheet(views: dict[str, np.ndarray], order: Sequence[str] = ("ll", "l", "c", "r", "rr"),
               positions: dict[str, float] | None = None) -> np.ndarray:
    """Contact sheet of the views present, in baseline order (Fig. 4(a)), with vertical guides."""
    names = [n for n in order if n in views] + [n for n in views if n not in order]
    if positions:
        names.sort(key=lambda n: positions.get(n, 0.0))
    panels = []
    for n in names:
        caption = n if not positions or n not in positions else f"{n}  s={positions[n]:+.3g}"
        big = enlarge(views[n])
        panels.append((caption, vertical_guides(big, max(8, big.shape[1] // 16))))
    return stack(panels, axis=0)


def warp_sheet(views: dict[str, np.ndarray], positions: dict[str, float], disp_left_px: np.ndarray,
               left: np.ndarray) -> np.ndarray:
    """Each view warped to the left with GT disparity, beside the left image, with guide lines."""
    big_left = enlarge(left)
    every = max(8, big_left.shape[0] // 12)
    rows = [[("left", guide_lines(big_left, every))]]
    for name, img in views.items():
        warped = warp_to_left(img, disp_left_px, positions[name])
        err = np.abs(warped.astype(np.int16) - left.astype(np.int16)).mean(axis=2)
        err[warped.sum(axis=2) == 0] = np.nan
        rows.append([
            (f"{name} -> left", guide_lines(enlarge(warped), every)),
            (f"|{name}->left - left|", enlarge(colorize(err, 0, 64, cv2.COLORMAP_INFERNO))),
        ])
    return grid(rows)
