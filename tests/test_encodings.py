"""GPU encodings: round trips across the whole range against each format's derived error bound.

Property tests (hypothesis) draw values from zero through 1e-30 … 1e30, the
half limit 65504 and half subnormals; each bound asserted here is the one the
docstring derives, and a dense sweep shows it is tight (the measured worst case
comes within a hair of it).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from irradiance import InputError, encodings as enc

# Modest example counts keep the file to seconds; no deadline or speed health check,
# because the test machine is shared and timing there says nothing about the code.
SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# float32 rounding of a computation done in float64 and cast at the end: a few ulp.
F32 = 4 * 2.0**-24

LO, HI = float(np.float32(1e-30)), float(np.float32(1e30))
# 1e-30 … 1e30: hypothesis's own float draws plus a log-uniform spread of magnitudes.
positive_wide = st.one_of(
    st.floats(min_value=LO, max_value=HI, width=32),
    st.builds(
        lambda m, k: float(np.clip(np.float32(m * 2.0**k), LO, HI)),
        st.floats(0.5, 1.0),
        st.integers(-100, 100),
    ),
)
channel_wide = st.one_of(st.just(0.0), positive_wide)


def pixels(elements, max_rows=16):
    return hnp.arrays(np.float32, st.tuples(st.integers(1, max_rows), st.just(3)), elements=elements)


def rel_peak_error(decoded, original):
    """Error of every channel, relative to the pixel's largest channel (float64)."""
    d, o = decoded.astype(np.float64), original.astype(np.float64)
    peak = o.max(axis=-1)
    return np.abs(d - o).max(axis=-1) / np.where(peak > 0, peak, 1.0), peak


# --------------------------------------------------------------------- RGBE
# Truncating t = v·2^(8-e) ∈ [128, 256) loses t - floor(t) < 1: the largest channel
# is low by (t - floor t)/t < 1/129 (the sup, just below t = 129); any channel's
# absolute error is below 2^(e-8) ≤ 2^-7 · v (docstring).
RGBE_PEAK_BOUND = 1 / 129
RGBE_BOUND = 2.0**-7


def ward_float2rgbe(r, g, b):
    """Ward's float2rgbe for one pixel, in plain Python floats (independent reference)."""
    v = max(r, g, b)
    if v < 1e-32:
        return (0, 0, 0, 0)
    mantissa, e = math.frexp(v)
    f = mantissa * 256.0 / v
    return (int(r * f), int(g * f), int(b * f), e + 128)


@SETTINGS
@given(pixels(channel_wide))
def test_rgbe_round_trip_within_bound(rgb):
    codes = enc.encode_rgbe(rgb)
    assert codes.dtype == np.uint8 and codes.shape == rgb.shape[:-1] + (4,)
    assert [tuple(int(v) for v in c) for c in codes] == [ward_float2rgbe(*map(float, p)) for p in rgb]
    back = enc.decode_rgbe(codes)
    err, peak = rel_peak_error(back, rgb)
    live = peak >= enc.RGBE_ZERO_THRESHOLD
    assert np.all(err[live] < RGBE_BOUND)
    peak_back = back.max(axis=-1).astype(np.float64)
    assert np.all(peak_back[live] <= peak[live])  # truncation: never above
    assert np.all((peak - peak_back)[live] < RGBE_PEAK_BOUND * peak[live])
    assert np.all(back[~live] == 0)


def test_rgbe_bound_is_tight_and_zero_exact():
    x = np.geomspace(1e-30, 1e30, 200_001, dtype=np.float64).astype(np.float32)
    rgb = np.stack([x, x * np.float32(0.3), np.zeros_like(x)], axis=-1)
    back = enc.decode_rgbe(enc.encode_rgbe(rgb))
    err, _ = rel_peak_error(back, rgb)
    assert err.max() < RGBE_BOUND
    peak_err = 1 - back[:, 0].astype(np.float64) / x
    assert 0.999 * RGBE_PEAK_BOUND < peak_err.max() < RGBE_PEAK_BOUND  # measured 0.99995 of 1/129
    assert np.all(enc.encode_rgbe(np.zeros((2, 3), np.float32)) == 0)
    assert np.all(enc.decode_rgbe(np.zeros((2, 4), np.uint8)) == 0)


