"""HDR image files: Radiance RGBE, OpenEXR, PFM and 32-bit float TIFF.

Public functions
----------------
* :func:`read_hdr` — any supported file → ``(H, W, C)`` float32 linear radiance.
* :func:`write_hdr` — ``(H, W, C)`` float radiance → file, format by extension,
  written to a temporary file and renamed into place.
* :func:`read_exr_channels` — every channel of an OpenEXR part, by name.

=================  ==============================  ===============================
extension          read                            write
=================  ==============================  ===============================
``.hdr`` ``.pic``  RGBE: new-style RLE, flat,      RGBE, new-style RLE (Ward 1991)
                   old-style RLE; ``FORMAT``,
                   ``EXPOSURE``, ``COLORCORR``,
                   all 8 orientations
``.exr``           any channel set, half/float     half or float; RGB, RGBA, Y;
                   (OpenEXR 3 bindings)            any OpenEXR compression
``.pfm``           ``PF``/``Pf``, either byte      ``PF``/``Pf``, either byte
                   order (sign of the scale)       order
``.tif`` ``.tiff`` float32/float16 RGB(A) or grey  float32 (the dissertation's
                   (tifffile)                      96-bit RGB TIFF) or float16
=================  ==============================  ===============================

References: G. Ward, "Real Pixels", Graphics Gems II (1991) and the Radiance
file-format notes (RGBE, header, resolution string); ILM/ASWF OpenEXR 3 Python
bindings; P. Debevec's PFM notes (HDRShop).
"""

from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path

import numpy as np

from . import _limits, _rgbe
from ._atomic import atomic_output, check_destination
from ._capture import library_output, library_says
from ._errors import InputError

__all__ = ["read_hdr", "write_hdr", "read_exr_channels", "EXR_COMPRESSIONS"]

_FORMATS = {".hdr": "rgbe", ".pic": "rgbe", ".exr": "exr", ".pfm": "pfm", ".tif": "tiff", ".tiff": "tiff"}
_EXTENSIONS = " ".join(_FORMATS)

#: Largest finite IEEE binary16 value; larger values would be written as Inf.
HALF_MAX = 65504.0


# ----------------------------------------------------------------- helpers
def _sniff(head: bytes) -> str:
    """Name the format a file's first bytes look like (for error messages)."""
    signatures = [
        (b"#?", "Radiance RGBE"),
        (b"\x76\x2f\x31\x01", "OpenEXR"),
        (b"PF", "PFM"),
        (b"Pf", "PFM"),
        (b"II*\x00", "TIFF"),
        (b"MM\x00*", "TIFF"),
        (b"II+\x00", "BigTIFF"),
        (b"MM\x00+", "BigTIFF"),
        (b"\x89PNG\r\n\x1a\n", "PNG"),
        (b"\xff\xd8\xff", "JPEG"),
        (b"GIF8", "GIF"),
        (b"BM", "BMP"),
    ]
    for magic, name in signatures:
        if head.startswith(magic):
            return name
    return "unknown"


def _format_of(path: Path, verb: str) -> str:
    fmt = _FORMATS.get(path.suffix.lower())
    if fmt is None:
        extra = " (for PNG/JPEG exposure brackets use irradiance.load_stack)" if verb == "read" else ""
        raise InputError(
            f"{path}: unknown HDR file extension {path.suffix or '(none)'!r}; "
            f"{verb}_hdr handles {_EXTENSIONS}{extra}"
        )
    return fmt


def _check_readable(path: Path) -> bytes:
    """Return the first bytes of ``path`` after checking it is a non-empty file."""
    if not path.exists():
        raise InputError(f"{path} does not exist; check the path")
    if path.is_dir():
        raise InputError(f"{path} is a folder; give an HDR file")
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError as err:
        raise InputError(f"cannot read {path}: {err.strerror}; check its permissions") from None
    if not head:
        raise InputError(f"{path} is empty (0 bytes); re-export or re-download it")
    return head


def _wrong_magic(path: Path, head: bytes, expected: str) -> InputError:
    seen = _sniff(head)
    looks = f"it looks like a {seen} file" if seen != "unknown" else "its first bytes match no HDR format"
    return InputError(
        f"{path} is not a valid {expected} file ({looks}); "
        "check the file, or give it the extension of its real format"
    )


