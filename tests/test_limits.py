"""Resource bounds (irradiance._limits, #15): huge declared sizes are refused before allocating, with
the size, the limit and the variable that raises it; library chatter goes into the message."""

from __future__ import annotations

import struct
import time
import tracemalloc
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

import irradiance
from irradiance import InputError

DATA = Path(__file__).resolve().parents[1] / "data"


def _refused_small(fn, path, match):
    """fn(path) raises InputError matching ``match`` quickly and without allocating much."""
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(InputError, match=match) as info:
            fn(path)
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert time.perf_counter() - t0 < 2.0
    assert peak < 64 << 20, f"{peak / 2**20:.0f} MiB allocated before refusing"
    assert str(path) in str(info.value)
    return str(info.value)


def test_rgbe_header_of_ten_gigapixels_is_refused_before_decoding(tmp_path):
    path = tmp_path / "huge.hdr"
    path.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 100000 +X 100000\n" + b"\x02\x02\x00\x08" * 4)
    msg = _refused_small(irradiance.read_hdr, path, "100000 x 100000")
    assert "SONDA_MAX_PIXELS" in msg and "limit" in msg


def test_rgbe_too_short_for_its_scanlines_is_truncated(tmp_path):
    path = tmp_path / "short.hdr"
    path.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 4000 +X 4000\n" + b"\x02\x02\x0f\xa0" + b"\x00" * 40)
    _refused_small(irradiance.read_hdr, path, "truncated")


def test_pfm_header_of_ten_gigapixels_is_refused(tmp_path):
    path = tmp_path / "huge.pfm"
    path.write_bytes(b"PF\n100000 100000\n-1.0\n" + b"\x00" * 64)
    _refused_small(irradiance.read_hdr, path, "SONDA_MAX_PIXELS")


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png16(width, height, idat: bytes) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat)
            + _png_chunk(b"IEND", b""))


def _load_one(path):
    return irradiance.load_stack([path], times=[1.0])


def test_png16_declaring_more_than_its_stream_can_hold_is_refused(tmp_path):
    path = tmp_path / "huge16.png"
    path.write_bytes(_png16(15000, 15000, zlib.compress(b"\x00" * 1000)))
    _refused_small(_load_one, path, "decompression bomb|damaged")
    path.write_bytes(_png16(100000, 100000, zlib.compress(b"\x00" * 1000)))
    _refused_small(_load_one, path, "SONDA_MAX_PIXELS")


def test_png16_bomb_inflates_only_what_the_header_declares(tmp_path):
    # a 4 x 4 grey image whose IDAT inflates to 64 MiB: only the 36 bytes the image needs are inflated
    rows = b"".join(b"\x00" + struct.pack(">4H", *(1000 * (r + 1) for _ in range(4))) for r in range(4))
    path = tmp_path / "bomb16.png"
    path.write_bytes(_png16(4, 4, zlib.compress(rows + b"\x00" * (64 << 20), 9)))
    tracemalloc.start()
    stack = _load_one(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 16 << 20
    np.testing.assert_array_equal(stack.images[0, :, 0, 0], [1000, 2000, 3000, 4000])


@pytest.mark.parametrize("name,reader", [
    ("probes/pisa.hdr", irradiance.read_hdr),
    ("exr/Single_Channel.exr", irradiance.read_hdr),
    ("memorial/memorial0061.png", _load_one),
    ("ldr_brackets/stlouis_arch/StLouisArchMultExpEV-4.72.jpeg", _load_one),
])
def test_every_reader_applies_the_pixel_limit_and_it_can_be_raised(monkeypatch, name, reader):
    path = DATA / name
    monkeypatch.setenv("SONDA_MAX_PIXELS", "1000")
    msg = _refused_small(reader, path, "over the limit of 1 kpx")
    assert "SONDA_MAX_PIXELS=" in msg
    monkeypatch.setenv("SONDA_MAX_PIXELS", "100000000")
    reader(path)


def test_float_tiff_and_png16_apply_the_pixel_limit(tmp_path, monkeypatch):
    tif = tmp_path / "r.tif"
    irradiance.write_hdr(tif, np.ones((40, 50, 3), np.float32))
    png = tmp_path / "c16.png"
    assert cv2.imwrite(str(png), np.full((40, 50, 3), 40000, np.uint16))
    monkeypatch.setenv("SONDA_MAX_PIXELS", "1999")
    _refused_small(irradiance.read_hdr, tif, "50 x 40")
    _refused_small(_load_one, png, "50 x 40")
    monkeypatch.setenv("SONDA_MAX_PIXELS", "2000")
    assert irradiance.read_hdr(tif).shape == (40, 50, 3)
    assert _load_one(png).images.shape == (1, 40, 50, 3)


def test_bracket_over_the_byte_limit_is_refused_after_one_image(monkeypatch):
    files = sorted((DATA / "memorial").glob("*.png"))
    monkeypatch.setenv("SONDA_MAX_STACK_BYTES", str(10 << 20))
    with pytest.raises(InputError, match=r"16 exposures of 512 x 768 x 3 .* SONDA_MAX_STACK_BYTES"):
        irradiance.load_stack(DATA / "memorial")
    monkeypatch.setenv("SONDA_MAX_STACK_BYTES", str(1 << 30))
    assert irradiance.load_stack(DATA / "memorial").images.shape[0] == len(files)


def test_limits_themselves_must_be_numbers(monkeypatch):
    monkeypatch.setenv("SONDA_MAX_PIXELS", "lots")
    with pytest.raises(InputError, match="SONDA_MAX_PIXELS='lots'"):
        irradiance.read_hdr(DATA / "probes" / "pisa.hdr")


@pytest.mark.parametrize("name,count", [("teapot.obj", 6320), ("bun_zipper_res2.ply", 16301)])
def test_mesh_triangle_limit_is_checked_before_parsing(monkeypatch, name, count):
    from render.mesh import declared_faces, load_mesh

    path = DATA / "meshes" / name
    assert declared_faces(path) == count
    monkeypatch.setenv("SONDA_MAX_TRIANGLES", "5000")
    with pytest.raises(InputError, match=f"{count} triangles, over the limit .*SONDA_MAX_TRIANGLES"):
        load_mesh(path)
    monkeypatch.setenv("SONDA_MAX_TRIANGLES", "20000")
    assert len(load_mesh(path).faces) == count


def test_damaged_exr_says_what_openexr_said_and_prints_nothing(tmp_path, capfd):
    path = tmp_path / "cut.exr"
    path.write_bytes((DATA / "exr" / "piz_compressed.exr").read_bytes()[:900_000])
    capfd.readouterr()
    with pytest.raises(InputError) as info:
        irradiance.read_hdr(path)
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    msg = str(info.value)
    assert str(path) in msg and "OpenEXR: " in msg and "EXR_ERR" in msg


def test_gltf_and_stl_triangle_counts_are_read_before_parsing(tmp_path, monkeypatch):
    import trimesh

    from render.mesh import declared_faces, load_mesh

    ball = trimesh.creation.icosphere(subdivisions=3)                 # 1280 triangles
    glb = tmp_path / "two.glb"
    glb.write_bytes(trimesh.exchange.gltf.export_glb(trimesh.Scene([ball, ball.copy()])))
    stl, ascii_stl = tmp_path / "ball.stl", tmp_path / "ball_ascii.stl"
    ball.export(stl)
    ball.export(ascii_stl, file_type="stl_ascii")
    assert (declared_faces(glb), declared_faces(stl), declared_faces(ascii_stl)) == (2560, 1280, 1280)
    monkeypatch.setenv("SONDA_MAX_TRIANGLES", "2000")
    with pytest.raises(InputError, match="2560 triangles, over the limit"):
        load_mesh(glb)
    assert len(load_mesh(stl).faces) == 1280
    monkeypatch.setenv("SONDA_MAX_TRIANGLES", "3000")
    assert len(load_mesh(glb).faces) == 2560


def test_8bit_png_declaring_more_rows_than_its_bytes_inflate_to_is_refused(tmp_path):
    # found by the reliability run: 64 x 2,097,200 RGB pixels declared in a few KB took 3 s and 400 MB
    ihdr = struct.pack(">IIBBBBB", 64, 2_097_200, 8, 2, 0, 0, 0)
    path = tmp_path / "tall.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
                     + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 4000)) + _png_chunk(b"IEND", b""))
    message = _refused_small(_load_one, path, "cannot hold the 404759600 bytes")
    assert "1032× zlib's ratio" in message


