"""Disparity files: readers that validate, writers that write atomically.

Readers return ``float32 (H, W)`` in pixels, NaN where there is no ground truth (docs/DESIGN.md
contract). Formats:

- KITTI PNG16 (16-bit single-channel PNG): ``value / 256``; 0 = no ground truth.
- PFM (SceneFlow, Middlebury): float32 of either endianness (the sign of the scale: negative =
  little endian), rows stored bottom-up, channel 0 of a 3-channel file; ``inf`` = none.
- Sintel PNG (8-bit RGB): ``R * 4 + G / 2**6 + B / 2**14`` (Sintel SDK
  ``sintel_io.disparity_read``); every pixel valid (below).
- ``.npy``: a 2-D numeric array (or ``(H, W, 1)``); non-finite = none.

Sintel stereo ground truth is dense: every pixel, including a disparity of exactly 0, is
valid. Occluded and out-of-frame pixels are marked by separate mask files
(:func:`dms_ray.data.formats.read_mask`), not inside the disparity PNG, so :func:`read_disparity`
never returns NaN for a Sintel file.

Every reader raises :class:`~dms_ray.data.formats.FormatError` naming the file and the problem;
PNGs go through the structural checks of :mod:`dms_ray.data.formats` before decoding.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from dms_ray.data.codec import DecodeError, check_size, encode_png
from dms_ray.data.formats import FormatError, _decode_unchanged, _read_bytes, sniff_format
from dms_ray.data.shards import atomic_write_bytes

DISPARITY_SUFFIXES = (".png", ".pfm", ".npy")
KITTI_SCALE = 256.0

DisparityKind = Literal["kitti", "sintel"]


# --------------------------------------------------------------------------------------------
# disparity: dispatch
# --------------------------------------------------------------------------------------------


def read_disparity(path: str | Path, kind: DisparityKind | None = None) -> np.ndarray:
    """Disparity file -> ``float32 (H, W)`` in pixels, NaN where there is no ground truth.

    Args:
        path: ``.pfm``, ``.npy`` or ``.png`` file.
        kind: for PNGs, ``"kitti"`` (16-bit, value/256) or ``"sintel"`` (8-bit RGB). ``None``
            detects it from the PNG: 16-bit single channel -> KITTI, 8-bit 3-channel -> Sintel.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        return read_pfm(path)
    if suffix == ".npy":
        return read_npy(path)
    if suffix == ".png":
        return read_disparity_png(path, kind)
    raise FormatError(f"{path}: unsupported disparity suffix {suffix!r}; "
                      f"expected one of {DISPARITY_SUFFIXES}")


def read_disparity_png(path: str | Path, kind: DisparityKind | None = None) -> np.ndarray:
    """KITTI PNG16 or Sintel RGB disparity PNG -> float32 (H, W); see :func:`read_disparity`."""
    what = str(path)
    data = _read_bytes(path)
    if sniff_format(data) != "png":
        raise FormatError(f"{what}: not a PNG file")
    arr = _decode_unchanged(data, what)
    detected: str | None = None
    if arr.dtype == np.uint16 and arr.ndim == 2:
        detected = "kitti"
    elif arr.dtype == np.uint8 and arr.ndim == 3 and arr.shape[2] == 3:
        detected = "sintel"
    layout = f"{arr.dtype} with {1 if arr.ndim == 2 else arr.shape[2]} channel(s)"
    if kind is None:
        if detected is None:
            raise FormatError(f"{what}: PNG is {layout}; a disparity PNG is 16-bit grey (KITTI) "
                              "or 8-bit RGB (Sintel)")
        kind = detected  # type: ignore[assignment]
    if kind == "kitti":
        if detected != "kitti":
            raise FormatError(f"{what}: KITTI disparity must be a 16-bit single-channel PNG, "
                              f"got {layout}")
        return decode_kitti_disparity(arr)
    if kind == "sintel":
        if detected != "sintel":
            raise FormatError(f"{what}: Sintel disparity must be an 8-bit RGB PNG, got {layout}")
        return decode_sintel_disparity(arr[:, :, ::-1])  # OpenCV BGR -> RGB
    raise ValueError(f"unknown disparity PNG kind {kind!r}; use 'kitti' or 'sintel'")


# --------------------------------------------------------------------------------------------
# KITTI PNG16
# --------------------------------------------------------------------------------------------


def decode_kitti_disparity(raw: np.ndarray) -> np.ndarray:
    """uint16 (H, W) -> float32 disparity: value / 256, 0 -> NaN (KITTI devkit ``disp_read``)."""
    disp_px = raw.astype(np.float32) / KITTI_SCALE
    disp_px[raw == 0] = np.nan
    return disp_px


