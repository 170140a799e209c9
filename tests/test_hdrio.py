"""HDR files: every reader checked against an independent library on real data.

OpenCV is the peer for RGBE (and reads our PFM/TIFF too), the OpenEXR bindings
read our EXR files directly, tifffile reads our TIFFs.
"""

from __future__ import annotations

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


@pytest.mark.parametrize("cut", [1, 5, 40])
def test_rgbe_cut_inside_the_last_run(tmp_path, rng, cut):
    pixels = rng.integers(0, 256, size=(3, 20, 4), dtype=np.uint8)  # noise: literal runs
    path = _rgbe_file(tmp_path / "cut.hdr", _rgbe.encode_pixels(pixels)[:-cut], "-Y 3 +X 20")
    with pytest.raises(InputError, match=r"cut\.hdr: corrupt or truncated RGBE pixel data \(.*scanline 2"):
        read_hdr(path)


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


# --------------------------------------------------------------- OpenEXR
EXR_SAMPLES = {
    # name: (channels, dtype, (h, w), compression, read_hdr shape)
    "CMS_Test_Pattern.exr": (["B", "G", "R"], np.float16, (1267, 1274), "ZIPS", 3),
    "piz_compressed.exr": (["B", "G", "R"], np.float16, (512, 1024), "PIZ", 3),
    "Single_Channel.exr": (["R"], np.float16, (256, 256), "ZIPS", 1),
    "Polarised.exr": (None, np.float32, (32, 32), "ZIP", 3),
}


@pytest.mark.parametrize("name", sorted(EXR_SAMPLES))
def test_exr_samples_read_with_their_channels(data_dir, name):
    import OpenEXR

    names, dtype, shape, compression, n_out = EXR_SAMPLES[name]
    path = data_dir / "exr" / name
    channels = read_exr_channels(path)
    if names is None:  # the spectral polarised render: RGBA + 4 Stokes × 8 wavelengths
        assert len(channels) == 36 and {"R", "G", "B", "A", "S0.400,000000nm", "S3.680,000000nm"} <= set(channels)
    else:
        assert sorted(channels) == names
    for array in channels.values():
        assert array.dtype == dtype and array.shape == shape
    with OpenEXR.File(str(path)) as direct:  # the bindings' own interleaved RGB(A) read
        part = direct.parts[0]
        assert compression in str(part.header["compression"])
        if n_out == 3:
            key = "RGB" if "RGB" in part.channels else "RGBA"
            expected = part.channels[key].pixels[..., :3].astype(np.float32)
        else:
            expected = part.channels["R"].pixels[..., None].astype(np.float32)
    image = read_hdr(path)
    assert image.dtype == np.float32 and image.shape == shape + (n_out,)
    np.testing.assert_array_equal(image, expected)


def test_exr_channel_selection(data_dir):
    path = data_dir / "exr/Polarised.exr"
    rgba = read_hdr(path, channels=("R", "G", "B", "A"))
    channels = read_exr_channels(path)
    assert rgba.shape == (32, 32, 4)
    np.testing.assert_array_equal(rgba[..., 3], channels["A"])
    stokes = read_hdr(path, channels=["S0.400,000000nm"])
    np.testing.assert_array_equal(stokes[..., 0], channels["S0.400,000000nm"])
    with pytest.raises(InputError, match=r"no channel\(s\) \['Z'\]; its channels are \['A', 'B'"):
        read_hdr(path, channels=("Z",))
    with pytest.raises(InputError, match=r"part 3 out of range; the file has 1 part"):
        read_exr_channels(path, part=3)
    with pytest.raises(InputError, match=r"channels= applies to OpenEXR files only"):
        read_hdr(data_dir / "probes/grace.hdr", channels=("R",))


def test_exr_without_rgb_says_which_channels_and_how(tmp_path, rng):
    import OpenEXR

    bands = {f"S0.{nm}nm": rng.random((4, 6)).astype(np.float32) for nm in (400, 500, 600)}
    expected = np.stack(list(bands.values()), axis=-1)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, dict(bands)) as f:  # the bindings replace the dict's arrays by Channels
        f.write(str(tmp_path / "spectral.exr"))
    with pytest.raises(
        InputError, match=r"spectral\.exr has no R, G, B or Y channel; its channels are .*read_exr_channels"
    ):
        read_hdr(tmp_path / "spectral.exr")
    got = read_hdr(tmp_path / "spectral.exr", channels=list(bands))
    np.testing.assert_array_equal(got, expected)


