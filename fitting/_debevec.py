"""Debevec & Malik (1997) response recovery as one exact linear least-squares solve.

The objective (Debevec & Malik 1997, Eq. 3), with ``g = Φ c`` in a basis of
``K`` coefficients (:mod:`fitting._knots`), per channel::

    O(c, x) = (1/N) Σ_ij ω_ij (φ(Z_ij)·c − x_i − t_j)²  +  λ cᵀ R c

with ``ω_ij = w(Z_ij)²`` (hat weight w, Eq. 4, peak 1, zero at both end
codes), ``x_i = ln E_i``, ``t_j = ln Δt_j``, ``N`` the number of data equations
with ``ω > 0`` (so λ does not change with the sample count), ``R`` the weighted
second-difference penalty of :meth:`Basis.smoothness_operator`, and the gauge
fixed by the anchor ``g(z_mid) = 0``. Debevec & Malik's own λ is ``λ·N``.

**Schur elimination of the per-pixel unknowns.** For fixed ``c`` each ``x_i``
is the weighted mean ``x_i = Σ_j ω_ij (φ_ij·c − t_j) / W_i``, ``W_i = Σ_j ω_ij``.
Substituting leaves a quadratic in ``c`` only::

    O(c) = cᵀ (H + λR) c − 2 hᵀ c + κ
    H = Σ_ij ω_ij φ_ij φ_ijᵀ − Σ_i s_i s_iᵀ / W_i,      s_i = Σ_j ω_ij φ_ij
    h = Σ_ij ω_ij t_j φ_ij − Σ_i (T_i / W_i) s_i,        T_i = Σ_j ω_ij t_j
    κ = Σ_ij ω_ij t_j² − Σ_i T_i² / W_i

(all divided by ``N``). ``H``, ``h`` and ``κ`` are sums over pixels, assembled
exactly in float64 NumPy by :func:`assemble` (any basis) and, for one unknown
per code, :func:`assemble_planes`: each pixel contributes only over its run of
``n_i`` weighted exposures (ω > 0; ~7–9 of Memorial's 16), and the cross terms
``ω_ij ω_ik / W_i`` of its exposure pairs are scattered into a code-pair
histogram, so the cost is ``O(Σ_i n_i² m²)`` for m non-zeros per code, then
``O(K³)`` for the solve, instead of the ``O((P·J)·(P + K)²)`` of a dense SVD of
the stacked system (Debevec & Malik's ``gsolve``, OpenCV). No JAX compile is
involved in the assembly; the K×K solve is one jitted lineax Cholesky (one
compile per K). :func:`_pair_sums` is the same statistics in JAX (pairwise
form), used by the differentiable :func:`debevec_curve`. Sums over pixels are
additive, which the cross-validation of :mod:`fitting._selection` uses: the
statistics of a fold are those of its pixels (:func:`assemble_planes` sums
per pixel label in one pass).

**Work units and determinism.** :func:`assemble_planes` splits the pixels into
fixed blocks of :data:`BLOCK_PIXELS`; each (channel, block) is one task with
its own accumulators, run on a small thread pool (:func:`parallel_map`; NumPy
releases the GIL in its loops), and the partial sums are added in block order.
The partition depends only on the data's shape, never on the thread count or
scheduling, so the result is bitwise the same on 1 or many threads.

**Gauge.** Both terms are invariant under ``c → c + α·1`` (the bases are
partitions of unity), so ``(H + λR)·1 = 0`` and ``1ᵀh = 0``. Solving
``(H + λR + σ a aᵀ) c = h`` with ``a = φ(z_mid)`` and any ``σ > 0`` gives
exactly the constrained minimiser with ``aᵀc = 0`` (multiply by ``1ᵀ``:
``σ (1ᵀa)(aᵀc) = 1ᵀh = 0``). The matrix is symmetric positive definite when
the data tie all codes together (or λ > 0 smooths over unobserved codes), so
one Cholesky solve (lineax) is exact; ``σ = tr(H + λR)/K`` keeps it well scaled.

**Precision.** Everything runs in float64 (the caller's x64 setting is
restored afterwards): ``H`` is a difference of two large positive sums whose
null vector must survive. λ from 1e-3 to 1e4 keeps the condition number below
~1e12 for the curves of :mod:`tests.test_recover_response`.

Reference: P. E. Debevec, J. Malik, "Recovering high dynamic range radiance
maps from photographs", SIGGRAPH 1997, Eqs. 2–4 and appendix ``gsolve``.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import scipy.linalg

from irradiance import InputError

from ._knots import Basis, basis_entries

__all__ = ["hat_weight", "assemble", "assemble_planes", "solve_normal", "debevec_curve", "NormalEquations"]

#: Pixels per work unit of the plane passes and the assembly (fixed: results never depend on threads).
BLOCK_PIXELS = 1 << 16
#: Exposure-pair entries scattered per call (keys and values of one chunk stay in the cache).
CHUNK_PAIRS = 1 << 17
#: Exposure pairs per assembly work unit (one accumulator each; units are added in order).
UNIT_PAIRS = 1 << 21
#: Threads of :func:`parallel_map` (``SONDA_THREADS`` overrides; 1 runs in the calling thread).
def _default_threads() -> int:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    try:
        return max(1, int(os.environ.get("SONDA_THREADS", "") or min(cores, 4)))
    except ValueError:
        return max(1, min(cores, 4))


THREADS = _default_threads()

_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def parallel_map(fn, items, *, threads: int | None = None) -> list:
    """``[fn(x) for x in items]`` on a shared thread pool, results in input order.

    For NumPy work that releases the GIL (ufunc loops, ``np.add.at``,
    ``bincount``, ``take``). Each item must own its outputs (no shared
    accumulators), so the results do not depend on scheduling; ``fn`` must
    not call :func:`parallel_map` itself.
    """
    global _pool
    items = list(items)
    threads = THREADS if threads is None else int(threads)
    if threads <= 1 or len(items) <= 1 or threading.current_thread().name.startswith("sonda-"):
        return [fn(x) for x in items]
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=THREADS, thread_name_prefix="sonda-")
    return list(_pool.map(fn, items))


def hat_weight(xp, codes, levels: int):
    """Debevec & Malik (1997, Eq. 4) hat ``w(z) = 1 − |2z/(levels−1) − 1|``: 1 at mid-grey, 0 at both ends."""
    return 1.0 - xp.abs(2.0 * codes / (levels - 1) - 1.0)


class NormalEquations:
    """Summed statistics ``(H, h, κ, N)`` of one channel (NumPy float64), additive over pixel sets."""

    def __init__(self, H, h, kappa, count):
        self.H = np.asarray(H, dtype=np.float64)
        self.h = np.asarray(h, dtype=np.float64)
        self.kappa = float(kappa)
        self.count = float(count)

    def __add__(self, other: "NormalEquations") -> "NormalEquations":
        return NormalEquations(self.H + other.H, self.h + other.h, self.kappa + other.kappa,
                               self.count + other.count)

    def __sub__(self, other: "NormalEquations") -> "NormalEquations":
        return NormalEquations(self.H - other.H, self.h - other.h, self.kappa - other.kappa,
                               self.count - other.count)

    def energy(self, c: np.ndarray) -> float:
        """``Σ ω r²`` of these pixels' data equations at coefficients ``c`` (x eliminated)."""
        return float(c @ self.H @ c - 2.0 * self.h @ c + self.kappa)


