"""Monotone Debevec–Malik curves: an active-set solve over non-negative increments.

A response is non-decreasing in the code value. Writing the coefficients as a
cumulative sum ``c = T y``, ``y = (c_0, d_1, …, d_{K−1})``, ``c_k = c_0 + Σ_{l≤k} d_l``
(all three bases of :mod:`fitting._knots` give a non-decreasing ``g`` when the
coefficients are non-decreasing: hats interpolate, B-splines are variation
diminishing), the eliminated objective of :mod:`fitting._debevec` becomes the
convex quadratic program::

    min_y  yᵀQy − 2qᵀy   subject to  d_k ≥ 0,      Q = Tᵀ A T,  q = Tᵀ h/N

with ``A`` the gauge-fixed system matrix. It is solved exactly by the active
set method of Lawson & Hanson (1974, *Solving Least Squares Problems*, ch. 23,
NNLS), generalised to a quadratic with one free variable ``c_0``: increments
whose gradient points into the feasible region are freed one at a time; each
step is one lineax Cholesky solve of the free block (masked to a fixed shape,
so it compiles once), and a step that would make a free increment negative is
cut back to the boundary, where that increment becomes active again. It stops
when the KKT conditions hold: free increments ≥ 0, gradients of the active ones
≤ tolerance. If the unconstrained curve is already monotone it is returned
after one solve.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np

from ._debevec import NormalEquations, SolveError, solve_normal


@jax.jit
def _masked_solve(Q, q, mask):
    m = mask.astype(Q.dtype)
    A = Q * m[:, None] * m[None, :] + jnp.diag(1.0 - m)
    sol = lx.linear_solve(lx.MatrixLinearOperator(A, lx.positive_semidefinite_tag), q * m,
                          solver=lx.Cholesky(), throw=False)
    return sol.value * m, sol.result == lx.RESULTS.successful


def solve_monotone(eq: NormalEquations, R: np.ndarray, smoothness: float, anchor: np.ndarray,
                   basis=None, *, tol: float = 1e-12) -> np.ndarray:
    """Coefficients of the best non-decreasing curve (module doc), anchored ``a·c = 0``."""
    c = solve_normal(eq, R, smoothness, anchor)
    if np.all(np.diff(c) >= 0):
        return c
    k = c.size
    n = max(eq.count, 1.0)
    M = eq.H / n + smoothness * R
    A = M + (np.trace(M) / k) * np.outer(anchor, anchor)
    T = np.tril(np.ones((k, k)))
    Q = T.T @ A @ T
    q = T.T @ (eq.h / n)
    scale = np.abs(q).max(initial=1.0) * tol
    free = np.zeros(k, bool)
    free[0] = True
    y = np.zeros(k)

    def solve(mask):
        with jax.enable_x64(True):
            s, ok = _masked_solve(jnp.asarray(Q), jnp.asarray(q), jnp.asarray(mask))
            s = np.asarray(s)
        if not bool(ok) or not np.all(np.isfinite(s)):
            raise SolveError("the monotone response solve is singular; give a smoothness λ > 0")
        return s

    y = solve(free)
    for _ in range(3 * k):
        grad = q - Q @ y
        grad[free] = -np.inf
        j = int(np.argmax(grad))
        if grad[j] <= scale:
            break
        free[j] = True
        for _ in range(k):
            s = solve(free)
            bad = free & (s <= 0)
            bad[0] = False
            if not bad.any():
                y = s
                break
            ratio = np.where(bad, y / np.where(bad, y - s, 1.0), np.inf)
            alpha = float(np.min(ratio))
            y = y + alpha * (s - y)
            drop = free & (y <= scale)
            drop[0] = False
            free &= ~drop
            y[~free] = 0.0
    else:
        raise SolveError("the monotone response solve did not converge; try monotone=False")
    c = T @ y
    return c - anchor @ c
