"""In-memory encodings used by the shards: PNG bytes for images, raw float32 for disparity.

Every image is sized from its header before it is decoded (:func:`check_pixels`): a small file
can claim 40000 x 40000 pixels, and decoding it would take gigabytes. The cap is
:data:`MAX_PIXELS` (100 megapixels), or ``DMS_RAY_MAX_PIXELS`` in the environment of the process
that decodes (on a local cluster the workers inherit the driver's; on a remote one, set it in
the job's runtime environment, e.g. ``ray job submit --runtime-env-json``).
"""

from __future__ import annotations

import io
import os

import cv2
import numpy as np

MAX_PIXELS = 100_000_000
MAX_PIXELS_ENV = "DMS_RAY_MAX_PIXELS"


class DecodeError(ValueError):
    """Bytes that do not decode to what the schema promises."""


def encode_png(image: np.ndarray, compression: int = 3) -> bytes:
    """uint8 ``(H, W, 3)`` RGB -> PNG bytes."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"encode_png wants uint8 (H, W, 3) RGB, got {image.dtype} {image.shape}")
    ok, buf = cv2.imencode(
        ".png", np.ascontiguousarray(image[:, :, ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, compression]
    )
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def max_pixels() -> int:
    """The pixel cap in force: ``DMS_RAY_MAX_PIXELS`` if set, else :data:`MAX_PIXELS`."""
    raw = os.environ.get(MAX_PIXELS_ENV, "").strip()
    if not raw:
        return MAX_PIXELS
    try:
        value = int(float(raw))
    except ValueError:
        raise DecodeError(f"{MAX_PIXELS_ENV}={raw!r}: expected a number of pixels") from None
    if value < 1:
        raise DecodeError(f"{MAX_PIXELS_ENV}={raw!r}: must be >= 1")
    return value


def header_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from an image's header without decoding it: a PNG's IHDR directly,
    other formats through Pillow (which reads only the header); None when the header is not
    one it knows (OpenCV decides then). A header over Pillow's own bomb limit (~179 Mpx) is
    a :class:`DecodeError` here already."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            return int(im.size[0]), int(im.size[1])
    except Image.DecompressionBombError as exc:
        raise DecodeError(f"image header over the pixel cap: {exc}") from exc
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError):
        return None


def check_pixels(data: bytes, what: str) -> None:
    """:class:`DecodeError` when the header claims more than :func:`max_pixels` pixels."""
    try:
        size = header_size(data)
    except DecodeError as exc:
        raise DecodeError(f"{what}: {exc}") from exc
    if size is not None:
        check_size(size[0], size[1], what)


def check_size(width: int, height: int, what: str) -> None:
    """:class:`DecodeError` when a ``width x height`` header (an image's, a PFM's, an
    ``.npy``'s shape) is over :func:`max_pixels`."""
    cap = max_pixels()
    if width * height > cap:
        raise DecodeError(f"{what}: the header claims {width}x{height} = {width * height:,} "
                          f"pixels, over the cap of {cap:,} ({MAX_PIXELS_ENV}); not decoded")


#: An upper bound of the bytes per pixel of any file read (PFM RGB float32: 12), plus headers:
#: a file larger than ``max_pixels() * BYTES_PER_PIXEL + 1 MiB`` is refused before it is read.
BYTES_PER_PIXEL = 16


def max_file_bytes() -> int:
    """The largest input file read whole (see :data:`BYTES_PER_PIXEL`)."""
    return max_pixels() * BYTES_PER_PIXEL + (1 << 20)


def imdecode(data: bytes, what: str) -> np.ndarray | None:
    """``cv2.imdecode`` (as stored) after :func:`check_pixels`; an OpenCV error is a
    :class:`DecodeError` naming ``what``."""
    check_pixels(data, what)
    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else "cv2.error"
        raise DecodeError(f"{what}: the decoder failed: {first}") from exc


def decode_png(data: bytes, what: str = "image") -> np.ndarray:
    """PNG (or any OpenCV-readable) bytes -> uint8 ``(H, W, 3)`` RGB."""
    if not data:
        raise DecodeError(f"{what}: empty image bytes")
    arr = imdecode(data, what)
    if arr is None:
        raise DecodeError(f"{what}: bytes are not a decodable image")
    return to_rgb8(arr, what)


def to_rgb8(arr: np.ndarray, what: str = "image") -> np.ndarray:
    """Any OpenCV-decoded array (grey, BGR, BGRA, 8/16-bit, float) -> uint8 RGB."""
    if arr.dtype == np.uint16:
        arr = (arr.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif arr.dtype in (np.float32, np.float64):
        arr = (np.clip(arr, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    elif arr.dtype != np.uint8:
        raise DecodeError(f"{what}: unsupported pixel type {arr.dtype}")
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    elif arr.ndim == 3 and arr.shape[2] == 1:
        arr = np.repeat(arr, 3, axis=2)
    elif arr.ndim == 3 and arr.shape[2] == 4:
        arr = arr[:, :, 2::-1]
    elif arr.ndim == 3 and arr.shape[2] == 3:
        arr = arr[:, :, ::-1]
    else:
        raise DecodeError(f"{what}: unsupported image shape {arr.shape}")
    return np.ascontiguousarray(arr)


def disp_to_bytes(disp: np.ndarray) -> bytes:
    """float32 ``(H, W)`` disparity (NaN = no ground truth) -> little-endian raw bytes."""
    if disp.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got {disp.shape}")
    return np.ascontiguousarray(disp, dtype="<f4").tobytes()


def disp_from_bytes(data: bytes, height: int, width: int, what: str = "disparity") -> np.ndarray:
    expected = int(height) * int(width) * 4
    if len(data) != expected:
        raise DecodeError(
            f"{what}: {len(data)} bytes, expected {expected} for float32 {height}x{width}"
        )
    return np.frombuffer(data, dtype="<f4").reshape(int(height), int(width)).astype(np.float32)
