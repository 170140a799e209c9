"""HDR radiance packed into 8/16-bit textures, for GPUs without float textures.

Array functions (NumPy, any leading shape); every encoder refuses NaN, Inf and
negative radiance with :class:`~irradiance.InputError` (none of the formats but
half floats has a sign, and a silently clamped value is a wrong answer), and
zero always encodes to exact zero.

=========================  ===========================  ================================  ===================
format                     range (nonzero)              worst relative error              beyond the range
=========================  ===========================  ================================  ===================
:func:`encode_rgbe`        pixel max 1e-32 … < 2^127    < 1/129 = 0.78 % (max channel)    refused above;
                                                                                          below 1e-32 → 0
:func:`encode_rgbm`        ``max_value``/255² …         1/255 = 0.39 % (max channel,      refused above;
                           ``max_value`` (linear)       pixel max ≥ ``max_value``/255)    tiny → 0
:func:`encode_logluv32`    Y 2^-63.996 … < 2^64         Y: 2^(1/512) - 1 = 0.135 %;       refused above;
                           (5.4e-20 … 1.8e19)           u', v' ± 1/820                    below → 0
:func:`float_to_half_bits` ±2^-24 … ±65504              2^-11 = 0.049 % (normal half,     refused above;
                                                        ≥ 2^-14); subnormal: ± 2^-25      < 2^-25 → 0
=========================  ===========================  ================================  ===================

References
----------
* G. Ward, "Real Pixels", Graphics Gems II, 1991 (RGBE).
* G. W. Larson, "LogLuv encoding for full-gamut, high-dynamic range images",
  Journal of Graphics Tools 3(1), 1998 (LogLuv 32: 1 sign bit, 15-bit log2
  luminance in 1/256 steps, 8-bit u' and v').
* B. Karis, "RGBM color encoding", 2009 (RGBM: a shared 8-bit multiplier).
* IEEE 754-2008 binary16 (half), round to nearest, ties to even.
"""

from __future__ import annotations

import numpy as np

from . import _rgbe
from ._errors import InputError

__all__ = [
    "encode_rgbe",
    "decode_rgbe",
    "encode_rgbm",
    "decode_rgbm",
    "encode_logluv32",
    "decode_logluv32",
    "float_to_half_bits",
    "half_bits_to_float",
    "RGBE_MAX_EXCLUSIVE",
    "RGBE_ZERO_THRESHOLD",
    "RGBM_DEFAULT_MAX",
    "LOGLUV_MAX_EXCLUSIVE",
    "LOGLUV_MIN",
    "HALF_MAX",
    "HALF_MIN_NORMAL",
    "HALF_MIN_SUBNORMAL",
]

RGBE_MAX_EXCLUSIVE = _rgbe.RGBE_MAX_EXCLUSIVE
RGBE_ZERO_THRESHOLD = _rgbe.RGBE_ZERO_THRESHOLD
RGBM_DEFAULT_MAX = 6.0
#: Luminance at or above 2^64 needs a 16th magnitude bit.
LOGLUV_MAX_EXCLUSIVE = 2.0**64
#: Smallest luminance with a nonzero code (Le = 1); anything lower encodes as 0.
LOGLUV_MIN = 2.0 ** (-64 + 1 / 256)
HALF_MAX = 65504.0
HALF_MIN_NORMAL = 2.0**-14
HALF_MIN_SUBNORMAL = 2.0**-24


# ------------------------------------------------------------------ checks
def _radiance(name: str, rgb, channels: int | None = 3) -> np.ndarray:
    a = np.asarray(rgb)
    if a.dtype.kind != "f":
        raise InputError(
            f"{name}: expected float radiance, got dtype {a.dtype}; convert with .astype(np.float32)"
        )
    if channels is not None and (a.ndim == 0 or a.shape[-1] != channels):
        raise InputError(f"{name}: expected shape (..., {channels}), got {a.shape}")
    finite = np.isfinite(a)
    if not finite.all():
        bad = int(a.size - np.count_nonzero(finite))
        raise InputError(f"{name}: {bad} NaN/Inf value(s) cannot be encoded; replace or mask them first")
    return a


