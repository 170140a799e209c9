"""Loading exposure brackets from files: :func:`load_stack`.

Public function
---------------
- :func:`load_stack` — a folder or a list of image files → :class:`irradiance.Stack`.

Formats
-------
- PNG 8 and 16 bit (16-bit PNGs through a small decoder of our own, because
  Pillow truncates 16-bit colour PNGs to 8 bits), JPEG (8 bit), TIFF 8 and 16
  bit (tifffile, with imagecodecs for LZW/PackBits/JPEG compression). Grayscale
  images give C = 1; an alpha channel is dropped with
  a warning. Pixel data are used as stored: the EXIF Orientation tag is not applied.
- RAW (``.dng .cr2 .nef .arw …``) through rawpy, as linear float32 in [0, 1]:
  black level subtracted and divided by (white level − black level) per CFA
  channel, no gamma, no brightening, no white balance (camera-native RGB).
  By default each 2 × 2 Bayer block becomes one RGB pixel (the two greens
  averaged; half resolution, no demosaicing, so every value stays an exact
  linear function of the sensor's counts); ``raw_demosaic=True`` uses LibRaw's
  demosaicing at full resolution instead (linear, camera white balance, sRGB
  primaries).

Exposure times, in this order of priority
-----------------------------------------
1. the ``times`` argument: numbers or strings such as ``"1/1024"``, one per
   file, or the path of a times file;
2. a times file in the folder (only when ``source`` is a folder), the first of
   :data:`TIMES_FILE_NAMES` that exists. A ``.txt`` file holds one value a line
   (decimals or fractions such as ``1/1024``; blank lines and ``#`` comments
   allowed), in the order of the images sorted by file name. A ``.csv`` file has
   a header row with a ``file`` column and an exposure-time column
   (:data:`CSV_TIME_COLUMNS`), rows matched to images by file name;
3. the EXIF ``ExposureTime`` tag of each file (read with exifread).

The EXIF aperture (``FNumber``), ISO (``ISOSpeedRatings`` /
``PhotographicSensitivity``), camera (``Make`` + ``Model``) and exposure time go
into each image's :class:`~irradiance.ShotMetadata` whichever source gave the
times, so a caller's override still leaves the camera's own value on record.
"""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import math
import os
import re
import warnings
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

import numpy as np

from . import _limits
from ._capture import library_output, library_says
from ._errors import InputError
from .stack import ShotMetadata, Stack

__all__ = ["load_stack", "read_times_file", "parse_exposure_time", "TIMES_FILE_NAMES",
           "LDR_EXTENSIONS", "RAW_EXTENSIONS"]

#: Image extensions read as 8/16-bit code values (case-insensitive).
LDR_EXTENSIONS = (".png", ".jpg", ".jpeg", ".jpe", ".tif", ".tiff")
#: RAW extensions read through rawpy (case-insensitive).
RAW_EXTENSIONS = (".dng", ".cr2", ".cr3", ".crw", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".orf",
                  ".rw2", ".raf", ".pef", ".srw", ".3fr", ".erf", ".kdc", ".mrw", ".x3f", ".iiq",
                  ".rwl", ".mef", ".mos")
#: Times files looked for in a bracket's folder, in this order of priority.
TIMES_FILE_NAMES = ("shutter_times.txt", "exposure_times.txt", "exposures.txt", "times.txt",
                    "exposure_times.csv", "exposures.csv", "times.csv")
#: Accepted names of the exposure-time column of a times CSV (seconds).
CSV_TIME_COLUMNS = ("exposure_time_s", "exposure_time", "exposure_s", "time_s", "time", "times",
                    "shutter", "shutter_time")

_HOW_TO_GIVE_TIMES = (
    "give the exposure times in seconds in one of three ways: "
    "load_stack(..., times=[...]) (numbers or strings like '1/1024'), "
    f"a times file in the folder ({', '.join(TIMES_FILE_NAMES[:2])}, ...: one value a line, "
    "in the order of the file names), or EXIF ExposureTime tags in the images"
)


# --------------------------------------------------------------------------------------------
# Exposure times
# --------------------------------------------------------------------------------------------
_NUMBER = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")


