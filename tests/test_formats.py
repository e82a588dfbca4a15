"""File formats: hand-made files with known values, round trips, and named bad inputs."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from dms_ray.data.disparity_io import (
    read_disparity,
    read_pfm_array,
    write_disparity_kitti,
    write_disparity_sintel,
    write_npy,
    write_pfm,
)
from dms_ray.data.formats import FormatError, read_image, read_mask, write_image, write_mask


def _rgb(h: int = 6, w: int = 5, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _chunk(ctype: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + ctype + data + struct.pack(">I", zlib.crc32(ctype + data))


def _png(width: int, height: int, depth: int, color_type: int, rows: list[bytes],
         extra: bytes = b"") -> bytes:
    """A PNG written by hand (filter type 0 per row), independent of OpenCV's encoder."""
    ihdr = struct.pack(">IIBBBBB", width, height, depth, color_type, 0, 0, 0)
    raw = b"".join(b"\x00" + r for r in rows)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + extra
            + _chunk(b"IDAT", zlib.compress(raw)) + _chunk(b"IEND", b""))


def _pfm(values: np.ndarray, little_endian: bool, magic: bytes = b"Pf") -> bytes:
    """PFM by hand with struct: rows bottom-up, scale sign = byte order."""
    h, w = values.shape[:2]
    fmt = "<" if little_endian else ">"
    flat = values[::-1].reshape(-1).tolist()
    scale = b"-1.0" if little_endian else b"1.0"
    header = magic + b"\n" + f"{w} {h}".encode() + b"\n" + scale + b"\n"
    return header + struct.pack(f"{fmt}{len(flat)}f", *flat)


# ------------------------------------------------------------------------------------ images


def test_png_round_trip_exact(tmp_path: Path) -> None:
    img = _rgb()
    write_image(tmp_path / "a.png", img)
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), img)
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]  # atomic: no temp file left


def test_hand_made_palette_png_is_rgb(tmp_path: Path) -> None:
    plte = bytes([255, 0, 0, 0, 255, 0, 0, 0, 255])  # index 0 red, 1 green, 2 blue
    (tmp_path / "p.png").write_bytes(
        _png(3, 1, 8, 3, [bytes([2, 0, 1])], _chunk(b"PLTE", plte)))
    out = read_image(tmp_path / "p.png")
    assert out.dtype == np.uint8 and out.shape == (1, 3, 3)
    np.testing.assert_array_equal(out[0], [[0, 0, 255], [255, 0, 0], [0, 255, 0]])


def test_hand_made_palette_with_transparency_drops_alpha(tmp_path: Path) -> None:
    plte = bytes([10, 20, 30, 40, 50, 60])
    (tmp_path / "p.png").write_bytes(
        _png(2, 1, 8, 3, [bytes([1, 0])], _chunk(b"PLTE", plte) + _chunk(b"tRNS", bytes([0]))))
    np.testing.assert_array_equal(read_image(tmp_path / "p.png")[0], [[40, 50, 60], [10, 20, 30]])


def test_grey_and_grey_alpha_png(tmp_path: Path) -> None:
    (tmp_path / "g.png").write_bytes(_png(2, 1, 8, 0, [bytes([7, 200])]))
    np.testing.assert_array_equal(read_image(tmp_path / "g.png")[0], [[7] * 3, [200] * 3])
    (tmp_path / "ga.png").write_bytes(_png(2, 1, 8, 4, [bytes([9, 255, 100, 0])]))
    np.testing.assert_array_equal(read_image(tmp_path / "ga.png")[0], [[9] * 3, [100] * 3])


def test_rgba_and_16_bit_png(tmp_path: Path) -> None:
    (tmp_path / "rgba.png").write_bytes(_png(1, 1, 8, 6, [bytes([1, 2, 3, 4])]))
    np.testing.assert_array_equal(read_image(tmp_path / "rgba.png")[0, 0], [1, 2, 3])
    row16 = struct.pack(">HHH", 65535, 0, 257 * 100)
    (tmp_path / "rgb16.png").write_bytes(_png(1, 1, 16, 2, [row16]))
    np.testing.assert_array_equal(read_image(tmp_path / "rgb16.png")[0, 0], [255, 0, 100])
    (tmp_path / "g16.png").write_bytes(_png(1, 1, 16, 0, [struct.pack(">H", 257 * 42)]))
    np.testing.assert_array_equal(read_image(tmp_path / "g16.png")[0, 0], [42, 42, 42])


def test_jpeg_reads_close(tmp_path: Path) -> None:
    img = np.full((16, 16, 3), (200, 100, 50), np.uint8)
    write_image(tmp_path / "a.jpg", img)
    assert np.abs(read_image(tmp_path / "a.jpg").astype(int) - img).max() <= 3


