"""HDR files: every reader checked against an independent library on real data.

OpenCV is the peer for RGBE (and reads our PFM/TIFF too), the OpenEXR bindings
read our EXR files directly, tifffile reads our TIFFs.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

import irradiance
from irradiance import InputError, read_exr_channels, read_hdr, write_hdr
from irradiance import _rgbe

RGBE_FILES = [
    "equirect/pedestrian_overpass_1k.hdr",
    "equirect/quarry_01_1k.hdr",
    "equirect/royal_esplanade_1k.hdr",
    "equirect/venice_sunset_1k.hdr",
    "probes/beach_probe.hdr",
    "probes/grace.hdr",
    "probes/uffizi.hdr",
]

# RGBE truncates each mantissa (Ward's float2rgbe) and decodes m·2^(E-136): the
# largest channel of a pixel loses less than one step of 2^(E-136), i.e. < 2^-7 of
# its value (0.78 %, inside the 0.8 %); every channel's absolute error is
# below 2^-7 of the pixel's largest channel.
RGBE_REL = 2.0**-7


def cv2_read_rgb(path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, f"OpenCV could not read {path}"
    return np.ascontiguousarray(image[..., ::-1]) if image.ndim == 3 else image


def cv2_write_rgb(path, image: np.ndarray) -> None:
    assert cv2.imwrite(str(path), np.ascontiguousarray(image[..., ::-1]))


def assert_rgbe_close(decoded: np.ndarray, original: np.ndarray) -> None:
    peak = original.max(axis=-1, keepdims=True)
    err = np.abs(decoded.astype(np.float64) - original)
    big = peak[..., 0] >= 1e-30
    assert np.all(err[big] < RGBE_REL * peak[big]), (err / np.maximum(peak, 1e-300)).max()
    rel_peak = np.abs(decoded.max(axis=-1) - original.max(axis=-1))[big] / peak[big, 0]
    assert rel_peak.max() < 0.008


@pytest.fixture(scope="module")
def real_radiance(data_dir) -> np.ndarray:
    """Real radiance that is not already RGBE-quantised: the half-float PIZ lat-long."""
    image = read_hdr(data_dir / "exr/piz_compressed.exr")
    assert image.shape == (512, 1024, 3)
    return image


# ------------------------------------------------------------------ RGBE
@pytest.mark.parametrize("name", RGBE_FILES)
def test_real_rgbe_decodes_identically_to_opencv(data_dir, name):
    ours = read_hdr(data_dir / name)
    theirs = cv2_read_rgb(data_dir / name)
    assert ours.dtype == np.float32 and ours.shape == theirs.shape
    np.testing.assert_array_equal(ours, theirs)


def test_fast_and_sequential_rle_decoders_agree(data_dir):
    path = data_dir / "equirect/quarry_01_1k.hdr"
    buf = np.fromfile(path, np.uint8)
    start = buf.tobytes().index(b"-Y 512 +X 1024\n") + len(b"-Y 512 +X 1024\n")
    fast = _rgbe._decode_new_rle_fast(buf, start, 512, 1024)
    assert fast is not None
    np.testing.assert_array_equal(fast, _rgbe._decode_sequential(buf, start, 512, 1024))


def test_rgbe_encoder_matches_opencv_byte_for_byte(tmp_path, real_radiance, data_dir):
    # Real data not on the RGBE grid: the half-float probe, and a real RGBE map
    # scaled by a non-power of two.
    scaled = read_hdr(data_dir / "equirect/venice_sunset_1k.hdr") * np.float32(1.37)
    for k, image in enumerate([real_radiance, scaled]):
        cv2_write_rgb(tmp_path / f"cv{k}.hdr", image)
        write_hdr(tmp_path / f"us{k}.hdr", image)
        # Decoding is injective on normalised RGBE, so equal floats mean equal bytes.
        np.testing.assert_array_equal(read_hdr(tmp_path / f"us{k}.hdr"), read_hdr(tmp_path / f"cv{k}.hdr"))
        np.testing.assert_array_equal(
            _rgbe.float_to_rgbe(image), _rgbe.float_to_rgbe(cv2_read_rgb(tmp_path / f"cv{k}.hdr"))
        )


def test_rgbe_written_by_us_read_by_opencv(tmp_path, real_radiance):
    write_hdr(tmp_path / "probe.hdr", real_radiance)
    raw = (tmp_path / "probe.hdr").read_bytes()
    body = raw[raw.index(b"-Y 512 +X 1024\n") + 15 :]
    assert body[:4] == bytes([2, 2, 4, 0])  # new-style RLE scanline header
    assert len(body) < 0.8 * 4 * 512 * 1024  # and it compresses (this probe: ~0.6)
    assert_rgbe_close(cv2_read_rgb(tmp_path / "probe.hdr"), real_radiance)


def test_rgbe_written_by_opencv_read_by_us(tmp_path, real_radiance):
    cv2_write_rgb(tmp_path / "probe.hdr", real_radiance)
    assert_rgbe_close(read_hdr(tmp_path / "probe.hdr"), real_radiance)


@pytest.mark.parametrize("width", [1, 7, 8, 9, 300, 0x7FFF + 1])
def test_rgbe_widths_round_trip_through_opencv(tmp_path, rng, width):
    # Widths below 8 and above 32767 cannot be run-length encoded: written flat.
    image = (rng.lognormal(0.0, 3.0, size=(3, width, 3))).astype(np.float32)
    write_hdr(tmp_path / "w.hdr", image)
    expected = _rgbe.rgbe_to_float(_rgbe.float_to_rgbe(image))
    np.testing.assert_array_equal(read_hdr(tmp_path / "w.hdr"), expected)
    np.testing.assert_array_equal(cv2_read_rgb(tmp_path / "w.hdr"), expected)


def _rgbe_file(path: Path, pixel_bytes: bytes, resolution: str, header: str = "") -> Path:
    text = "#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n" + header + "\n" + resolution + "\n"
    path.write_bytes(text.encode("ascii") + pixel_bytes)
    return path


def _reference_decode(rgbe: np.ndarray) -> np.ndarray:
    """m · 2^(E-136) in float64, E = 0 → 0: OpenCV's mapping written independently."""
    e = rgbe[..., 3:4].astype(np.float64)
    out = rgbe[..., :3] * np.where(e > 0, 2.0 ** (e - 136), 0.0)
    return out.astype(np.float32)