def parse_exposure_time(value: float | int | str, *, name: str = "time") -> float:
    """One exposure time in seconds from a number or a string (``"0.25"``, ``"1/1024"``, ``"2.5e-3"``).

    Raises :class:`InputError` (naming ``name``) if it cannot be parsed or is not
    a positive finite number.
    """
    if isinstance(value, str):
        text = value.strip()
        if text.lower().endswith("s"):  # "1/250 s", "0.5s"
            text = text[:-1].strip()
        try:
            if "/" in text:
                num, den = (part.strip() for part in text.split("/", 1))
                if not (_NUMBER.match(num) and _NUMBER.match(den)):
                    raise ValueError
                seconds = float(num) / float(den)
            elif _NUMBER.match(text):
                seconds = float(text)
            else:
                raise ValueError
        except (ValueError, ZeroDivisionError):
            raise InputError(
                f"{name}: cannot read {value!r} as an exposure time; write seconds as a decimal "
                "(0.25) or a fraction (1/1024)"
            ) from None
    else:
        try:
            seconds = float(value)
        except (TypeError, ValueError):
            raise InputError(
                f"{name}: {value!r} is not an exposure time; give seconds as a number or a string "
                "like '1/1024'"
            ) from None
    if not math.isfinite(seconds) or seconds <= 0:
        raise InputError(f"{name}: exposure time {value!r} must be a positive number of seconds")
    return seconds