@pytest.mark.parametrize("cut", [-1, -12, -20, 0.5, 33, 9])
def test_truncated_png_names_file(tmp_path: Path, cut: float) -> None:
    data = (tmp_path / "x").with_suffix(".png")
    write_image(data, _rgb(32, 32))
    full = data.read_bytes()
    n = int(len(full) * cut) if isinstance(cut, float) else len(full) + cut if cut < 0 else cut
    bad = tmp_path / "bad.png"
    bad.write_bytes(full[:n])
    with pytest.raises(FormatError, match=r"bad\.png.*truncated PNG"):
        read_image(bad)


def test_png_with_corrupt_data_is_rejected(tmp_path: Path) -> None:
    write_image(tmp_path / "a.png", _rgb(32, 32))
    data = bytearray((tmp_path / "a.png").read_bytes())
    idat = data.index(b"IDAT")
    data[idat + 20 : idat + 30] = b"\x00" * 10  # payload changed, CRC now wrong
    (tmp_path / "c.png").write_bytes(bytes(data))
    with pytest.raises(FormatError, match=r"c\.png.*corrupt PNG"):
        read_image(tmp_path / "c.png")


def test_zero_byte_file(tmp_path: Path) -> None:
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(FormatError, match=r"empty\.png: empty file \(0 bytes\)"):
        read_image(tmp_path / "empty.png")
    (tmp_path / "empty.pfm").write_bytes(b"")
    with pytest.raises(FormatError, match=r"empty\.pfm: empty file"):
        read_disparity(tmp_path / "empty.pfm")


def test_non_image_file(tmp_path: Path) -> None:
    (tmp_path / "notes.png").write_text("this is not an image\n")
    with pytest.raises(FormatError, match=r"notes\.png: not an image file"):
        read_image(tmp_path / "notes.png")


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match=r"nothere\.png: no such file"):
        read_image(tmp_path / "nothere.png")


def test_truncated_jpeg(tmp_path: Path) -> None:
    write_image(tmp_path / "a.jpg", _rgb(64, 64))
    data = (tmp_path / "a.jpg").read_bytes()
    (tmp_path / "t.jpg").write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(FormatError, match=r"t\.jpg: truncated JPEG"):
        read_image(tmp_path / "t.jpg")


def test_mask_round_trip(tmp_path: Path) -> None:
    m = np.zeros((4, 5), bool)
    m[1:3, 2:] = True
    write_mask(tmp_path / "m.png", m)
    np.testing.assert_array_equal(read_mask(tmp_path / "m.png"), m)
    (tmp_path / "ones.png").write_bytes(_png(2, 1, 8, 0, [bytes([0, 1])]))  # Sintel: 1 = set
    np.testing.assert_array_equal(read_mask(tmp_path / "ones.png"), [[False, True]])


# ------------------------------------------------------------------------------------ KITTI


def test_kitti_png16_known_values(tmp_path: Path) -> None:
    raw = np.array([[0, 256, 257], [65535, 1, 12800]], np.uint16)
    ok, buf = cv2.imencode(".png", raw)
    assert ok
    (tmp_path / "000000_10.png").write_bytes(buf.tobytes())
    d = read_disparity(tmp_path / "000000_10.png")
    assert d.dtype == np.float32 and d.shape == (2, 3)
    assert np.isnan(d[0, 0])
    np.testing.assert_allclose(d[0, 1:], [1.0, 257 / 256])
    np.testing.assert_allclose(d[1], [65535 / 256, 1 / 256, 50.0])


def test_kitti_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    d = (rng.integers(1, 40000, (5, 7)) / 256.0).astype(np.float32)
    d[0, 0] = np.nan
    write_disparity_kitti(tmp_path / "d.png", d)
    back = read_disparity(tmp_path / "d.png", kind="kitti")
    np.testing.assert_array_equal(np.isnan(back), np.isnan(d))
    np.testing.assert_array_equal(back[1:], d[1:])
    with pytest.raises(ValueError, match="negative"):
        write_disparity_kitti(tmp_path / "n.png", -np.ones((2, 2), np.float32))


def test_disparity_png_kind_checked(tmp_path: Path) -> None:
    write_image(tmp_path / "rgb.png", _rgb())
    with pytest.raises(FormatError, match=r"rgb\.png: KITTI disparity must be a 16-bit"):
        read_disparity(tmp_path / "rgb.png", kind="kitti")
    (tmp_path / "g8.png").write_bytes(_png(2, 1, 8, 0, [bytes([1, 2])]))
    with pytest.raises(FormatError, match=r"g8\.png: PNG is uint8 with 1 channel"):
        read_disparity(tmp_path / "g8.png")


# ------------------------------------------------------------------------------------ PFM