def _non_negative(name: str, a: np.ndarray, fmt: str) -> None:
    if a.size and a.min() < 0:
        n_neg = int(np.count_nonzero(a < 0))
        raise InputError(
            f"{name}: {n_neg} negative value(s) (min {a.min():.3g}); {fmt} has no sign — "
            "clip with np.maximum(x, 0) if they are noise, or use half floats"
        )


def _codes(name: str, codes, channels: int, dtype=np.uint8) -> np.ndarray:
    c = np.asarray(codes)
    if c.dtype != dtype or c.ndim == 0 or c.shape[-1] != channels:
        raise InputError(
            f"{name}: expected a {np.dtype(dtype).name} array of shape (..., {channels}), "
            f"got {c.dtype} {c.shape}"
        )
    return c


# -------------------------------------------------------------------- RGBE
def encode_rgbe(rgb) -> np.ndarray:
    """Linear RGB ``(..., 3)`` → RGBE bytes ``(..., 4)`` uint8 (Ward 1991).

    With ``v = max(r, g, b) = f · 2^e``, ``f ∈ [0.5, 1)``: ``m_c = floor(c · 2^(8-e))``,
    ``E = e + 128`` — Ward's ``float2rgbe``, byte-identical to OpenCV's writer.
    :func:`decode_rgbe` returns ``m_c · 2^(E-136)``.

    Range: the pixel maximum ``v`` in ``[1e-32, 2^127)``; pixels with
    ``v < 1e-32`` become exact zero (deliberate flush, as in Walter's rgbe.c and
    OpenCV), ``v ≥ 2^127`` (≈ 1.7e38, exponent byte > 255) is refused.

    Error (derived): ``t = v · 2^(8-e) ∈ [128, 256)`` loses its fraction
    ``t - floor(t) < 1``, so the decoded maximum is low by ``(t - floor t)/t``:
    relative error in ``[0, 1/129)`` (the sup is just below ``t = 129``),
    0.775 %. Every channel's absolute error is below one step
    ``2^(e-8) ≤ 2^-7 · v`` (0.78 % of the pixel maximum; a channel far below
    ``v`` keeps few bits). Measured in ``tests/test_encodings.py``: a log sweep
    over 1e-30 … 1e30 reaches 0.9999 of 1/129.
    """
    a = _radiance("encode_rgbe", rgb)
    _non_negative("encode_rgbe", a, "RGBE")
    if a.size and a.max() >= RGBE_MAX_EXCLUSIVE:
        raise InputError(
            f"encode_rgbe: max {a.max():.3g} is ≥ 2^127, beyond RGBE's exponent; rescale first"
        )
    return _rgbe.float_to_rgbe(a.astype(np.float32))


def decode_rgbe(rgbe) -> np.ndarray:
    """RGBE bytes ``(..., 4)`` uint8 → float32 ``(..., 3)``: ``m · 2^(E-136)``, ``E = 0`` → 0.

    No Radiance ``+0.5`` mid-point: this is OpenCV's and most shaders' decode
    (``rgb * exp2(E*255 - 136)`` on normalised texels), so decoded values are
    never above the original.
    """
    return _rgbe.rgbe_to_float(_codes("decode_rgbe", rgbe, 4))


# -------------------------------------------------------------------- RGBM
def _rgbm_range(max_value: float, sqrt: bool) -> float:
    if not (np.isfinite(max_value) and max_value > 0):
        raise InputError(f"RGBM max_value must be a positive number, not {max_value!r}")
    return float(np.sqrt(max_value)) if sqrt else float(max_value)