def encode_kitti_disparity(disp_px: np.ndarray) -> np.ndarray:
    """float32 (H, W), NaN = invalid -> uint16 (H, W) (``round(d * 256)``, invalid -> 0).

    KITTI cannot store 0 px as valid: valid values below 1/256 px are stored as 1 (1/256 px).
    Negative or > 65535/256 px valid values are an error.
    """
    if disp_px.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got {disp_px.shape}")
    valid = np.isfinite(disp_px)
    d = np.where(valid, disp_px, 0.0).astype(np.float64)
    if (d < 0).any():
        raise ValueError(f"KITTI PNG cannot store negative disparity (min {d.min():.3f} px)")
    if (d > 65535 / KITTI_SCALE).any():
        raise ValueError(f"KITTI PNG cannot store disparity above {65535 / KITTI_SCALE:.2f} px "
                         f"(max {d.max():.3f} px)")
    raw = np.rint(d * KITTI_SCALE)
    raw = np.where(valid, np.maximum(raw, 1), 0)
    return raw.astype(np.uint16)


def write_disparity_kitti(path: str | Path, disp_px: np.ndarray) -> None:
    """Write a KITTI 16-bit disparity PNG atomically (see :func:`encode_kitti_disparity`)."""
    ok, buf = cv2.imencode(".png", encode_kitti_disparity(disp_px))
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


# --------------------------------------------------------------------------------------------
# Sintel RGB PNG
# --------------------------------------------------------------------------------------------