def test_rgbe_range_edges():
    tiny = np.array([[9.9e-33, 0, 0], [1.0e-32, 0, 0]], np.float32)
    codes = enc.encode_rgbe(tiny)
    assert np.all(codes[0] == 0) and codes[1, 3] > 0  # the documented flush below 1e-32
    big = np.array([[2.0**127 * 0.999, 1.0, 0.0]], np.float32)
    assert enc.decode_rgbe(enc.encode_rgbe(big))[0, 0] > 1.6e38
    with pytest.raises(InputError, match=r"≥ 2\^127, beyond RGBE's exponent"):
        enc.encode_rgbe(np.array([[2.0**127, 0, 0]], np.float32))


# --------------------------------------------------------------------- RGBM
RGBM_BOUND = 1 / 255  # 0.5 / 127.5 for pixel maxima ≥ R/255 (docstring)
RGBM_SQRT_BOUND = (1 + 1 / 255) ** 2 - 1


@SETTINGS
@given(
    st.sampled_from([6.0, 8.0, 1.0, 1e4]),
    st.booleans(),
    hnp.arrays(np.float64, st.tuples(st.integers(1, 16), st.just(3)), elements=st.floats(0, 1)),
    st.floats(-40, 0),
)
def test_rgbm_round_trip_within_bound(max_value, sqrt, unit, log2_scale):
    rgb = (unit * max_value * 2.0**log2_scale).astype(np.float32)
    rgb = np.minimum(rgb, np.float32(max_value))
    back = enc.decode_rgbm(enc.encode_rgbm(rgb, max_value=max_value, sqrt=sqrt), max_value=max_value, sqrt=sqrt)
    err, peak = rel_peak_error(back, rgb)
    # The relative bound holds from R/255 up (linear: max_value/255, sqrt: max_value/255²)…
    floor = max_value / 255 if not sqrt else max_value / 255**2
    good = peak >= floor
    bound = RGBM_SQRT_BOUND if sqrt else RGBM_BOUND
    assert np.all(err[good] <= bound + F32)
    # …below it the absolute error is at most half a step of the smallest multiplier.
    if sqrt:
        s = np.sqrt(rgb.astype(np.float64))
        s_back = np.sqrt(back.astype(np.float64))
        step = np.sqrt(max_value) / 255**2
        assert np.all(np.abs(s_back - s)[~good] <= 0.5 * step * (1 + 1e-6) + 1e-12)
    else:
        abs_err = np.abs(back.astype(np.float64) - rgb).max(axis=-1)
        assert np.all(abs_err[~good] <= 0.5 * max_value / 255**2 * (1 + 1e-6))
    assert np.all(back[peak == 0] == 0)


def test_rgbm_bound_is_tight_and_range_refused():
    x = np.geomspace(6.0 / 255, 6.0, 200_001).astype(np.float32)
    rgb = np.stack([x, x * np.float32(0.5), np.zeros_like(x)], axis=-1)
    err, _ = rel_peak_error(enc.decode_rgbm(enc.encode_rgbm(rgb)), rgb)
    assert 0.98 * RGBM_BOUND < err.max() <= RGBM_BOUND + F32  # measured: 0.9998 of 1/255
    assert np.all(enc.encode_rgbm(np.zeros((3, 3), np.float32)) == 0)
    top = enc.encode_rgbm(np.array([[6.0, 6.0, 6.0]], np.float32))
    assert top.tolist() == [[255, 255, 255, 255]]
    with pytest.raises(InputError, match=r"max 6\.01 exceeds max_value=6; pass a larger max_value"):
        enc.encode_rgbm(np.array([[6.01, 0, 0]], np.float32))
    with pytest.raises(InputError, match=r"exceeds max_value=8"):
        enc.encode_rgbm(np.array([[1e30, 0, 0]], np.float32), max_value=8.0)
    with pytest.raises(InputError, match=r"max_value must be a positive number"):
        enc.encode_rgbm(np.ones((1, 3), np.float32), max_value=0.0)
    # Tiny values: flushed to 0 once below half the smallest step (documented).
    assert np.all(enc.encode_rgbm(np.array([[1e-30, 0, 0]], np.float32))[..., :3] == 0)


# ------------------------------------------------------------------- LogLuv
LOGLUV_Y_BOUND = 2.0 ** (1 / 512) - 1  # half a 1/256 step of log2 Y (docstring)
LOGLUV_UV_BOUND = 0.5 / 410


def luminance(rgb):
    return rgb.astype(np.float64) @ enc._RGB_TO_XYZ[1]


def chromaticity(rgb):
    xyz = rgb.astype(np.float64) @ enc._RGB_TO_XYZ.T
    d = xyz[..., 0] + 15 * xyz[..., 1] + 3 * xyz[..., 2]
    return 4 * xyz[..., 0] / d, 9 * xyz[..., 1] / d