def _pairs(j: int) -> tuple[np.ndarray, np.ndarray]:
    """Exposure index pairs ``j < k`` (NumPy constants: no traced constant leaks)."""
    a, b = np.triu_indices(j, k=1)
    return a.astype(np.int32), b.astype(np.int32)


def _pair_sums(idx, val, omega, log_times, size: int, *, laplacian: bool = False):
    """Statistics ``(H, h, κ)`` (unnormalised) of a set of pixels, in the pairwise form.

    Eliminating ``x_i`` turns pixel i's data term into a sum over its exposure
    pairs (the weighted variance identity ``Σ_j ω_j (y_j − ȳ)² =
    Σ_{j<k} ω_j ω_k (y_j − y_k)² / W``)::

        Σ_{j<k} v_ijk (d_ijk·c − (t_j − t_k))²,   v = ω_ij ω_ik / W_i,   d = φ(Z_ij) − φ(Z_ik)

    so ``H = Σ v d dᵀ``, ``h = Σ v (t_j − t_k) d``, ``κ = Σ v (t_j − t_k)²``.
    ``d·1 = 0`` makes ``H·1 = 0`` hold term by term. With one unknown per code
    (``laplacian=True``), ``d = e_a − e_b`` and H is the Laplacian of the code
    co-occurrence graph: only the edge weights ``C_ab = Σ v`` are scattered (one
    add per pair, float32 is enough for a weight) and the diagonal is set to
    the row sums, so ``H·1 = 0`` holds exactly in floating point.

    idx, val: (P, J, m) basis entries; omega: (P, J) weights ω; log_times: (J,).
    """
    p, j, m = idx.shape
    ja, jb = _pairs(j)
    W = omega.sum(axis=1)
    safe = W > 0
    inv_w = jnp.where(safe, 1.0 / jnp.where(safe, W, 1.0), 0.0)
    v = omega[:, ja] * omega[:, jb] * inv_w[:, None]                  # (P, pairs)
    dt = (log_times[ja] - log_times[jb])[None, :]                     # (1, pairs)
    kappa = (v * dt * dt).sum()
    if laplacian:  # only the edge weights C (K, K); H, h and κ come from _direct_terms
        za, zb = idx[:, ja, 0], idx[:, jb, 0]
        edge = jax.ops.segment_sum(v.astype(jnp.float32).reshape(-1), (za * size + zb).reshape(-1),
                                   num_segments=size * size).reshape(size, size)
        return edge, jnp.zeros(size, val.dtype), jnp.zeros((), val.dtype)
    d_idx = jnp.concatenate([idx[:, ja], idx[:, jb]], axis=-1)       # (P, pairs, 2m)
    d_val = jnp.concatenate([val[:, ja], -val[:, jb]], axis=-1)
    hv = (v * dt)[..., None] * d_val
    h = jax.ops.segment_sum(hv.reshape(-1), d_idx.reshape(-1), num_segments=size)
    outer_idx = (d_idx[..., :, None] * size + d_idx[..., None, :]).reshape(-1)
    outer_val = (v[..., None, None] * d_val[..., :, None] * d_val[..., None, :]).reshape(-1)
    H = jax.ops.segment_sum(outer_val, outer_idx, num_segments=size * size).reshape(size, size)
    return H, h, kappa


