"""Image and mask files: readers that validate, writers that write atomically; common checks.

Readers return the project's in-memory types: images are ``uint8 (H, W, 3)`` RGB. Grey,
grey+alpha, RGBA (alpha dropped, not composited), 16-bit (``v / 257`` rounded) and palette PNGs
are converted; masks are bool ``(H, W)``. Disparity files (KITTI PNG16, PFM, Sintel, ``.npy``)
are in :mod:`dms_ray.data.disparity_io`, which shares this module's raw-byte reading, format
sniffing and structural checks.

Every reader raises :class:`FormatError` (a ``ValueError``) naming the file and the problem for a
missing, empty, truncated or non-image file. PNG and JPEG files are checked structurally before
decoding (chunk walk to ``IEND``; an end-of-image marker after the last scan), because a decoder
can return a partly decoded picture from a truncated file.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np

from dms_ray.data.codec import (
    MAX_PIXELS_ENV,
    DecodeError,
    encode_png,
    imdecode,
    max_file_bytes,
    max_pixels,
    to_rgb8,
)
from dms_ray.data.shards import atomic_write_bytes

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")


class FormatError(ValueError):
    """A file that cannot be read as the image or disparity format it claims to be."""


# --------------------------------------------------------------------------------------------
# raw bytes and structural checks
# --------------------------------------------------------------------------------------------


def _read_bytes(path: str | Path) -> bytes:
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: no such file")
    if not path.is_file():
        raise FormatError(f"{path}: not a regular file")
    limit = max_file_bytes()
    try:
        size = path.stat().st_size
        if size > limit:  # before reading: no image or disparity of capped size is this big
            raise FormatError(f"{path}: {size:,} bytes, over the {limit:,} that "
                              f"{max_pixels():,} pixels ({MAX_PIXELS_ENV}) can need; not read")
        data = path.read_bytes()
    except OSError as exc:
        raise FormatError(f"{path}: cannot be read: {exc}") from exc
    if not data:
        raise FormatError(f"{path}: empty file (0 bytes)")
    return data


def sniff_format(data: bytes) -> str | None:
    """Container format from the magic bytes: ``png``, ``jpeg``, ``pfm``, ``npy``, ... or None."""
    if data.startswith(PNG_SIGNATURE):
        return "png"
    if data.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if data[:3] in (b"PF\n", b"Pf\n", b"PF\r", b"Pf\r", b"PF ", b"Pf "):
        return "pfm"
    if data.startswith(b"\x93NUMPY"):
        return "npy"
    if data[:2] == b"BM":
        return "bmp"
    if data[:2] in (b"P5", b"P6"):
        return "pnm"
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return "tiff"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    return None


def check_png_structure(data: bytes, what: str) -> None:
    """Walk the PNG chunks; raise :class:`FormatError` unless they end with a complete ``IEND``.

    Catches truncated files (a chunk that runs past the end, or no ``IEND``) and garbage after
    the signature. CRCs are left to libpng, which checks them while decoding.
    """
    if not data.startswith(PNG_SIGNATURE):
        raise FormatError(f"{what}: not a PNG file (bad signature)")
    pos, n = len(PNG_SIGNATURE), len(data)
    first = True
    while True:
        if pos + 8 > n:
            raise FormatError(f"{what}: truncated PNG (file ends at byte {n} with no IEND chunk)")
        length, ctype = struct.unpack(">I4s", data[pos : pos + 8])
        if first and ctype != b"IHDR":
            raise FormatError(f"{what}: corrupt PNG (first chunk is {ctype!r}, not IHDR)")
        first = False
        end = pos + 8 + length + 4  # header, payload, CRC
        if end > n:
            name = ctype.decode("latin-1")
            raise FormatError(
                f"{what}: truncated PNG (chunk {name} at byte {pos} needs {end - pos} bytes, "
                f"file ends at byte {n})"
            )
        if ctype == b"IEND":
            return
        pos = end


def check_jpeg_structure(data: bytes, what: str) -> None:
    """Raise :class:`FormatError` unless an end-of-image marker follows the last scan.

    Inside entropy-coded data every ``0xFF`` is followed by ``0x00`` or a restart marker, so an
    ``FF D9`` after the last ``FF DA`` (start of scan) is the real end of image; embedded EXIF
    thumbnails come before the main scan and cannot fool the check.
    """
    last_scan = data.rfind(b"\xff\xda")
    if last_scan < 0:
        raise FormatError(f"{what}: truncated JPEG (no start-of-scan marker)")
    if data.find(b"\xff\xd9", last_scan + 2) < 0:
        raise FormatError(f"{what}: truncated JPEG (no end-of-image marker after the last scan)")


def _decode_unchanged(data: bytes, what: str) -> np.ndarray:
    """Bytes -> OpenCV array as stored (grey / BGR / BGRA, 8 or 16 bit), after structural checks."""
    kind = sniff_format(data)
    if kind is None:
        raise FormatError(f"{what}: not an image file (unrecognised header {data[:8]!r})")
    if kind in ("pfm", "npy"):
        raise FormatError(f"{what}: is a {kind.upper()} array file, not an image")
    if kind == "png":
        check_png_structure(data, what)
    elif kind == "jpeg":
        check_jpeg_structure(data, what)
    try:
        arr = imdecode(data, what)  # sized from the header first: the pixel cap
    except DecodeError as exc:
        raise FormatError(str(exc)) from exc
    if arr is None or arr.size == 0:
        raise FormatError(f"{what}: corrupt {kind.upper()} (the decoder rejected it)")
    return arr


# --------------------------------------------------------------------------------------------
# images
# --------------------------------------------------------------------------------------------


def read_image(path: str | Path) -> np.ndarray:
    """Any PNG/JPEG/PPM/BMP/TIFF/WebP file -> ``uint8 (H, W, 3)`` RGB.

    Palette PNGs decode to BGR in OpenCV (checked), grey and grey+alpha are expanded, alpha is
    dropped, 16-bit is scaled by 1/257.
    """
    what = str(path)
    arr = _decode_unchanged(_read_bytes(path), what)
    try:
        return to_rgb8(arr, what)
    except DecodeError as exc:
        raise FormatError(str(exc)) from exc


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write ``uint8 (H, W, 3)`` RGB atomically; the suffix picks the codec (``.png`` lossless)."""
    path = Path(path)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{path}: write_image wants uint8 (H, W, 3) RGB, got {image.dtype} "
                         f"{image.shape}")
    suffix = path.suffix.lower()
    if suffix == ".png":
        data = encode_png(image)
    elif suffix in IMAGE_SUFFIXES:
        ok, buf = cv2.imencode(suffix, np.ascontiguousarray(image[:, :, ::-1]))
        if not ok:
            raise ValueError(f"{path}: OpenCV could not encode {suffix}")
        data = buf.tobytes()
    else:
        raise ValueError(f"{path}: unsupported image suffix {suffix!r}; use one of {IMAGE_SUFFIXES}")
    atomic_write_bytes(path, data)


def read_mask(path: str | Path) -> np.ndarray:
    """A single-channel mask image (e.g. Sintel ``occlusions/``, ``outofframe/``) -> bool (H, W).

    Any non-zero value is True (Sintel documents 1; its files store 255).
    """
    what = str(path)
    arr = _decode_unchanged(_read_bytes(path), what)
    if arr.ndim == 3:
        if arr.shape[2] not in (1, 3, 4):
            raise FormatError(f"{what}: mask has {arr.shape[2]} channels")
        arr = arr[:, :, 0]
    return arr != 0


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    """bool (H, W) -> 8-bit grey PNG with 0 / 255, atomically."""
    if mask.ndim != 2:
        raise ValueError(f"{path}: mask must be (H, W), got {mask.shape}")
    ok, buf = cv2.imencode(".png", np.where(mask, 255, 0).astype(np.uint8))
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())