@pytest.mark.parametrize("little_endian", [True, False])
def test_pfm_hand_made_known_values(tmp_path: Path, little_endian: bool) -> None:
    top_first = np.array([[1.5, 2.0, np.inf], [4.25, 0.0, 6.0]], np.float32)
    (tmp_path / "d.pfm").write_bytes(_pfm(top_first, little_endian))
    d = read_disparity(tmp_path / "d.pfm")
    assert d.dtype == np.float32 and d.shape == (2, 3)
    assert d[0, 0] == 1.5 and d[1, 0] == 4.25  # rows bottom-up on disk, top-first in memory
    assert np.isnan(d[0, 2]) and d[1, 1] == 0.0


def test_pfm_three_channels_takes_channel_zero(tmp_path: Path) -> None:
    vals = np.zeros((2, 2, 3), np.float32)
    vals[..., 0] = [[1, 2], [3, 4]]
    vals[..., 1:] = 99
    (tmp_path / "c.pfm").write_bytes(_pfm(vals, True, magic=b"PF"))
    np.testing.assert_array_equal(read_disparity(tmp_path / "c.pfm"), [[1, 2], [3, 4]])
    assert read_pfm_array(tmp_path / "c.pfm").shape == (2, 2, 3)


@pytest.mark.parametrize("little_endian", [True, False])
def test_pfm_round_trip(tmp_path: Path, little_endian: bool) -> None:
    d = np.random.default_rng(2).random((4, 6)).astype(np.float32) * 100
    d[2, 3] = np.nan
    write_pfm(tmp_path / "d.pfm", d, little_endian)
    raw = (tmp_path / "d.pfm").read_bytes()
    assert (b"-1.0" in raw[:20]) == little_endian
    assert np.isinf(read_pfm_array(tmp_path / "d.pfm")[2, 3])  # NaN stored as inf
    back = read_disparity(tmp_path / "d.pfm")
    np.testing.assert_array_equal(np.isnan(back), np.isnan(d))
    np.testing.assert_array_equal(np.nan_to_num(back), np.nan_to_num(d))


def test_pfm_truncated_and_bad_header(tmp_path: Path) -> None:
    data = _pfm(np.ones((3, 3), np.float32), True)
    (tmp_path / "t.pfm").write_bytes(data[:-4])
    with pytest.raises(FormatError, match=r"t\.pfm: truncated PFM"):
        read_disparity(tmp_path / "t.pfm")
    (tmp_path / "h.pfm").write_bytes(b"P7\n3 3\n-1\n" + b"\x00" * 36)
    with pytest.raises(FormatError, match=r"h\.pfm: not a PFM file"):
        read_disparity(tmp_path / "h.pfm")


# ------------------------------------------------------------------------------------ Sintel


def test_sintel_hand_made_known_value(tmp_path: Path) -> None:
    # R=10, G=32, B=128 -> 10*4 + 32/64 + 128/16384 = 40.5078125 (Sintel SDK formula)
    (tmp_path / "frame_0001.png").write_bytes(_png(2, 1, 8, 2, [bytes([10, 32, 128, 0, 0, 0])]))
    d = read_disparity(tmp_path / "frame_0001.png")
    assert d.dtype == np.float32
    np.testing.assert_array_equal(d, [[40.5078125, 0.0]])  # 0 is a valid Sintel disparity


def test_sintel_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    d = (rng.integers(0, 1024 * 2**14, (5, 4)) / 2**14).astype(np.float64)
    write_disparity_sintel(tmp_path / "s.png", d)
    np.testing.assert_allclose(read_disparity(tmp_path / "s.png", kind="sintel"), d, atol=1e-4)
    with pytest.raises(ValueError, match="NaN"):
        write_disparity_sintel(tmp_path / "n.png", np.full((2, 2), np.nan))


# ------------------------------------------------------------------------------------ npy


def test_npy_round_trip_and_shape(tmp_path: Path) -> None:
    d = np.arange(12, dtype=np.float32).reshape(3, 4)
    d[0, 1] = np.nan
    write_npy(tmp_path / "d.npy", d)
    back = read_disparity(tmp_path / "d.npy")
    np.testing.assert_array_equal(np.isnan(back), np.isnan(d))
    np.save(tmp_path / "inf.npy", np.array([[np.inf, 1.0]], np.float64))
    inf = read_disparity(tmp_path / "inf.npy")
    assert inf.dtype == np.float32 and np.isnan(inf[0, 0]) and inf[0, 1] == 1.0
    np.save(tmp_path / "rgb.npy", np.zeros((3, 4, 3), np.float32))
    with pytest.raises(FormatError, match=r"rgb\.npy: disparity array must be \(H, W\)"):
        read_disparity(tmp_path / "rgb.npy")
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(FormatError, match=r"bad\.npy: not a readable \.npy"):
        read_disparity(tmp_path / "bad.npy")


def test_unknown_disparity_suffix(tmp_path: Path) -> None:
    (tmp_path / "d.exr").write_bytes(b"x")
    with pytest.raises(FormatError, match=r"d\.exr: unsupported disparity suffix"):
        read_disparity(tmp_path / "d.exr")
