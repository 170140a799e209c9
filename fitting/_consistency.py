"""Merging with a recovered response, and how well the merge agrees with its own data.

The *self-consistency residual* of a merged radiance map ``E`` is, for every
pixel ``i`` and exposure ``j`` that the merge used,
``r_ij = (g(Z_ij) − ln Δt_j − ln E_i) / ln 2`` (stops): how far exposure j's
reading, pushed back through the curve, lands from the merged value.

:func:`consistent_code_range` uses it to choose the codes a merge should use.
A code whose readings are *systematically* off — median residual more than
``tolerance`` stops from 0 — is one the curve does not explain: a black-level
pedestal or flare at the toe, clipping that noise spreads below the end code
at the shoulder (a saturated pixel's noisy readings land on 250–254 and look
valid), or a code the fit barely constrained. Noise alone leaves the median at
0, so the test is not fooled by noisy but unbiased codes. The merge range is
the widest run of codes around mid-grey, inside the calibrated range, whose
median residual stays within the tolerance in every channel (codes seen fewer
than ``min_count`` times are not judged).

Measured (``python -m experiments self_consistency``, results/self_consistency.md):
on brackets simulated through DoRF curve 80 over quarry_01 with 2 codes of
noise the merge is 0.054–0.056 ln RMS from the true radiance, against
0.071–0.072 over the calibrated range; with half a code of noise or none the
change is below 0.001 ln. On Memorial the range becomes 28–216 and the
hat-weighted self-consistency 0.041/0.040/0.065 stops (R/G/B), from
0.043/0.045/0.072.
"""

from __future__ import annotations

import math

import numpy as np

from irradiance import InputError

#: Largest |median residual| (stops) a code may show and stay in the merge range.
DEFAULT_TOLERANCE = 0.05

#: A code needs this many merged readings before its median residual is judged.
DEFAULT_MIN_COUNT = 50

#: The consistent range must keep at least this share of the calibrated codes, else the merge keeps them all.
MIN_KEPT_SHARE = 0.5

#: Residual histogram used for the per-code medians: this many bins over ±RESIDUAL_SPAN stops.
RESIDUAL_BINS = 1024
RESIDUAL_SPAN = 2.0

#: What the self-consistency numbers mean (printed in the summary's wording and stored in response.json).
SELF_CONSISTENCY_DEFINITION = (
    "r_ij = |g(Z_ij) - ln dt_j - ln E_i| / ln 2 (stops) of the merged radiance E over every (pixel i, "
    "exposure j) the merge used (codes in merge_code_range); 'median_stops' counts each such equation "
    "once, so it is dominated by the darkest usable codes, whose sensor noise sets it; "
    "'hat_weighted_median_stops' counts each equation with the merge's hat weight, i.e. as much as it "
    "counts in E_i (the residual of the merge itself)"
)


def calibrated_code_range(response) -> tuple[int, int] | tuple[None, None]:
    """Usable codes for :func:`irradiance.merge` from the response's diagnostics (one range for all channels).

    Prefers ``diagnostics["merge_code_range"]`` (written by :func:`merge_bracket`
    and the calibrate CLI), else the intersection of the per-channel
    ``code_range`` of the solve; ``(None, None)`` when neither is there.
    """
    chosen = response.diagnostics.get("merge_code_range")
    if isinstance(chosen, (list, tuple)) and len(chosen) == 2:
        return int(chosen[0]), int(chosen[1])
    ranges = response.diagnostics.get("code_range")
    if not isinstance(ranges, dict) or not ranges:
        return None, None
    lo = max(int(v[0]) for v in ranges.values())
    hi = min(int(v[1]) for v in ranges.values())
    return (lo, hi) if lo <= hi else (None, None)


def residuals(stack, response, radiance, ch: int) -> tuple[np.ndarray, np.ndarray]:
    """``(Z, r)``: channel ``ch``'s (N, P) codes and residuals in stops."""
    n = stack.count
    g = response.log_exposure[:, ch if response.channel_count > 1 else 0]
    z = stack.images[..., ch].reshape(n, -1)
    ln_e = np.log(radiance[..., ch].astype(np.float64).reshape(1, -1))
    return z, (g[z] - stack.log_times[:, None] - ln_e) / math.log(2.0)


def code_bias(stack, response, radiance, min_code: int, max_code: int, *,
              min_count: int = DEFAULT_MIN_COUNT) -> np.ndarray:
    """``(levels, C)`` median residual (stops) of the readings at each code in ``[min_code, max_code]``.

    NaN for codes outside the range or seen fewer than ``min_count`` times. The
    medians come from one histogram of (code, residual) pairs
    (:data:`RESIDUAL_BINS` bins over ±:data:`RESIDUAL_SPAN` stops, so ±0.004
    stops; residuals beyond the span count in the end bins), not a sort.
    """
    levels = response.levels
    channels = stack.shape[-1]
    out = np.full((levels, channels), np.nan)
    scale = RESIDUAL_BINS / (2.0 * RESIDUAL_SPAN)
    for ch in range(channels):
        z, r = residuals(stack, response, radiance, ch)
        use = (z >= min_code) & (z <= max_code)
        zs = z[use].astype(np.intp)
        bins = np.clip(((r[use] + RESIDUAL_SPAN) * scale).astype(np.intp), 0, RESIDUAL_BINS - 1)
        hist = np.bincount(zs * RESIDUAL_BINS + bins, minlength=levels * RESIDUAL_BINS)
        hist = hist.reshape(levels, RESIDUAL_BINS)
        count = hist.sum(axis=1)
        judged = count >= max(int(min_count), 1)
        cum = np.cumsum(hist, axis=1)
        median_bin = np.argmax(cum >= 0.5 * count[:, None], axis=1)
        centre = (median_bin + 0.5) / scale - RESIDUAL_SPAN
        out[judged, ch] = centre[judged]
    return out