def encode_rgbm(rgb, *, max_value: float = RGBM_DEFAULT_MAX, sqrt: bool = False) -> np.ndarray:
    """Linear RGB ``(..., 3)`` in ``[0, max_value]`` → RGBM bytes ``(..., 4)`` uint8 (Karis 2009).

    ``s`` is the colour (``sqrt=False``) or its square root (``sqrt=True``,
    "gamma 2" RGBM as in PlayCanvas), with range ``R = max_value`` or
    ``sqrt(max_value)``. ``M = ceil(255 · max(s) / R)`` (so ``s ≤ M/255 · R``),
    ``q_c = round(255 · s_c / (M/255 · R))``. Decode: ``s_c = q_c/255 · M/255 · R``
    (squared for ``sqrt=True``). Engines commonly use a range of 6 or 8; pass
    the same ``max_value``/``sqrt`` to :func:`decode_rgbm`.

    Range: values above ``max_value`` are refused (raise ``max_value`` or clip
    deliberately). Linear: nonzero outputs from ``R/255²`` (``max_value/65025``,
    a 16-stop range) up to ``max_value``; pixel maxima below ``R/(2·255²)`` decode
    to 0. ``sqrt=True``: from ``max_value/255⁴`` (32 stops).

    Error (derived, linear): if ``M ≥ 2`` the ideal ``q`` of the largest channel
    is ``> 255·(M-1)/M ≥ 127.5``, so rounding costs at most ``0.5/127.5 = 1/255``
    (0.39 %) of it; that holds for pixel maxima ``≥ R/255`` (8 stops below the
    top). Every channel's absolute error is ``≤ 0.5/255 · M/255 · R``, which is
    also ``≤ max/255`` there. Below ``R/255`` (``M = 1``) the absolute error is
    ``≤ R/(2·255²)``. With ``sqrt=True`` the error doubles (``(1 + 1/255)² - 1 =
    0.79 %``) but holds down to ``max_value/255²``.
    """
    a = _radiance("encode_rgbm", rgb)
    _non_negative("encode_rgbm", a, "RGBM")
    r = _rgbm_range(max_value, sqrt)
    if a.size and a.max() > max_value:
        raise InputError(
            f"encode_rgbm: max {a.max():.6g} exceeds max_value={max_value:g}; pass a larger "
            "max_value (same for decode_rgbm) or clip deliberately with np.minimum"
        )
    s = np.sqrt(a.astype(np.float64)) if sqrt else a.astype(np.float64)
    m = np.clip(np.ceil(s.max(axis=-1) / r * 255.0), 0, 255)
    scale = np.where(m > 0, m / 255.0 * r, 1.0)
    q = np.clip(np.rint(s / scale[..., None] * 255.0), 0, 255)
    out = np.empty(a.shape[:-1] + (4,), np.uint8)
    out[..., :3] = q
    out[..., 3] = m
    return out


def decode_rgbm(rgbm, *, max_value: float = RGBM_DEFAULT_MAX, sqrt: bool = False) -> np.ndarray:
    """RGBM bytes ``(..., 4)`` → float32 ``(..., 3)``: ``q/255 · M/255 · R`` (squared if ``sqrt``)."""
    c = _codes("decode_rgbm", rgbm, 4).astype(np.float64)
    r = _rgbm_range(max_value, sqrt)
    s = c[..., :3] / 255.0 * (c[..., 3:4] / 255.0 * r)
    return (s * s if sqrt else s).astype(np.float32)


# ------------------------------------------------------------------ LogLuv
def _rgb_to_xyz_matrix() -> np.ndarray:
    """Linear sRGB / Rec. 709 primaries, D65 white (IEC 61966-2-1), from chromaticities."""
    xy = np.array([[0.64, 0.33], [0.30, 0.60], [0.15, 0.06]])
    white = np.array([0.3127, 0.3290])
    xyz = np.column_stack([xy[:, 0] / xy[:, 1], np.ones(3), (1 - xy.sum(axis=1)) / xy[:, 1]])  # rows: R, G, B
    white_xyz = np.array([white[0] / white[1], 1.0, (1 - white.sum()) / white[1]])
    gains = np.linalg.solve(xyz.T, white_xyz)
    return xyz.T * gains  # XYZ = M @ rgb; its middle row is the luminance weights


_RGB_TO_XYZ = _rgb_to_xyz_matrix()
_XYZ_TO_RGB = np.linalg.inv(_RGB_TO_XYZ)