@SETTINGS
@given(
    hnp.arrays(np.float64, st.tuples(st.integers(1, 16), st.just(3)), elements=st.floats(0.05, 1)),
    st.floats(-59.0, 62.0),  # Y = 0.05·2^-59 ≈ 2^-63.3 … 2^62: inside the range
)
def test_logluv_round_trip_within_bound(unit, log2_scale):
    rgb = (unit * 2.0**log2_scale).astype(np.float32)
    codes = enc.encode_logluv32(rgb)
    assert np.all(codes[..., 0] < 0x80)  # sign bit clear
    back = enc.decode_logluv32(codes)
    y, y_back = luminance(rgb), luminance(back)
    # The gamut clamp on decode can only matter where a decoded component hit 0.
    inside = np.all(back > 0, axis=-1)
    assert np.all(np.abs(y_back / y - 1)[inside] <= LOGLUV_Y_BOUND + F32)
    u, v = chromaticity(rgb)
    ub, vb = chromaticity(back)
    assert np.all(np.abs(ub - u)[inside] <= LOGLUV_UV_BOUND + 1e-6)
    assert np.all(np.abs(vb - v)[inside] <= LOGLUV_UV_BOUND + 1e-6)
    err, _ = rel_peak_error(back, rgb)
    assert np.all(err <= 0.025)  # measured worst on random colours: 2.1 % (docstring)


@SETTINGS
@given(pixels(channel_wide))
def test_logluv_whole_float_range_flush_or_refuse(rgb):
    y = luminance(rgb)
    if y.max() >= enc.LOGLUV_MAX_EXCLUSIVE:
        with pytest.raises(InputError, match=r"≥ 2\^64 ≈ 1\.8e19, beyond LogLuv 32"):
            enc.encode_logluv32(rgb)
        return
    back = enc.decode_logluv32(enc.encode_logluv32(rgb))
    flushed = y < enc.LOGLUV_MIN * (1 - 1e-9)
    assert np.all(back[flushed] == 0)
    live = y >= enc.LOGLUV_MIN * (1 + 1e-9)
    y_back = luminance(back)
    inside = live & np.all(back > 0, axis=-1)
    assert np.all(np.abs(y_back / np.where(live, y, 1) - 1)[inside] <= LOGLUV_Y_BOUND + F32)


def test_logluv_bound_is_tight_and_edges():
    y = np.geomspace(1e-19, 1e18, 200_001)
    grey = np.repeat(y[:, None], 3, axis=1).astype(np.float32)
    y_back = luminance(enc.decode_logluv32(enc.encode_logluv32(grey)))
    rel = np.abs(y_back / luminance(grey) - 1)
    assert 0.99 * LOGLUV_Y_BOUND < rel.max() <= LOGLUV_Y_BOUND + F32  # measured 0.9999 of the bound
    assert np.all(enc.encode_logluv32(np.zeros((2, 3), np.float32)) == 0)
    assert np.all(enc.decode_logluv32(np.zeros((2, 4), np.uint8)) == 0)
    with pytest.raises(InputError, match=r"sign bit set"):
        enc.decode_logluv32(np.array([[0x80, 1, 2, 3]], np.uint8))
    top = enc.encode_logluv32(np.full((1, 3), 2.0**64 * (1 - 2.0**-20), np.float32))
    assert ((int(top[0, 0]) << 8) | int(top[0, 1])) == 0x7FFF  # the largest code
    with pytest.raises(InputError, match=r"beyond LogLuv 32"):
        enc.encode_logluv32(np.full((1, 3), 2.0**64 * 1.001, np.float32))


# --------------------------------------------------------------------- half
HALF_REL = 2.0**-11  # half an ulp of an 11-bit significand


@SETTINGS
@given(hnp.arrays(np.float32, st.integers(1, 64), elements=st.floats(-65504, 65504, width=32)))
def test_half_bits_match_ieee_rounding(x):
    bits = enc.float_to_half_bits(x)
    # numpy's float32 → float16 cast is IEEE round-to-nearest-even: an independent reference.
    np.testing.assert_array_equal(bits, x.astype(np.float16).view(np.uint16))
    back = enc.half_bits_to_float(bits)
    normal = np.abs(x) >= enc.HALF_MIN_NORMAL
    assert np.all(np.abs(back - x)[normal] <= HALF_REL * np.abs(x)[normal])
    assert np.all(np.abs(back - x)[~normal] <= 2.0**-25)
    assert np.all(np.signbit(back) == np.signbit(x))