def test_flat_scanlines_read_like_opencv(tmp_path, rng):
    rgbe = rng.integers(0, 256, size=(6, 20, 4), dtype=np.uint8)
    rgbe[..., 0] |= 0x80  # no scanline may look like an RLE header (2, 2, …)
    path = _rgbe_file(tmp_path / "flat.hdr", rgbe.tobytes(), "-Y 6 +X 20")
    np.testing.assert_array_equal(read_hdr(path), _reference_decode(rgbe))
    np.testing.assert_array_equal(read_hdr(path), cv2_read_rgb(path))


def test_old_style_rle_repeats_previous_pixel(tmp_path):
    a, b = [200, 100, 50, 130], [10, 20, 30, 140]
    # a, then (1,1,1,3): three more a; b, then 260 - 1 more b as two markers (3 + 1<<8).
    stream = bytes(a + [1, 1, 1, 3] + b + [1, 1, 1, 3] + [1, 1, 1, 1])
    path = _rgbe_file(tmp_path / "old.hdr", stream, "-Y 1 +X 264")
    expected = np.array([a] * 4 + [b] * 260, np.uint8)[None]
    np.testing.assert_array_equal(read_hdr(path), _reference_decode(expected))


def test_rle_data_containing_a_scanline_header_pattern(tmp_path):
    # A literal run holding the bytes 2 2 4 0 (the header of a 1024-wide scanline)
    # must not confuse the decoder.
    rgbe = np.zeros((3, 1024, 4), np.uint8)
    rgbe[..., 1] = 255
    rgbe[..., 3] = 130
    rgbe[1, 100:104, 0] = [2, 2, 4, 0]
    rgbe[1, 104:110, 0] = [9, 2, 2, 4, 0, 7]
    path = _rgbe_file(tmp_path / "tricky.hdr", _rgbe.encode_pixels(rgbe), "-Y 3 +X 1024")
    raw = path.read_bytes()
    assert raw.count(bytes([2, 2, 4, 0])) > 3  # the pattern really is in the data
    np.testing.assert_array_equal(read_hdr(path), _reference_decode(rgbe))
    np.testing.assert_array_equal(read_hdr(path), cv2_read_rgb(path))


