"""Variable projection with its exact Jacobian, for Optimistix's least-squares solvers.

A separable model ``t ≈ A(θ) x``: the linear unknowns x are solved exactly for each θ, and the solver
sees the residual ``r(θ) = A x(θ) − t`` of the nonlinear θ alone (Golub & Pereyra 1973). Here the first
K columns of A each depend on their own P parameters (a light's direction, a lobe's axis and
sharpness) and the rest are fixed (an SH remainder). The linear solve is ridged:

    G = AᵀA + ρ I + diag(1 − keep),   ρ = ridge · tr(AᵀA) / divisor,   x = G⁻¹ Aᵀ t,

``keep`` zeroing the columns of padding (their x is then 0). A parameter p of column k moves that column
alone (``dA = d e_kᵀ``, d = ∂a_k/∂p), so

    dx = G⁻¹ (−e_k dᵀr − (Aᵀd) x_kᵀ − dρ x),   dr = d x_kᵀ + A dx,   dρ = 2 ridge · dᵀa_k / divisor:

one Cholesky factorisation of G serves every parameter, and the Jacobian ``(M, C, K·P)`` costs a few
small products. Forward-mode differentiation through the solve cost about ten residuals a Jacobian and
made the compiled Levenberg–Marquardt program several times larger.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def residual_and_jacobian(a, partials, target, keep, ridge: float, divisor=1.0):
    """``(r (M, C), ∂r/∂θ (M, C, K·P))`` (module doc) for ``a (M, N)`` (padding columns already
    zeroed), ``partials (M, K, P)`` = ∂a_mk/∂θ_kp (zero for padding), ``target (M, C)``, ``keep (N,)``.
    Parameter index ``k·P + p``."""
    m, n = a.shape
    k, p = partials.shape[1:]
    gram = a.T @ a
    scale = ridge / divisor
    factor = jax.scipy.linalg.cho_factor(gram + scale * jnp.trace(gram) * jnp.eye(n, dtype=a.dtype)
                                         + jnp.diag(1.0 - keep))
    x = jax.scipy.linalg.cho_solve(factor, a.T @ target)                        # (N, C)
    r = a @ x - target                                                           # (M, C)
    channels = r.shape[1]
    d = partials.reshape(m, k * p)
    column = np.repeat(np.arange(k), p)                                          # the column each parameter moves
    own = np.asarray(column[None, :] == np.arange(n)[:, None], np.float64)      # (N, K·P): e_k of each parameter
    d_r, d_a, x_k = r.T @ d, a.T @ d, x[column].T                                # (C, KP), (N, KP), (C, KP)
    d_ridge = 2.0 * scale * jnp.sum(d_a * own, axis=0)                           # (KP,)
    rhs = -own[:, None, :] * d_r[None] - d_a[:, None, :] * x_k[None] - x[:, :, None] * d_ridge[None, None]
    dx = jax.scipy.linalg.cho_solve(factor, rhs.reshape(n, -1))                 # (N, C·KP)
    jac = d[:, None, :] * x_k[None] + (a @ dx).reshape(m, channels, -1)          # (M, C, K·P)
    return r, jac


def _is_zero(t) -> bool:
    return isinstance(t, jax.custom_derivatives.SymbolicZero)


def _instantiate(tangents, primals):
    return jax.tree_util.tree_map(lambda t, p: jnp.zeros_like(p) if _is_zero(t) else t, tangents, primals,
                                  is_leaf=_is_zero)


def with_jacobian(kernel, flatten, gauge=None):
    """A residual ``fn(params, data) -> (M·C [+ gauge rows],)`` whose JVP applies ``kernel``'s Jacobian.

    ``kernel(params, data) -> (r (M, C), jac (M, C, Q))``; ``flatten(tangent_params) -> (Q,)`` orders a
    tangent as the Jacobian's columns; ``gauge(params, data) -> rows`` (optional, differentiated by JAX):
    rows appended to the residual, e.g. to pin what the residual ignores. Differentiable in ``params``
    only: a tangent on ``data`` raises instead of being dropped."""

    @jax.custom_jvp
    def residual(params, data):
        rows = [kernel(params, data)[0].reshape(-1)]
        if gauge is not None:
            rows.append(gauge(params, data))
        return jnp.concatenate(rows)

    def rule(primals, tangents):
        params, data = primals
        if not all(_is_zero(t) for t in jax.tree_util.tree_leaves(tangents[1], is_leaf=_is_zero)):
            raise NotImplementedError("this residual is differentiable in its parameters only, not its data")
        tangent = _instantiate(tangents[0], params)
        r, jac = kernel(params, data)
        t = flatten(tangent)
        out, out_dot = [r.reshape(-1)], [jac.reshape(-1, t.shape[0]) @ t]
        if gauge is not None:
            rows, rows_dot = jax.jvp(lambda q: gauge(q, data), (params,), (tangent,))
            out.append(rows)
            out_dot.append(rows_dot)
        return jnp.concatenate(out), jnp.concatenate(out_dot)

    residual.defjvp(rule, symbolic_zeros=True)
    return residual