def consistent_code_range(stack, response, radiance, min_code: int, max_code: int, *,
                          tolerance: float = DEFAULT_TOLERANCE, min_count: int = DEFAULT_MIN_COUNT
                          ) -> tuple[int, int]:
    """The widest run of codes around mid-grey whose median residual is within ``tolerance`` (module doc).

    ``radiance`` is a merge of ``stack`` over ``[min_code, max_code]``; the
    result lies inside that range and always contains ``levels // 2``.
    """
    tolerance = float(tolerance)
    if not math.isfinite(tolerance) or tolerance <= 0:
        raise InputError(f"tolerance={tolerance!r}; give the largest median residual in stops (> 0)")
    bias = code_bias(stack, response, radiance, min_code, max_code, min_count=min_count)
    bad = np.any(np.abs(np.nan_to_num(bias, nan=0.0)) > tolerance, axis=1)   # NaN: not judged
    mid = response.levels // 2
    lo = mid
    while lo - 1 >= min_code and not bad[lo - 1]:
        lo -= 1
    hi = mid
    while hi + 1 <= max_code and not bad[hi + 1]:
        hi += 1
    return lo, hi


def weighted_median(values: np.ndarray, weights: np.ndarray, *, bins: int = 1 << 14) -> float:
    """Exact weighted median (the smallest v with Σ_{values ≤ v} w ≥ ½ Σ w) without a full sort.

    One weighted histogram finds the bin that holds the half-weight point; only
    that bin's values are sorted.
    """
    lo, hi = float(values.min()), float(values.max())
    if hi <= lo:
        return lo
    scale = bins / (hi - lo)
    b = np.minimum(((values - lo) * scale).astype(np.intp), bins - 1)
    hist = np.bincount(b, weights, minlength=bins)
    cum = np.cumsum(hist)
    half = 0.5 * cum[-1]
    k = int(np.searchsorted(cum, half))
    inside = b == k
    v, w = values[inside], weights[inside]
    order = np.argsort(v, kind="stable")
    before = cum[k - 1] if k > 0 else 0.0
    pos = int(np.searchsorted(before + np.cumsum(w[order]), half))
    return float(v[order][min(pos, v.size - 1)])


def self_consistency(stack, response, radiance, min_code, max_code) -> tuple[dict, dict]:
    """Median ``|g(Z_ij) − ln Δt_j − ln E_i|`` in stops per channel over the equations the merge used.

    ``E_i`` is the merged radiance of pixel i, ``Z_ij`` its code in exposure j;
    the equations are every (pixel, exposure) whose code the merge gives a
    non-zero weight (``min_code ≤ Z ≤ max_code``). Returns ``(median,
    weighted)``: the plain median over those equations (a dark, noisy code
    counts as much as a mid-grey one), and the median weighted by the merge's
    hat weights, i.e. each equation counted as much as it counts in ``E_i``
    (the residual as the merge sees it).
    """
    from irradiance.merge import merge_weights

    weights = merge_weights(response, "hat", min_code=min_code, max_code=max_code)
    plain, weighted = {}, {}
    for ch, name in enumerate(response.channels):
        z, r = residuals(stack, response, radiance, ch)
        w = weights[:, ch][z]
        use = w > 0
        r = np.abs(r[use])
        if not r.size:
            plain[name] = weighted[name] = None
            continue
        plain[name] = float(np.median(r))
        weighted[name] = weighted_median(r, w[use])
    return plain, weighted


def merge_bracket(stack, response, *, tolerance: float | None = DEFAULT_TOLERANCE):
    """Merge ``stack`` with its recovered ``response`` over the codes the data support.

    ``irradiance.merge`` (hat weights) over :func:`calibrated_code_range`, then,
    unless ``tolerance`` is None, again over :func:`consistent_code_range` of that
    first merge — unless that range would keep fewer than :data:`MIN_KEPT_SHARE`
    of the calibrated codes (the curve itself disagrees with the data near
    mid-grey, e.g. one solved from a few hundred samples): then the calibrated
    range stays and ``info["note"]`` says why. Returns ``(radiance, info)``:
    ``info`` has ``merge_code_range`` ``[lo, hi]``, ``calibrated_code_range``
    and the ``tolerance``. A linear (RAW)
    stack is merged by inverse variance and needs no range.
    """
    import irradiance

    if stack.linear:
        return irradiance.merge(stack), {}
    lo, hi = calibrated_code_range(response)
    radiance = irradiance.merge(stack, response, min_code=lo, max_code=hi)
    lo, hi = (1, response.levels - 2) if lo is None else (lo, hi)
    info = {"calibrated_code_range": [int(lo), int(hi)], "tolerance_stops": tolerance}
    if tolerance is not None:
        lo2, hi2 = consistent_code_range(stack, response, radiance, lo, hi, tolerance=tolerance)
        if hi2 - lo2 + 1 < MIN_KEPT_SHARE * (hi - lo + 1):
            # the curve disagrees with its data around mid-grey itself (a sampled or mismatched
            # response): trimming would throw most codes away, so merge over the calibrated range
            info["note"] = (
                f"the response disagrees with this bracket by more than {tolerance:g} stops near mid-grey "
                f"(only codes {lo2}..{hi2} pass), so the merge keeps the calibrated range {lo}..{hi}; a "
                "curve solved from this bracket over every pixel (samples='all') with a flexible model "
                "(model='debevec') fits it closely")
        else:
            if (lo2, hi2) != (lo, hi):
                radiance = irradiance.merge(stack, response, min_code=lo2, max_code=hi2)
            lo, hi = lo2, hi2
    info["merge_code_range"] = [int(lo), int(hi)]
    return radiance, info