def _finite_or_raise(path: Path, image: np.ndarray) -> np.ndarray:
    finite = np.isfinite(image)
    if not finite.all():
        bad = int(image.size - np.count_nonzero(finite))
        raw = " (or read its raw channels with read_exr_channels)" if path.suffix.lower() == ".exr" else ""
        raise InputError(
            f"{path}: {bad} value(s) are NaN or Inf; sonda refuses non-finite radiance — "
            f"repair or re-export the file{raw}"
        )
    return image


# ----------------------------------------------------------------- reading
def read_hdr(path: str | os.PathLike, *, channels: tuple[str, ...] | list[str] | None = None) -> np.ndarray:
    """Read an HDR image as linear float32 radiance, ``(H, W, C)``, row 0 at the top.

    Parameters
    ----------
    path:
        ``.hdr``/``.pic`` (Radiance RGBE), ``.exr``, ``.pfm``, ``.tif``/``.tiff``.
    channels:
        OpenEXR only: the channel names to stack, in order (e.g.
        ``("R", "G", "B", "A")`` to keep alpha, or ``("diffuse.R", "diffuse.G",
        "diffuse.B")`` for a layer). Default: ``R, G, B``.

    Returns
    -------
    ``(H, W, 3)`` for colour files. ``(H, W, 1)`` for single-channel files
    (a PFM ``Pf``, a grey TIFF, an EXR holding only ``Y`` or one channel).
    Alpha is dropped (RGBA EXR or TIFF) unless asked for with ``channels``.

    Notes
    -----
    * RGBE decodes ``m · 2^(E-136)`` exactly as OpenCV's reader does (bit-exact;
      see :mod:`irradiance._rgbe`), then divides by the product of the
      header's ``EXPOSURE`` values and per channel by ``COLORCORR`` (Radiance's
      meaning: the pixels were multiplied by them). OpenCV ignores
      ``EXPOSURE``; the files differ only when it is not 1. ``FORMAT`` must be
      ``32-bit_rle_rgbe`` (an XYZE file is refused with how to convert it). Any
      of the 8 resolution-line orientations is turned into top-to-bottom,
      left-to-right rows.
    * PFM divides by ``|scale|`` like OpenCV's reader (1 for files we write).
    * Non-finite pixels raise :class:`InputError`.
    """
    path = Path(path)
    fmt = _format_of(path, "read")
    head = _check_readable(path)
    if channels is not None and fmt != "exr":
        raise InputError(f"read_hdr({path}): channels= applies to OpenEXR files only; omit it")
    if fmt == "rgbe":
        image = _read_rgbe(path, head)
    elif fmt == "exr":
        image = _read_exr_image(path, head, channels)
    elif fmt == "pfm":
        image = _read_pfm(path, head)
    else:
        image = _read_tiff(path, head)
    return _finite_or_raise(path, image)


