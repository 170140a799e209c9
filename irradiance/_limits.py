"""Resource bounds of the readers: a file's declared size is checked before anything is allocated.

A header can declare any size (a 100000 × 100000 RGBE file is 30 bytes long), and a bracket or a mesh
can be larger than the machine. Each reader compares what the file declares with a limit and refuses
with :class:`irradiance.InputError` naming the file, the size and the limit, before it allocates.

The limits are environment variables, read at each call so a user (or a test) can raise them:

- ``SONDA_MAX_PIXELS``: pixels of one image (default 2²⁸ ≈ 268 Mpx, e.g. 16384 × 16384; a float32
  RGB image of that size is 3.2 GB).
- ``SONDA_MAX_STACK_BYTES``: decoded bytes of one exposure bracket (default 8 GiB; 16 exposures of
  a 24 Mpx 8-bit camera are 1.2 GB).
- ``SONDA_MAX_TRIANGLES``: triangles of one mesh (default 2²⁴ ≈ 16.8 M).
- ``SONDA_MAX_INFLATE_RATIO``: how many times larger than its compressed bytes a PNG's (or a deflate
  TIFF's) image data may inflate (default 1032, zlib's own maximum), so a decompression bomb is refused
  before it is inflated.

A header within the pixel limit can still declare far more pixels than the file can hold (a 4 KB PNG
that declares 64 × 2,097,200 pixels took 3 s and 400 MB to decode into zeros; a 14 KB TIFF declaring
200 Mpx of float RGB allocated 2.4 GB before failing: both found by the reliability run).
:func:`check_expansion` compares the declared bytes with what the file's codec can expand its own
bytes into, before decoding.
"""

from __future__ import annotations

import os

from ._errors import InputError

DEFAULTS = {
    "SONDA_MAX_PIXELS": 1 << 28,
    "SONDA_MAX_STACK_BYTES": 8 << 30,
    "SONDA_MAX_TRIANGLES": 1 << 24,
    "SONDA_MAX_INFLATE_RATIO": 1032,
}


def limit(name: str) -> int:
    """The limit ``name`` (an environment variable of the module doc), or its default."""
    raw = os.environ.get(name)
    if raw is None or raw.strip() == "":
        return DEFAULTS[name]
    try:
        value = int(float(raw))
    except ValueError:
        raise InputError(f"{name}={raw!r}: give a whole number (the default is {DEFAULTS[name]})") from None
    if value <= 0:
        raise InputError(f"{name}={raw!r}: give a positive number (the default is {DEFAULTS[name]})")
    return value


def _human(n: float) -> str:
    for unit, size in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n:.0f} "


def check_pixels(path, width: int, height: int) -> None:
    """Refuse an image whose header declares more than ``SONDA_MAX_PIXELS`` pixels."""
    width, height = int(width), int(height)
    cap = limit("SONDA_MAX_PIXELS")
    if width < 0 or height < 0:
        raise InputError(f"{path}: the header declares a {width} x {height} image; the file is damaged")
    if width * height > cap:
        raise InputError(
            f"{path}: the header declares {width} x {height} pixels ({_human(width * height)}px), over the "
            f"limit of {_human(cap)}px; if the file is genuine, raise it with SONDA_MAX_PIXELS="
            f"{width * height}")


def check_stack_bytes(where, count: int, width: int, height: int, channels: int, itemsize: int) -> None:
    """Refuse a bracket whose decoded images would exceed ``SONDA_MAX_STACK_BYTES``."""
    need = int(count) * int(width) * int(height) * int(channels) * int(itemsize)
    cap = limit("SONDA_MAX_STACK_BYTES")
    if need > cap:
        raise InputError(
            f"{where}: {count} exposures of {width} x {height} x {channels} ({itemsize}-byte samples) "
            f"need {_human(need)}B, over the limit of {_human(cap)}B; load fewer or smaller exposures, "
            f"or raise it with SONDA_MAX_STACK_BYTES={need}")


def check_triangles(path, count: int) -> None:
    """Refuse a mesh that declares more than ``SONDA_MAX_TRIANGLES`` triangles."""
    cap = limit("SONDA_MAX_TRIANGLES")
    if int(count) > cap:
        raise InputError(
            f"{path}: {count} triangles, over the limit of {_human(cap)}; decimate the mesh or raise "
            f"it with SONDA_MAX_TRIANGLES={count}")


def check_expansion(path, stored: int, expected: int, codec: str, ratio: float) -> None:
    """Refuse an image whose header declares more bytes of samples (``expected``) than ``stored`` bytes
    of ``codec`` data can decode to: ``expected > ratio · stored`` (``ratio``: the codec's largest
    expansion; 1 for uncompressed data, 1032 for deflate)."""
    if int(expected) > ratio * int(stored):
        raise InputError(
            f"{path}: the header declares {_human(expected)}B of image data, but the file's {_human(stored)}B "
            f"of {codec} data expand to at most {ratio:g} times that; the file is truncated or damaged")


def inflate_bound(path, compressed: int, expected: int) -> int:
    """The most bytes a zlib stream of ``compressed`` bytes may inflate to (``expected`` + slack)."""
    ratio = limit("SONDA_MAX_INFLATE_RATIO")
    cap = int(compressed) * ratio
    if expected > cap:
        raise InputError(
            f"{path}: {compressed} compressed bytes cannot hold the {expected} bytes of image data the "
            f"header declares (more than {ratio}× zlib's ratio); the file is damaged or a "
            f"decompression bomb (SONDA_MAX_INFLATE_RATIO raises the bound)")
    return expected
