"""Merge an exposure bracket into a radiance map: :func:`merge`.

Code-value stacks (8–16 bit) are merged in the log domain, Debevec & Malik
(1997, Eq. 6)::

    ln E = Σ_i w(Z_i) (g(Z_i) − ln Δt_i) / Σ_i w(Z_i)

with the response ``g`` of a :class:`~irradiance.Response` and a weighting
function ``w`` on code values (hat, Gaussian or a noise model). RAW-like
stacks (``Stack.linear``) are merged in the linear domain with inverse-variance
weights from a shot + read noise model (Granados et al. 2010).

How it runs
-----------
For code stacks every term depends on one exposure's code only, so each
exposure ``i`` gets a lookup table over its codes and channels of pairs
``(w[z, c], w[z, c] · (g[z, c] − ln Δt_i))`` (float32, channel-major,
``(N, C·levels, 2)``), and the merge is one pass of table lookups and sums.
That pass is a single jitted XLA kernel (:func:`_kernel`): XLA fuses the N
gathers, the sums and the division into one loop over the elements, split
over the CPU cores, that reads each code once and writes ``log2 E`` once; a
second, vectorised kernel turns it into ``E = 2^r`` in place (:func:`_exp2`;
fused into the gather loop, XLA's scalar ``exp`` cost as much as the lookups). The stack is handed to XLA without
a copy when it is 64-byte aligned, so that XLA can alias it (an unaligned stack is
copied once: :func:`_aligned`; every pixel goes through the same kernel, so the
result does not depend on where the image lies in memory), and the result is
handed back without a copy (:class:`_HostBuffer`). The loop is
scalar (XLA does not vectorise gathers), about 1 ns per lookup per core, so it
runs at a few times the memory-bandwidth floor rather than at it.

Measured on the shared 2-core development machine for 12 MP × 7 exposures
(``python experiments/bench_merge.py``, warm medians; the machine was running
other jobs, load ≈ 9, so wall times are inflated and CPU times are the steadier
numbers): this kernel 1.05 s wall / 0.28 s CPU; the best NumPy version (row
chunks, ``np.take`` on complex64 pair tables with flattened channel offsets,
float accumulators, two threads) 4.9 s / 1.35 s, so the XLA kernel is kept;
OpenCV's ``MergeDebevec`` 10.9 s / 3.2 s; reading the stack once and writing
the output once 0.10 s / 0.028 s. Row-chunked variants of the kernel (dynamic
slices, a fixed chunk size) were slower. A kernel is compiled once per stack
shape; new responses, weights or times reuse it.

Pixels without a usable exposure
--------------------------------
A code ``z`` is usable when ``min_code ≤ z ≤ max_code``; every usable code has
a weight ≥ ``_WEIGHT_FLOOR`` (1e-8 of the largest). A pixel with no usable
exposure would give 0/0. Instead, the tables carry two tiny fallback weights
that are invisible next to any usable weight (float32 cannot resolve them):

* ``1e-20`` on the saturated codes (``z > max_code``) of the *shortest*
  exposure and on the black codes (``z < min_code``) of the *longest*: a pixel
  saturated everywhere gets ``g(Z_0) − ln Δt_0``, a lower bound on ln E (the
  shortest exposure was still saturated), and a pixel black everywhere gets
  ``g(Z_{N−1}) − ln Δt_{N−1}``, an upper bound (the longest exposure was still
  black; ``g(0)`` is half a code, see :mod:`irradiance.response`);
* ``1e-35`` on every other unusable code, so that even a pixel black in the
  short and saturated in the long exposures (only possible with gaps of many
  stops, or motion) gets the log-domain mean of its exposures.

The optional mask says which case a value is: 0 usable, 1 saturated in every
exposure (value is a lower bound), 2 black in every exposure (value is an upper
bound), 3 clipped at both ends (no bound). The result is never 0, NaN or Inf:
the inputs are checked so that ``|ln E| < 87`` (the float32 ``exp`` range).

References:
    P. E. Debevec, J. Malik. Recovering high dynamic range radiance maps from
    photographs. SIGGRAPH 1997 (Eq. 4 hat weight, Eq. 6 merge).
    M. A. Robertson, S. Borman, R. L. Stevenson. Estimation-theoretic approach to
    dynamic range enhancement using multiple exposures. J. Electronic Imaging
    12(2), 2003 (Gaussian weight, Eq. 11).
    K. Kirk, H. J. Andersen. Noise characterization of weighting schemes for
    combination of multiple exposures. BMVC 2006 (inverse-variance weights).
    M. Granados, B. Ajdin, M. Wand, C. Theobalt, H.-P. Seidel, H. P. A. Lensch.
    Optimal HDR reconstruction with linear digital cameras. CVPR 2010.
"""

