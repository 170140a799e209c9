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

**Layout.** The bracket is read once into one exposure-major *plane* per
channel, ``(J, P)`` codes (:func:`channel_planes`; ``stack.images`` is
``(N, H, W, C)``, so a plane is a strided copy of rows), and every pass below
runs over long contiguous rows of ``P`` pixels in blocks of
:data:`BLOCK_PIXELS` (the work units of :func:`fitting._debevec.parallel_map`):
the noise-floor histogram (:func:`plane_valid_range`), the runs of usable
exposures (:func:`plane_runs`) and the pools of the stratified sampling.
"""

from __future__ import annotations

import numpy as np

from irradiance import InputError

from ._debevec import BLOCK_PIXELS, hat_weight, parallel_map


def channel_planes(stack) -> tuple[list[np.ndarray], int]:
    """Per channel the ``(J, P)`` codes (exposure-major, C-contiguous) and the number of levels.

    uint8 up to 8 bits, else uint16. Linear RAW-like stacks (float in [0, 1])
    are quantised to ``2**bit_depth`` codes, as in :func:`pixel_codes`.
    """
    images = stack.images
    levels = 1 << int(stack.bit_depth)
    dtype = np.uint16 if levels > 256 else np.uint8
    n, h, w, c = images.shape
    flat = images.reshape(n, h * w, c)

    def plane(ch):
        z = flat[:, :, ch]
        if z.dtype.kind == "f":
            z = np.clip(np.rint(z * (levels - 1)), 0, levels - 1)
        return np.ascontiguousarray(z, dtype=dtype)

    return parallel_map(plane, range(c)), levels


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


def _blocks(p: int) -> list[tuple[int, int]]:
    return [(p0, min(p, p0 + BLOCK_PIXELS)) for p0 in range(0, max(p, 1), BLOCK_PIXELS)]


def _pair_histograms(plane: np.ndarray, levels: int, p0: int, p1: int):
    """Code-pair counts of consecutive exposures ``(Z_j, Z_{j+1})`` over pixels ``p0:p1``.

    Up to 256 levels the joint histogram (levels², int64); above, the two
    marginal splits ``[Z_{j+1} ≤ Z_j + 1]`` per ``Z_j`` and ``[Z_j ≥ Z_{j+1} − 1]`` per
    ``Z_{j+1}`` ((levels, 2) each).
    """
    a, b = plane[:-1, p0:p1], plane[1:, p0:p1]   # codes of exposure j and j + 1 (longer)
    if levels <= 256:
        joint = np.zeros(65536, np.int64)
        for c0 in range(0, p1 - p0, 8192):     # keys of a chunk stay in the L2 cache (2× bincount's speed)
            keys = (a[:, c0:c0 + 8192].astype(np.intp) << 8) | b[:, c0:c0 + 8192]   # a·256 + b
            np.add.at(joint, keys.reshape(-1), 1)
        return joint.reshape(256, 256)[:levels, :levels]
    a, b = a.reshape(-1).astype(np.int64), b.reshape(-1).astype(np.int64)
    up = np.bincount(2 * a + (b <= a + 1), minlength=2 * levels).reshape(levels, 2)
    dn = np.bincount(2 * b + (a >= b - 1), minlength=2 * levels).reshape(levels, 2)
    return up, dn


def _range_from_histograms(hist, levels: int, min_count: int) -> tuple[int, int]:
    z = np.arange(levels)
    low, high = z < levels // 4, z > 3 * levels // 4
    if levels <= 256:
        joint = hist
        cum_b = np.cumsum(joint, axis=1)          # Σ_{b' ≤ b} joint[a, b']
        total_up = cum_b[:, -1]
        stuck_up = cum_b[z, np.minimum(z + 1, levels - 1)]              # Z_{j+1} ≤ z + 1
        cum_a = np.cumsum(joint[::-1], axis=0)[::-1]  # Σ_{a' ≥ a} joint[a', b]
        total_dn = cum_a[0]
        stuck_dn = cum_a[np.maximum(z - 1, 0), z]                       # Z_j ≥ z − 1
    else:
        up, dn = hist
        total_up, stuck_up = up.sum(axis=1), up[:, 1]
        total_dn, stuck_dn = dn.sum(axis=1), dn[:, 1]
    lo, hi = 0, levels - 1
    floor = low & (total_up >= min_count) & (stuck_up > 0.5 * total_up)
    if floor.any():
        lo = int(np.flatnonzero(floor).max())
    sat = high & (total_dn >= min_count) & (stuck_dn > 0.5 * total_dn)
    if sat.any():
        hi = int(np.flatnonzero(sat).min())
    return lo, hi


def planes_valid_range(planes: list[np.ndarray], levels: int, *, min_count: int = 20
                       ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`valid_range` of per-channel ``(J, P)`` planes (blocks of pixels in parallel, exact integer sums)."""
    c = len(planes)
    lo = np.zeros(c, np.int64)
    hi = np.full(c, levels - 1, np.int64)
    j, p = planes[0].shape
    if j < 2:
        return lo, hi
    blocks = _blocks(p)
    tasks = [(ch, p0, p1) for ch in range(c) for p0, p1 in blocks]
    parts = parallel_map(lambda task: _pair_histograms(planes[task[0]], levels, task[1], task[2]), tasks)
    for ch in range(c):
        mine = parts[ch * len(blocks):(ch + 1) * len(blocks)]
        hist = (sum(mine[1:], mine[0]) if levels <= 256 else
                tuple(sum((m[k] for m in mine[1:]), mine[0][k]) for k in range(2)))
        lo[ch], hi[ch] = _range_from_histograms(hist, levels, min_count)
    return lo, hi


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

    ``codes`` is ``(P, J, C)`` (:func:`pixel_codes`); the solver itself calls
    :func:`planes_valid_range` on the exposure-major planes.
    """
    planes = [np.ascontiguousarray(codes[:, :, ch].T) for ch in range(codes.shape[2])]
    return planes_valid_range(planes, levels, min_count=min_count)


def code_interval(table: np.ndarray) -> tuple[int, int] | None:
    """``(a, b)`` when the codes of positive weight are exactly ``a ≤ z ≤ b``; None otherwise."""
    inside = np.flatnonzero(np.asarray(table) > 0)
    if inside.size and inside[-1] - inside[0] + 1 == inside.size:
        return int(inside[0]), int(inside[-1])
    return None


def plane_runs(plane: np.ndarray, table: np.ndarray, out=None, p0: int = 0, p1: int | None = None):
    """Per pixel ``(n, first, last)``: the number of exposures with weight ``table[z] > 0``, the
    first and the last of them (``first = J`` when ``n = 0``), over pixels ``p0:p1`` of a
    ``(J, P)`` plane, in exposure passes over contiguous rows (uint8 counts up to 255 exposures).

    ``out``: three (P,) arrays to write the slice ``p0:p1`` of (blocks run in parallel).
    """
    j, p = plane.shape
    p1 = p if p1 is None else p1
    small = np.uint8 if j < 256 else np.uint16
    if out is None:
        out = tuple(np.zeros(p, small) for _ in range(3))
    n, first, last = (o[p0:p1] for o in out)
    n[...] = 0
    first[...] = 0
    last[...] = 0
    interval = code_interval(table)
    positive = np.asarray(table) > 0
    m = p1 - p0
    seen = np.zeros(m, bool)
    col = np.empty(m, bool)
    shifted = np.empty(m, plane.dtype)
    for e in range(j):
        row = plane[e, p0:p1]
        if interval is None:
            np.take(positive, row, out=col)
        else:  # a ≤ z ≤ b as one unsigned compare: (z − a) mod 2^bits ≤ b − a
            np.subtract(row, plane.dtype.type(interval[0]), out=shifted)
            np.less_equal(shifted, plane.dtype.type(interval[1] - interval[0]), out=col)
        n += col
        seen |= col
        first += ~seen                   # exposures before the first weighted one
        np.copyto(last, small(e), where=col)
    return out


def planes_runs(planes: list[np.ndarray], tables: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`plane_runs` of every channel (``tables`` (C, levels)), blocks of pixels in parallel."""
    j, p = planes[0].shape
    small = np.uint8 if j < 256 else np.uint16
    outs = [tuple(np.zeros(p, small) for _ in range(3)) for _ in planes]
    tasks = [(ch, p0, p1) for ch in range(len(planes)) for p0, p1 in _blocks(p)]
    parallel_map(lambda t: plane_runs(planes[t[0]], tables[t[0]], outs[t[0]], t[1], t[2]), tasks)
    return outs