def _runs(nz: np.ndarray):
    """Group the pixels by their number ``n`` of weighted exposures (``nz``: ω > 0), n ≥ 2.

    Yields ``(n, rows, cols)``: the pixels with n weighted exposures and their
    (rows, n) exposure indices in increasing order. Pixels with < 2 weighted
    exposures carry no information about ``g`` (their ``x_i`` absorbs the one
    equation) and are skipped: they contribute exactly zero.
    """
    p, j = nz.shape
    small = np.uint8 if j < 256 else np.intp
    # per-pixel count, first and last weighted exposure: J vector passes over the pixels
    # (a reduction along the short exposure axis would loop per pixel)
    n = np.zeros(p, small)
    first = np.full(p, j, small)
    last = np.zeros(p, small)
    nz_t = np.ascontiguousarray(nz.T)
    for e in range(j - 1, -1, -1):
        col = nz_t[e]
        n += col
        first[col] = e   # the last write (smallest e) wins
    for e in range(j):
        last[nz_t[e]] = e
    keep = np.flatnonzero(n >= 2)
    if keep.size == 0:
        return
    order = keep[np.argsort(n[keep], kind="stable")]   # radix sort of small counts
    counts = n[order]
    bounds = np.searchsorted(counts, np.arange(2, j + 2))
    for k in range(2, j + 1):
        rows = order[bounds[k - 2]:bounds[k - 1]]
        if rows.size == 0:
            continue
        # Usable exposures are almost always one contiguous run (codes grow with Δt):
        # then the columns are first + 0..k−1; otherwise take them from the mask.
        f = first[rows].astype(np.intp)
        cols = f[:, None] + np.arange(k)[None, :]
        broken = np.flatnonzero(last[rows].astype(np.intp) - f + 1 != k)
        if broken.size:
            cols[broken] = np.nonzero(nz[rows[broken]])[1].reshape(broken.size, k)
        yield k, rows, cols