from __future__ import annotations

import functools
import math
from typing import Literal

import numpy as np

from ._errors import InputError
from .response import Response
from .stack import Stack

__all__ = ["merge", "merge_weights", "MASK_VALID", "MASK_SATURATED", "MASK_BLACK", "MASK_CLIPPED_BOTH"]

MASK_VALID = 0
MASK_SATURATED = 1
MASK_BLACK = 2
MASK_CLIPPED_BOTH = 3

_WEIGHT_FLOOR = 1e-8     # smallest weight of a usable code, relative to the largest
_EPS_BOUND = 1e-20       # fallback weight: shortest exposure's saturated / longest's black codes
_EPS_ANY = 1e-35         # fallback weight of every other unusable code (still a float32 normal)
_LOG_LIMIT = 87.0        # exp(±87) is a finite, nonzero float32
_ALIGN = 64              # XLA CPU aliases host buffers aligned to 64 bytes

Weighting = Literal["hat", "gaussian", "noise"]


# ----------------------------------------------------------------------------
# Weights
# ----------------------------------------------------------------------------
def _code_range(levels: int, min_code: int | None, max_code: int | None,
                code_noise: float = 0.0) -> tuple[int, int]:
    """The usable codes ``[lo, hi]``.

    Defaults: ``1`` and ``levels − 2`` widened by ``ceil(3·code_noise)``: with
    additive noise σ (code units) a reading within 3σ of an end code may be a
    clipped value that noise moved off the end, so it is censored, not a
    measurement (found by ``experiments stability``: a noisy saturated scene
    otherwise merged up to 260× below its lower bound).
    """
    code_noise = float(code_noise)
    if not math.isfinite(code_noise) or code_noise < 0:
        raise InputError(f"code_noise={code_noise}; give the noise std in code units (≥ 0)")
    margin = math.ceil(3.0 * code_noise - 1e-9) if code_noise > 0 else 0
    lo = 1 + margin if min_code is None else min_code
    hi = levels - 2 - margin if max_code is None else max_code
    if min_code is None and max_code is None and lo > hi:
        raise InputError(f"code_noise={code_noise} censors every code of a {levels}-level stack; "
                         "give a smaller noise or explicit min_code/max_code")
    for name, v in (("min_code", lo), ("max_code", hi)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v < levels:
            raise InputError(f"{name}={v!r}; give a code value 0..{levels - 1}")
    if lo > hi:
        raise InputError(f"min_code={lo} > max_code={hi}; no code would be usable")
    return int(lo), int(hi)


def merge_weights(response: Response, weighting: Weighting = "hat", *, min_code: int | None = None,
                  max_code: int | None = None, code_noise: float = 0.0,
                  full_well: float | None = None) -> np.ndarray:
    """The weight ``w(z)`` of every code and channel, ``(levels, C)`` float64, largest 1.

    Zero outside ``[min_code, max_code]`` (defaults 1 and ``levels − 2``: black
    and saturated codes excluded); inside, at least 1e-8.

    * ``"hat"`` (Debevec & Malik 1997, Eq. 4): ``w = min(z − Z_min, Z_max − z)``
      with ``Z_min = min_code − 1``, ``Z_max = max_code + 1`` (for 8 bits and the
      default range exactly their ``Z_min = 0``, ``Z_max = 255``).
    * ``"gaussian"`` (Robertson et al. 2003, Eq. 11):
      ``w = exp(−4 (z − z_c)² / h²)``, ``z_c = (Z_min + Z_max)/2``,
      ``h = (Z_max − Z_min)/2`` (their 127.5 for 8 bits).
    * ``"noise"``: inverse variance of the log-exposure estimate ``g(Z)``
      (Kirk & Andersen 2006), first-order error propagation through the curve::

          Var[ln X](z) = g'(z)² (σ_z² + 1/12) + X_sat / (F · X(z))

      where ``σ_z = code_noise`` is the additive noise in code units, 1/12 the
      variance of uniform quantisation, ``X(z) = exp(g(z))`` the exposure of
      the code, ``X_sat = exp(g(levels − 1))`` and ``F = full_well`` the
      electrons collected at saturation (shot noise; ``None`` drops the term).
      ``g'`` is the central difference of the curve's monotone envelope,
      floored at a tenth of its median positive slope (a flat run would
      otherwise claim infinite precision). The same variance holds for every
      exposure (``ln Δt`` is exact), so the weight depends on the code only.
      Mitsunaga & Nayar's (1999) SNR weight ``f/f'`` is the square root of the
      code-noise part.
    """
    levels = response.levels
    lo, hi = _code_range(levels, min_code, max_code)
    z = np.arange(levels, dtype=np.float64)
    channels = response.channel_count
    if weighting == "hat":
        w = np.minimum(z - (lo - 1), (hi + 1) - z)
        w = np.repeat(w[:, None], channels, axis=1)
    elif weighting == "gaussian":
        centre = 0.5 * ((lo - 1) + (hi + 1))
        half = 0.5 * ((hi + 1) - (lo - 1))
        w = np.exp(-4.0 * ((z - centre) / half) ** 2)
        w = np.repeat(w[:, None], channels, axis=1)
    elif weighting == "noise":
        code_noise = float(code_noise)
        if not math.isfinite(code_noise) or code_noise < 0:
            raise InputError(f"code_noise={code_noise}; give the noise std in code units (≥ 0)")
        g = np.maximum.accumulate(response.log_exposure, axis=0)
        slope = np.gradient(g, axis=0)
        for c in range(channels):
            positive = slope[:, c][slope[:, c] > 0]
            floor = 0.1 * np.median(positive) if positive.size else 1.0
            slope[:, c] = np.maximum(slope[:, c], floor)
        variance = slope ** 2 * (code_noise ** 2 + 1.0 / 12.0)
        if full_well is not None:
            full_well = float(full_well)
            if not math.isfinite(full_well) or full_well <= 0:
                raise InputError(f"full_well={full_well}; give the electrons at saturation (> 0) or None")
            variance = variance + np.exp(g[-1] - g) / full_well
        w = 1.0 / variance
    else:
        raise InputError(f"weighting={weighting!r}; choose 'hat', 'gaussian' or 'noise'")
    usable = (z >= lo) & (z <= hi)
    w = np.where(usable[:, None], w, 0.0)
    w = w / w.max(axis=0, keepdims=True)
    return np.where(usable[:, None], np.maximum(w, _WEIGHT_FLOOR), 0.0)


def _tables(stack: Stack, response: Response, weights: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Per-exposure lookup tables ``(N, C·levels, 2)`` float32: ``(w, w·(g − ln Δt)/ln 2)``, channel-major.

    The numerator is in log2 units so that the kernel ends with ``2^r``
    (:func:`_exp2`), computed from float64 values: no extra rounding.
    """
    n, levels = stack.count, response.levels
    channels = stack.shape[-1]
    g = response.log_exposure
    if g.shape[1] == 1 and channels > 1:
        g = np.repeat(g, channels, axis=1)
        weights = np.repeat(weights, channels, axis=1)
    z = np.arange(levels)
    out = np.empty((n, channels, levels, 2), dtype=np.float64)
    for i in range(n):
        w = weights.copy()
        fallback = np.where((z < lo) | (z > hi), _EPS_ANY, 0.0)
        if i == 0:
            fallback = np.where(z > hi, _EPS_BOUND, fallback)
        if i == n - 1:
            fallback = np.where(z < lo, _EPS_BOUND, fallback)
        if n == 1:
            fallback = np.where((z > hi) | (z < lo), _EPS_BOUND, 0.0)
        w = w + fallback[:, None]
        out[i, :, :, 0] = w.T
        out[i, :, :, 1] = (w * (g - stack.log_times[i]) / math.log(2.0)).T
    return out.reshape(n, channels * levels, 2).astype(np.float32)


# ----------------------------------------------------------------------------
# The fused kernel
# ----------------------------------------------------------------------------
def _exposure_codes(codes, n: int, m: int):
    """Exposure ``i``'s codes for output elements ``0 … m − 1``: ``codes[i·m : (i+1)·m]``."""
    return [codes[i * m:(i + 1) * m] for i in range(n)]


# 2^f = exp(f ln 2) on f ∈ [−1/2, 1/2]: Taylor coefficients (ln 2)^k / k!, k ≤ 7. The truncation
# error (ln 2 / 2)^8 / 8! ≈ 5e-9 is below float32 rounding (6e-8).
_EXP2_COEFFICIENTS = tuple(math.log(2.0) ** k / math.factorial(k) for k in range(8))


def _exp2(r):
    """``2^r`` for float32 ``|r| < 125.5`` (a normal float32), ≲ 1e-7 relative error.

    Written out (round to the nearest integer n, polynomial for 2^(r − n), n
    into the exponent bits) because XLA:CPU's ``exp`` does not vectorise and
    took as long as all the table lookups; this loop does.
    """
    import jax
    import jax.numpy as jnp

    n = jnp.floor(r + 0.5)
    f = r - n
    p = jnp.float32(_EXP2_COEFFICIENTS[-1])
    for c in _EXP2_COEFFICIENTS[-2::-1]:
        p = p * f + jnp.float32(c)
    scale = jax.lax.bitcast_convert_type((n.astype(jnp.int32) + 127) << 23, jnp.float32)
    return p * scale


@functools.lru_cache(maxsize=None)
def _exp2_kernel():
    """Jitted in-place ``2^r`` (the input buffer is donated and becomes the output)."""
    import jax

    return jax.jit(_exp2, donate_argnums=0)


@functools.lru_cache(maxsize=None)
def _kernel(n: int, m: int, channels: int, levels: int):
    """Jitted ``log2 E`` of ``n`` exposures of ``m`` elements each (one fused XLA loop).

    The ``2^r`` is a second kernel (:func:`_exp2_kernel`, in place): fused into
    this scalar gather loop it would not vectorise. Compiled once per shape; the
    tables are arguments, so new responses, weights or times do not retrace.
    """
    import jax
    import jax.numpy as jnp

    def kernel(codes, tables):
        offsets = jnp.arange(channels, dtype=jnp.int32) * levels
        acc = None
        for i, z in enumerate(_exposure_codes(codes, n, m)):
            index = z.reshape(-1, channels).astype(jnp.int32) + offsets
            pair = tables[i].at[index].get(mode="promise_in_bounds")  # codes < levels: Stack checks
            acc = pair if acc is None else acc + pair
        return acc[..., 1] / acc[..., 0]

    return jax.jit(kernel)


@functools.lru_cache(maxsize=None)
def _mask_kernel(n: int, m: int):
    """Jitted mask (module doc) from the codes alone: usable ⇔ some code in [lo, hi].

    A separate kernel: returned from the merge kernel as a second output it
    would make XLA materialise the gathered tables instead of fusing them.
    """
    import jax
    import jax.numpy as jnp

    def kernel(codes, lo, hi):
        exposures = _exposure_codes(codes, n, m)
        usable = functools.reduce(jnp.logical_or, [(z >= lo) & (z <= hi) for z in exposures])
        mask = jnp.where(usable, MASK_VALID,
                         jnp.where(exposures[0] > hi, MASK_SATURATED,
                                   jnp.where(exposures[-1] < lo, MASK_BLACK, MASK_CLIPPED_BOTH)))
        return mask.astype(jnp.uint8)

    return jax.jit(kernel)


class _HostBuffer:
    """A CPU ``jax.Array``'s buffer as a writable NumPy array, without a copy.

    ``np.asarray(jax_array)`` is read-only; copying a 24 MP × 3 float32 result
    costs about as much as a fifth of the merge. The array is a fresh output of
    our kernel that nothing else references; the wrapper (the NumPy array's
    ``base``) keeps it alive.
    """

    def __init__(self, array) -> None:
        array.block_until_ready()
        self._array = array
        self.__array_interface__ = {
            "shape": tuple(array.shape), "typestr": np.dtype(array.dtype).str,
            "data": (array.unsafe_buffer_pointer(), False), "version": 3,
        }


def _aligned(flat: np.ndarray) -> np.ndarray:
    """``flat`` itself when it starts on an :data:`_ALIGN`-byte boundary, else an aligned copy.

    XLA aliases an aligned host buffer without a copy. An unaligned one used to have its first
    elements merged by a NumPy formula (float64 ``exp2``) and the rest by the kernel (float32
    polynomial): which pixels got which, and so the result's last bits, depended on where the
    allocator put the image. Every pixel now goes through the kernel.
    """
    if flat.ctypes.data % _ALIGN == 0:
        return flat
    raw = np.empty(flat.nbytes + _ALIGN, np.uint8)
    offset = (-raw.ctypes.data) % _ALIGN
    out = raw[offset: offset + flat.nbytes].view(flat.dtype)
    out[:] = flat
    return out


def _merge_codes(images: np.ndarray, tables: np.ndarray, lo: int, hi: int, with_mask: bool):
    import jax

    n, h, w, channels = images.shape
    m = h * w * channels
    flat = _aligned(np.ascontiguousarray(images).reshape(-1))
    levels = tables.shape[1] // channels
    try:
        device = jax.devices("cpu")[0]  # the stack is in host memory: merge it there
    except RuntimeError:  # JAX_PLATFORMS without cpu: use the default device (copies)
        device = jax.devices()[0]
    codes = jax.device_put(flat, device)  # aliases the NumPy buffer (aligned, CPU)
    log2_radiance = _kernel(n, m, channels, levels)(codes, jax.device_put(tables, device))
    to_numpy = (lambda a: np.asarray(_HostBuffer(a))) if device.platform == "cpu" else np.array
    radiance = to_numpy(_exp2_kernel()(log2_radiance)).reshape(h, w, channels)
    if not with_mask:
        return radiance
    mask = to_numpy(_mask_kernel(n, m)(codes, np.int32(lo), np.int32(hi))).reshape(h, w, channels)
    return radiance, mask


# ----------------------------------------------------------------------------
# RAW (linear) merge
# ----------------------------------------------------------------------------
def _merge_linear(stack: Stack, *, full_well: float, read_noise: float, saturation: float,
                  with_mask: bool, rows_per_chunk: int = 64):
    """Granados et al. (2010) style inverse-variance merge of linear values X_i ∈ [0, 1].

    ``E_i = X_i / Δt_i`` with ``Var[X_i] = X̂_i / F + (σ_r / F)²`` (shot noise of
    ``F·X̂`` electrons, read noise ``σ_r`` electrons), ``w_i = Δt_i² / Var[X_i]``,
    ``E = Σ w_i E_i / Σ w_i`` over the unclipped ``X_i < saturation``. The
    variance is evaluated at the merged estimate ``X̂_i = E·Δt_i`` (a second
    pass, as Granados et al. recommend: weights from the noisy X_i would
    favour values that happened to come out low), starting from ``X̂_i = X_i``.
    """
    images, times = stack.images, stack.times
    n, h, w, c = images.shape
    floor_step = max(read_noise / full_well, 0.5 / (1 << stack.bit_depth))
    floor = floor_step / times[-1]  # one noise σ (or half an ADC step) in the longest exposure
    radiance = np.empty((h, w, c), dtype=np.float32)
    mask = np.zeros((h, w, c), dtype=np.uint8) if with_mask else None
    t = times.astype(np.float32)[:, None, None, None]
    read_var = np.float32((read_noise / full_well) ** 2)
    for r0 in range(0, h, rows_per_chunk):
        x = images[:, r0:r0 + rows_per_chunk]
        usable = x < saturation
        estimate_x = np.maximum(x, 0.0)
        e = None
        for _ in range(2):
            var = estimate_x / np.float32(full_well) + read_var
            var = np.maximum(var, np.float32(floor_step ** 2))
            wgt = np.where(usable, t * t / var, 0.0).astype(np.float32)
            den = wgt.sum(axis=0)
            num = (wgt * (x / t)).sum(axis=0)
            e = num / np.where(den > 0, den, 1.0)
            estimate_x = np.clip(np.maximum(e, floor)[None] * t, 0.0, saturation)
        saturated = den <= 0
        e = np.where(saturated, x[0] / np.float32(times[0]), e)  # lower bound from the shortest exposure
        black = ~saturated & (e < floor)
        e = np.where(black, np.float32(floor), e)
        radiance[r0:r0 + rows_per_chunk] = e
        if with_mask:
            mask[r0:r0 + rows_per_chunk] = np.where(saturated, MASK_SATURATED,
                                                    np.where(black, MASK_BLACK, MASK_VALID))
    return (radiance, mask) if with_mask else radiance


# ----------------------------------------------------------------------------
# Public entry point
# ----------------------------------------------------------------------------
def merge(stack: Stack, response: Response | None = None, *, weighting: Weighting = "hat",
          min_code: int | None = None, max_code: int | None = None, code_noise: float = 0.0,
          full_well: float | None = None, read_noise: float = 0.0, saturation: float = 0.98,
          return_mask: bool = False):
    """Merge a bracket into a radiance map ``E`` (relative units), ``(H, W, C)`` float32.

    Code stacks: Debevec & Malik (1997, Eq. 6),
    ``ln E = Σ_i w(Z_i)(g(Z_i) − ln Δt_i) / Σ_i w(Z_i)``, evaluated as
    per-exposure lookup tables in one fused pass (module doc). RAW-like stacks
    (``stack.linear``): inverse-variance merge of the linear values
    (:func:`_merge_linear`, Granados et al. 2010); ``response`` must be None.

    Args:
        stack: the bracket.
        response: its curve; same bit depth as the stack, one channel per stack
            channel (or one channel used for all).
        weighting: ``"hat"``, ``"gaussian"`` or ``"noise"`` (formulas in
            :func:`merge_weights`). Linear stacks always use the noise model.
        min_code, max_code: usable code range (defaults 1 and ``levels − 2``,
            each moved inwards by ``ceil(3·code_noise)``): codes outside it
            are black (noise floor) or saturated and excluded.
        code_noise: σ of additive noise in code units: widens the censored
            ends (above) and enters the ``"noise"`` weights.
        full_well: electrons at saturation (``"noise"`` weights; for linear
            stacks default 10 000).
        read_noise: read noise in electrons (linear stacks).
        saturation: linear value from which a RAW sample counts as clipped
            (0.98 of white: sensors leave linearity just below full well).
        return_mask: also return the ``(H, W, C)`` uint8 mask: 0 usable,
            1 saturated in every exposure (the value is a lower bound from the
            shortest exposure), 2 black in every exposure (an upper bound from
            the longest; for RAW: below one noise σ of the longest exposure),
            3 black in the short and saturated in the long exposures.

    Returns:
        ``radiance`` or ``(radiance, mask)``. Never 0, NaN or Inf.

    Raises:
        InputError: bit depth or channel count of ``response`` and ``stack``
            differ, a bad option, or values that would leave float32 range.
    """
    if not isinstance(stack, Stack):
        raise InputError(f"stack must be an irradiance.Stack; got {type(stack).__name__}")
    if stack.linear:
        if response is not None:
            raise InputError("stack is linear (RAW): merge it without a response (response=None)")
        full_well = 10_000.0 if full_well is None else float(full_well)
        read_noise = float(read_noise)
        saturation = float(saturation)
        if not math.isfinite(full_well) or full_well <= 0:
            raise InputError(f"full_well={full_well}; give the electrons at saturation (> 0)")
        if not math.isfinite(read_noise) or read_noise < 0:
            raise InputError(f"read_noise={read_noise}; give the read noise in electrons (≥ 0)")
        if not 0 < saturation <= 1:
            raise InputError(f"saturation={saturation}; give the clipping level as a fraction of white (0, 1]")
        return _merge_linear(stack, full_well=full_well, read_noise=read_noise, saturation=saturation,
                             with_mask=return_mask)
    if not isinstance(response, Response):
        raise InputError("merge needs the stack's response (an irradiance.Response); "
                         "recover one with fitting.recover_response")
    if response.bit_depth != stack.bit_depth:
        raise InputError(f"response is {response.bit_depth}-bit but the stack is {stack.bit_depth}-bit; "
                         "use a response recovered for this bit depth")
    channels = stack.shape[-1]
    if response.channel_count not in (1, channels):
        raise InputError(f"response has {response.channel_count} channels {response.channels} but the "
                         f"stack has {channels}; give one curve per stack channel (or a single curve)")
    lo, hi = _code_range(response.levels, min_code, max_code, code_noise)
    g = response.log_exposure
    worst = float(np.max(np.abs(g))) + float(np.max(np.abs(stack.log_times)))
    if worst >= _LOG_LIMIT:
        raise InputError(f"|g(z) − ln Δt| reaches {worst:.1f}, beyond float32 range (±{_LOG_LIMIT:g}); "
                         "give times in seconds and an anchored response (g(z_mid) = 0)")
    weights = merge_weights(response, weighting, min_code=lo, max_code=hi, code_noise=code_noise,
                            full_well=full_well)
    tables = _tables(stack, response, weights, lo, hi)
    return _merge_codes(stack.images, tables, lo, hi, return_mask)