def test_images_at_their_codecs_best_ratio_still_load(tmp_path):
    """The expansion bound never refuses a genuine file: all-zero images, which deflate compresses
    close to its 1032:1 limit, load."""
    from PIL import Image

    png = tmp_path / "zeros.png"
    Image.fromarray(np.zeros((4096, 4096), np.uint8)).save(png, compress_level=9)
    assert png.stat().st_size < 4096 * 4097 / 500       # near deflate's limit indeed
    assert _load_one(png).images.max() == 0
    tif = tmp_path / "zeros.tif"
    irradiance.write_hdr(tif, np.zeros((1024, 1024, 3), np.float32), compression="zlib")
    assert tif.stat().st_size < 1024 * 1024 * 12 / 500
    assert irradiance.read_hdr(tif).shape == (1024, 1024, 3)


def test_uncompressed_tiff_shorter_than_its_declared_samples_is_refused(tmp_path):
    import tifffile

    path = tmp_path / "short.tif"
    irradiance.write_hdr(path, np.ones((32, 48, 3), np.float32))
    with tifffile.TiffFile(path) as tif:
        tag = tif.pages[0].tags["ImageLength"]
        offset, dtype = tag.valueoffset, tag.dtype
    data = bytearray(path.read_bytes())
    data[offset:offset + 4] = struct.pack("<I", 4_000_000)     # 32 rows become 4 M: 2.3 GB of floats
    path.write_bytes(bytes(data))
    message = _refused_small(irradiance.read_hdr, path, "uncompressed data expand to at most 1 times")
    assert "2.3 GB of image data" in message


def test_png_whose_header_declares_more_rows_than_its_data_is_refused_not_zero_filled(tmp_path):
    """Pillow decodes a complete zlib stream that ends before the last row as rows of zeros without an
    error: a Memorial exposure whose IHDR height is doubled (its CRC recomputed) must be refused."""
    data = bytearray((DATA / "memorial" / "memorial0061.png").read_bytes())
    assert data[12:16] == b"IHDR"
    height = int.from_bytes(data[20:24], "big")
    data[20:24] = (2 * height).to_bytes(4, "big")
    data[29:33] = zlib.crc32(bytes(data[12:29])).to_bytes(4, "big")
    path = tmp_path / "taller.png"
    path.write_bytes(bytes(data))
    message = _refused_small(_load_one, path, "image data inflate to")
    assert f"x {2 * height} pixels need" in message
    assert _load_one(DATA / "memorial" / "memorial0061.png").images.shape[1] == height