def assemble(idx: np.ndarray, val: np.ndarray | None, omega: np.ndarray, log_times: np.ndarray,
             size: int, *, count: float | None = None) -> NormalEquations:
    """Normal equations of one channel's pixels; idx/val (P, J, m), omega (P, J) (zero entries allowed).

    ``val=None`` with ``m = 1`` means one unknown per code (``φ = e_idx``).

    Exact float64 assembly in NumPy, cost O(Σ_i n_i² m²) with ``n_i`` the
    number of weighted exposures of pixel i (not J): with ``s_ij = ω_ij/√W_i``
    and ``u_i = Σ_j ω_ij φ_ij``::

        H = Σ_ij ω_ij φ_ij φ_ijᵀ − Σ_i u_i u_iᵀ / W_i
          = Σ_ij ω_ij (1 − ω_ij/W_i) φ_ij φ_ijᵀ − Σ_i Σ_{j≠k} s_ij s_ik φ_ij φ_ikᵀ

    The cross terms are weighted histograms of basis-index pairs (np.bincount)
    over the exposure pairs of each pixel's run of weighted exposures only.
    With one unknown per code (m = 1, ``φ = e_Z``) H is the Laplacian of the
    code co-occurrence graph and its diagonal is set to the row sums of the
    edge weights, so ``H·1 = 0`` holds exactly in floating point. The right
    side is direct: ``h = Σ_ij ω_ij (t_j − T_i/W_i) φ_ij``, ``κ = Σ_ij ω_ij t_j²
    − Σ_i T_i²/W_i`` with ``T_i = Σ_j ω_ij t_j``.
    """
    idx = np.asarray(idx)
    omega = np.asarray(omega, dtype=np.float64)
    t = np.asarray(log_times, dtype=np.float64)
    p, j, m = idx.shape
    if count is None:
        count = float(np.count_nonzero(omega > 0))
    code_basis = m == 1 and (val is None or bool(np.all(np.asarray(val) == 1.0)))
    if not code_basis:
        val = np.asarray(val, dtype=np.float64)
    edges = np.zeros(size * size)
    h = np.zeros(size)
    kappa = 0.0
    diag_terms = np.zeros(size * size) if not code_basis else None
    for k, rows, cols in _runs(omega > 0):
        om = np.take_along_axis(omega[rows], cols, axis=1)              # (n_k, k)
        W = om.sum(axis=1)
        tk = t[cols]
        T = (om * tk).sum(axis=1)
        kappa += float((om * tk * tk).sum() - (T * T / W).sum())
        s = om / np.sqrt(W)[:, None]
        zi = np.take_along_axis(idx[rows], cols[:, :, None], axis=1).astype(np.intp)   # (n_k, k, m)
        coef = om * (tk - (T / W)[:, None])
        if code_basis:
            z = zi[:, :, 0]
            h += np.bincount(z.ravel(), coef.ravel(), minlength=size)
            zh = z * size
            for d in range(1, k):  # exposure pairs (j, j + d) of the run: slices, no gathers
                edges += np.bincount((zh[:, :-d] + z[:, d:]).ravel(), (s[:, :-d] * s[:, d:]).ravel(),
                                     minlength=size * size)
            continue
        v = np.take_along_axis(val[rows], cols[:, :, None], axis=1)                   # (n_k, k, m)
        h += np.bincount(zi.ravel(), (coef[:, :, None] * v).ravel(), minlength=size)
        # same-exposure terms ω (1 − ω/W) φ φᵀ
        self_w = (om * (1.0 - om / W[:, None]))[:, :, None, None] * v[:, :, :, None] * v[:, :, None, :]
        diag_terms += np.bincount((zi[:, :, :, None] * size + zi[:, :, None, :]).ravel(), self_w.ravel(),
                                  minlength=size * size)
        sv = s[:, :, None] * v
        for d in range(1, k):
            a_i, b_i = zi[:, :-d, :, None], zi[:, d:, None, :]
            edges += np.bincount((a_i * size + b_i).ravel(),
                                 (sv[:, :-d, :, None] * sv[:, d:, None, :]).ravel(), minlength=size * size)
    edges = edges.reshape(size, size)
    edges = edges + edges.T
    if code_basis:
        np.fill_diagonal(edges, 0.0)  # a pair of equal codes has d = e_a − e_a = 0
        H = np.diag(edges.sum(axis=1)) - edges  # H·1 = 0 exactly
    else:
        H = diag_terms.reshape(size, size) - edges
        H = 0.5 * (H + H.T)
    return NormalEquations(H, h, kappa, count)