ORIENTATIONS = [
    ("-", "Y", "+", "X"),
    ("-", "Y", "-", "X"),
    ("+", "Y", "+", "X"),
    ("+", "Y", "-", "X"),
    ("+", "X", "-", "Y"),
    ("+", "X", "+", "Y"),
    ("-", "X", "-", "Y"),
    ("-", "X", "+", "Y"),
]


@pytest.mark.parametrize("orientation", ORIENTATIONS, ids=lambda o: "".join(o))
def test_every_resolution_orientation(tmp_path, rng, orientation):
    s1, a1, s2, a2 = orientation
    height, width = 9, 12  # both ≥ 8 so each layout is run-length encoded
    image = rng.integers(0, 256, size=(height, width, 4), dtype=np.uint8)
    image[..., 3] = rng.integers(120, 140, size=(height, width))
    # Radiance: +Y up, +X right; the first axis named is the scanline (slow) axis.
    row = lambda y, sign: y if sign == "-" else height - 1 - y  # noqa: E731
    col = lambda x, sign: x if sign == "+" else width - 1 - x  # noqa: E731
    if a1 == "Y":
        stored = np.array([[image[row(i, s1), col(j, s2)] for j in range(width)] for i in range(height)])
        resolution = f"{s1}Y {height} {s2}X {width}"
    else:
        stored = np.array([[image[row(j, s2), col(i, s1)] for j in range(height)] for i in range(width)])
        resolution = f"{s1}X {width} {s2}Y {height}"
    path = _rgbe_file(tmp_path / "o.hdr", _rgbe.encode_pixels(stored), resolution)
    np.testing.assert_array_equal(read_hdr(path), _reference_decode(image))


def test_exposure_and_colorcorr_divide_the_pixels(tmp_path, data_dir):
    src = data_dir / "probes/grace.hdr"
    raw = src.read_bytes()
    extra = b"EXPOSURE=2.0\nEXPOSURE=1.5\nCOLORCORR=1 2 4\n"
    marked = raw.replace(b"FORMAT=32-bit_rle_rgbe\n", b"FORMAT=32-bit_rle_rgbe\n" + extra, 1)
    (tmp_path / "e.hdr").write_bytes(marked)
    reference = cv2_read_rgb(src)  # OpenCV ignores EXPOSURE: the stored values
    expected = reference / np.float32(3.0) / np.array([1, 2, 4], np.float32)
    # Division by 3 rounds in float32: within one ulp of the float64 quotient.
    np.testing.assert_allclose(read_hdr(tmp_path / "e.hdr"), expected, rtol=2e-7)


def test_xyze_is_refused_with_how_to_convert(tmp_path, data_dir):
    raw = (data_dir / "probes/grace.hdr").read_bytes().replace(b"32-bit_rle_rgbe", b"32-bit_rle_xyze")
    (tmp_path / "x.hdr").write_bytes(raw)
    with pytest.raises(InputError, match=r"x\.hdr stores CIE XYZ.*ra_xyze"):
        read_hdr(tmp_path / "x.hdr")


