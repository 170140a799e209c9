"""A simulated camera: exposure brackets with known ground truth.

Public functions:

- :func:`simulate_bracket`: code-value bracket (8–16 bit) of a radiance map
  through a :class:`~irradiance.Response`, with shot, read and code noise,
  quantisation and clipping.
- :func:`simulate_raw_bracket`: RAW-like linear bracket (``Stack.linear``).
- :func:`bracket_times`: exposure times spaced by a number of stops.

The image formation model, per pixel, channel and exposure ``i``::

    X   = E · Δt_i                             exposure (relative units of the response)
    e   ~ Poisson(F · X / X_sat) + N(0, σ_r²)   electrons (only with full_well=F)
    X'  = e · X_sat / F                         noisy exposure
    c   = f(ln X') + N(0, σ_z²)                 response applied forwards, code noise (codes)
    Z   = clip(floor(c + 1/2), 0, levels − 1)   quantised, clipped code

``X_sat = exp(g(levels − 1))`` is the exposure at the top code of the response
``g`` (so ``full_well`` electrons saturate the sensor), ``σ_r = read_noise``
electrons, ``σ_z = code_noise`` code units: ``code_noise=0.5`` is "half a code
of noise", N(0, 0.5²) added to the continuous code before rounding (on top of
the rounding itself, a uniform error of variance 1/12). ``f`` is
:meth:`Response.forward`; a non-positive ``X'`` gives code 0.

All randomness comes from ``numpy.random.default_rng(seed)``, drawn in a fixed
order (exposure by exposure: shot, read, code noise): the same arguments give
an identical stack.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ._errors import InputError, check_finite
from .response import Response
from .stack import Stack

__all__ = ["simulate_bracket", "simulate_raw_bracket", "bracket_times"]


def bracket_times(center: float = 1 / 60, stops: float = 1.0, count: int = 5) -> np.ndarray:
    """``count`` exposure times ``center · 2^(stops · (k − (count − 1)/2))``, shortest first, seconds."""
    center, stops = float(center), float(stops)
    if not math.isfinite(center) or center <= 0:
        raise InputError(f"center={center}; give a positive exposure time in seconds")
    if not math.isfinite(stops) or stops <= 0:
        raise InputError(f"stops={stops}; give a positive spacing in stops (EV)")
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise InputError(f"count={count!r}; give a positive number of exposures")
    k = np.arange(int(count), dtype=np.float64)
    return center * np.exp2(stops * (k - (count - 1) / 2))


def _check_radiance(radiance, channels: int | None) -> np.ndarray:
    e = np.asarray(radiance, dtype=np.float64)
    if e.ndim == 2:
        e = e[..., None]
    if e.ndim != 3:
        raise InputError(f"radiance has shape {np.shape(radiance)}; give an (H, W, C) radiance map")
    check_finite("radiance", e)
    if e.size and e.min() < 0:
        raise InputError(f"radiance has negative values (min {e.min():.3g}); radiance must be ≥ 0")
    if channels is not None and e.shape[-1] != channels and channels != 1:
        raise InputError(f"radiance has {e.shape[-1]} channels but the response has {channels}; "
                         "give one curve per channel (or a one-channel response)")
    return e


def _check_times(times) -> np.ndarray:
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if t.size == 0:
        raise InputError("times is empty; give one exposure time per image (see bracket_times)")
    if not np.all(np.isfinite(t)) or np.any(t <= 0):
        raise InputError(f"times must be positive seconds; got {t.tolist()}")
    return t


def _check_nonnegative(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise InputError(f"{name}={value}; give a finite value ≥ 0")
    return value


def _electrons(rng: np.random.Generator, mean: np.ndarray, read_noise: float, poisson: bool) -> np.ndarray:
    if poisson:
        e = rng.poisson(mean).astype(np.float64)
    else:  # Gaussian approximation of the Poisson count, good once the mean is ≳ 10 electrons
        e = mean + np.sqrt(mean) * rng.standard_normal(mean.shape)
    if read_noise > 0:
        e += read_noise * rng.standard_normal(mean.shape)
    return e


def simulate_bracket(radiance: np.ndarray, times: Sequence[float] | np.ndarray, response: Response, *,
                     bit_depth: int | None = None, full_well: float | None = None,
                     read_noise: float = 0.0, code_noise: float = 0.0, poisson: bool = True,
                     noisy_clipping: bool = False, seed: int = 0) -> Stack:
    """Photograph ``radiance`` with exposure times ``times`` through ``response`` (module doc).

    Args:
        radiance: ``(H, W, C)`` scene radiance E ≥ 0, in the relative units of
            the response (``E·Δt = exp(g(z))`` at code z).
        times: exposure times Δt, seconds.
        response: the camera's curve; its bit depth is the stack's.
        bit_depth: if given, must equal ``response.bit_depth`` (a check).
        full_well: electrons at the saturation exposure ``X_sat``; enables
            photon shot noise. None: noiseless photon counts.
        read_noise: read noise σ_r in electrons (needs ``full_well``).
        code_noise: σ_z of Gaussian noise added in code units before
            quantisation (0.5 = half a code); saturated pixels (at or past the
            top code) read the top code exactly, as a camera clips after its noise.
        noisy_clipping: give saturated pixels the code noise too (a camera whose
            white level lies above its clip: clipped highlights read noisy codes
            just below white, which bias the top codes of every estimator).
        poisson: exact Poisson shot noise, else its Gaussian approximation.
        seed: seed of the NumPy generator.

    Returns:
        A :class:`~irradiance.Stack` of uint8 (≤ 8 bits) or uint16 codes with the
        response's channel names.
    """
    if not isinstance(response, Response):
        raise InputError(f"response must be an irradiance.Response; got {type(response).__name__}")
    if bit_depth is not None and bit_depth != response.bit_depth:
        raise InputError(f"bit_depth={bit_depth} but the response is {response.bit_depth}-bit; "
                         "build the response for the bit depth you want to simulate")
    e = _check_radiance(radiance, response.channel_count)
    t = _check_times(times)
    read_noise = _check_nonnegative("read_noise", read_noise)
    code_noise = _check_nonnegative("code_noise", code_noise)
    if full_well is not None:
        full_well = float(full_well)
        if not math.isfinite(full_well) or full_well <= 0:
            raise InputError(f"full_well={full_well}; give the electrons at saturation (> 0) or None")
    elif read_noise > 0:
        raise InputError("read_noise is in electrons: give full_well (electrons at saturation) as well")

    levels = response.levels
    x_sat = np.exp(response.log_exposure[-1])  # (C,): saturation exposure of each channel
    rng = np.random.default_rng(seed)
    dtype = np.uint8 if response.bit_depth <= 8 else np.uint16
    images = np.empty((t.size,) + e.shape, dtype=dtype)
    for i, dt in enumerate(t):
        x = e * dt
        if full_well is not None:
            x = _electrons(rng, x * (full_well / x_sat), read_noise, poisson) * (x_sat / full_well)
        with np.errstate(divide="ignore"):
            log_x = np.where(x > 0, np.log(np.maximum(x, np.finfo(np.float64).tiny)), -np.inf)
        codes = response.forward(log_x)
        if code_noise > 0:
            # a saturated photosite reads the top code: the camera clips after its noise (RAW white
            # level, then the tone curve), so there is no noise below white on a clipped highlight
            saturated = (codes >= levels - 1) & (not noisy_clipping)
            codes = np.where(saturated, levels - 1, codes + code_noise * rng.standard_normal(codes.shape))
        images[i] = np.clip(np.floor(codes + 0.5), 0, levels - 1).astype(dtype)
    names = response.channels if response.channel_count == e.shape[-1] else None
    return Stack(images, t, response.bit_depth, channels=names)


def simulate_raw_bracket(radiance: np.ndarray, times: Sequence[float] | np.ndarray, *,
                         full_well: float = 10_000.0, read_noise: float = 5.0, bit_depth: int = 14,
                         poisson: bool = True, seed: int = 0) -> Stack:
    """A RAW-like linear bracket: ``X = clip(quantise(e / F), 0, 1)``, ``e`` as in the module doc.

    The exposure ``E·Δt = 1`` saturates the sensor (white). Values are
    quantised to ``bit_depth`` bits (the ADC) and returned as float32 in [0, 1]
    in a ``Stack(linear=True)``, like :func:`irradiance.load_stack` gives for RAW
    files (black level subtracted, then clipped at 0).
    """
    e = _check_radiance(radiance, None)
    t = _check_times(times)
    read_noise = _check_nonnegative("read_noise", read_noise)
    full_well = float(full_well)
    if not math.isfinite(full_well) or full_well <= 0:
        raise InputError(f"full_well={full_well}; give the electrons at saturation (> 0)")
    if isinstance(bit_depth, bool) or not isinstance(bit_depth, (int, np.integer)) or not 1 <= bit_depth <= 16:
        raise InputError(f"bit_depth={bit_depth!r}; give the ADC's bits, 1..16")
    rng = np.random.default_rng(seed)
    step = (1 << int(bit_depth)) - 1
    images = np.empty((t.size,) + e.shape, dtype=np.float32)
    for i, dt in enumerate(t):
        electrons = _electrons(rng, np.minimum(e * dt, 2.0) * full_well, read_noise, poisson)
        x = np.clip(np.floor(electrons / full_well * step + 0.5) / step, 0.0, 1.0)
        images[i] = x
    return Stack(images, t, int(bit_depth), linear=True)
