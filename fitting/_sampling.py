"""Which pixels a response solve uses: usable pixels, stratified deterministic sampling.

A pixel is *usable* in a channel when at least two of its exposures have a
non-zero weight (a code strictly between the end codes): with one exposure its
``ln E`` absorbs the equation exactly and it carries no information about
``g``. ``samples="all"`` keeps every usable pixel.

For ``samples=n`` the choice is stratified over code values and exposures, so
rare codes (highlights, deep shadows) are represented as well as the common
ones: each (exposure, code bin) pair is a stratum, the usable pixels are put in
a seeded random order, each pixel gets the rank it has inside the strata it
belongs to (its minimum over exposures), and the ``n`` pixels of lowest rank
are taken (ties broken by the seeded order). This is a vectorised round robin
over strata: every stratum gives its first pixel before any gives its second.
Strata are filled from a seeded random pool of ``max(50·n, 20000)`` usable
pixels, so choosing 70 pixels of a 12 MP bracket does not sort every pixel.
The same stack, ``n`` and seed always give the same pixels.
"""

from __future__ import annotations

import numpy as np

from irradiance import InputError

from ._debevec import hat_weight


def pixel_codes(stack) -> tuple[np.ndarray, int]:
    """``(P, J, C)`` code values (int32) of every pixel and the number of levels.

    Linear RAW-like stacks (float in [0, 1]) are quantised to ``2**bit_depth``
    codes, so they are calibrated like any other bracket (with knots).
    """
    images = stack.images
    levels = 1 << int(stack.bit_depth)
    if images.dtype.kind == "f":
        images = np.clip(np.rint(images * (levels - 1)), 0, levels - 1)
    n, h, w, c = images.shape
    z = np.ascontiguousarray(np.moveaxis(images.reshape(n, h * w, c), 0, 1))
    return z.astype(np.uint16 if levels > 256 else np.uint8, copy=False), levels


def valid_range(codes: np.ndarray, levels: int, *, min_count: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Per channel ``(lo, hi)``: codes ``lo < z < hi`` carry signal; the rest are floor or saturation.

    Always ``lo ≥ 0`` and ``hi ≤ levels − 1`` (the end codes are clipped). A
    low code ``z < levels/4`` is also a *noise floor* code (a black-level
    pedestal or flare, e.g. codes 12–20 of the Memorial bracket) when most
    pixels that show it do not get brighter in the next longer exposure
    (``Z_{j+1} ≤ z + 1`` for more than half of them, at least ``min_count``
    samples); symmetrically a high code ``z > 3·levels/4`` is saturation when
    most pixels showing it do not get darker in the next shorter exposure.
    Brackets step by ≥ ½ stop, so a code that responds to light moves by more
    than one code between neighbouring exposures except at the deepest
    shadows, where the weight is negligible anyway.
    """
    p, j, c = codes.shape
    lo = np.zeros(c, np.int64)
    hi = np.full(c, levels - 1, np.int64)
    if j < 2:
        return lo, hi
    z = np.arange(levels)
    low, high = z < levels // 4, z > 3 * levels // 4
    for ch in range(c):
        zc = np.ascontiguousarray(codes[:, :, ch])
        a, b = zc[:, :-1], zc[:, 1:]          # codes of exposure j and j + 1 (longer)
        if levels <= 256:
            # one joint histogram of consecutive-exposure code pairs (levels² bins, memory speed)
            joint = np.bincount((a.astype(np.intp) * levels + b).ravel(),
                                minlength=levels * levels).reshape(levels, levels)
            cum_b = np.cumsum(joint, axis=1)          # Σ_{b' ≤ b} joint[a, b']
            total_up = cum_b[:, -1]
            stuck_up = cum_b[z, np.minimum(z + 1, levels - 1)]              # Z_{j+1} ≤ z + 1
            cum_a = np.cumsum(joint[::-1], axis=0)[::-1]  # Σ_{a' ≥ a} joint[a', b]
            total_dn = cum_a[0]
            stuck_dn = cum_a[np.maximum(z - 1, 0), z]                       # Z_j ≥ z − 1
        else:
            a, b = a.reshape(-1).astype(np.int64), b.reshape(-1).astype(np.int64)
            up = np.bincount(2 * a + (b <= a + 1), minlength=2 * levels).reshape(levels, 2)
            total_up, stuck_up = up.sum(axis=1), up[:, 1]
            dn = np.bincount(2 * b + (a >= b - 1), minlength=2 * levels).reshape(levels, 2)
            total_dn, stuck_dn = dn.sum(axis=1), dn[:, 1]
        floor = low & (total_up >= min_count) & (stuck_up > 0.5 * total_up)
        if floor.any():
            lo[ch] = int(np.flatnonzero(floor).max())
        sat = high & (total_dn >= min_count) & (stuck_dn > 0.5 * total_dn)
        if sat.any():
            hi[ch] = int(np.flatnonzero(sat).min())
    return lo, hi


def valid_entries(codes: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(P, J, C) True where ``lo < z < hi`` (per channel)."""
    return (codes > lo[None, None, :]) & (codes < hi[None, None, :])


def usable_mask(valid: np.ndarray) -> np.ndarray:
    """(P, C) True where the pixel has ≥ 2 valid exposures in that channel."""
    return valid.sum(axis=1) >= 2


def select_pixels(codes: np.ndarray, valid: np.ndarray, levels: int, samples, seed: int = 0,
                  *, bins: int = 64) -> np.ndarray:
    """Indices (sorted) of the pixels a solve uses (module doc); ``samples`` is ``"all"`` or an int ≥ 1."""
    usable = np.flatnonzero(usable_mask(valid).any(axis=1))
    if isinstance(samples, str):
        if samples != "all":
            raise InputError(f"samples={samples!r}; give 'all' or a positive number of pixels")
        return usable
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise InputError(f"samples={samples!r}; give 'all' or a positive number of pixels")
    if usable.size <= samples:
        return usable
    rng = np.random.default_rng(seed)
    pool = max(50 * int(samples), 20000)
    if usable.size > pool:  # stratify within a seeded random pool: O(pool·J), not O(P·J log P)
        usable = np.sort(rng.choice(usable, pool, replace=False))
    order = rng.permutation(usable.size)             # seeded random order of the usable pixels
    z = codes[usable].mean(axis=2)                   # (U, J) channel-mean code
    valid = valid[usable].any(axis=2)
    j = codes.shape[1]
    stratum = np.minimum((z * bins / levels).astype(np.int64), bins - 1) + bins * np.arange(j)[None, :]
    stratum = np.where(valid, stratum, -1)
    rank_of = np.empty(usable.size, np.int64)
    rank_of[order] = np.arange(usable.size)
    # rank of each (pixel, exposure) membership inside its stratum, in the seeded order
    pix, exp = np.nonzero(valid)
    keys = stratum[pix, exp]
    sort = np.lexsort((rank_of[pix], keys))
    keys_sorted = keys[sort]
    start = np.searchsorted(keys_sorted, keys_sorted, side="left")
    within = np.arange(keys_sorted.size) - start
    priority = np.full(usable.size, np.iinfo(np.int64).max)
    np.minimum.at(priority, pix[sort], within)
    chosen = np.lexsort((rank_of, priority))[: int(samples)]
    return np.sort(usable[chosen])