def write_hdr(path: str | os.PathLike, image, *, overwrite: bool = False, **options) -> Path:
    """Write float radiance ``(H, W, C)`` to ``path``, format chosen by extension.

    The file is written to a temporary name beside ``path`` and renamed into
    place, so a failure leaves nothing behind; an existing ``path`` is kept
    unless ``overwrite=True``. NaN/Inf are refused, as are non-float arrays and
    shapes the format cannot hold.

    Options by format:

    * ``.hdr``/``.pic``: none. RGB only (C = 3), values ≥ 0 and < 2^127
      (≈ 1.7e38); negative values are refused (RGBE has no sign). The largest
      channel of each pixel is kept to < 1/129 relative, the others to
      < 2^-7 of it (truncating encoder, byte-identical to Ward's ``float2rgbe``
      and OpenCV's writer); pixels whose maximum is below 1e-32 are stored as 0.
    * ``.exr``: ``pixel_type="half"`` (default) or ``"float"``;
      ``compression="zip"`` (default) or any name in :data:`EXR_COMPRESSIONS`;
      ``channel_names`` (default ``Y``, ``R G B`` or ``R G B A`` for C = 1, 3, 4).
      Half refuses ``|value| > 65504`` instead of writing Inf. Negative values allowed.
    * ``.pfm``: ``byteorder="little"`` (default, scale ``-1``) or ``"big"`` (``+1``).
      C = 1 (``Pf``) or 3 (``PF``); negative values allowed.
    * ``.tif``/``.tiff``: ``pixel_type="float"`` (default, 32-bit) or ``"half"``;
      ``compression="none"`` (default) or ``"zlib"``. C = 1, 3 or 4 (alpha).

    Returns the destination path.
    """
    path = Path(path)
    fmt = _format_of(path, "write")
    allowed = _WRITE_OPTIONS[fmt]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise InputError(
            f"write_hdr({path}): unknown option(s) {', '.join(unknown)} for {path.suffix} files; "
            f"valid options: {', '.join(allowed) if allowed else 'none'}"
        )
    image = _validate_image(path, image, _WRITE_CHANNELS[fmt])
    check_destination(path, overwrite=overwrite)  # before encoding; atomic_output checks again
    if fmt == "rgbe":
        payload = _encode_rgbe(path, image)
        writer = lambda tmp: tmp.write_bytes(payload)  # noqa: E731
    elif fmt == "exr":
        exr_file = _build_exr(path, image, **options)
        writer = lambda tmp: _write_exr(exr_file, tmp)  # noqa: E731
    elif fmt == "pfm":
        payload = _encode_pfm(path, image, **options)
        writer = lambda tmp: tmp.write_bytes(payload)  # noqa: E731
    else:
        writer = _tiff_writer(path, image, **options)
    with atomic_output(path, overwrite=overwrite) as tmp:
        writer(tmp)
    return path


_WRITE_OPTIONS = {
    "rgbe": (),
    "exr": ("pixel_type", "compression", "channel_names"),
    "pfm": ("byteorder",),
    "tiff": ("pixel_type", "compression"),
}
_WRITE_CHANNELS = {"rgbe": (3,), "exr": None, "pfm": (1, 3), "tiff": (1, 3, 4)}


def _validate_image(path: Path, image, channel_counts) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype.kind != "f":
        raise InputError(
            f"write_hdr({path}): image has dtype {a.dtype}; write linear float radiance "
            "(convert with image.astype(np.float32), after linearising LDR codes)"
        )
    if a.ndim != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise InputError(
            f"write_hdr({path}): image has shape {a.shape}; give (H, W, C) "
            "(add a channel axis to a grey image with image[..., None])"
        )
    if channel_counts is not None and a.shape[2] not in channel_counts:
        raise InputError(
            f"write_hdr({path}): {path.suffix} holds {' or '.join(map(str, channel_counts))} "
            f"channel(s), the image has {a.shape[2]}; choose channels (e.g. image[..., :3]) "
            "or write .exr, which holds any number"
        )
    if not np.all(np.isfinite(a)):
        bad = int(a.size - np.count_nonzero(np.isfinite(a)))
        raise InputError(
            f"write_hdr({path}): image holds {bad} NaN/Inf value(s); replace or mask them first"
        )
    if a.dtype.itemsize > 4 and a.size and np.abs(a).max() > np.finfo(np.float32).max:
        raise InputError(
            f"write_hdr({path}): values exceed the float32 range (max {np.abs(a).max():.3g}); "
            "rescale the image"
        )
    return np.ascontiguousarray(a, dtype=np.float32)


# --------------------------------------------------------------------- RGBE
_RESOLUTION = re.compile(rb"^([-+])([XY]) +(\d+) +([-+])([XY]) +(\d+)$")