@SETTINGS
@given(st.floats(0, 2.0**-14, width=32), st.booleans())
def test_half_subnormals(x, negative):
    v = np.float32(-x if negative else x)
    bits = enc.float_to_half_bits(np.array([v]))
    assert bits[0] == np.array([v]).astype(np.float16).view(np.uint16)[0]
    assert abs(float(enc.half_bits_to_float(bits)[0]) - float(v)) <= 2.0**-25


def test_half_edges_and_exhaustive_decode():
    cases = [
        (0.0, 0x0000),
        (-0.0, 0x8000),
        (65504.0, 0x7BFF),
        (-65504.0, 0xFBFF),
        (2.0**-24, 0x0001),  # smallest subnormal
        (2.0**-25, 0x0000),  # exactly half of it: ties to even → 0
        (3 * 2.0**-26, 0x0001),  # 0.75 units → 1
        (3 * 2.0**-25, 0x0002),  # 1.5 units: tie → even (2)
        (2.0**-14, 0x0400),  # smallest normal
        (1.0 + 2.0**-11, 0x3C00),  # tie → even (1.0)
        (1.0 + 3 * 2.0**-11, 0x3C02),  # tie → even (up)
        (1e-30, 0x0000),  # far below the subnormals: rounds to zero
    ]
    x = np.array([c[0] for c in cases], np.float32)
    assert enc.float_to_half_bits(x).tolist() == [c[1] for c in cases]
    all_bits = np.arange(65536).astype(np.uint16)
    finite = ((all_bits >> 10) & 0x1F) != 0x1F
    back = enc.half_bits_to_float(all_bits[finite])
    expected = all_bits[finite].view(np.float16).astype(np.float32)
    np.testing.assert_array_equal(back.view(np.uint32), expected.view(np.uint32))  # bit-exact, -0 included
    with pytest.raises(InputError, match=r"2048 Inf/NaN bit pattern"):
        enc.half_bits_to_float(all_bits)
    with pytest.raises(InputError, match=r"1 value\(s\) exceed the half-float maximum 65504"):
        enc.float_to_half_bits(np.array([1.0, 65504.01], np.float32))
    with pytest.raises(InputError, match=r"exceed the half-float maximum"):
        enc.float_to_half_bits(np.array([1e30], np.float32))


# --------------------------------------------------------------- refusals
ENCODERS = [enc.encode_rgbe, enc.encode_rgbm, enc.encode_logluv32]


@pytest.mark.parametrize("encode", ENCODERS + [enc.float_to_half_bits], ids=lambda f: f.__name__)
def test_nan_and_inf_refused(encode):
    for bad in (np.nan, np.inf, -np.inf):
        x = np.array([[0.5, bad, 0.25]], np.float32)
        with pytest.raises(InputError, match=rf"{encode.__name__}: 1 NaN/Inf value\(s\) cannot be encoded"):
            encode(x)


@pytest.mark.parametrize("encode", ENCODERS, ids=lambda f: f.__name__)
def test_negative_refused_and_shapes_checked(encode):
    with pytest.raises(InputError, match=rf"{encode.__name__}: 1 negative value\(s\).*has no sign"):
        encode(np.array([[0.5, -1e-6, 0.25]], np.float32))
    with pytest.raises(InputError, match=r"expected shape \(\.\.\., 3\)"):
        encode(np.ones((4, 4), np.float32))
    with pytest.raises(InputError, match=r"expected float radiance, got dtype uint8"):
        encode(np.ones((4, 3), np.uint8))
    n_dim = np.ones((2, 3, 5, 3), np.float32)  # any leading shape
    assert encode(n_dim).shape == (2, 3, 5, 4)


@pytest.mark.parametrize("decode", [enc.decode_rgbe, enc.decode_rgbm, enc.decode_logluv32], ids=lambda f: f.__name__)
def test_decoders_check_their_input(decode):
    with pytest.raises(InputError, match=r"expected a uint8 array of shape \(\.\.\., 4\)"):
        decode(np.ones((3, 4), np.float32))
    with pytest.raises(InputError, match=r"expected a uint8 array of shape \(\.\.\., 4\)"):
        decode(np.ones((3, 3), np.uint8))
    with pytest.raises(InputError, match=r"expected uint16 bit patterns"):
        enc.half_bits_to_float(np.ones(3, np.int32))


def test_half_keeps_sign():
    x = np.array([-3.5, -1e-6, -65504.0], np.float32)
    np.testing.assert_array_equal(enc.half_bits_to_float(enc.float_to_half_bits(x)), x.astype(np.float16))
