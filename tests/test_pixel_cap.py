"""Images are sized from their headers before they are decoded: a tiny file that claims
40000 x 40000 pixels is refused by name instead of taking gigabytes (or crashing OpenCV)."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from dms_ray.data.codec import MAX_PIXELS_ENV, DecodeError, decode_png, encode_png, header_size
from dms_ray.data.formats import FormatError, read_image, write_image


def _png_claiming(width: int, height: int) -> bytes:
    """A syntactically valid PNG signature + IHDR (+ an empty IDAT and IEND): 8-bit RGB."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"") + chunk(b"IEND", b"")


def test_a_header_claiming_too_many_pixels_is_refused_before_decoding(tmp_path):
    bomb = _png_claiming(40000, 40000)
    assert len(bomb) < 100 and header_size(bomb) == (40000, 40000)
    with pytest.raises(DecodeError, match=r"shard x left: the header claims 40000x40000 = "
                                          r"1,600,000,000 pixels, over the cap of 100,000,000"):
        decode_png(bomb, "shard x left")
    path = tmp_path / "bomb.png"
    path.write_bytes(bomb)
    with pytest.raises(FormatError, match=r"bomb.png: the header claims 40000x40000"):
        read_image(path)


def test_the_cap_comes_from_the_environment(monkeypatch, tmp_path):
    image = np.zeros((64, 64, 3), np.uint8)
    assert decode_png(encode_png(image)).shape == (64, 64, 3)
    monkeypatch.setenv(MAX_PIXELS_ENV, "1000")
    with pytest.raises(DecodeError, match="64x64 = 4,096 pixels, over the cap of 1,000"):
        decode_png(encode_png(image))
    write_image(tmp_path / "a.png", image)
    with pytest.raises(FormatError, match="over the cap of 1,000"):
        read_image(tmp_path / "a.png")
    monkeypatch.setenv(MAX_PIXELS_ENV, "lots")
    with pytest.raises(DecodeError, match="expected a number of pixels"):
        decode_png(encode_png(image))


def test_make_shards_records_the_bomb_and_writes_the_rest(tmp_path):
    from dms_ray.data.make_shards import MakeShardsConfig, make_shards
    from dms_ray.data.synthetic import SceneConfig, render_scene

    root = tmp_path / "generic"
    for i in range(3):
        scene = render_scene(0, SceneConfig(height=24, width=40), i)
        write_image(root / "left" / f"f{i}.png", scene.views["left"])
        write_image(root / "right" / f"f{i}.png", scene.views["right"])
    (root / "right" / "f1.png").write_bytes(_png_claiming(40000, 40000))
    report = make_shards(MakeShardsConfig(dataset="generic", root=str(root),
                                          output=str(tmp_path / "shards"), progress=False))
    assert (report.num_listed, report.num_written, len(report.errors)) == (3, 2, 1)
    assert report.errors[0][0] == "generic/f1" and "40000x40000" in report.errors[0][1]
    assert "40000x40000" in (tmp_path / "shards" / "errors.csv").read_text()


def test_disparity_readers_size_pfm_npy_and_png16_from_their_headers(tmp_path, monkeypatch):
    from dms_ray.data.disparity_io import (
        read_disparity,
        write_disparity_kitti,
        write_npy,
        write_pfm,
    )

    disp = np.full((40, 50), 7.5, np.float32)
    write_pfm(tmp_path / "d.pfm", disp)
    write_npy(tmp_path / "d.npy", disp)
    write_disparity_kitti(tmp_path / "d.png", disp)
    for name in ("d.pfm", "d.npy", "d.png"):
        assert read_disparity(tmp_path / name).shape == (40, 50)
    # a PFM / .npy header claiming 40000 x 40000 with no data behind it: refused by its header
    (tmp_path / "bomb.pfm").write_bytes(b"Pf\n40000 40000\n-1.0\n" + b"\0" * 64)
    npy_header = b"{'descr': '<f4', 'fortran_order': False, 'shape': (40000, 40000), }"
    npy_header += b" " * (63 - (10 + len(npy_header)) % 64) + b"\n"
    (tmp_path / "bomb.npy").write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(npy_header))
                                        + npy_header + b"\0" * 64)
    for name in ("bomb.pfm", "bomb.npy"):
        with pytest.raises(FormatError, match=rf"{name}: the header claims 40000x40000"):
            read_disparity(tmp_path / name)
    monkeypatch.setenv(MAX_PIXELS_ENV, "1000")  # 40 x 50 = 2000 pixels: every reader refuses
    for name in ("d.pfm", "d.npy", "d.png"):
        with pytest.raises(FormatError, match="over the cap of 1,000"):
            read_disparity(tmp_path / name)


def test_a_file_larger_than_the_cap_can_need_is_not_read(tmp_path, monkeypatch):
    from dms_ray.data.disparity_io import read_disparity

    monkeypatch.setenv(MAX_PIXELS_ENV, "10")  # at most 10 * 16 bytes + 1 MiB
    big = tmp_path / "big.pfm"
    big.write_bytes(b"Pf\n1 1\n-1.0\n" + b"\0" * ((1 << 20) + 200))
    with pytest.raises(FormatError, match=r"big.pfm: 1,048,78\d bytes, over the 1,048,736"):
        read_disparity(big)