def _run_groups(runs, j: int) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
    """Pixels of one channel grouped by their (first, last) weighted exposure (``j`` exposures).

    Returns the pixel order (grouped, increasing pixel index inside a group)
    and the groups as ``(first, last, start, end)`` slices of it, for pixels
    with ≥ 2 weighted exposures (the others carry no information on g).
    """
    n, first, last = runs
    # key first·J + last in the narrowest type (one radix pass for J ≤ 16); the sentinel of unusable
    # pixels is the largest key, never a real one (a run of ≥ 2 exposures has first < last)
    group_dtype = np.uint8 if j * j <= 256 else (np.uint16 if j < 256 else np.int64)
    unused = j * j - 1 if j * j <= 256 else int(np.iinfo(group_dtype).max)
    group = first.astype(group_dtype) * group_dtype(j) + last.astype(group_dtype)
    group[n < 2] = unused
    order = np.argsort(group, kind="stable")    # radix sort of small keys
    sorted_group = group[order]
    starts = np.flatnonzero(np.r_[True, sorted_group[1:] != sorted_group[:-1]])
    ends = np.r_[starts[1:], sorted_group.size]
    groups = []
    for g0, g1 in zip(starts.tolist(), ends.tolist()):
        code = int(sorted_group[g0])
        if code == unused:
            break
        f, l = divmod(code, j)
        groups.append((f, l, g0, g1))
    return order, groups