def test_exr_with_nan_refused_by_read_hdr_kept_by_channel_reader(tmp_path):
    import OpenEXR

    red = np.ones((3, 4), np.float32)
    red[1, 2] = np.nan
    channels = {"R": red.copy(), "G": np.ones((3, 4), np.float32), "B": np.ones((3, 4), np.float32)}
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels) as f:
        f.write(str(tmp_path / "nan.exr"))
    with pytest.raises(InputError, match=r"nan\.exr: 1 value\(s\) are NaN or Inf.*read_exr_channels"):
        read_hdr(tmp_path / "nan.exr")
    assert np.isnan(read_exr_channels(tmp_path / "nan.exr")["R"][1, 2])


LOSSLESS = ["none", "rle", "zips", "zip", "piz", "zstd"]


@pytest.mark.parametrize("pixel_type", ["half", "float"])
@pytest.mark.parametrize("n_channels", [1, 3, 4])
@pytest.mark.parametrize("compression", LOSSLESS)
def test_exr_written_by_us_read_by_openexr(tmp_path, real_radiance, pixel_type, n_channels, compression):
    import OpenEXR

    image = real_radiance[:64, :96].copy()
    image[0, 0] = -1.5  # EXR keeps the sign
    if n_channels == 1:
        image = image[..., :1]
    elif n_channels == 4:
        image = np.concatenate([image, np.linspace(0, 1, 64 * 96, dtype=np.float32).reshape(64, 96, 1)], -1)
    path = write_hdr(tmp_path / "out.exr", image, pixel_type=pixel_type, compression=compression)
    dtype = np.float16 if pixel_type == "half" else np.float32
    names = {1: ["Y"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}[n_channels]
    with OpenEXR.File(str(path), separate_channels=True) as f:
        part = f.parts[0]
        stored = "no" if compression == "none" else compression
        assert part.header["compression"].name == f"{stored.upper()}_COMPRESSION"
        assert sorted(part.channels) == sorted(names)
        for i, name in enumerate(names):
            pixels = part.channels[name].pixels
            assert pixels.dtype == dtype
            # Lossless codec: exactly the stored type's value (half: IEEE rounding of float32).
            np.testing.assert_array_equal(pixels, image[..., i].astype(dtype))


@pytest.mark.parametrize("compression", ["pxr24", "b44", "b44a", "dwaa", "dwab"])
def test_exr_lossy_compressions(tmp_path, real_radiance, compression):
    image = real_radiance[:64, :128]
    write_hdr(tmp_path / "lossy.exr", image, compression=compression)
    back = read_hdr(tmp_path / "lossy.exr")
    # Lossy codecs promise no bound; on this smooth indoor probe the mean relative
    # error stays well under 2 % (measured: pxr24 ≈ 0, b44 ≈ 0.3 %, dwa ≈ 0.5 %).
    rel = np.abs(back - image) / np.maximum(image, 1e-3)
    assert rel.mean() < 0.02


def test_exr_half_overflow_refused_float_accepted(tmp_path):
    import OpenEXR

    image = np.ones((2, 3, 3), np.float32)
    image[1, 1, 1] = 1.0e5
    with pytest.raises(InputError, match=r"1 value\(s\) exceed the half-float maximum 65504.*pixel_type='float'"):
        write_hdr(tmp_path / "h.exr", image)
    assert not (tmp_path / "h.exr").exists()
    write_hdr(tmp_path / "h.exr", image, pixel_type="float")
    with OpenEXR.File(str(tmp_path / "h.exr"), separate_channels=True) as f:
        assert f.parts[0].channels["G"].pixels[1, 1] == np.float32(1.0e5)
    image[1, 1, 1] = 65504.0  # the half maximum itself is finite
    write_hdr(tmp_path / "edge.exr", image)
    assert read_hdr(tmp_path / "edge.exr")[1, 1, 1] == 65504.0


def test_exr_bad_options_and_files(tmp_path, data_dir):
    image = np.ones((2, 3, 3), np.float32)
    with pytest.raises(InputError, match=r"unknown EXR compression 'lzma'; choose one of .*piz"):
        write_hdr(tmp_path / "c.exr", image, compression="lzma")
    with pytest.raises(InputError, match=r"pixel_type must be 'half' or 'float'"):
        write_hdr(tmp_path / "c.exr", image, pixel_type="double")
    with pytest.raises(InputError, match=r"2 channels have no default names; pass channel_names"):
        write_hdr(tmp_path / "c.exr", np.ones((2, 3, 2), np.float32))
    write_hdr(tmp_path / "uv.exr", np.ones((2, 3, 2), np.float32), channel_names=("u", "v"))
    assert sorted(read_exr_channels(tmp_path / "uv.exr")) == ["u", "v"]
    png = next((data_dir / "memorial").glob("*.png")).read_bytes()
    (tmp_path / "png.exr").write_bytes(png)
    with pytest.raises(InputError, match=r"png\.exr is not a valid OpenEXR file \(it looks like a PNG file\)"):
        read_hdr(tmp_path / "png.exr")
    real = (data_dir / "exr/piz_compressed.exr").read_bytes()
    (tmp_path / "trunc.exr").write_bytes(real[: len(real) // 2])
    with pytest.raises(InputError, match=r"trunc\.exr: .*(truncated|damaged)"):
        read_hdr(tmp_path / "trunc.exr")
    (tmp_path / "hdr.exr").write_bytes(b"\x76\x2f\x31\x01" + bytes(20))
    with pytest.raises(InputError, match=r"hdr\.exr: OpenEXR cannot read it"):
        read_hdr(tmp_path / "hdr.exr")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hdr.exr", "png.exr", "trunc.exr", "uv.exr"]


# -------------------------------------------------------------------- PFM
@pytest.mark.parametrize("byteorder", ["little", "big"])
@pytest.mark.parametrize("n_channels", [1, 3])
def test_pfm_round_trips(tmp_path, rng, byteorder, n_channels):
    image = rng.normal(0, 100, size=(5, 7, n_channels)).astype(np.float32)
    path = write_hdr(tmp_path / "x.pfm", image, byteorder=byteorder)
    raw = path.read_bytes()
    magic = b"PF" if n_channels == 3 else b"Pf"
    scale = b"-1.0" if byteorder == "little" else b"1.0"
    assert raw.startswith(magic + b"\n7 5\n" + scale + b"\n")
    # Parsed independently: rows are stored bottom-up in the byte order the scale names.
    body = np.frombuffer(raw[-5 * 7 * n_channels * 4 :], "<f4" if byteorder == "little" else ">f4")
    np.testing.assert_array_equal(body.reshape(5, 7, n_channels)[::-1], image)
    np.testing.assert_array_equal(read_hdr(path), image)
    theirs = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(theirs[..., ::-1] if n_channels == 3 else theirs[..., None], image)


def test_pfm_written_by_opencv_read_by_us(tmp_path, real_radiance):
    image = real_radiance[:40, :60]
    assert cv2.imwrite(str(tmp_path / "cv.pfm"), np.ascontiguousarray(image[..., ::-1]))
    np.testing.assert_array_equal(read_hdr(tmp_path / "cv.pfm"), image)


def test_pfm_scale_magnitude_divides_like_opencv(tmp_path):
    values = np.arange(1, 13, dtype=np.float32).reshape(2, 2, 3)
    (tmp_path / "s.pfm").write_bytes(b"PF\n2 2\n-2.0\n" + values.astype("<f4").tobytes())
    theirs = cv2.imread(str(tmp_path / "s.pfm"), cv2.IMREAD_UNCHANGED)[..., ::-1]
    np.testing.assert_array_equal(read_hdr(tmp_path / "s.pfm"), values[::-1] / 2)
    np.testing.assert_array_equal(read_hdr(tmp_path / "s.pfm"), theirs)


def test_pfm_bad_files(tmp_path):
    good = write_hdr(tmp_path / "g.pfm", np.ones((4, 4, 3), np.float32)).read_bytes()
    (tmp_path / "t.pfm").write_bytes(good[:-10])
    with pytest.raises(InputError, match=r"t\.pfm: PFM pixel data is 182 bytes.*need 192; the file is truncated"):
        read_hdr(tmp_path / "t.pfm")
    (tmp_path / "m.pfm").write_bytes(b"P6\n4 4\n255\n" + bytes(48))
    with pytest.raises(InputError, match=r"m\.pfm is not a valid PFM file"):
        read_hdr(tmp_path / "m.pfm")
    (tmp_path / "z.pfm").write_bytes(b"PF\n1 1\n0.0\n" + bytes(12))
    with pytest.raises(InputError, match=r"scale 0.0 must be non-zero"):
        read_hdr(tmp_path / "z.pfm")
    (tmp_path / "h.pfm").write_bytes(b"PF\n1 x\n-1\n")
    with pytest.raises(InputError, match=r"bad PFM header"):
        read_hdr(tmp_path / "h.pfm")
    with pytest.raises(InputError, match=r"\.pfm holds 1 or 3 channel\(s\), the image has 4"):
        write_hdr(tmp_path / "a.pfm", np.ones((2, 2, 4), np.float32))
    with pytest.raises(InputError, match=r"byteorder must be 'little' or 'big'"):
        write_hdr(tmp_path / "b.pfm", np.ones((2, 2, 3), np.float32), byteorder="middle")
    nan = np.ones((1, 1, 3), "<f4")
    nan[0, 0, 1] = np.nan
    (tmp_path / "n.pfm").write_bytes(b"PF\n1 1\n-1.0\n" + nan.tobytes())
    with pytest.raises(InputError, match=r"n\.pfm: 1 value\(s\) are NaN or Inf; sonda refuses"):
        read_hdr(tmp_path / "n.pfm")


# ------------------------------------------------------------------- TIFF
def test_float_tiff_written_by_us_read_by_tifffile_and_opencv(tmp_path, real_radiance):
    import tifffile

    image = real_radiance[:50, :70].copy()
    image[0, 0, 0] = -2.0  # float TIFF keeps the sign
    path = write_hdr(tmp_path / "map.tif", image)
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        assert page.dtype == np.float32 and page.samplesperpixel == 3  # 3 × 32 = 96-bit pixels
        assert page.sampleformat == 3  # IEEE floating point
        np.testing.assert_array_equal(page.asarray(), image)
    np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1], image)
    np.testing.assert_array_equal(read_hdr(path), image)


def test_tiff_variants(tmp_path, rng):
    import tifffile

    image = rng.random((6, 5, 3)).astype(np.float32) * 1000
    write_hdr(tmp_path / "z.tiff", image, compression="zlib")
    assert tifffile.TiffFile(tmp_path / "z.tiff").pages[0].compression == 8  # ADOBE_DEFLATE
    np.testing.assert_array_equal(tifffile.imread(tmp_path / "z.tiff"), image)
    write_hdr(tmp_path / "h.tif", image, pixel_type="half")
    np.testing.assert_array_equal(tifffile.imread(tmp_path / "h.tif"), image.astype(np.float16))
    np.testing.assert_array_equal(read_hdr(tmp_path / "h.tif"), image.astype(np.float16).astype(np.float32))
    rgba = np.concatenate([image, np.ones((6, 5, 1), np.float32)], -1)
    write_hdr(tmp_path / "a.tif", rgba)
    np.testing.assert_array_equal(tifffile.imread(tmp_path / "a.tif"), rgba)
    np.testing.assert_array_equal(read_hdr(tmp_path / "a.tif"), image)  # alpha dropped
    write_hdr(tmp_path / "g.tif", image[..., :1])
    np.testing.assert_array_equal(tifffile.imread(tmp_path / "g.tif"), image[..., 0])
    np.testing.assert_array_equal(read_hdr(tmp_path / "g.tif"), image[..., :1])
    tifffile.imwrite(tmp_path / "planar.tif", np.moveaxis(image, -1, 0), photometric="rgb", planarconfig="separate")
    np.testing.assert_array_equal(read_hdr(tmp_path / "planar.tif"), image)


def test_tiff_bad_files(tmp_path, data_dir):
    import tifffile

    tifffile.imwrite(tmp_path / "u16.tif", np.ones((4, 4, 3), np.uint16), photometric="rgb")
    with pytest.raises(InputError, match=r"u16\.tif is a uint16 TIFF: integer codes, not linear radiance"):
        read_hdr(tmp_path / "u16.tif")
    good = write_hdr(tmp_path / "g.tif", np.ones((64, 64, 3), np.float32)).read_bytes()
    (tmp_path / "t.tif").write_bytes(good[:200])
    with pytest.raises(InputError, match=r"t\.tif: cannot read the TIFF"):
        read_hdr(tmp_path / "t.tif")
    (tmp_path / "hdr.tif").write_bytes((data_dir / "probes/grace.hdr").read_bytes())
    with pytest.raises(InputError, match=r"hdr\.tif is not a valid TIFF file \(it looks like a Radiance RGBE file\)"):
        read_hdr(tmp_path / "hdr.tif")
    with pytest.raises(InputError, match=r"unknown TIFF compression 'jpeg'"):
        write_hdr(tmp_path / "j.tif", np.ones((2, 2, 3), np.float32), compression="jpeg")
    with pytest.raises(InputError, match=r"exceeds the half-float maximum 65504"):
        write_hdr(tmp_path / "j.tif", np.full((2, 2, 3), 7e4, np.float32), pixel_type="half")


def test_public_api_is_reexported():
    assert irradiance.read_hdr is read_hdr and irradiance.write_hdr is write_hdr
    assert irradiance.read_exr_channels is read_exr_channels
