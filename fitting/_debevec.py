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

(all divided by ``N``). ``H``, ``h`` and ``κ`` are sums over pixels of their
exposure pairs (:func:`_pair_sums` gives the pairwise form that is assembled),
accumulated by scatter-adds (``segment_sum``): cost ``O(P·J²·m²)`` for P
pixels, J exposures and m non-zeros per code (the elimination couples every
pair of a pixel's exposures; with one unknown per code it is one add per
pair), then ``O(K³)`` for the solve, instead of the ``O((P·J)·(P + K)²)`` of a
dense SVD of the stacked system (Debevec & Malik's ``gsolve``, OpenCV). Sums over pixels are additive, which the
cross-validation of :mod:`fitting._selection` uses: the statistics of a fold
are those of its pixels.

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

import functools
import math

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np

from irradiance import InputError

from ._knots import Basis, basis_entries

__all__ = ["hat_weight", "assemble", "solve_normal", "debevec_curve", "NormalEquations"]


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


@functools.partial(jax.jit, static_argnames=("size", "chunks", "laplacian"))
def _assemble_jit(idx, val, omega, log_times, *, size: int, chunks: int, laplacian: bool):
    """Scan over ``chunks`` equal pixel chunks, one channel; the bounded pair buffer keeps memory flat."""
    p = idx.shape[0]
    shape = lambda a: a.reshape((chunks, p // chunks) + a.shape[1:])

    def step(carry, xs):
        H, h, k = carry
        dH, dh, dk = _pair_sums(*xs, log_times, size, laplacian=laplacian)
        return (H + dH, h + dh, k + dk), None

    acc = jnp.float32 if laplacian else val.dtype
    zero = (jnp.zeros((size, size), acc), jnp.zeros(size, val.dtype), jnp.zeros((), val.dtype))
    (H, h, k), _ = jax.lax.scan(step, zero, (shape(idx), shape(val), shape(omega)))
    return H, h, k


def _direct_terms(codes: np.ndarray, omega: np.ndarray, log_times: np.ndarray, size: int):
    """``h`` and ``κ`` for one unknown per code in the direct O(P·J) form (NumPy float64)::

        h_a = Σ_ij ω_ij (t_j − T_i/W_i) [Z_ij = a],   κ = Σ_ij ω_ij t_j² − Σ_i T_i²/W_i
    """
    W = omega.sum(axis=1)
    inv_w = np.divide(1.0, W, out=np.zeros_like(W), where=W > 0)
    T = omega @ log_times
    coef = omega * (log_times[None, :] - (T * inv_w)[:, None])
    h = np.bincount(codes.reshape(-1), weights=coef.reshape(-1), minlength=size)[:size]
    kappa = float((omega @ (log_times ** 2)).sum() - (T * T * inv_w).sum())
    return h, kappa


@functools.partial(jax.jit, static_argnames=("size", "chunks"))
def _edges_jit(codes, omega, *, size: int, chunks: int):
    """Edge weights ``C_ab = Σ_i Σ_{j<k, Z_ij=a, Z_ik=b} ω_ij ω_ik / W_i`` (float32), chunked scan."""
    p, j = codes.shape
    ja, jb = _pairs(j)

    def step(acc, xs):
        z, om = xs
        W = om.sum(axis=1)
        inv_w = jnp.where(W > 0, 1.0 / jnp.where(W > 0, W, 1.0), 0.0)
        v = om[:, ja] * om[:, jb] * inv_w[:, None]
        return acc + jax.ops.segment_sum(v.reshape(-1), (z[:, ja] * size + z[:, jb]).reshape(-1),
                                         num_segments=size * size), None

    xs = (codes.reshape(chunks, p // chunks, j), omega.reshape(chunks, p // chunks, j))
    acc, _ = jax.lax.scan(step, jnp.zeros(size * size, jnp.float32), xs)
    return acc.reshape(size, size)


# Pixel counts are padded up to one of these chunk multiples (≤ 1.5× waste) so
# that brackets of similar size share one compiled assembly.
def _bucket_chunks(n: int) -> int:
    """Smallest of 1, 2, 3, 4, 6, 8, 12, 16, 24 … (2**k and 3·2**k) that is ≥ n."""
    b = 1
    while b < n:
        b = b * 3 // 2 if (b & (b - 1)) == 0 and b >= 2 else (b // 3) * 4 if b % 3 == 0 else b * 2
    return b


def chunk_pixels(scatters_per_pixel: int, target: int = 1 << 20) -> int:
    """Pixels per chunk so one chunk scatters about ``target`` values (a power of two ≥ 64)."""
    return max(64, 1 << max(0, int(math.log2(max(1, target // max(1, scatters_per_pixel))))))


def assemble(idx: np.ndarray, val: np.ndarray, omega: np.ndarray, log_times: np.ndarray,
             size: int, *, count: float | None = None) -> NormalEquations:
    """Normal equations of one channel's pixels; idx/val (P, J, m), omega (P, J) (zero rows allowed).

    Runs in float64 inside ``jax.enable_x64``. Pads P to a bucketed multiple of
    the chunk size with zero-weight pixels (which contribute exactly nothing).
    """
    p, j, m = idx.shape
    laplacian = m == 1
    pairs = j * (j - 1) // 2
    per_chunk = chunk_pixels(pairs * (1 if laplacian else 4 * m * m))
    per_chunk = min(per_chunk, max(64, 1 << int(math.ceil(math.log2(max(p, 1))))))
    chunks = _bucket_chunks(max(1, -(-p // per_chunk)))
    total = chunks * per_chunk
    pad = total - p
    if pad:
        idx = np.concatenate([idx, np.zeros((pad, j, m), idx.dtype)])
        val = np.concatenate([val, np.zeros((pad, j, m), val.dtype)])
        omega = np.concatenate([omega, np.zeros((pad, j), omega.dtype)])
    if count is None:
        count = float(np.count_nonzero(omega))
    if laplacian:
        # Stride the pixels across chunks: neighbouring pixels share codes, and
        # runs of adds to one bin serialise the scatter (2× slower).
        order = np.arange(total).reshape(-1, chunks).T.reshape(-1)
        codes = np.ascontiguousarray(idx[order, :, 0])
        om = omega[order]
        with jax.enable_x64(True):
            edge = np.asarray(_edges_jit(jnp.asarray(codes, jnp.int32), jnp.asarray(om, jnp.float32),
                                         size=size, chunks=chunks), dtype=np.float64)
        edge = edge + edge.T
        H = np.diag(edge.sum(axis=1)) - edge  # H·1 = 0 exactly
        h, k = _direct_terms(codes, om, np.asarray(log_times, np.float64), size)
        return NormalEquations(H, h, k, count)
    with jax.enable_x64(True):
        H, h, k = _assemble_jit(jnp.asarray(idx, jnp.int32), jnp.asarray(val, jnp.float64),
                                jnp.asarray(omega, jnp.float64), jnp.asarray(log_times, jnp.float64),
                                size=size, chunks=chunks, laplacian=False)
        H, h, k = np.asarray(H), np.asarray(h), float(k)
    return NormalEquations(0.5 * (H + H.T), h, k, count)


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
    with jax.enable_x64(True):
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
    # XLA's eigensolver: NumPy's LAPACK call oversubscribes threads on a busy 2-core machine
    with jax.enable_x64(True):
        ev = np.asarray(_eigvalsh(jnp.asarray(0.5 * (A + A.T))))
    return float(ev[-1] / ev[0]) if ev[0] > 0 else math.inf


@jax.jit
def _eigvalsh(A):
    return jnp.linalg.eigvalsh(A)


def effective_parameters(eq: NormalEquations, R: np.ndarray, smoothness: float, anchor: np.ndarray) -> float:
    """Degrees of freedom ``tr((H/N + λR + σaaᵀ)⁻¹ H/N)`` of the smoothed fit (model complexity)."""
    n = max(eq.count, 1.0)
    Hn = eq.H / n
    M = Hn + smoothness * R
    A = M + (np.trace(M) / M.shape[0]) * np.outer(anchor, anchor)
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