def test_rgbe_bad_files(tmp_path, data_dir):
    real = (data_dir / "probes/grace.hdr").read_bytes()
    (tmp_path / "trunc.hdr").write_bytes(real[: len(real) // 2])
    with pytest.raises(InputError, match=r"trunc\.hdr: corrupt or truncated RGBE"):
        read_hdr(tmp_path / "trunc.hdr")
    png = next((data_dir / "memorial").glob("*.png")).read_bytes()
    (tmp_path / "png.hdr").write_bytes(png)
    with pytest.raises(InputError, match=r"png\.hdr is not a valid Radiance RGBE.*looks like a PNG"):
        read_hdr(tmp_path / "png.hdr")
    (tmp_path / "res.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 10 X 10\n" + bytes(400))
    with pytest.raises(InputError, match=r"res\.hdr: bad resolution line '-Y 10 X 10'"):
        read_hdr(tmp_path / "res.hdr")
    (tmp_path / "nohead.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n")
    with pytest.raises(InputError, match=r"header never ends"):
        read_hdr(tmp_path / "nohead.hdr")
    (tmp_path / "exp.hdr").write_bytes(real.replace(b"EXPOSURE=", b"EXPOSURE=-", 1))
    with pytest.raises(InputError, match=r"bad header line 'EXPOSURE=-"):
        read_hdr(tmp_path / "exp.hdr")
    (tmp_path / "empty.hdr").write_bytes(b"")
    with pytest.raises(InputError, match=r"empty\.hdr is empty"):
        read_hdr(tmp_path / "empty.hdr")


def test_rgbe_write_refuses_negative_and_huge(tmp_path):
    image = np.ones((4, 8, 3), np.float32)
    image[1, 2, 0] = -0.5
    with pytest.raises(InputError, match=r"1 negative value.*RGBE has no sign.*np\.maximum"):
        write_hdr(tmp_path / "neg.hdr", image)
    image[1, 2, 0] = 2.0**127
    with pytest.raises(InputError, match=r"beyond RGBE's range"):
        write_hdr(tmp_path / "big.hdr", image)
    with pytest.raises(InputError, match=r"\.hdr holds 3 channel"):
        write_hdr(tmp_path / "grey.hdr", np.ones((4, 8, 1), np.float32))
    assert list(tmp_path.iterdir()) == []  # refused writes leave nothing, not even temp files


def test_rgbe_tiny_values_flush_to_zero_and_large_ones_survive(tmp_path):
    image = np.array([[[0.0, 0.0, 0.0], [9e-33, 0, 0], [1.1e-32, 0, 0], [1e38, 5e37, 1.0]]], np.float32)
    image = np.repeat(image, 2, axis=1)
    write_hdr(tmp_path / "r.hdr", image)
    back = read_hdr(tmp_path / "r.hdr")
    assert np.all(back[0, :4] == 0)  # below 1e-32 (Walter's/OpenCV's threshold) → 0
    assert back[0, 4, 0] > 0
    assert_rgbe_close(back, image)
    np.testing.assert_array_equal(back, cv2_read_rgb(tmp_path / "r.hdr"))


# ---------------------------------------------------------- common errors
def test_missing_unknown_and_folder(tmp_path):
    with pytest.raises(InputError, match=r"nope\.hdr does not exist"):
        read_hdr(tmp_path / "nope.hdr")
    (tmp_path / "a.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    with pytest.raises(InputError, match=r"unknown HDR file extension '\.png'.*load_stack"):
        read_hdr(tmp_path / "a.png")
    (tmp_path / "d.exr").mkdir()
    with pytest.raises(InputError, match=r"d\.exr is a folder"):
        read_hdr(tmp_path / "d.exr")
    with pytest.raises(InputError, match=r"unknown HDR file extension '\.jpg'"):
        write_hdr(tmp_path / "x.jpg", np.ones((2, 2, 3), np.float32))


@pytest.mark.parametrize("suffix", [".hdr", ".exr", ".pfm", ".tif"])
def test_write_refuses_bad_arrays(tmp_path, suffix):
    path = tmp_path / f"bad{suffix}"
    with pytest.raises(InputError, match=r"dtype uint8; write linear float radiance"):
        write_hdr(path, np.ones((2, 2, 3), np.uint8))
    with pytest.raises(InputError, match=r"shape \(2, 2\); give \(H, W, C\)"):
        write_hdr(path, np.ones((2, 2), np.float32))
    image = np.ones((2, 2, 3), np.float32)
    image[0, 0, 1] = np.nan
    image[1, 1, 2] = np.inf
    with pytest.raises(InputError, match=r"2 NaN/Inf value"):
        write_hdr(path, image)
    with pytest.raises(InputError, match=r"unknown option\(s\) bogus"):
        write_hdr(path, np.ones((2, 2, 3), np.float32), bogus=1)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("suffix", [".hdr", ".exr", ".pfm", ".tif"])
def test_existing_file_kept_unless_overwrite(tmp_path, suffix):
    path = tmp_path / f"keep{suffix}"
    write_hdr(path, np.full((3, 9, 3), 2.0, np.float32))
    before = path.read_bytes()
    with pytest.raises(InputError, match=r"already exists; pass overwrite=True"):
        write_hdr(path, np.full((3, 9, 3), 4.0, np.float32))
    assert path.read_bytes() == before
    write_hdr(path, np.full((3, 9, 3), 4.0, np.float32), overwrite=True)
    np.testing.assert_array_equal(read_hdr(path), np.full((3, 9, 3), 4.0, np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_failed_write_leaves_no_file(tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise OSError("disk full")

    import tifffile

    monkeypatch.setattr(tifffile, "imwrite", boom)
    with pytest.raises(OSError, match="disk full"):
        write_hdr(tmp_path / "t.tif", np.ones((2, 2, 3), np.float32))
    assert list(tmp_path.iterdir()) == []