def decode_sintel_disparity(rgb: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) RGB -> float32 ``R * 4 + G / 2**6 + B / 2**14`` (Sintel SDK)."""
    c = rgb.astype(np.float64)
    return (c[:, :, 0] * 4.0 + c[:, :, 1] / 2**6 + c[:, :, 2] / 2**14).astype(np.float32)


def encode_sintel_disparity(disp_px: np.ndarray) -> np.ndarray:
    """float (H, W) in [0, 1024) -> uint8 (H, W, 3) RGB, as the Sintel SDK's ``disparity_write``.

    ``R = floor(d / 4)``, ``G = floor(d * 2**6 mod 256)``, ``B = floor(d * 2**14 mod 256)``:
    exact for multiples of 2**-14 px. The format has no invalid value: NaN is an error.
    """
    if disp_px.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got {disp_px.shape}")
    d = disp_px.astype(np.float64)
    if not np.isfinite(d).all():
        raise ValueError("Sintel disparity PNG cannot store NaN/inf (it has no invalid value)")
    if (d < 0).any() or (d >= 1024).any():
        raise ValueError(f"Sintel disparity PNG stores [0, 1024) px, got [{d.min()}, {d.max()}]")
    r = np.floor(d / 4.0)
    g = np.floor(np.mod(d * 2**6, 256.0))
    b = np.floor(np.mod(d * 2**14, 256.0))
    return np.stack([r, g, b], axis=2).astype(np.uint8)


def write_disparity_sintel(path: str | Path, disp_px: np.ndarray) -> None:
    """Write a Sintel RGB disparity PNG atomically (see :func:`encode_sintel_disparity`)."""
    rgb = encode_sintel_disparity(disp_px)
    atomic_write_bytes(path, encode_png(rgb))


# --------------------------------------------------------------------------------------------
# PFM
# --------------------------------------------------------------------------------------------


def _pfm_header(data: bytes, what: str) -> tuple[int, int, int, str, int]:
    """-> (channels, width, height, numpy byte order '<' or '>', offset of the pixel data)."""
    tokens: list[bytes] = []
    pos = 0
    n = len(data)
    while len(tokens) < 4:
        while pos < n and data[pos : pos + 1].isspace():
            pos += 1
        start = pos
        while pos < n and not data[pos : pos + 1].isspace():
            pos += 1
        if start == pos or pos >= n:
            raise FormatError(f"{what}: truncated PFM header")
        tokens.append(data[start:pos])
        if len(tokens) == 1 and tokens[0] not in (b"PF", b"Pf"):
            raise FormatError(f"{what}: not a PFM file (magic {tokens[0][:8]!r}, expected PF/Pf)")
    pos += 1  # exactly one whitespace character ends the header
    try:
        width, height, scale = int(tokens[1]), int(tokens[2]), float(tokens[3])
    except ValueError as exc:
        raise FormatError(f"{what}: bad PFM header {b' '.join(tokens)!r}") from exc
    if width <= 0 or height <= 0:
        raise FormatError(f"{what}: PFM size {width}x{height} is not positive")
    if scale == 0.0:
        raise FormatError(f"{what}: PFM scale is 0 (its sign gives the byte order)")
    try:
        check_size(width, height, what)
    except DecodeError as exc:
        raise FormatError(str(exc)) from exc
    channels = 3 if tokens[0] == b"PF" else 1
    return channels, width, height, ("<" if scale < 0 else ">"), pos


def read_pfm_array(path: str | Path) -> np.ndarray:
    """PFM -> float32 ``(H, W)`` or ``(H, W, 3)``, top row first, values as stored."""
    what = str(path)
    data = _read_bytes(path)
    channels, width, height, order, offset = _pfm_header(data, what)
    expected = width * height * channels * 4
    got = len(data) - offset
    if got < expected:
        raise FormatError(f"{what}: truncated PFM ({got} data bytes, {width}x{height}x{channels} "
                          f"float32 needs {expected})")
    if got > expected:
        raise FormatError(f"{what}: PFM has {got - expected} unexpected trailing bytes")
    arr = np.frombuffer(data, dtype=f"{order}f4", count=width * height * channels, offset=offset)
    shape = (height, width) if channels == 1 else (height, width, 3)
    return np.ascontiguousarray(arr.reshape(shape)[::-1]).astype(np.float32)  # rows bottom-up


def read_pfm(path: str | Path) -> np.ndarray:
    """PFM disparity -> float32 (H, W); channel 0 of a 3-channel file; inf/NaN -> NaN."""
    arr = read_pfm_array(path)
    if arr.ndim == 3:
        arr = np.ascontiguousarray(arr[:, :, 0])
    arr[~np.isfinite(arr)] = np.nan
    return arr


def encode_pfm(array: np.ndarray, little_endian: bool = True) -> bytes:
    """float (H, W) or (H, W, 3) -> PFM bytes (rows bottom-up; scale -1 = little endian)."""
    if array.ndim == 2:
        magic = b"Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        magic = b"PF"
    else:
        raise ValueError(f"PFM stores (H, W) or (H, W, 3), got {array.shape}")
    h, w = array.shape[:2]
    scale = -1.0 if little_endian else 1.0
    header = magic + b"\n" + f"{w} {h}\n{scale}\n".encode("ascii")
    body = np.ascontiguousarray(array[::-1], dtype="<f4" if little_endian else ">f4").tobytes()
    return header + body


def write_pfm(path: str | Path, disp_px: np.ndarray, little_endian: bool = True) -> None:
    """Write a disparity PFM atomically; NaN (no ground truth) is stored as ``inf``."""
    d = np.asarray(disp_px, dtype=np.float32).copy()
    d[np.isnan(d)] = np.inf
    atomic_write_bytes(path, encode_pfm(d, little_endian))


# --------------------------------------------------------------------------------------------
# .npy
# --------------------------------------------------------------------------------------------


def _check_npy_header(data: bytes, what: str) -> None:
    """The pixel cap on an ``.npy``'s shape, read from its header before the array."""
    stream = io.BytesIO(data)
    version = np.lib.format.read_magic(stream)
    read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
            else np.lib.format.read_array_header_2_0)
    shape, _, _ = read(stream, max_header_size=1 << 16)  # the header only
    if len(shape) >= 2:
        try:
            check_size(int(shape[1]), int(shape[0]), what)
        except DecodeError as exc:
            raise FormatError(str(exc)) from exc


def read_npy(path: str | Path) -> np.ndarray:
    """``.npy`` disparity -> float32 (H, W); ``(H, W, 1)`` accepted; non-finite -> NaN."""
    what = str(path)
    data = _read_bytes(path)
    try:
        _check_npy_header(data, what)
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise FormatError(f"{what}: not a readable .npy array: {exc}") from exc
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2:
        raise FormatError(f"{what}: disparity array must be (H, W), got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise FormatError(f"{what}: disparity array has non-numeric dtype {arr.dtype}")
    out = arr.astype(np.float32)
    out[~np.isfinite(out)] = np.nan
    return out


def write_npy(path: str | Path, disp_px: np.ndarray) -> None:
    """Write float32 (H, W) ``.npy`` atomically (NaN kept: it means no ground truth)."""
    if disp_px.ndim != 2:
        raise ValueError(f"{path}: disparity must be (H, W), got {disp_px.shape}")
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(disp_px, dtype=np.float32), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())