def _read_rgbe(path: Path, head: bytes) -> np.ndarray:
    if not head.startswith(b"#?"):
        raise _wrong_magic(path, head, "Radiance RGBE (.hdr)")
    buf = np.fromfile(path, np.uint8)
    head_bytes = buf[: min(buf.size, 1 << 16)].tobytes()
    end = head_bytes.find(b"\n\n")
    if end < 0:
        raise InputError(
            f"{path}: the Radiance header never ends (no blank line in its first "
            f"{len(head_bytes)} bytes); the file is truncated or not RGBE"
        )
    lines = head_bytes[:end].split(b"\n")[1:]
    exposure = 1.0
    colorcorr = np.ones(3)
    for line in lines:
        line = line.strip()
        key, sep, value = line.partition(b"=")
        if line.startswith(b"#") or not sep:
            continue
        key = key.strip().upper()
        if key == b"FORMAT":
            fmt = value.strip().decode("ascii", "replace")
            if fmt == "32-bit_rle_xyze":
                raise InputError(
                    f"{path} stores CIE XYZ (FORMAT=32-bit_rle_xyze) and read_hdr returns RGB; "
                    f"convert it first, e.g. with Radiance's `ra_xyze -r {path} out.hdr`"
                )
            if fmt != "32-bit_rle_rgbe":
                raise InputError(
                    f"{path}: unsupported FORMAT={fmt!r}; only 32-bit_rle_rgbe is read"
                )
        elif key == b"EXPOSURE":
            exposure *= _header_numbers(path, line, value, 1)[0]
        elif key == b"COLORCORR":
            colorcorr *= _header_numbers(path, line, value, 3)
    res_end = head_bytes.find(b"\n", end + 2)
    if res_end < 0:
        raise InputError(f"{path}: no resolution line after the header; the file is truncated")
    match = _RESOLUTION.match(head_bytes[end + 2 : res_end].strip())
    if match is None or match.group(2) == match.group(5):
        text = head_bytes[end + 2 : res_end][:40].decode("ascii", "replace")
        raise InputError(
            f"{path}: bad resolution line {text!r}; expected e.g. '-Y 512 +X 1024'"
        )
    sign1, axis1, n1, sign2, axis2, n2 = match.groups()
    n_scanlines, length = int(n1), int(n2)
    if n_scanlines == 0 or length == 0:
        raise InputError(f"{path}: image size is {n_scanlines} x {length}; the file is empty")
    _limits.check_pixels(path, length, n_scanlines)
    start = res_end + 1
    if 8 <= length <= 0x7FFF and _rgbe.is_new_rle(buf, start):
        # a new-style RLE scanline takes at least its 4-byte header and 2 bytes per run of ≤ 127
        # bytes in each of its 4 planes: a file shorter than that is truncated (checked before decoding)
        least = n_scanlines * (4 + 8 * -(-length // 127))
        if buf.size - start < least:
            raise InputError(
                f"{path}: {buf.size - start} bytes of pixel data cannot hold {n_scanlines} RLE scanlines of "
                f"{length} pixels (at least {least} bytes); the file is truncated")
    try:
        image = _rgbe.decode_image(buf, start, n_scanlines, length)
    except _rgbe.ScanlineError as err:
        raise InputError(
            f"{path}: corrupt or truncated RGBE pixel data ({err}); re-export or re-download the file"
        ) from None
    image = _orient(image, sign1, axis1, sign2)
    if exposure != 1.0:
        image /= np.float32(exposure)
    if np.any(colorcorr != 1.0):
        image /= colorcorr.astype(np.float32)
    return np.ascontiguousarray(image)


def _header_numbers(path: Path, line: bytes, value: bytes, count: int) -> np.ndarray:
    try:
        numbers = np.array([float(v) for v in value.split()], dtype=np.float64)
    except ValueError:
        numbers = np.array([])
    if numbers.size != count or not np.all(np.isfinite(numbers)) or np.any(numbers <= 0):
        raise InputError(
            f"{path}: bad header line {line.decode('ascii', 'replace')!r}; "
            f"expected {count} positive number(s)"
        )
    return numbers


def _orient(image: np.ndarray, sign1: bytes, axis1: bytes, sign2: bytes) -> np.ndarray:
    """Scanline-major pixels → rows top to bottom, columns left to right.

    The resolution string names the major axis first; in Radiance +Y is up and
    +X is right, so ``-Y`` means the first scanline is the top row, ``+X`` that
    pixels run left to right. Each number is the extent of the axis it follows.
    """
    if axis1 == b"Y":
        y_sign, x_sign = sign1, sign2
    else:  # X major: each scanline is a column
        image = image.transpose(1, 0, 2)
        x_sign, y_sign = sign1, sign2
    if y_sign == b"+":
        image = image[::-1]
    if x_sign == b"-":
        image = image[:, ::-1]
    return image


def _encode_rgbe(path: Path, image: np.ndarray) -> bytes:
    if image.size and image.min() < 0:
        n_neg = int(np.count_nonzero(image < 0))
        raise InputError(
            f"write_hdr({path}): {n_neg} negative value(s) (min {image.min():.3g}); RGBE has no "
            "sign — clip with np.maximum(image, 0) or write .exr/.pfm/.tif, which keep it"
        )
    if image.size and image.max() >= _rgbe.RGBE_MAX_EXCLUSIVE:
        raise InputError(
            f"write_hdr({path}): max value {image.max():.3g} is beyond RGBE's range (< 2^127); "
            "rescale the image or write .exr with pixel_type='float'"
        )
    height, width, _ = image.shape
    header = (
        b"#?RADIANCE\n# Written by sonda (irradiance.write_hdr)\n"
        b"FORMAT=32-bit_rle_rgbe\n\n" + f"-Y {height} +X {width}\n".encode("ascii")
    )
    return header + _rgbe.encode_pixels(_rgbe.float_to_rgbe(image))


# ------------------------------------------------------------------ OpenEXR
def _exr_compressions() -> dict:
    import OpenEXR

    out = {}
    for name, value in OpenEXR.Compression.__members__.items():
        if name.endswith("_COMPRESSION"):
            key = name[: -len("_COMPRESSION")].lower()
            out["none" if key == "no" else key] = value
    return out


#: Compression names accepted by ``write_hdr(..., compression=)`` for ``.exr``.
EXR_COMPRESSIONS = tuple(sorted(_exr_compressions()))


def read_exr_channels(path: str | os.PathLike, *, part: int | str = 0) -> dict[str, np.ndarray]:
    """Every channel of one part of an OpenEXR file: ``{name: (h, w) array}``.

    Arrays keep their stored type (float16, float32 or uint32) and cover the
    data window; subsampled channels are smaller by their sampling factors.
    ``part`` is an index or a part name. Values are returned as stored (NaN/Inf
    included); :func:`read_hdr` is the checked path to radiance.
    """
    path = Path(path)
    if path.suffix.lower() != ".exr":
        raise InputError(f"read_exr_channels({path}): give an .exr file")
    head = _check_readable(path)
    part_obj = _open_exr_part(path, head, part)
    return {name: np.array(ch.pixels) for name, ch in part_obj.channels.items()}


def _open_exr_part(path: Path, head: bytes, part):
    import OpenEXR

    if not head.startswith(b"\x76\x2f\x31\x01"):
        raise _wrong_magic(path, head, "OpenEXR")
    try:
        with library_output() as said:
            header_file = OpenEXR.File(str(path), header_only=True)
        expected = [p.header.get("channels") for p in header_file.parts]
        for p in header_file.parts:
            (x0, y0), (x1, y1) = (np.asarray(v).reshape(-1)[:2] for v in p.header["dataWindow"])
            _limits.check_pixels(path, int(x1) - int(x0) + 1, int(y1) - int(y0) + 1)
        with library_output() as said:
            exr = OpenEXR.File(str(path), separate_channels=True)
    except InputError:
        raise
    except Exception as err:  # the bindings raise RuntimeError/IndexError on damaged files
        raise InputError(f"{path}: OpenEXR cannot read it ({library_says(err, said)}); the file is damaged "
                         "or truncated") from None
    parts = exr.parts
    if len(parts) != len(expected) or not parts:
        told = f" (OpenEXR: {library_says(None, said)})" if said.text else ""
        raise InputError(
            f"{path}: the header lists {len(expected)} part(s) but only {len(parts)} could be read{told}; "
            "the file is truncated or corrupt — re-export or re-download it"
        )
    names = [p.name() for p in parts]
    if isinstance(part, str):
        if part not in names:
            raise InputError(f"{path}: no part named {part!r}; its parts are {names}")
        index = names.index(part)
    else:
        if not 0 <= part < len(parts):
            raise InputError(f"{path}: part {part} out of range; the file has {len(parts)} part(s)")
        index = part
    chosen = parts[index]
    if "deep" in str(chosen.type()):
        raise InputError(f"{path}: part {index} is a deep image; read_hdr reads flat images only")
    try:
        channels = chosen.channels
        got = set(channels)
    except Exception:
        got = set()
    want = expected[index]
    want_names = {c.name for c in want} if want is not None else set()
    if not got or (want_names and got != want_names):
        told = f" (OpenEXR: {library_says(None, said)})" if said.text else ""
        raise InputError(
            f"{path}: pixel data of part {index} could not be read{told}; the file is truncated or corrupt: "
            "re-export or re-download it"
        )
    return chosen


def _read_exr_image(path: Path, head: bytes, channels) -> np.ndarray:
    part = _open_exr_part(path, head, 0)
    names = list(part.channels)
    how = (
        f"read them with irradiance.read_exr_channels({str(path)!r}) or pick some with "
        "read_hdr(path, channels=(...))"
    )
    if channels is None:
        if {"R", "G", "B"} <= set(names):
            channels = ("R", "G", "B")
        elif {"RY", "BY"} & set(names):
            raise InputError(
                f"{path} is a luminance/chroma EXR (channels {names}); convert it to RGB first "
                "(e.g. with exrmaketiled/oiiotool)"
            )
        elif "Y" in names:
            channels = ("Y",)
        elif len(names) == 1:
            channels = (names[0],)
        else:
            raise InputError(f"{path} has no R, G, B or Y channel; its channels are {names}; {how}")
    missing = [c for c in channels if c not in part.channels]
    if missing:
        raise InputError(f"{path}: no channel(s) {missing}; its channels are {names}; {how}")
    arrays = [part.channels[c].pixels for c in channels]
    for c, a in zip(channels, arrays):
        if a.dtype.kind != "f":
            raise InputError(f"{path}: channel {c} holds {a.dtype} integers, not radiance; {how}")
        if a.shape != arrays[0].shape:
            raise InputError(
                f"{path}: channel {c} is subsampled ({a.shape} vs {arrays[0].shape}); {how}"
            )
    return np.stack([a.astype(np.float32) for a in arrays], axis=-1)


def _write_exr(exr_file, tmp: Path) -> None:
    """``exr_file.write``; OpenEXR reports a failed write as RuntimeError with the system's message:
    give it back its errno so a full disk reads as one (irradiance._atomic)."""
    import errno

    try:
        exr_file.write(str(tmp))
    except RuntimeError as err:
        for code in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS):
            if os.strerror(code) in str(err):
                raise OSError(code, os.strerror(code), str(tmp)) from None
        raise


def _build_exr(path: Path, image: np.ndarray, *, pixel_type: str = "half", compression: str = "zip",
               channel_names=None):
    import OpenEXR

    compressions = _exr_compressions()
    key = str(compression).lower().removesuffix("_compression")
    if key not in compressions:
        raise InputError(
            f"write_hdr({path}): unknown EXR compression {compression!r}; "
            f"choose one of {', '.join(EXR_COMPRESSIONS)}"
        )
    if pixel_type not in ("half", "float"):
        raise InputError(f"write_hdr({path}): pixel_type must be 'half' or 'float', not {pixel_type!r}")
    n_channels = image.shape[2]
    if channel_names is None:
        defaults = {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}
        if n_channels not in defaults:
            raise InputError(
                f"write_hdr({path}): {n_channels} channels have no default names; "
                "pass channel_names=(...) with one name each"
            )
        channel_names = defaults[n_channels]
    channel_names = tuple(channel_names)
    if len(channel_names) != n_channels or len(set(channel_names)) != n_channels:
        raise InputError(
            f"write_hdr({path}): channel_names {channel_names} must be {n_channels} distinct names"
        )
    if pixel_type == "half":
        peak = float(np.abs(image).max())
        if peak > HALF_MAX:
            n_big = int(np.count_nonzero(np.abs(image) > HALF_MAX))
            raise InputError(
                f"write_hdr({path}): {n_big} value(s) exceed the half-float maximum 65504 "
                f"(max {peak:.6g}) and would be written as Inf; pass pixel_type='float'"
            )
        dtype = np.float16
    else:
        dtype = np.float32
    channels = {
        name: np.ascontiguousarray(image[..., i].astype(dtype)) for i, name in enumerate(channel_names)
    }
    header = {"compression": compressions[key], "type": OpenEXR.scanlineimage}
    return OpenEXR.File(header, channels)


# ---------------------------------------------------------------------- PFM
_PFM_HEADER = re.compile(rb"\A(P[Ff])\s+(\d+)\s+(\d+)\s+([-+]?[0-9.]+(?:[eE][-+]?\d+)?)\s")


def _read_pfm(path: Path, head: bytes) -> np.ndarray:
    if not head.startswith((b"PF", b"Pf")):
        raise _wrong_magic(path, head, "PFM")
    data = path.read_bytes()
    match = _PFM_HEADER.match(data[:256])
    if match is None:
        raise InputError(
            f"{path}: bad PFM header {data[:40]!r}; expected 'PF' or 'Pf', width height, scale"
        )
    kind, width, height, scale = match.groups()
    width, height, scale = int(width), int(height), float(scale)
    if width == 0 or height == 0:
        raise InputError(f"{path}: PFM size is {width} x {height}; the image is empty")
    _limits.check_pixels(path, width, height)
    if scale == 0 or not np.isfinite(scale):
        raise InputError(f"{path}: PFM scale {scale} must be non-zero (its sign gives the byte order)")
    n_channels = 3 if kind == b"PF" else 1
    need = width * height * n_channels * 4
    body = data[match.end() :]
    if len(body) < need:
        raise InputError(
            f"{path}: PFM pixel data is {len(body)} bytes, {width}x{height}x{n_channels} floats "
            f"need {need}; the file is truncated"
        )
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    image = np.frombuffer(body, dtype=dtype, count=width * height * n_channels)
    image = image.reshape(height, width, n_channels)[::-1].astype(np.float32)  # rows stored bottom-up
    if abs(scale) != 1.0:
        image /= np.float32(abs(scale))
    return np.ascontiguousarray(image)


def _encode_pfm(path: Path, image: np.ndarray, *, byteorder: str = "little") -> bytes:
    if byteorder not in ("little", "big"):
        raise InputError(f"write_hdr({path}): byteorder must be 'little' or 'big', not {byteorder!r}")
    height, width, n_channels = image.shape
    kind = b"PF" if n_channels == 3 else b"Pf"
    scale = b"-1.0" if byteorder == "little" else b"1.0"
    dtype = "<f4" if byteorder == "little" else ">f4"
    header = kind + b"\n" + f"{width} {height}\n".encode("ascii") + scale + b"\n"
    return header + np.ascontiguousarray(image[::-1], dtype=dtype).tobytes()


# --------------------------------------------------------------------- TIFF
def _read_tiff(path: Path, head: bytes) -> np.ndarray:
    import tifffile

    if _sniff(head) not in ("TIFF", "BigTIFF"):
        raise _wrong_magic(path, head, "TIFF")
    try:
        with _tifffile_says() as said, tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            axes = page.axes
            _limits.check_pixels(path, page.imagewidth, page.imagelength)
            _check_tiff_expansion(path, page)
            image = page.asarray()
    except InputError:
        raise
    except Exception as err:  # tifffile raises many types on damaged files
        told = "; ".join([str(err)] + said[:3])
        raise InputError(f"{path}: cannot read the TIFF ({told}); the file is damaged") from None
    if image.dtype.kind != "f":
        raise InputError(
            f"{path} is a {image.dtype} TIFF: integer codes, not linear radiance; load LDR "
            "exposures with irradiance.load_stack, or save the radiance map as 32-bit float"
        )
    if axes == "YX":
        image = image[..., None]
    elif axes == "SYX":
        image = np.moveaxis(image, 0, -1)
    elif axes != "YXS":
        raise InputError(f"{path}: TIFF layout {axes!r} not supported; save a single RGB/grey image")
    if image.ndim != 3:
        raise InputError(f"{path}: the TIFF's {axes!r} layout decodes to shape {image.shape}; the file is "
                         "damaged")
    if image.shape[2] in (2, 4):  # grey + alpha, RGB + alpha: drop alpha
        image = image[..., : image.shape[2] - 1]
    if image.shape[2] not in (1, 3):
        raise InputError(f"{path}: TIFF has {image.shape[2]} samples a pixel; expected 1, 3 or 4")
    return np.ascontiguousarray(image, dtype=np.float32)


#: the largest expansion of each TIFF compression (tag 259) that can code float samples: none 1,
#: LZW under 4096 bytes per code of at least 9 bits, PackBits 128 bytes per 2, deflate zlib's 1032
#: (``SONDA_MAX_INFLATE_RATIO``); any other codec (zstd, LZMA, ...) is bounded by a generous 1e5
_TIFF_RATIO = {1: 1.0, 5: 4096 * 8 / 9, 32773: 64.0}
_TIFF_BILEVEL = (2, 3, 4)   # CCITT RLE, Group 3 and Group 4 fax: 1-bit samples only


def _check_tiff_expansion(path: Path, page) -> None:
    """Refuse a TIFF page whose declared samples cannot come out of the file's bytes, before tifffile
    allocates them (:func:`irradiance._limits.check_expansion`)."""
    compression = int(page.compression)
    bits = int(page.bitspersample)
    if compression in _TIFF_BILEVEL and bits != 1:
        raise InputError(f"{path}: the TIFF declares CCITT fax compression, which codes 1-bit images only, for "
                         f"{bits}-bit samples; the file is damaged")
    if compression in (8, 32946):
        ratio = float(_limits.limit("SONDA_MAX_INFLATE_RATIO"))
    else:
        ratio = _TIFF_RATIO.get(compression, 1e5)
    samples = int(page.imagewidth) * int(page.imagelength) * int(page.samplesperpixel)
    expected = samples * bits // 8
    codec = "uncompressed" if compression == 1 else f"compression {compression}"
    _limits.check_expansion(path, path.stat().st_size, expected, codec, ratio)


@contextlib.contextmanager
def _tifffile_says():
    """tifffile logs what it finds wrong in a file (``incorrect StripByteCounts``…), and NumPy warns of
    overflow in its tag arithmetic on damaged values (found by the reliability run): collect both for the
    error message instead of letting them reach the terminal."""
    import logging
    import warnings

    said: list[str] = []

    class _Keep(logging.Handler):
        def emit(self, record):
            said.append(record.getMessage())

    logger = logging.getLogger("tifffile")
    handler = _Keep(logging.WARNING)
    saved = logger.propagate
    logger.addHandler(handler)
    logger.propagate = False
    try:
        with warnings.catch_warnings(record=True) as warned:
            warnings.simplefilter("always")
            yield said
            said.extend(str(w.message) for w in warned)
    finally:
        logger.removeHandler(handler)
        logger.propagate = saved


def _tiff_writer(path: Path, image: np.ndarray, *, pixel_type: str = "float", compression: str = "none"):
    import tifffile

    codecs = {"none": None, "zlib": "zlib", "deflate": "zlib"}
    if compression not in codecs:
        raise InputError(
            f"write_hdr({path}): unknown TIFF compression {compression!r}; choose none or zlib"
        )
    if pixel_type not in ("float", "half"):
        raise InputError(f"write_hdr({path}): pixel_type must be 'float' or 'half', not {pixel_type!r}")
    if pixel_type == "half":
        peak = float(np.abs(image).max())
        if peak > HALF_MAX:
            raise InputError(
                f"write_hdr({path}): max {peak:.6g} exceeds the half-float maximum 65504; "
                "pass pixel_type='float'"
            )
        data = image.astype(np.float16)
    else:
        data = image
    n_channels = image.shape[2]
    kwargs = {"photometric": "minisblack" if n_channels == 1 else "rgb", "compression": codecs[compression]}
    if n_channels == 1:
        data = data[..., 0]
    if n_channels == 4:
        kwargs["extrasamples"] = ("unassalpha",)
    return lambda tmp: tifffile.imwrite(tmp, data, **kwargs)
