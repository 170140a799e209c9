"""Exposure refinement: estimate the true exposure times when the given ones are nominal.

Camera EXIF times are nominal (1/60 s may be 1/64 s; mechanical shutters are
off by a few percent). Debevec & Malik's data term ``g(Z_ij) − ln E_i − t_j``
is linear in ``t_j = ln Δt_j`` too, so the curve and the times are one joint
linear least-squares problem: the per-pixel statistics are assembled over the
unknowns ``(c, t)`` (the basis entries of each equation extended by ``−1`` at
``t_j``), and ``t = t_nominal + N δ``.

Gauge: the images determine the times only up to ``t → γ t + β`` together with
``g → γ g`` (the exponential ambiguity of Grossberg & Nayar 2003, "What can be
known about the radiometric response from images?"). The columns of ``N``
(orthonormal) therefore span the changes ``δ`` that keep the shortest
exposure fixed (``δ_0 = 0``) and leave the least-squares slope of ``t`` over
``t_nominal`` unchanged (``Σ_j δ_j (t_nom,j − mean t_nom) = 0``): the refined
times correct the ratios between exposures, not the overall scale. This needs
at least three exposures.

The joint solve couples the channels through the shared times: one Cholesky
solve over ``(c_R, c_G, c_B, δ)``. It uses at most :data:`REFINE_SAMPLES`
pixels (stratified, seeded): each pixel's pairs now carry ``(2m + 2)²``
entries instead of one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import scipy.linalg

from irradiance import InputError

from . import _debevec, _sampling
from ._debevec import SolveError

REFINE_SAMPLES = 20000


def ratio_basis(t_nom: np.ndarray) -> np.ndarray:
    """``N`` (J, J−2): orthonormal basis of the admissible changes of ``ln Δt`` (module doc)."""
    t_nom = np.asarray(t_nom, dtype=np.float64)
    if t_nom.size < 3:
        raise InputError(f"refine_exposures needs at least 3 exposures (the bracket has {t_nom.size}): "
                         "with two, only the curve's scale could change")
    constraints = np.stack([np.eye(t_nom.size)[0], t_nom - t_nom.mean()])
    return scipy.linalg.null_space(constraints)


def _subset_rows(prep) -> np.ndarray | None:
    p = prep.codes.shape[0]
    if p <= REFINE_SAMPLES:
        return None
    valid = prep.omega > 0
    return _sampling.select_pixels(prep.codes, valid, prep.levels, REFINE_SAMPLES, seed=prep.seed)


def joint_statistics(prep, ch: int, basis, rows=None, weights: str | None = None) -> _debevec.NormalEquations:
    """Homogeneous statistics over ``(c, t)`` (K + J unknowns) of one channel (module doc).

    ``weights``: a weight table registered with ``prep.use_weights`` (default the hat).
    """
    if rows is None:
        rows = _subset_rows(prep)
    z = prep.codes[:, :, ch] if rows is None else prep.codes[rows, :, ch]
    om = prep.channel_weights(ch, weights)
    om = om if rows is None else om[rows]
    idx, val = basis.entries(z)
    p, j, m = idx.shape
    t_idx = np.broadcast_to(basis.size + np.arange(j, dtype=np.int32)[None, :, None], (p, j, 1))
    idx = np.concatenate([idx.astype(np.int32), t_idx], axis=2)
    val = np.concatenate([val.astype(np.float64), -np.ones((p, j, 1))], axis=2)
    return _debevec.assemble(idx, val, om, np.zeros(j), basis.size + j)


@jax.jit
def _solve_spd(A, rhs):
    op = lx.MatrixLinearOperator(A, lx.positive_semidefinite_tag)
    sol = lx.linear_solve(op, rhs, solver=lx.Cholesky(), throw=False)
    return sol.value, sol.result == lx.RESULTS.successful


def refine_debevec(prep, lam: float) -> tuple[np.ndarray, dict]:
    """Refined ``ln Δt`` for the Debevec model: one joint Cholesky solve over all channels."""
    t_nom = prep.log_times
    nb = ratio_basis(t_nom)
    k, d = prep.basis.size, nb.shape[1]
    c = prep.channel_count
    rows = _subset_rows(prep)
    size = c * k + d
    A = np.zeros((size, size))
    rhs = np.zeros(size)
    for ch in range(c):
        eq = joint_statistics(prep, ch, prep.basis, rows)
        G = eq.H / max(eq.count, 1.0)
        Gcc, Gct, Gtt = G[:k, :k], G[:k, k:], G[k:, k:]
        Mcc = Gcc + lam * prep.R
        sl = slice(ch * k, (ch + 1) * k)
        A[sl, sl] = Mcc + (np.trace(Mcc) / k) * np.outer(prep.anchor, prep.anchor)
        A[sl, c * k:] = Gct @ nb
        A[c * k:, sl] = (Gct @ nb).T
        A[c * k:, c * k:] += nb.T @ Gtt @ nb
        rhs[sl] = -Gct @ t_nom
        rhs[c * k:] += -nb.T @ Gtt @ t_nom
    with jax.enable_x64(True):
        u, ok = _solve_spd(jnp.asarray(A), jnp.asarray(rhs))
        u = np.asarray(u)
    if not bool(ok) or not np.all(np.isfinite(u)):
        raise SolveError("the joint curve/exposure system is singular: the exposures do not overlap "
                         "enough to compare them; use refine_exposures=False")
    log_times = t_nom + nb @ u[c * k:]
    return log_times, describe(t_nom, log_times)


def describe(t_nom: np.ndarray, log_times: np.ndarray) -> dict:
    return {"nominal_times": np.exp(t_nom).tolist(), "refined_times": np.exp(log_times).tolist(),
            "max_change_stops": float(np.max(np.abs(log_times - t_nom)) / np.log(2.0))}
