"""load_stack: real brackets, every supported format, and every bad input with its message."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import irradiance
from irradiance import InputError, load_stack


# --------------------------------------------------------------------------- real brackets
def test_memorial_loads_with_its_times_file(data_dir):
    stack = load_stack(data_dir / "memorial")
    # The PNGs are portrait: 512 pixels wide, 768 rows (PIL reports size (512, 768)).
    assert stack.images.shape == (16, 768, 512, 3)
    assert stack.images.dtype == np.uint8 and stack.bit_depth == 8 and not stack.linear
    # shutter_times.txt lists 32 s ... 1/1024 s for memorial0061 ... memorial0076 (by name).
    np.testing.assert_array_equal(stack.times, 2.0 ** np.arange(-10, 6))
    assert Path(stack.paths[0]).name == "memorial0076.png"  # shortest exposure first
    assert Path(stack.paths[-1]).name == "memorial0061.png"
    # Longer shots are brighter: the order of the times file matches the file names. (The
    # shortest shots sit at the noise floor and the longest saturate, so compare groups.)
    means = stack.images.reshape(16, -1).mean(axis=1)
    assert means[-4:].mean() > 3 * means[:4].mean()
    assert np.all(np.diff(means[5:-1]) > 0)


def test_memorial_pixels_match_opencv(data_dir):
    cv2 = pytest.importorskip("cv2")
    stack = load_stack(data_dir / "memorial")
    for i in (0, 15):
        ref = cv2.imread(stack.paths[i], cv2.IMREAD_UNCHANGED)[..., ::-1]
        np.testing.assert_array_equal(stack.images[i], ref)


def test_list_of_files_with_times_argument(data_dir):
    files = sorted((data_dir / "memorial").glob("*.png"))[:3]
    stack = load_stack(files, times=["32", 16, "1/0.125"])
    np.testing.assert_array_equal(stack.times, [8.0, 16.0, 32.0])
    assert [Path(p).name for p in stack.paths] == [f.name for f in files[::-1]]


def test_stlouis_jpegs_take_exif_times_and_metadata(data_dir):
    folder = data_dir / "ldr_brackets" / "stlouis_arch"
    stack = load_stack(folder)  # exposures_exif.csv is not a times-file name: EXIF gives the times
    np.testing.assert_allclose(stack.times, [1 / 30, 1 / 4], rtol=1e-12)
    assert stack.images.shape == (2, 2112, 2816, 3) and stack.images.dtype == np.uint8
    for shot in stack.metadata:
        assert shot.camera == "Canon PowerShot S3 IS"
        assert shot.f_number == pytest.approx(2.7)
        assert shot.iso is None  # the S3 IS wrote no ISO tag
    # The EXIF times agree with the independent listing shipped beside the files.
    rows = {}
    for line in (folder / "exposures_exif.csv").read_text().splitlines():
        if line and not line.startswith(("#", "file")):
            cells = line.split(",")
            rows[cells[0]] = float(cells[1])
    for path, t in zip(stack.paths, stack.times):
        assert t == pytest.approx(rows[Path(path).name], rel=1e-9)  # the CSV rounds to 11 digits
    # Pixels as OpenCV decodes them (both use libjpeg-turbo's accurate integer IDCT).
    cv2 = pytest.importorskip("cv2")
    np.testing.assert_array_equal(stack.images[0], cv2.imread(stack.paths[0])[..., ::-1])


def test_times_argument_overrides_exif_and_keeps_exif_in_metadata(data_dir):
    folder = data_dir / "ldr_brackets" / "stlouis_arch"
    files = sorted(folder.glob("*.jpeg"))  # EV-1.82 (1/4 s), EV-4.72 (1/30 s)
    stack = load_stack(files, times=["1/5", "1/40"])
    np.testing.assert_allclose(stack.times, [1 / 40, 1 / 5])
    np.testing.assert_allclose([m.exposure_time for m in stack.metadata], [1 / 30, 1 / 4])


def test_min_exposures(data_dir):
    files = sorted((data_dir / "ldr_brackets" / "stlouis_arch").glob("*.jpeg"))[:1]
    assert load_stack(files).count == 1  # default min_exposures=1
    with pytest.raises(InputError, match=r"gives 1 exposure\(s\) \(StLouisArchMultExpEV-1\.82\.jpeg\); "
                                         r"this needs at least 2 .*add more exposures"):
        load_stack(files, min_exposures=2)


# --------------------------------------------------------------------------- synthetic brackets
def _bracket(rng, n=3, h=6, w=5, c=3, dtype=np.uint8):
    top = np.iinfo(dtype).max + 1
    return rng.integers(0, top, (n, h, w, c), dtype=dtype)


def _write_cv2(folder: Path, images, ext=".png", names=None):
    cv2 = pytest.importorskip("cv2")
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, im in enumerate(images):
        path = folder / (names[i] if names else f"shot{i:02d}{ext}")
        bgr = im[..., ::-1] if im.shape[-1] in (3, 4) else im[..., 0]
        if im.shape[-1] == 4:
            bgr = np.concatenate([im[..., 2::-1], im[..., 3:]], axis=-1)
        assert cv2.imwrite(str(path), np.ascontiguousarray(bgr))
        paths.append(path)
    return paths


def _write_times(path: Path, text: str) -> None:
    path.write_text(text)


def test_times_file_formats(tmp_path, rng):
    images = _bracket(rng, n=4)
    _write_cv2(tmp_path, images)
    (tmp_path / "notes.csv").write_text("not,an,image\n")  # ignored: not an image, not a times file
    # Fractions, decimals, exponents, a comment line, a trailing comment, blank lines, no final newline.
    _write_times(tmp_path / "times.txt", "# bracket\n1/1024\n\n0.25   # quarter\n2.5e-1\n2")
    with pytest.raises(InputError, match=r"same exposure time 0\.25 s.*shot01\.png and shot02\.png|"
                                         r"shot01\.png and shot02\.png have the same exposure time"):
        load_stack(tmp_path)
    _write_times(tmp_path / "times.txt", "# bracket\n1/1024\n\n0.25   # quarter\n2.5e-2\n2")
    stack = load_stack(tmp_path)
    np.testing.assert_allclose(stack.times, [1 / 1024, 0.025, 0.25, 2.0])
    np.testing.assert_array_equal(stack.images, images[[0, 2, 1, 3]])  # sorted by time


def test_times_file_priority_and_csv(tmp_path, rng):
    images = _bracket(rng, n=3)
    paths = _write_cv2(tmp_path, images)
    (tmp_path / "exposures.csv").write_text(
        "# comment line\nfile,exposure_time_s,other\n"
        f"{paths[2].name},1/2,x\n{paths[0].name},0.125,y\n{paths[1].name},4,z\nmissing.png,9,w\n"
    )
    stack = load_stack(tmp_path)  # rows matched by name; the extra row is ignored
    np.testing.assert_allclose(stack.times, [0.125, 0.5, 4.0])
    np.testing.assert_array_equal(stack.images, images[[0, 2, 1]])
    (tmp_path / "shutter_times.txt").write_text("1\n2\n3\n")  # a .txt name comes first
    np.testing.assert_allclose(load_stack(tmp_path).times, [1, 2, 3])
    np.testing.assert_allclose(load_stack(tmp_path, times=[9, 8, 7]).times, [7, 8, 9])  # argument wins
    # times= may also name a times file anywhere.
    np.testing.assert_allclose(load_stack(paths, times=tmp_path / "exposures.csv").times, [0.125, 0.5, 4.0])


def test_memorial_csv_matches_its_times_file(tmp_path, data_dir):
    src = data_dir / "memorial"
    for png in src.glob("*.png"):
        (tmp_path / png.name).symlink_to(png)
    (tmp_path / "exposures.csv").symlink_to(src / "exposures.csv")
    from_csv = load_stack(tmp_path)
    np.testing.assert_array_equal(from_csv.times, load_stack(src).times)


def test_grayscale_and_rgba(tmp_path, rng):
    gray = _bracket(rng, n=2, c=1)
    stack = load_stack(_write_cv2(tmp_path / "g", gray), times=[1, 2])
    assert stack.images.shape == (2, 6, 5, 1)
    np.testing.assert_array_equal(stack.images, gray)
    rgba = _bracket(rng, n=2, c=4)
    with pytest.warns(UserWarning, match=r"dropping the alpha channel of shot00\.png, shot01\.png"):
        stack = load_stack(_write_cv2(tmp_path / "a", rgba), times=[1, 2])
    np.testing.assert_array_equal(stack.images, rgba[..., :3])


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_16bit_png_written_by_opencv(tmp_path, rng, channels):
    images = _bracket(rng, n=2, h=40, w=33, c=channels, dtype=np.uint16)
    paths = _write_cv2(tmp_path, images)
    with warnings_for_alpha(channels):
        stack = load_stack(paths, times=[1, 2])
    assert stack.images.dtype == np.uint16 and stack.bit_depth == 16
    np.testing.assert_array_equal(stack.images, images[..., : min(channels, 3)])


def warnings_for_alpha(channels):
    import contextlib

    return pytest.warns(UserWarning, match="alpha") if channels in (2, 4) else contextlib.nullcontext()


# A PNG writer of our own, to force every filter type (libpng picks them adaptively) and Adam7.
def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _filter_rows(pixels: np.ndarray, filters) -> bytes:
    """PNG-filter a (h, w, C) big-endian uint16 image, one filter type per row (PNG spec §9)."""
    h, w, c = pixels.shape
    raw = pixels.astype(">u2").view(np.uint8).reshape(h, w * c * 2).astype(np.int32)
    bpp = 2 * c
    left = np.zeros_like(raw)
    left[:, bpp:] = raw[:, :-bpp]
    up = np.zeros_like(raw)
    up[1:] = raw[:-1]
    upleft = np.zeros_like(raw)
    upleft[1:, bpp:] = raw[:-1, :-bpp]
    preds = [np.zeros_like(raw), left, up, (left + up) // 2, _paeth(left, up, upleft)]
    out = bytearray()
    for r in range(h):
        f = filters[r % len(filters)]
        out.append(f)
        out += ((raw[r] - preds[f][r]) % 256).astype(np.uint8).tobytes()
    return bytes(out)


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    import zlib

    return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")


def _write_png16(path: Path, image: np.ndarray, filters, interlace=False, sbit=None) -> None:
    import zlib

    h, w, c = image.shape
    colour_type = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    if interlace:
        passes = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
        data = b"".join(_filter_rows(image[y0::dy, x0::dx], filters) for x0, y0, dx, dy in passes
                        if image[y0::dy, x0::dx].size)
    else:
        data = _filter_rows(image, filters)
    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([16, colour_type, 0, 0, int(interlace)])
    chunks = _png_chunk(b"IHDR", ihdr)
    if sbit is not None:
        chunks += _png_chunk(b"sBIT", bytes([sbit] * min(c, 3)))
    chunks += _png_chunk(b"IDAT", zlib.compress(data)) + _png_chunk(b"IEND", b"")
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunks)


@pytest.mark.parametrize("filters", [[0], [1], [2], [3], [4], [4, 3, 0, 1, 2, 3, 4]])
@pytest.mark.parametrize("interlace", [False, True])
def test_16bit_png_every_filter_and_adam7(tmp_path, rng, filters, interlace):
    image = rng.integers(0, 65536, (13, 11, 3), dtype=np.uint16)
    path = tmp_path / "x.png"
    _write_png16(path, image, filters, interlace)
    cv2 = pytest.importorskip("cv2")
    np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1], image)  # writer ok
    stack = load_stack([path], times=[1])
    np.testing.assert_array_equal(stack.images[0], image)


def test_16bit_png_sbit_sets_bit_depth(tmp_path, rng):
    images = rng.integers(0, 4096, (2, 8, 9, 3), dtype=np.uint16)  # 12-bit data, right-aligned
    for i, im in enumerate(images):
        _write_png16(tmp_path / f"s{i}.png", im, [4], sbit=12)
    stack = load_stack(tmp_path, times=[1, 2])
    assert stack.bit_depth == 12 and stack.levels == 4096
    np.testing.assert_array_equal(stack.images, images)


@pytest.mark.parametrize("planar", [False, True])
def test_tiff_8_and_16_bit(tmp_path, rng, planar):
    import tifffile

    for dtype in (np.uint8, np.uint16):
        images = _bracket(rng, n=2, h=9, w=7, dtype=dtype)
        paths = []
        for i, im in enumerate(images):
            path = tmp_path / f"{np.dtype(dtype).name}_{i}.tif"
            data = np.moveaxis(im, -1, 0) if planar else im
            tifffile.imwrite(path, data, photometric="rgb", planarconfig="separate" if planar else "contig")
            paths.append(path)
        stack = load_stack(paths, times=[0.5, 1])
        assert stack.images.dtype == dtype and stack.bit_depth == np.dtype(dtype).itemsize * 8
        np.testing.assert_array_equal(stack.images, images)
    # OpenCV writes LZW-compressed TIFFs (the common case, decoded through imagecodecs).
    images = _bracket(rng, n=2, h=9, w=7, dtype=np.uint16)
    stack = load_stack(_write_cv2(tmp_path / "lzw", images, ext=".tif"), times=[1, 2])
    np.testing.assert_array_equal(stack.images, images)
    gray = _bracket(rng, n=2, h=9, w=7, c=1, dtype=np.uint16) >> 4  # 12-bit data
    for i, im in enumerate(gray):
        tifffile.imwrite(tmp_path / f"gray_{i}.tif", im[..., 0])
    stack = load_stack(sorted(tmp_path.glob("gray_*.tif")), times=[1, 2], bit_depth=12)
    assert stack.shape == (9, 7, 1) and stack.bit_depth == 12
    np.testing.assert_array_equal(stack.images, gray)


# --------------------------------------------------------------------------- RAW
def test_raw_dng_is_linear_with_black_level_subtracted(data_dir):
    dng = data_dir / "raw" / "colorchart.dng"
    stack = load_stack([dng], times=["1/60"])
    assert stack.linear and stack.images.dtype == np.float32
    assert stack.bit_depth == 14  # white level 15000 of a 14-bit sensor (EXIF BitsPerSample 14)
    image = stack.images[0]
    assert image.shape == (578, 867, 3)  # 2 × 2 Bayer blocks of the 1156 × 1734 visible area
    assert image.min() >= 0.0 and image.max() <= 1.0
    assert stack.metadata[0].camera == "Canon EOS Kiss X4"
    # The ColorChecker's neutral row (bottom of the lower chart), green channel, as a fraction of
    # the white patch, against the chart's CIE Y (X-Rite: 90.0, 59.1, 36.2, 19.8, 9.0, 3.1).
    greens = np.array([image[450:478, x0:x0 + 30, 1].mean() for x0 in (335, 390, 445, 500, 555, 612)])
    expected = np.array([90.0, 59.1, 36.2, 19.8, 9.0, 3.1]) / 90.0
    # 15 %: uneven light across the chart and flare; leaving the black level (2056 of 15000 counts,
    # 0.159 after scaling) in would put the black patch near 0.16 instead of ~0.004.
    np.testing.assert_allclose(greens[:5] / greens[0], expected[:5], rtol=0.15)
    assert greens[-1] < 0.01
    assert greens[-1] / greens[0] < 0.06  # black/white ≈ 0.034 for the chart, + flare


def test_raw_demosaic_option(data_dir):
    stack = load_stack([data_dir / "raw" / "colorchart.dng"], times=[0.01], raw_demosaic=True)
    image = stack.images[0]
    assert image.shape == (1156, 1734, 3) and image.dtype == np.float32
    assert image.min() >= 0.0 and image.max() <= 1.0
    assert image[900:956, 1224:1284].mean() < 0.02  # the black patch, at full resolution


def test_raw_without_times_says_how_to_give_them(data_dir):
    # colorchart.dng's EXIF ExposureTime is 0: there is no time to use.
    with pytest.raises(InputError, match=r"no exposure times .* no EXIF ExposureTime in colorchart\.dng; "
                                         r"give the exposure times .*times=\[\.\.\.\].*times file.*EXIF"):
        load_stack([data_dir / "raw" / "colorchart.dng"])


def test_raw_that_rawpy_cannot_open(tmp_path, data_dir):
    fake = tmp_path / "fake.dng"
    fake.write_text("this is not a raw file\n")
    with pytest.raises(InputError, match=r"rawpy cannot read RAW file .*fake\.dng.*convert it to DNG"):
        load_stack([fake], times=[1])
    truncated = tmp_path / "cut.dng"
    truncated.write_bytes((data_dir / "raw" / "colorchart.dng").read_bytes()[:200_000])
    with pytest.raises(InputError, match=r"rawpy cannot read RAW file .*cut\.dng.*complete"):
        load_stack([truncated], times=[1])


def test_mixed_raw_and_ldr(tmp_path, data_dir, rng):
    png = _write_cv2(tmp_path, _bracket(rng, n=1))[0]
    with pytest.raises(InputError, match=r"mixes RAW \(colorchart\.dng\) and non-RAW \(shot00\.png\)"):
        load_stack([data_dir / "raw" / "colorchart.dng", png], times=[1, 2])


# --------------------------------------------------------------------------- bad input
def test_mislabelled_truncated_and_unreadable_files(tmp_path, rng):
    paths = _write_cv2(tmp_path, _bracket(rng, n=2, h=64, w=64))
    text = tmp_path / "notes.png"
    text.write_text("just some text, not an image\n")
    with pytest.raises(InputError, match=r"cannot read image .*notes\.png.*complete, uncorrupted PNG"):
        load_stack([paths[0], text], times=[1, 2])
    cut = tmp_path / "cut.png"
    cut.write_bytes(paths[1].read_bytes()[:200])
    with pytest.raises(InputError, match=r"cannot read image .*cut\.png"):
        load_stack([paths[0], cut], times=[1, 2])
    jpg = _write_cv2(tmp_path / "j", _bracket(rng, n=1, h=64, w=64), ext=".jpg")[0]
    cutjpg = tmp_path / "cut.jpg"
    cutjpg.write_bytes(jpg.read_bytes()[:400])
    with pytest.raises(InputError, match=r"cannot read image .*cut\.jpg"):
        load_stack([cutjpg], times=[1])
    png16 = tmp_path / "p16.png"
    _write_png16(png16, rng.integers(0, 65536, (20, 20, 3), dtype=np.uint16), [4])
    cut16 = tmp_path / "cut16.png"
    cut16.write_bytes(png16.read_bytes()[:-40])
    with pytest.raises(InputError, match=r"cannot read image .*cut16\.png.*(truncated|IEND)"):
        load_stack([cut16], times=[1])
    broken = bytearray(png16.read_bytes())
    broken[60] ^= 0xFF  # flip a byte of the compressed data: CRC mismatch
    (tmp_path / "crc.png").write_bytes(bytes(broken))
    with pytest.raises(InputError, match=r"crc\.png.*CRC"):
        load_stack([tmp_path / "crc.png"], times=[1])
    tif = tmp_path / "fake.tif"
    tif.write_bytes(b"II*\x00garbage")
    with pytest.raises(InputError, match=r"cannot read image .*fake\.tif"):
        load_stack([tif], times=[1])


def test_float_tiff_is_refused_with_advice(tmp_path):
    import tifffile

    tifffile.imwrite(tmp_path / "hdr.tif", np.ones((4, 4, 3), np.float32), photometric="rgb")
    with pytest.raises(InputError, match=r"hdr\.tif holds floating-point data.*read_hdr"):
        load_stack([tmp_path / "hdr.tif"], times=[1])


def test_different_sizes_channels_and_bit_depths(tmp_path, rng):
    a = _write_cv2(tmp_path / "a", _bracket(rng, n=1, h=6, w=5))[0]
    b = _write_cv2(tmp_path / "b", _bracket(rng, n=1, h=6, w=7), names=["wide.png"])[0]
    with pytest.raises(InputError, match=r"wide\.png is 7×6 pixels but shot00\.png is 5×6.*same size"):
        load_stack([a, b], times=[1, 2])
    g = _write_cv2(tmp_path / "c", _bracket(rng, n=1, h=6, w=5, c=1), names=["gray.png"])[0]
    with pytest.raises(InputError, match=r"gray\.png has 1 channel\(s\) but shot00\.png has 3"):
        load_stack([a, g], times=[1, 2])
    d = _write_cv2(tmp_path / "d", _bracket(rng, n=1, h=6, w=5, dtype=np.uint16), names=["deep.png"])[0]
    with pytest.raises(InputError, match=r"mixed bit depths: shot00\.png is 8-bit but deep\.png is 16-bit"):
        load_stack([a, d], times=[1, 2])


def test_bad_times_argument(tmp_path, rng):
    paths = _write_cv2(tmp_path, _bracket(rng, n=3))
    with pytest.raises(InputError, match=r"shot00\.png and shot02\.png have the same exposure time 0\.5 s"):
        load_stack(paths, times=[0.5, 1, "1/2"])
    with pytest.raises(InputError, match=r"times\[1\]: exposure time -1 must be a positive"):
        load_stack(paths, times=[0.5, -1, 2])
    with pytest.raises(InputError, match=r"times\[2\]: exposure time 0 must be a positive"):
        load_stack(paths, times=[0.5, 1, 0])
    with pytest.raises(InputError, match=r"times\[0\]: cannot read 'fast'"):
        load_stack(paths, times=["fast", 1, 2])
    with pytest.raises(InputError, match=r"times gives 2 exposure times for 3 images"):
        load_stack(paths, times=[1, 2])
    with pytest.raises(InputError, match=r"times=.*is not a file"):
        load_stack(paths, times=str(tmp_path / "nope.txt"))


def test_bad_times_file(tmp_path, rng):
    _write_cv2(tmp_path, _bracket(rng, n=3))
    times = tmp_path / "shutter_times.txt"
    times.write_text("1/4\n1/2\n")
    with pytest.raises(InputError, match=r"times file .*shutter_times\.txt gives 2 exposure times for 3 images"):
        load_stack(tmp_path)
    times.write_text("1/4\n# ok\n1/x\n1\n")
    with pytest.raises(InputError, match=r"shutter_times\.txt, line 3: cannot read '1/x'.*fraction \(1/1024\)"):
        load_stack(tmp_path)
    times.write_text("1/4\n1/0\n1\n")
    with pytest.raises(InputError, match=r"shutter_times\.txt, line 2: cannot read '1/0'"):
        load_stack(tmp_path)
    times.write_text("# nothing here\n\n")
    with pytest.raises(InputError, match=r"shutter_times\.txt holds no exposure times"):
        load_stack(tmp_path)
    times.unlink()
    (tmp_path / "exposures.csv").write_text("file,exposure_time_s\nshot00.png,1\nshot01.png,2\n")
    with pytest.raises(InputError, match=r"exposures\.csv has no row for shot02\.png"):
        load_stack(tmp_path)
    (tmp_path / "exposures.csv").write_text("name,seconds\nshot00.png,1\n")
    with pytest.raises(InputError, match=r"exposures\.csv: header .* needs a 'file' column"):
        load_stack(tmp_path)


def test_folder_without_images_or_times(tmp_path, rng):
    (tmp_path / "readme.txt").write_text("no images here")
    with pytest.raises(InputError, match=r"folder .* holds no image files"):
        load_stack(tmp_path)
    _write_cv2(tmp_path, _bracket(rng, n=2))
    with pytest.raises(InputError, match=r"no exposure times for folder .*: no times argument, no times file, "
                                         r"and no EXIF ExposureTime in shot00\.png, shot01\.png; .*"
                                         r"times=\[\.\.\.\].*shutter_times\.txt.*EXIF ExposureTime"):
        load_stack(tmp_path)


def test_bad_source(tmp_path):
    with pytest.raises(InputError, match=r"source .*missing does not exist"):
        load_stack(tmp_path / "missing")
    with pytest.raises(InputError, match="source is an empty list"):
        load_stack([])
    with pytest.raises(InputError, match=r"image file .*ghost\.png does not exist"):
        load_stack([tmp_path / "ghost.png"], times=[1])
    (tmp_path / "a.bmp").write_bytes(b"BM")
    with pytest.raises(InputError, match=r"a\.bmp: unknown image extension '\.bmp'"):
        load_stack([tmp_path / "a.bmp"], times=[1])


def test_bit_depth_argument_is_checked(tmp_path, rng):
    images = _bracket(rng, n=2, dtype=np.uint16)
    images[1, 0, 0, 0] = 5000
    paths = _write_cv2(tmp_path, images)
    with pytest.raises(InputError, match=r"bit_depth=12 but shot0[01]\.png holds code \d+; give bit_depth="):
        load_stack(paths, times=[1, 2], bit_depth=12)


def test_reexports():
    assert irradiance.load_stack is load_stack
    assert irradiance.Stack.__name__ == "Stack" and irradiance.ShotMetadata.__name__ == "ShotMetadata"