def encode_logluv32(rgb) -> np.ndarray:
    """Linear sRGB ``(..., 3)`` → LogLuv 32 ``(..., 4)`` uint8 (Ward Larson 1998).

    ``XYZ`` from linear sRGB/Rec. 709 (D65); ``Le = floor(256 · (log2 Y + 64))``
    (15 bits, the 16th bit is the sign, always 0 here), ``u' = 4X/(X+15Y+3Z)``,
    ``v' = 9Y/(X+15Y+3Z)``, ``ue = floor(410 u')``, ``ve = floor(410 v')``. The
    bytes are the paper's 32-bit word, most significant first:
    ``[sign·128 | Le >> 8, Le & 255, ue, ve]``.

    Range: ``Y`` from ``2^(-64+1/256)`` ≈ 5.44e-20 (``Le = 1``) to below ``2^64`` ≈
    1.84e19: 38 orders of magnitude. Smaller ``Y`` encodes as 0 (deliberate
    flush, ``Le = 0`` means zero in the paper); ``Y ≥ 2^64`` is refused.

    Error (derived): decoding at the bin centre ``(Le + 0.5)/256`` puts
    ``log2 Y`` within ``1/512``: relative luminance error ``≤ 2^(1/512) - 1``
    = 0.135 %, the same at every level. Chromaticity ``u', v'`` within
    ``0.5/410 = 1/820``. RGB channels mix both: the coarse 8-bit chroma
    dominates: measured on a million random sRGB colours scaled by
    ``e^U(-20, 20)``, each channel is within 2.1 % of the pixel's largest channel
    (tests/test_encodings.py asserts 2.5 %). A saturated colour can decode
    slightly outside the gamut; negative components are clamped to 0 on
    decode, so the luminance bound holds for pixels decoded inside the gamut
    (on the gamut edge the clamp cost up to 1.6 % of Y in the same measurement).
    """
    a = _radiance("encode_logluv32", rgb).astype(np.float64)
    _non_negative("encode_logluv32", a, "LogLuv 32 (as used here)")
    xyz = a @ _RGB_TO_XYZ.T
    y = xyz[..., 1]
    if y.size and y.max() >= LOGLUV_MAX_EXCLUSIVE:
        raise InputError(
            f"encode_logluv32: luminance {y.max():.3g} is ≥ 2^64 ≈ 1.8e19, beyond LogLuv 32; rescale first"
        )
    positive = y > 0
    with np.errstate(divide="ignore"):
        le = np.floor(256.0 * (np.log2(np.where(positive, y, 1.0)) + 64.0))
    keep = positive & (le >= 1)
    le = np.where(keep, le, 0).astype(np.int64)
    denom = np.where(keep, xyz[..., 0] + 15.0 * y + 3.0 * xyz[..., 2], 1.0)
    ue = np.clip(np.floor(410.0 * 4.0 * xyz[..., 0] / denom), 0, 255)
    ve = np.clip(np.floor(410.0 * 9.0 * y / denom), 0, 255)
    out = np.empty(a.shape[:-1] + (4,), np.uint8)
    out[..., 0] = le >> 8
    out[..., 1] = le & 0xFF
    out[..., 2] = np.where(keep, ue, 0)
    out[..., 3] = np.where(keep, ve, 0)
    return out


def decode_logluv32(codes) -> np.ndarray:
    """LogLuv 32 bytes ``(..., 4)`` → linear sRGB float32 ``(..., 3)`` (Ward Larson 1998).

    ``Y = 2^((Le + 0.5)/256 - 64)``, ``u' = (ue + 0.5)/410``, ``v' = (ve + 0.5)/410``,
    ``x = 9u'/(6u' - 16v' + 12)``, ``y = 4v'/(6u' - 16v' + 12)``, then XYZ → sRGB;
    ``Le = 0`` decodes to exact zero; negative RGB (out of gamut) clamps to 0.
    A set sign bit (negative luminance) is refused.
    """
    c = _codes("decode_logluv32", codes, 4).astype(np.int64)
    if np.any(c[..., 0] & 0x80):
        raise InputError("decode_logluv32: codes with the sign bit set (negative luminance) are refused")
    le = (c[..., 0] << 8) | c[..., 1]
    y = np.where(le > 0, np.exp2((le + 0.5) / 256.0 - 64.0), 0.0)
    u = (c[..., 2] + 0.5) / 410.0
    v = (c[..., 3] + 0.5) / 410.0
    d = 6.0 * u - 16.0 * v + 12.0
    x_c, y_c = 9.0 * u / d, 4.0 * v / d
    xyz = np.stack([x_c / y_c * y, y, (1.0 - x_c - y_c) / y_c * y], axis=-1)
    rgb = xyz @ _XYZ_TO_RGB.T
    return np.maximum(rgb, 0.0).astype(np.float32)