def read_times_file(path: str | os.PathLike, names: Sequence[str] | None = None) -> list[float]:
    """Exposure times from a times file.

    ``.txt`` (or any non-CSV name): one value a line, decimals or fractions; blank
    lines and ``#`` comments (whole-line or trailing) are skipped. ``.csv``: a
    header row with a ``file`` column and one of :data:`CSV_TIME_COLUMNS`; lines
    starting with ``#`` are skipped; ``names`` (file names of the images) pick
    and order the rows, which are otherwise returned in file order.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read times file {path}: {exc}; give a text file with one "
                         "exposure time a line") from None
    if path.suffix.lower() == ".csv":
        return _read_times_csv(path, text, names)
    times = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        entry = line.split("#", 1)[0].strip()
        if entry:
            times.append(parse_exposure_time(entry, name=f"{path}, line {lineno}"))
    if not times:
        raise InputError(f"times file {path} holds no exposure times; write one value a line "
                         "(seconds, e.g. 0.25 or 1/1024)")
    return times


def _read_times_csv(path: Path, text: str, names: Sequence[str] | None) -> list[float]:
    lines = [(n, line) for n, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"times file {path} holds no rows; give a header row (file,exposure_time_s) "
                         "and one row per image")
    rows = list(csv.reader(io.StringIO("\n".join(line for _, line in lines))))
    header = [h.strip().lower() for h in rows[0]]
    time_col = next((header.index(c) for c in CSV_TIME_COLUMNS if c in header), None)
    if "file" not in header or time_col is None:
        raise InputError(
            f"times file {path}: header {rows[0]} needs a 'file' column and an exposure-time column "
            f"(one of {', '.join(CSV_TIME_COLUMNS)}), in seconds"
        )
    file_col = header.index("file")
    by_name: dict[str, float] = {}
    ordered = []
    for (lineno, _), row in zip(lines[1:], rows[1:]):
        if len(row) <= max(file_col, time_col):
            raise InputError(f"{path}, line {lineno}: expected {len(header)} columns, got {len(row)}")
        fname = Path(row[file_col].strip()).name
        seconds = parse_exposure_time(row[time_col], name=f"{path}, line {lineno}")
        if fname in by_name:
            raise InputError(f"{path}, line {lineno}: file {fname} listed twice; keep one row per image")
        by_name[fname] = seconds
        ordered.append(seconds)
    if names is None:
        return ordered
    missing = [n for n in names if n not in by_name]
    if missing:
        raise InputError(f"times file {path} has no row for {', '.join(missing)}; add a row "
                         "'file,exposure_time_s' for each image")
    return [by_name[n] for n in names]


def _find_times_file(folder: Path) -> Path | None:
    for name in TIMES_FILE_NAMES:
        candidate = folder / name
        if candidate.is_file():
            return candidate
    return None


# --------------------------------------------------------------------------------------------
# EXIF
# --------------------------------------------------------------------------------------------
class _DropExifreadChatter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:  # exifread logs "no EXIF" as a warning
        return False


@contextlib.contextmanager
def _quiet_exifread():
    logger = logging.getLogger("exifread")
    flt = _DropExifreadChatter()
    logger.addFilter(flt)
    try:
        yield
    finally:
        logger.removeFilter(flt)


def _ratio(tag) -> float | None:
    """First value of an exifread tag as a float, None if absent, zero or unreadable."""
    if tag is None:
        return None
    try:
        value = tag.values[0] if isinstance(tag.values, (list, tuple)) else tag.values
        if hasattr(value, "num"):
            if value.den == 0:
                return None
            value = value.num / value.den
        value = float(value)
    except (TypeError, ValueError, IndexError, ZeroDivisionError):
        return None
    return value if math.isfinite(value) and value > 0 else None


def _camera_name(make: str | None, model: str | None) -> str | None:
    make = (make or "").strip().strip("\x00").strip()
    model = (model or "").strip().strip("\x00").strip()
    if model and make and model.lower().startswith(make.split()[0].lower()):
        return model  # "Canon" + "Canon PowerShot S3 IS"
    return " ".join(p for p in (make, model) if p) or None


def read_exif_metadata(path: str | os.PathLike) -> ShotMetadata:
    """Camera, ISO, f-number and exposure time from a file's EXIF tags (exifread).

    Missing, zero or unreadable values are None (a RAW converted without
    metadata, such as ``data/raw/colorchart.dng``, stores zeros).
    """
    try:
        import exifread

        with open(path, "rb") as fh, _quiet_exifread():
            tags = exifread.process_file(fh, details=False)
    except Exception:  # exifread raises many kinds on odd files: treat as "no EXIF"
        return ShotMetadata()

    def text(key):
        tag = tags.get(key)
        return str(tag.printable) if tag is not None else None

    iso = None
    for key in ("EXIF ISOSpeedRatings", "EXIF PhotographicSensitivity", "EXIF RecommendedExposureIndex",
                "MakerNote ISO"):
        iso = _ratio(tags.get(key))
        if iso is not None:
            break
    return ShotMetadata(
        camera=_camera_name(text("Image Make"), text("Image Model")),
        iso=iso,
        f_number=_ratio(tags.get("EXIF FNumber")),
        exposure_time=_ratio(tags.get("EXIF ExposureTime")),
    )


# --------------------------------------------------------------------------------------------
# Image readers: each returns (array (H, W, C) uint8/uint16 or float32, default bit depth,
# whether the last channel is alpha: load_stack drops it and warns, in the calling thread)
# --------------------------------------------------------------------------------------------
def _cannot_read(path: Path, exc: BaseException | str) -> InputError:
    return InputError(
        f"cannot read image {path}: {exc}. Check that it is a complete, uncorrupted "
        f"{path.suffix.lstrip('.').upper() or 'image'} file (re-export or re-copy it) or remove it "
        "from the bracket"
    )


_PNG_SAMPLES = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # colour type -> samples per pixel (3: palette index)


def _png_rows_bytes(width: int, height: int, bits_per_pixel: int, interlace: int) -> int:
    """The bytes a PNG's inflated image data hold: per pass of Adam7 (or the one image), a filter byte
    and ``ceil(width · bits / 8)`` bytes per row (PNG spec §7.2, §8.2)."""
    passes = _ADAM7 if interlace else ((0, 0, 1, 1),)
    total = 0
    for x0, y0, dx, dy in passes:
        pw, ph = (width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy
        if pw > 0 and ph > 0:
            total += ph * (1 + (pw * bits_per_pixel + 7) // 8)
    return total


def _png_chunks(data: bytes, *, strict: bool) -> tuple[bytes | None, list[bytes], bytes | None]:
    """The IHDR body, the IDAT bodies and the sBIT body of a PNG file's bytes (PNG spec §5.3).

    ``strict``: a truncated chunk, a failed CRC or a missing IEND is a ``ValueError`` (sonda's own 16-bit
    decoder); otherwise the walk stops at the first truncated chunk and leaves the checks to Pillow.
    """
    pos, ihdr, idat, sbit = 8, None, [], None
    while pos + 8 <= len(data):
        length = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        if len(body) != length or pos + 12 + length > len(data):
            if not strict:
                break
            raise ValueError(f"chunk {kind.decode('latin-1')!r} is truncated")
        if strict and zlib.crc32(kind + body) != int.from_bytes(data[pos + 8 + length:pos + 12 + length], "big"):
            raise ValueError(f"chunk {kind.decode('latin-1')!r} fails its CRC check")
        pos += 12 + length
        if kind == b"IHDR":
            ihdr = body
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"sBIT":
            sbit = body
        elif kind == b"IEND":
            return ihdr, idat, sbit
    if strict:
        raise ValueError("no IEND chunk: the file is truncated")
    return ihdr, idat, sbit


def _check_png_image_data(path: Path) -> None:
    """Refuse a PNG whose image data cannot fill the image its header declares, before Pillow decodes it.

    Pillow decodes a zlib stream that ends early as rows of zeros, without an error: a 475 KB PNG whose
    IHDR height became 262,912 rows loaded "fine" as 768 rows of Memorial and 262,144 of black, in 2 s
    and 400 MB (the reliability run). The IDAT stream is inflated here once, counting its bytes in 1 MiB
    pieces without keeping them; it first must be able to hold them at all (deflate's 1032:1,
    :func:`irradiance._limits.inflate_bound`).
    """
    ihdr, idat, _ = _png_chunks(path.read_bytes(), strict=False)
    if ihdr is None or len(ihdr) != 13 or not idat:
        return  # Pillow's own errors name what is missing
    width, height = int.from_bytes(ihdr[0:4], "big"), int.from_bytes(ihdr[4:8], "big")
    depth, colour_type, interlace = ihdr[8], ihdr[9], ihdr[12]
    if colour_type not in _PNG_SAMPLES or interlace not in (0, 1) or depth not in (1, 2, 4, 8, 16):
        return
    expected = _png_rows_bytes(width, height, depth * _PNG_SAMPLES[colour_type], interlace)
    stream = b"".join(idat)
    _limits.inflate_bound(path, len(stream), expected)
    inflater, inflated, rest = zlib.decompressobj(), 0, stream
    try:
        while rest and inflated < expected and not inflater.eof:
            inflated += len(inflater.decompress(rest, 1 << 20))
            rest = inflater.unconsumed_tail
    except zlib.error as exc:
        raise _cannot_read(path, f"its image data do not inflate ({exc})") from None
    if inflated < expected:
        raise _cannot_read(path, f"its image data inflate to {inflated} bytes, but {width} x {height} pixels "
                                 f"need {expected} (the header or the data are damaged)")


def _read_pillow(path: Path) -> tuple[np.ndarray, int, bool]:
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            # sonda's own bound (SONDA_MAX_PIXELS, below) replaces Pillow's decompression-bomb warning,
            # and Pillow's notes on damaged EXIF tags ("Corrupt EXIF data", "Tag data larger than
            # file") do not concern the pixels: the times come from exifread (read_exif_metadata)
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            warnings.simplefilter("ignore", UserWarning)
            im = Image.open(path)
        with im, warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            _limits.check_pixels(path, *im.size)
            if im.format == "PNG":
                _check_png_image_data(path)
            im.load()
            mode = im.mode
            if mode in ("P", "PA"):
                im = im.convert("RGBA" if ("transparency" in im.info or mode == "PA") else "RGB")
                mode = im.mode
            elif mode == "1":
                im = im.convert("L")
                mode = "L"
            if mode == "CMYK":
                raise InputError(f"{path} is a CMYK image; convert it to RGB before loading the bracket")
            if mode not in ("L", "LA", "RGB", "RGBA", "I;16", "I;16B", "I;16L", "I"):
                raise InputError(f"{path}: unsupported image mode {mode!r}; save it as 8/16-bit RGB "
                                 "or grayscale PNG/TIFF")
            array = np.asarray(im)
    except InputError:
        raise
    except Image.DecompressionBombError as exc:  # beyond twice Pillow's own MAX_IMAGE_PIXELS
        raise InputError(f"{path}: {exc}; if the file is genuine, raise PIL.Image.MAX_IMAGE_PIXELS "
                         "and SONDA_MAX_PIXELS") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError) as exc:
        raise _cannot_read(path, exc) from None
    if mode == "I":  # 32-bit integer container of 16-bit grayscale data
        if array.min(initial=0) < 0 or array.max(initial=0) > 65535:
            raise InputError(f"{path}: 32-bit integer image; save it as 8 or 16 bit")
        array = array.astype(np.uint16)
    elif mode.startswith("I;16"):
        array = array.astype(np.uint16)
    if array.ndim == 2:
        array = array[..., None]
    return array, (8 if array.dtype == np.uint8 else 16), mode in ("LA", "RGBA")


def _read_tiff(path: Path) -> tuple[np.ndarray, int, bool]:
    import tifffile

    from .hdrio import _tifffile_says  # tifffile's log lines go into the message, not the terminal

    try:
        with _tifffile_says() as said, tifffile.TiffFile(path) as tif:
            series = tif.series[0]
            axes = series.axes
            page = tif.pages[0]
            _limits.check_pixels(path, page.imagewidth, page.imagelength)
            array = series.asarray()
            extrasamples = getattr(page, "extrasamples", ())
            bits = int(page.bitspersample)
    except InputError:
        raise
    except Exception as exc:  # tifffile raises TiffFileError, ValueError, struct.error, ...
        if "imagecodecs" in str(exc):
            raise InputError(f"{path}: {exc} to decode this TIFF's compression; pip install imagecodecs "
                             "(a sonda dependency) or re-save the TIFF uncompressed") from None
        raise _cannot_read(path, "; ".join([str(exc)] + said[:3])) from None
    if array.dtype.kind == "f":
        raise InputError(f"{path} holds floating-point data (an HDR image); read it with "
                         "irradiance.read_hdr, not as a bracket exposure")
    if array.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: {array.dtype} TIFF; brackets need 8- or 16-bit unsigned images")
    axes = axes.replace("Q", "")
    if axes == "YX":
        array = array[..., None]
    elif axes == "SYX":
        array = np.moveaxis(array, 0, -1)
    elif axes != "YXS":
        raise InputError(f"{path}: TIFF with axes {series.axes!r} (several pages or planes?); "
                         "give one single-image TIFF per exposure")
    default_bits = bits if array.dtype == np.uint16 and 8 < bits < 16 else array.dtype.itemsize * 8
    return array, default_bits, bool(array.shape[-1] in (2, 4) and len(extrasamples))


def _read_ldr(path: Path) -> tuple[np.ndarray, int, bool]:
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        return _read_tiff(path)
    if suffix == ".png":
        with open(path, "rb") as fh:
            head = fh.read(33)
        if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 25 and head[24] == 16:
            return _read_png16(path)
    return _read_pillow(path)


# --------------------------------------------------------------------------------------------
# 16-bit PNG (Pillow reduces 16-bit colour PNGs to 8 bits)
# --------------------------------------------------------------------------------------------
# Adam7 passes as (first column, first row, column step, row step), PNG spec §8.2.
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))


def _read_png16(path: Path) -> tuple[np.ndarray, int, bool]:
    """Decode a 16-bit PNG (PNG spec, ISO/IEC 15948): chunks, zlib, per-row filters, Adam7."""
    try:
        ihdr, idat, sbit = _png_chunks(path.read_bytes(), strict=True)
        if ihdr is None or not idat:
            raise ValueError("missing IHDR or IDAT chunk")
        if len(ihdr) != 13:
            raise ValueError(f"the IHDR chunk is {len(ihdr)} bytes, not 13")
        width, height = int.from_bytes(ihdr[0:4], "big"), int.from_bytes(ihdr[4:8], "big")
        depth, colour_type, interlace = ihdr[8], ihdr[9], ihdr[12]
        if depth != 16:
            raise ValueError(f"bit depth {depth} where the signature said 16")
        if width == 0 or height == 0:
            raise ValueError(f"the image is {width} x {height} pixels")
        if colour_type not in _PNG_SAMPLES or colour_type == 3:
            raise ValueError(f"colour type {colour_type} is not valid for 16-bit samples")
        if interlace not in (0, 1):
            raise ValueError(f"unknown interlace method {interlace}")
        _limits.check_pixels(path, width, height)
        channels = _PNG_SAMPLES[colour_type]
        bpp = 2 * channels  # bytes per pixel
        passes = _ADAM7 if interlace else ((0, 0, 1, 1),)
        expected = _png_rows_bytes(width, height, 8 * bpp, interlace)
        stream = b"".join(idat)
        # inflate no more than the declared image needs: a decompression bomb stops here
        inflater = zlib.decompressobj()
        raw = inflater.decompress(stream, _limits.inflate_bound(path, len(stream), expected))
    except (ValueError, zlib.error) as exc:
        raise _cannot_read(path, exc) from None

    image = np.zeros((height, width, channels), dtype=np.uint16)
    offset = 0
    for x0, y0, dx, dy in passes:
        pw, ph = (width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy
        if pw <= 0 or ph <= 0:
            continue
        size = ph * (1 + pw * bpp)
        if offset + size > len(raw):
            raise _cannot_read(path, "image data are truncated")
        rows = np.frombuffer(raw, np.uint8, size, offset).reshape(ph, 1 + pw * bpp)
        offset += size
        if rows[:, 0].max() > 4:
            raise _cannot_read(path, f"unknown PNG filter type {int(rows[:, 0].max())}")
        pixels = _png_unfilter(rows[:, 0], rows[:, 1:].reshape(ph, pw, bpp))
        image[y0::dy, x0::dx] = pixels.view(">u2").reshape(ph, pw, channels)
    default_bits = 16
    if sbit is not None and len(sbit) >= 1:
        significant = max(sbit[: min(len(sbit), 3 if channels >= 3 else 1)])
        if 8 < significant < 16 and image.max(initial=0) < (1 << significant):
            default_bits = int(significant)  # only trust sBIT when the data are right-aligned
    return image, default_bits, channels in (2, 4)


def _png_unfilter(filters: np.ndarray, scan: np.ndarray) -> np.ndarray:
    """Undo PNG row filters (0 None, 1 Sub, 2 Up, 3 Average, 4 Paeth) on (H, W, bpp) bytes.

    Each reconstructed byte depends on its left (a), upper (b) and upper-left (c)
    neighbours, so pixels on one anti-diagonal r + c = k are independent: the
    loop runs over H + W − 1 diagonals, vectorised along each.
    """
    h, w, bpp = scan.shape
    if np.all(filters <= 2):  # the common fast case: no sequential dependence along the row
        out = np.empty((h, w, bpp), np.uint8)
        prev = np.zeros((w, bpp), np.uint8)
        for r in range(h):
            row = scan[r]
            f = filters[r]
            if f == 0:
                out[r] = row
            elif f == 1:
                out[r] = np.cumsum(row, axis=0, dtype=np.uint8)
            else:
                out[r] = row + prev
            prev = out[r]
        return out
    padded = np.zeros((h + 1, w + 1, bpp), np.int16)  # a zero row above and a zero column left
    filt = filters.astype(np.int16)
    scan16 = scan.astype(np.int16)
    for k in range(h + w - 1):
        r = np.arange(max(0, k - w + 1), min(h - 1, k) + 1)
        c = k - r
        a = padded[r + 1, c]
        b = padded[r, c + 1]
        ul = padded[r, c]
        f = filt[r][:, None]
        p = a + b - ul
        pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - ul)
        paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, ul))
        pred = np.select([f == 1, f == 2, f == 3, f == 4], [a, b, (a + b) >> 1, paeth], 0)
        padded[r + 1, c + 1] = (scan16[r, c] + pred) & 0xFF
    return padded[1:, 1:].astype(np.uint8)


# --------------------------------------------------------------------------------------------
# RAW
# --------------------------------------------------------------------------------------------
def _read_raw(path: Path, demosaic: bool) -> tuple[np.ndarray, int, bool]:
    """Linear float32 in [0, 1] from a RAW file: (counts − black) / (white − black) per CFA colour."""
    import rawpy

    ready = None  # the demosaiced or already three-plane image, returned once LibRaw's output is checked
    try:
        with library_output() as said, rawpy.imread(str(path)) as raw:
            white_levels = np.asarray(raw.camera_white_level_per_channel or [raw.white_level] * 4,
                                      np.float64)
            if np.any(white_levels <= 0):
                white_levels = np.full(4, float(raw.white_level))
            black_levels = np.asarray(raw.black_level_per_channel, np.float64)
            bit_depth = max(1, min(16, int(white_levels.max()).bit_length()))
            if demosaic:
                rgb = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=True,
                                      user_flip=0, output_color=rawpy.ColorSpace.sRGB)
                ready = (rgb.astype(np.float32) / np.float32(65535.0)), bit_depth, False
            else:
                counts = raw.raw_image_visible.astype(np.float32)  # a copy: raw's buffers die with it
                if counts.ndim == 3:  # already three planes (linear DNG)
                    lo = np.float32(black_levels[:counts.shape[-1]])
                    hi = np.float32(white_levels[:counts.shape[-1]])
                    ready = np.clip((counts - lo) / (hi - lo), 0, 1).astype(np.float32), bit_depth, False
                else:
                    colours = raw.raw_colors_visible.copy()
                    desc = raw.color_desc.decode("ascii", "replace")
                    pattern = raw.raw_pattern
    except InputError:
        raise
    except Exception as exc:  # rawpy.LibRawFileUnsupportedError, LibRawIOError (truncated data), ...
        raise InputError(
            f"rawpy cannot read RAW file {path} ({type(exc).__name__}: {library_says(exc, said)}); check that "
            "the file is complete and from a camera LibRaw supports, or convert it to DNG or 16-bit TIFF"
        ) from None
    if said.text:  # LibRaw's data-error callback ("Unexpected end of file", "data corrupted"): a partial mosaic
        raise InputError(f"{path}: LibRaw could not decode all of it ({library_says(None, said)}); the RAW file "
                         "is truncated or corrupt: copy it from the card again")
    if ready is not None:
        return ready
    if pattern is None or np.asarray(pattern).shape != (2, 2):
        raise InputError(f"{path}: CFA pattern is not 2 × 2 Bayer (e.g. X-Trans); load it with "
                         "raw_demosaic=True")
    h, w = (counts.shape[0] // 2) * 2, (counts.shape[1] // 2) * 2
    lo = black_levels[colours[:h, :w]].astype(np.float32)
    span = (white_levels - black_levels)[colours[:h, :w]].astype(np.float32)
    linear = np.clip((counts[:h, :w] - lo) / span, 0.0, 1.0)
    block_colours = [desc[int(colours[i, j])] for i in (0, 1) for j in (0, 1)]
    planes = {i * 2 + j: linear[i::2, j::2] for i in (0, 1) for j in (0, 1)}
    out = np.zeros((h // 2, w // 2, 3), np.float32)
    for ci, name in enumerate("RGB"):
        members = [planes[k] for k, col in enumerate(block_colours) if col == name]
        if not members:
            raise InputError(f"{path}: CFA colours {desc!r} lack {name}; load it with raw_demosaic=True")
        out[..., ci] = sum(members) / np.float32(len(members))
    return out, bit_depth, False


# --------------------------------------------------------------------------------------------
# load_stack
# --------------------------------------------------------------------------------------------
def _list_images(source) -> tuple[list[Path], Path | None]:
    """The image files of a bracket and the folder to search for a times file (None for a list)."""
    if isinstance(source, (str, os.PathLike)):
        folder = Path(source)
        if not folder.exists():
            raise InputError(f"source {folder} does not exist; give a folder of exposures or a list "
                             "of image files")
        if folder.is_file():
            raise InputError(f"source {folder} is one file; give the folder of the bracket or a list "
                             "of its image files")
        files = sorted((p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")
                        and p.suffix.lower() in LDR_EXTENSIONS + RAW_EXTENSIONS), key=lambda p: p.name)
        if not files:
            raise InputError(
                f"folder {folder} holds no image files; a bracket folder holds the exposures as "
                f"{', '.join(LDR_EXTENSIONS)} or RAW ({', '.join(RAW_EXTENSIONS[:6])}, ...) files"
            )
        return files, folder
    try:
        files = [Path(p) for p in source]
    except TypeError:
        raise InputError(f"source must be a folder or a list of image files; got {type(source).__name__}") from None
    if not files:
        raise InputError("source is an empty list; give the image files of the bracket")
    for p in files:
        if not p.is_file():
            raise InputError(f"image file {p} does not exist; check the path")
        if p.suffix.lower() not in LDR_EXTENSIONS + RAW_EXTENSIONS:
            raise InputError(f"{p}: unknown image extension {p.suffix!r}; use "
                             f"{', '.join(LDR_EXTENSIONS)} or a RAW extension")
    return files, None


def _resolve_times(times, files: list[Path], folder: Path | None,
                   metadata: list[ShotMetadata]) -> tuple[list[float], str]:
    n = len(files)
    names = [p.name for p in files]
    if times is not None:
        if isinstance(times, (str, os.PathLike)):
            path = Path(times)
            if not path.is_file():
                raise InputError(f"times={times!r} is not a file; give a list of exposure times or "
                                 "the path of a times file")
            values = read_times_file(path, names)
            where = f"times file {path}"
        else:
            try:
                values = [parse_exposure_time(v, name=f"times[{i}]") for i, v in enumerate(times)]
            except TypeError:
                raise InputError("times must be a sequence of exposure times in seconds") from None
            where = "times"
    elif folder is not None and (path := _find_times_file(folder)) is not None:
        values = read_times_file(path, names)
        where = f"times file {path}"
    else:
        missing = [p.name for p, m in zip(files, metadata) if m.exposure_time is None]
        if missing:
            shown = ", ".join(missing[:3]) + (", ..." if len(missing) > 3 else "")
            place = f"folder {folder}" if folder is not None else "the given files"
            raise InputError(f"no exposure times for {place}: no times argument, no times file, and "
                             f"no EXIF ExposureTime in {shown}; {_HOW_TO_GIVE_TIMES}")
        return [m.exposure_time for m in metadata], "EXIF ExposureTime"
    if len(values) != n:
        raise InputError(f"{where} gives {len(values)} exposure times for {n} images; give exactly one "
                         "time per image, in the order of the file names")
    return values, where


def _check_times(values: list[float], files: list[Path], where: str) -> None:
    seen: dict[float, Path] = {}
    for v, p in zip(values, files):
        if v in seen:
            raise InputError(f"{where}: {seen[v].name} and {p.name} have the same exposure time {v:g} s; "
                             "each exposure of a bracket needs a distinct time (remove the duplicate "
                             "shot or correct its time)")
        seen[v] = p


def load_stack(source, times=None, *, bit_depth: int | None = None, min_exposures: int = 1,
               raw_demosaic: bool = False, workers: int | None = None) -> Stack:
    """Load an exposure bracket from a folder or a list of image files.

    Args:
        source: a folder (every PNG/JPEG/TIFF/RAW file in it, sorted by file
            name; other files such as ``.txt``/``.csv`` are ignored) or a list of
            image files (in the order of ``times``).
        times: exposure times Δt in seconds, one per file in the order above:
            numbers or strings such as ``"1/1024"``; or the path of a times file.
            If None: a times file in the folder (:data:`TIMES_FILE_NAMES`), then
            the files' EXIF ExposureTime. See the module docstring.
        bit_depth: significant bits of 16-bit images (e.g. 12 for 12-bit data in
            a 16-bit TIFF). Default: 8 for 8-bit files, the PNG ``sBIT`` chunk or
            the TIFF ``BitsPerSample`` where they say so, else 16; for RAW, the
            bit length of the sensor's white level.
        min_exposures: refuse brackets with fewer images (calibration passes 2).
        raw_demosaic: RAW only; False (default) bins each 2 × 2 Bayer block into
            one camera-RGB pixel (half resolution, exactly linear); True uses
            LibRaw's linear demosaicing (full resolution, camera white balance,
            sRGB primaries).
        workers: threads that decode files in parallel (default: the CPU count, at most 4).

    Returns:
        A :class:`~irradiance.Stack` sorted by exposure time, shortest first:
        ``uint8``/``uint16`` code values, or for RAW ``float32`` in [0, 1] with
        ``linear=True``. Each image's :class:`~irradiance.ShotMetadata` holds
        the EXIF camera, ISO, f-number and exposure time (None where absent).

    Raises:
        InputError: for unreadable, truncated or mislabelled files, images of
            different sizes, channel counts or bit depths, a mix of RAW and
            non-RAW files, missing/duplicate/non-positive times, a times file
            with the wrong number of values or an unparsable line, or fewer than
            ``min_exposures`` images. The message names the file or parameter.
    """
    files, folder = _list_images(source)
    n = len(files)
    if n < min_exposures:
        raise InputError(
            f"{'folder ' + str(folder) if folder else 'source'} gives {n} exposure(s) "
            f"({', '.join(p.name for p in files)}); this needs at least {min_exposures} differently "
            "exposed images of the same scene: add more exposures to the bracket"
        )
    is_raw = [p.suffix.lower() in RAW_EXTENSIONS for p in files]
    if any(is_raw) and not all(is_raw):
        raw_one = files[is_raw.index(True)].name
        ldr_one = files[is_raw.index(False)].name
        raise InputError(f"bracket mixes RAW ({raw_one}) and non-RAW ({ldr_one}) files; load one kind: "
                         "give a list of files or separate folders")
    linear = all(is_raw)

    def read(path: Path):
        array, bits, alpha = _read_raw(path, raw_demosaic) if linear else _read_ldr(path)
        return array, bits, alpha, read_exif_metadata(path)

    # the first image alone, then the bound on the whole bracket before decoding the rest
    decoded = [read(files[0])]
    shape, itemsize = decoded[0][0].shape, decoded[0][0].dtype.itemsize
    _limits.check_stack_bytes(f"bracket {files[0].parent}", n, shape[1], shape[0], shape[2], itemsize)
    workers = workers if workers is not None else min(4, os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=max(1, min(int(workers), n - 1))) as pool:
        decoded += list(pool.map(read, files[1:]))
    with_alpha = [p.name for p, (_, _, alpha, _) in zip(files, decoded) if alpha]
    if with_alpha:
        warnings.warn(f"dropping the alpha channel of {', '.join(with_alpha)} (brackets use colour only)",
                      UserWarning, stacklevel=2)
    results = [(array[..., :-1] if alpha else array, bits, meta) for array, bits, alpha, meta in decoded]
    first_path, (first, _, _) = files[0], results[0]
    for path, (array, bits, _) in zip(files[1:], results[1:]):
        if array.dtype != first.dtype:
            raise InputError(
                f"mixed bit depths: {first_path.name} is {first.dtype.itemsize * 8}-bit but {path.name} is "
                f"{array.dtype.itemsize * 8}-bit; save every exposure at the same bit depth"
            )
        if array.shape[2] != first.shape[2]:
            raise InputError(
                f"{path.name} has {array.shape[2]} channel(s) but {first_path.name} has {first.shape[2]}; "
                "save every exposure with the same channels (all RGB or all grayscale)"
            )
        if array.shape != first.shape:
            raise InputError(
                f"{path.name} is {array.shape[1]}×{array.shape[0]} pixels but {first_path.name} is "
                f"{first.shape[1]}×{first.shape[0]}; every exposure must have the same size (crop or "
                "resize them identically, or remove the odd one)"
            )
    metadata = [m for _, _, m in results]
    values, where = _resolve_times(times, files, folder, metadata)
    _check_times(values, files, where)

    images = np.empty((n,) + first.shape, first.dtype)
    for i, (array, _, _) in enumerate(results):
        images[i] = array
    if bit_depth is None:
        bit_depth = max(bits for _, bits, _ in results) if first.dtype != np.uint8 else 8
    elif not isinstance(bit_depth, (int, np.integer)) or isinstance(bit_depth, bool):
        raise InputError(f"bit_depth must be an integer number of bits; got {bit_depth!r}")
    elif first.dtype == np.uint16 and images.max(initial=0) >= (1 << int(bit_depth)):
        worst = int(np.argmax(images.reshape(n, -1).max(axis=1)))
        raise InputError(
            f"bit_depth={bit_depth} but {files[worst].name} holds code {int(images[worst].max())}; give "
            f"bit_depth={int(images.max()).bit_length()} or more (or leave it None for 16)"
        )
    return Stack(images, np.asarray(values, np.float64), int(bit_depth), tuple(str(p) for p in files),
                 tuple(metadata), linear=linear, channels=None)