def weight_tables(lo: np.ndarray, hi: np.ndarray, levels: int) -> np.ndarray:
    """(C, levels) weights ``ω(z) = w(z)²`` for ``lo < z < hi`` per channel, else 0."""
    w2 = hat_weight(np, np.arange(levels, dtype=np.float64), levels) ** 2
    z = np.arange(levels)
    inside = (z[None, :] > np.asarray(lo)[:, None]) & (z[None, :] < np.asarray(hi)[:, None])
    return np.where(inside, w2[None, :], 0.0)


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

    def pool_codes(rows):
        return codes[rows].mean(axis=2), valid[rows].any(axis=2)

    return select_usable(usable, pool_codes, codes.shape[1], levels, samples, seed, bins=bins)


def check_samples(samples):
    if isinstance(samples, str):
        if samples != "all":
            raise InputError(f"samples={samples!r}; give 'all' or a positive number of pixels")
        return samples
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise InputError(f"samples={samples!r}; give 'all' or a positive number of pixels")
    return int(samples)


def select_usable(usable: np.ndarray, pool_codes, j: int, levels: int, samples, seed: int = 0,
                  *, bins: int = 64) -> np.ndarray:
    """:func:`select_pixels` given the sorted usable pixel indices and ``pool_codes(rows)`` →
    ``((U, J) channel-mean codes, (U, J) valid in any channel)`` of those rows."""
    samples = check_samples(samples)
    if isinstance(samples, str) or usable.size <= samples:
        return usable
    rng = np.random.default_rng(seed)
    pool = max(50 * int(samples), 20000)
    if usable.size > pool:  # stratify within a seeded random pool: O(pool·J), not O(P·J log P)
        usable = np.sort(rng.choice(usable, pool, replace=False))
    order = rng.permutation(usable.size)             # seeded random order of the usable pixels
    z, valid = pool_codes(usable)                    # (U, J) channel-mean code, valid in any channel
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


def select_from_planes(planes: list[np.ndarray], lo: np.ndarray, hi: np.ndarray, usable: np.ndarray,
                       levels: int, samples, seed: int = 0) -> np.ndarray:
    """:func:`select_pixels` on exposure-major planes: the same pixels, only the pool is gathered."""

    def pool_codes(rows):
        z = [np.take(plane, rows, axis=1) for plane in planes]       # C × (J, U)
        zc = np.stack([zz.T for zz in z], axis=2)                     # (U, J, C), as pixel_codes
        valid = np.zeros(zc.shape[:2], bool)
        for ch, zz in enumerate(z):
            valid |= ((zz > lo[ch]) & (zz < hi[ch])).T
        return zc.mean(axis=2), valid

    return select_usable(usable, pool_codes, planes[0].shape[0], levels, samples, seed)