def _work_units(groups, *, unit_pairs: int) -> list[list[tuple[int, int, int, int]]]:
    """Split the groups' pixel slices into units of about ``unit_pairs`` exposure pairs each.

    Depends only on the data (never on the thread count): the unit sums are added in order.
    """
    units, current, filled = [], [], 0
    for f, l, g0, g1 in groups:
        k = l - f + 1
        per_pixel = k * (k - 1) // 2 + k
        while g0 < g1:
            take = min(g1 - g0, max(1, (unit_pairs - filled) // per_pixel))
            current.append((f, l, g0, g0 + take))
            filled += take * per_pixel
            g0 += take
            if filled >= unit_pairs:
                units.append(current)
                current, filled = [], 0
    if current:
        units.append(current)
    return units


def _unit_sums(plane, table, t, n, order, unit, labels, n_labels):
    """Unnormalised sums of one work unit (slices of grouped pixels of one channel), per label.

    Returns ``(acc, kappa, count, w_sum, w2_sum)``: ``acc`` holds the code-pair
    weights ``Σ_i [z_ij = a][z_ik = b]/W_i`` (j < k) of each label (``L²``
    each) followed by ``Σ_ij [z_ij = a](t_j − x̄_i)`` (``L`` each), ``x̄_i =
    T_i/W_i``; the code weights ``ω_a ω_b`` and ``ω_a`` are applied by the
    caller. A group's codes are one contiguous slice of exposure rows
    (``take`` of its pixel columns); zero-weight holes inside a run add exactly zero.
    """
    size = table.size
    j = plane.shape[0]
    pair_cells = n_labels * size * size
    acc = np.zeros(pair_cells + n_labels * size)
    kappa = np.zeros(n_labels)
    count = np.zeros(n_labels)
    w_sum = np.zeros(n_labels)
    w2_sum = np.zeros(n_labels)
    key_buf = np.empty(CHUNK_PAIRS + j * j, np.intp)
    val_buf = np.empty(CHUNK_PAIRS + j * j)
    for f, l, g0, g1 in unit:
        k = l - f + 1
        n_pairs = k * (k - 1) // 2
        per_chunk = max(1, CHUNK_PAIRS // n_pairs)
        t_run = t[f:l + 1, None]
        run_plane = plane[f:l + 1]
        for c0 in range(g0, g1, per_chunk):
            rows = order[c0:min(g1, c0 + per_chunk)]
            m = rows.size
            z = np.take(run_plane, rows, axis=1).astype(np.intp)       # (k, m) codes of the run
            om = table.take(z)                                           # ω_ij (0 at holes)
            W = om.sum(axis=0)
            omt = om * t_run
            T = omt.sum(axis=0)
            inv_w = 1.0 / W
            xbar = T * inv_w
            kap = (omt * t_run).sum(axis=0) - T * xbar                  # Σ_j ω t² − T²/W per pixel
            cnt = n[rows]                                                # weighted exposures
            if labels is None:
                kappa[0] += kap.sum()
                count[0] += cnt.sum(dtype=np.int64)
                w_sum[0] += W.sum()
                w2_sum[0] += (W * W).sum()
                zh = z * size
                h_keys = z + pair_cells
            else:
                li = labels[rows].astype(np.intp)
                kappa += np.bincount(li, kap, minlength=n_labels)
                count += np.bincount(li, cnt, minlength=n_labels)
                w_sum += np.bincount(li, W, minlength=n_labels)
                w2_sum += np.bincount(li, W * W, minlength=n_labels)
                zh = z * size + (li * (size * size))[None, :]
                h_keys = z + (pair_cells + li * size)[None, :]
            keys = key_buf[: n_pairs * m].reshape(n_pairs, m)
            vals = val_buf[: n_pairs * m].reshape(n_pairs, m)
            o = 0
            for d in range(1, k):  # exposure pairs (j, j + d) of the run: row slices, no gathers
                np.add(zh[:-d], z[d:], out=keys[o:o + k - d])
                o += k - d
            np.copyto(vals, inv_w[None, :])
            # 1-D index and value arrays of equal length: NumPy 2.4's np.add.at adds a broadcast
            # (lower-dimensional) value array only once per index row, not per element
            np.add.at(acc, key_buf[: n_pairs * m], val_buf[: n_pairs * m])   # Σ 1/W_i per code pair
            np.add.at(acc, h_keys.reshape(-1), (t_run - xbar).reshape(-1))   # Σ (t_j − x̄_i) per code
    return acc, kappa, count, w_sum, w2_sum


def assemble_planes(planes, tables, log_times, runs, *, labels=None, n_labels: int = 1,
                    threads: int | None = None):
    """Normal equations of every channel for one unknown per code, from exposure-major planes.

    ``planes``: per channel ``(J, P)`` codes; ``tables``: (C, L) weights, ``ω_ij
    = table[Z_ij]``; ``runs``: per channel ``(n, first, last)`` of
    :func:`fitting._sampling.plane_runs` (pixels with ``n < 2`` are skipped:
    unusable); ``labels``: optional (P,) ints in ``[0, n_labels)`` (folds).
    Exact float64, the same sums as :func:`assemble` with ``φ = e_Z`` (module doc)::

        C_ab = ω_a ω_b Σ_i Σ_{j<k} [Z_ij = a][Z_ik = b] / W_i,   H = diag(C1) − C   (C symmetrised)
        h_a  = ω_a Σ_ij [Z_ij = a] (t_j − T_i/W_i),        κ = Σ_i (Σ_j ω_ij t_j² − T_i²/W_i)

    so ``H·1 = 0`` holds exactly in floating point. Returns per channel a list
    (per label) of ``(NormalEquations, (Σ_i W_i, Σ_i W_i²))``. Work units:
    slices of about :data:`UNIT_PAIRS` exposure pairs of one channel's pixels
    grouped by run (:func:`_work_units`), added in order (module doc).
    """
    t = np.asarray(log_times, dtype=np.float64)
    tables = [np.asarray(tb, dtype=np.float64) for tb in tables]
    size = tables[0].size
    j = planes[0].shape[0]
    plans = parallel_map(lambda r: _run_groups(r, j), runs, threads=threads)
    units = [_work_units(groups, unit_pairs=UNIT_PAIRS) for _, groups in plans]
    tasks = [(ch, u) for ch in range(len(planes)) for u in range(len(units[ch]))]

    def work(task):
        ch, u = task
        return _unit_sums(planes[ch], tables[ch], t, runs[ch][0], plans[ch][0], units[ch][u], labels, n_labels)

    parts = parallel_map(work, tasks, threads=threads)
    empty = (np.zeros(n_labels * (size * size + size)),) + tuple(np.zeros(n_labels) for _ in range(4))
    out = []
    for ch in range(len(planes)):
        mine = [empty] + [part for (c, _), part in zip(tasks, parts) if c == ch]
        acc, kappa, count, w_sum, w2_sum = (functools.reduce(np.add, [m[i] for m in mine]) for i in range(5))
        pair = acc[: n_labels * size * size].reshape(n_labels, size, size)
        hsum = acc[n_labels * size * size:].reshape(n_labels, size)
        table = tables[ch]
        per_label = []
        for lbl in range(n_labels):
            edges = pair[lbl] * np.outer(table, table)
            edges = edges + edges.T
            np.fill_diagonal(edges, 0.0)  # a pair of equal codes has d = e_a − e_a = 0
            H = np.diag(edges.sum(axis=1)) - edges  # H·1 = 0 exactly
            eq = NormalEquations(H, table * hsum[lbl], float(kappa[lbl]), float(count[lbl]))
            per_label.append((eq, (float(w_sum[lbl]), float(w2_sum[lbl]))))
        out.append(per_label)
    return out


def assemble_codes(codes: np.ndarray, table: np.ndarray, usable: np.ndarray, log_times: np.ndarray
                   ) -> tuple[NormalEquations, tuple[float, float]]:
    """:func:`assemble` for one unknown per code, from (P, J) codes and a per-code weight table.

    ``ω_ij = table[Z_ij]`` where ``usable[i]``, else 0: the same numbers as
    ``assemble(codes[..., None], None, ω, log_times, levels)`` without building
    the (P, J) float weights (:func:`assemble_planes` on the transposed codes).
    Also returns ``(Σ_i W_i, Σ_i W_i²)`` for the Kish effective sample size.
    """
    from ._sampling import plane_runs

    plane = np.ascontiguousarray(np.asarray(codes).T)
    table = np.asarray(table, dtype=np.float64)
    runs = plane_runs(plane, table)
    runs[0][~np.asarray(usable, bool)] = 0
    ((eq, moments),), = assemble_planes([plane], [table], log_times, [runs])
    return eq, moments


@functools.lru_cache(maxsize=1)
def _openblas_controls() -> tuple:
    """``(get, set)`` thread-count functions of every OpenBLAS loaded in this process (Linux), cached."""
    import ctypes

    found = []
    try:
        with open("/proc/self/maps") as maps:
            paths = sorted({line.split()[-1] for line in maps if "openblas" in line.lower()})
    except OSError:
        return ()
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for prefix in ("scipy_openblas", "openblas"):
            for suffix in ("64_", ""):
                get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                put = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                if get is not None and put is not None:
                    found.append((get, put))
                    break
            else:
                continue
            break
    return tuple(found)


@contextlib.contextmanager
def single_blas_thread():
    """Run the enclosed small dense LAPACK calls (K ≤ a few hundred) on one OpenBLAS thread.

    Why: once JAX is imported, OpenBLAS's worker threads compete with XLA's and
    a 256×256 eigvalsh or Cholesky takes ~0.5 s of CPU instead of 4 ms (measured
    on the 2-core machine; ``OPENBLAS_NUM_THREADS=1`` gives the same 4 ms). The
    previous thread counts are restored on exit.
    """
    controls = _openblas_controls()
    previous = [get() for get, _ in controls]
    for _, put in controls:
        put(1)
    try:
        yield
    finally:
        for (_, put), n in zip(controls, previous):
            put(n)


class SolveError(InputError):
    """The bracket cannot determine the curve (singular system, no convergence).

    An :class:`irradiance.InputError` (the CLIs print it as one ``error:``
    line): the message says what to change in the data or the options.
    """


def _gauge_matrix(M, anchor):
    sigma = jnp.trace(M) / M.shape[0]
    return M + sigma * jnp.outer(anchor, anchor)


@jax.jit
def _cholesky_solve(M, rhs, anchor):
    A = _gauge_matrix(M, anchor)
    op = lx.MatrixLinearOperator(A, lx.positive_semidefinite_tag)
    sol = lx.linear_solve(op, rhs, solver=lx.Cholesky(), throw=False)
    return sol.value, sol.result == lx.RESULTS.successful


def solve_normal(eq: NormalEquations, R: np.ndarray, smoothness: float, anchor: np.ndarray,
                 *, what: str = "response") -> np.ndarray:
    """Minimise ``(cᵀHc − 2hᵀc + κ)/N + λ cᵀRc`` with ``aᵀc = 0``: one Cholesky solve (module doc)."""
    n = max(eq.count, 1.0)
    with jax.enable_x64(True), single_blas_thread():
        M = jnp.asarray(eq.H / n + smoothness * R)
        c, ok = _cholesky_solve(M, jnp.asarray(eq.h / n), jnp.asarray(anchor, jnp.float64))
        c = np.asarray(c)
    if not bool(ok) or not np.all(np.isfinite(c)):
        raise SolveError(
            f"the {what} system is singular: the data do not tie all code values together. "
            "Give a smoothness λ > 0, more exposures that overlap, or fewer knots"
        )
    return c - (anchor @ c)  # exact gauge: a·c = g(z_mid) = 0 (a basis of unit partition)


def condition_number(eq: NormalEquations, R: np.ndarray, smoothness: float, anchor: np.ndarray) -> float:
    """2-norm condition number of the gauge-fixed system matrix that :func:`solve_normal` factors."""
    n = max(eq.count, 1.0)
    M = eq.H / n + smoothness * R
    A = M + (np.trace(M) / M.shape[0]) * np.outer(anchor, anchor)
    # LAPACK divide and conquer (no JAX compile): a K×K symmetric eigenvalue problem
    with single_blas_thread():
        ev = scipy.linalg.eigvalsh(0.5 * (A + A.T), driver="evd")
    return float(ev[-1] / ev[0]) if ev[0] > 0 else math.inf


def effective_parameters(eq: NormalEquations, R: np.ndarray, smoothness: float, anchor: np.ndarray) -> float:
    """Degrees of freedom ``tr((H/N + λR + σaaᵀ)⁻¹ H/N)`` of the smoothed fit (model complexity)."""
    n = max(eq.count, 1.0)
    Hn = eq.H / n
    M = Hn + smoothness * R
    A = M + (np.trace(M) / M.shape[0]) * np.outer(anchor, anchor)
    with single_blas_thread():
        return float(np.trace(np.linalg.solve(A, Hn)))


# ----------------------------------------------------------------------------
# The functional core: differentiable end to end
# ----------------------------------------------------------------------------
def debevec_curve(codes, log_times, smoothness, *, levels: int = 256, knots: int | None = None,
                  weights=None):
    """Recovered ``g`` at every code, as a pure, differentiable JAX function.

    Solves the objective of the module doc for one channel with a linear-hat
    basis (``knots`` knots, default one per code), so that float ``codes`` are
    interpolated and ``jax.grad`` exists with respect to ``smoothness`` (λ),
    ``codes``, ``log_times`` and ``weights``. Gradients come from lineax's
    implicit differentiation of the linear solve (no unrolled iterations).

    Args:
        codes: ``(P, J)`` code values of P pixels in J exposures (float or int).
        log_times: ``(J,)`` ``ln Δt_j``.
        smoothness: λ (scalar, normalised as in the module doc).
        levels: number of code values (256 for 8 bits).
        knots: number of linear-hat knots (``levels`` if None).
        weights: ``(P, J)`` data weights ω (default the squared hat ``w(z)²``).

    Returns:
        ``(levels,)`` ``g(z)``, anchored ``g(levels // 2) = 0``.

    Precision: the caller's (use ``with jax.enable_x64(True)`` for float64).
    """
    codes = jnp.asarray(codes)
    codes = codes.astype(jnp.result_type(float)) if not jnp.issubdtype(codes.dtype, jnp.floating) else codes
    k = int(knots) if knots is not None else int(levels)
    basis = Basis("linear", int(levels), k)
    idx, val = basis_entries(jnp, basis, codes)
    omega = hat_weight(jnp, codes, levels) ** 2 if weights is None else jnp.asarray(weights)
    n = jnp.maximum(jnp.sum(omega > 0), 1).astype(val.dtype)
    H, h, _ = _pair_sums(idx, val, omega, jnp.asarray(log_times, val.dtype), k)
    R = jnp.asarray(basis.smoothness_operator(lambda u: hat_weight(np, u, levels)), val.dtype)
    M = 0.5 * (H + H.T) / n + smoothness * R
    a_idx, a_val = basis.entries(np.array([levels // 2]))
    anchor = jnp.zeros(k, val.dtype).at[jnp.asarray(a_idx[0])].add(jnp.asarray(a_val[0], val.dtype))
    A = _gauge_matrix(M, anchor)
    sol = lx.linear_solve(lx.MatrixLinearOperator(A, lx.positive_semidefinite_tag), h / n,
                          solver=lx.Cholesky())
    c = sol.value - anchor @ sol.value
    return jnp.asarray(basis.matrix(), val.dtype) @ c