# -------------------------------------------------------------------- half
def float_to_half_bits(x) -> np.ndarray:
    """Float array → IEEE binary16 bit patterns (uint16), round to nearest, ties to even.

    Works on the float32 bits: a normal half (``|x| ≥ 2^-14``) rebases the
    exponent (127 → 15) and drops 13 mantissa bits with RNE (add ``0xFFF`` plus
    the kept lowest bit, so a carry may bump the exponent); a subnormal is
    ``rint(|x| · 2^24)`` units of ``2^-24``. Float64 input is rounded to
    float32 first (documented double rounding). Signs, including -0, are kept.

    Range: ``|x| ≤ 65504`` (larger values are refused rather than becoming Inf);
    subnormals from ``2^-24`` ≈ 6.0e-8; ``|x| ≤ 2^-25`` rounds to ±0.

    Error (derived): 11 significant bits, so a normal half is within
    ``2^-11`` relative (0.049 %); subnormals within ``2^-25`` absolute.
    """
    a = _radiance("float_to_half_bits", x, channels=None)
    a = np.asarray(a, dtype=np.float32)
    if a.size and np.abs(a).max() > HALF_MAX:
        n_big = int(np.count_nonzero(np.abs(a) > HALF_MAX))
        raise InputError(
            f"float_to_half_bits: {n_big} value(s) exceed the half-float maximum 65504 "
            f"(max |x| {np.abs(a).max():.6g}); rescale, or keep them in float32"
        )
    bits = a.view(np.uint32)
    sign = ((bits >> 16) & 0x8000).astype(np.uint32)
    mag = bits & np.uint32(0x7FFFFFFF)
    normal = mag >= np.uint32(0x38800000)  # |x| ≥ 2^-14
    rebased = np.where(normal, mag, np.uint32(0x38800000)) - np.uint32(0x38000000)
    h_normal = (rebased + np.uint32(0x0FFF) + ((rebased >> 13) & 1)) >> 13
    tiny = np.where(normal, np.float32(0.0), np.abs(a))
    h_sub = np.rint(tiny * np.float32(2.0**24)).astype(np.uint32)  # exact scale, then RNE
    return (sign | np.where(normal, h_normal, h_sub)).astype(np.uint16)


def half_bits_to_float(bits) -> np.ndarray:
    """IEEE binary16 bit patterns (uint16) → float32 (exact). Inf/NaN patterns are refused."""
    h = np.asarray(bits)
    if h.dtype != np.uint16:
        raise InputError(f"half_bits_to_float: expected uint16 bit patterns, got {h.dtype}")
    h = h.astype(np.uint32)
    exponent = (h >> 10) & 0x1F
    if np.any(exponent == 0x1F):
        n_bad = int(np.count_nonzero(exponent == 0x1F))
        raise InputError(f"half_bits_to_float: {n_bad} Inf/NaN bit pattern(s) (exponent 31) refused")
    mantissa = h & 0x3FF
    sign = (h & 0x8000) << 16
    normal_bits = sign | ((exponent + 112) << 23) | (mantissa << 13)
    out = np.where(exponent > 0, normal_bits, 0).astype(np.uint32).view(np.float32)
    subnormal = mantissa.astype(np.float32) * np.float32(2.0**-24)
    subnormal = np.where(sign > 0, -subnormal, subnormal)
    return np.where(exponent > 0, out, subnormal).astype(np.float32)
