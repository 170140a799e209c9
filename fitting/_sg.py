"""Spherical-Gaussian diffuse lighting: K lobes fitted to the irradiance (#12).

A lobe is ``G(ω) = a · exp(λ (μ·ω − 1))`` (unit axis μ, sharpness λ > 0, RGB amplitude a, radiance
units). Its irradiance at a normal at angle α from μ has no closed form under the clamped cosine; it is
a 1-D integral: in the normal's frame the azimuthal integral of the lobe is a Bessel
function, ``∫₀^{2π} exp(λ(cos α cos θ + sin α sin θ cos φ)) dφ = 2π e^{λ cos α cos θ} I₀(λ sin α sin θ)``, so

    E(α; λ) / a = 2π ∫₀^{π/2} cos θ sin θ · I₀ₑ(λ sin α sin θ) · exp(λ (cos(α − θ) − 1)) dθ

(``I₀ₑ(x) = e^{−x} I₀(x)``, the exponent ≤ 0, stable at any λ), by :data:`NODES`-point Gauss–Legendre
quadrature (:func:`exact_irradiance`). λ → 0 gives π (uniform radiance), and λ → ∞ the cosine law of a point
light. The fit and a shader read the same function from a 2-D table of ``(cos α, ln λ)``
(:func:`lobe_irradiance`, bilinear; within 1e-4·π of the quadrature, 1.3 % of it at worst where it is small): one texture read and a dot product per
lobe.

The fit (:func:`fit_lobes`) is greedy and refined: a lobe is added at the normal where the irradiance is
most under-predicted, and the axes and sharpness are refined by Optimistix Levenberg–Marquardt on the
irradiance residual with the amplitudes projected out (variable projection: they are linear, solved
exactly inside the residual, and the residual's Jacobian is written out: :func:`_vp_residual_and_jacobian`),
then solved by linear least squares. A refinement that runs out of steps still keeps its last iterate,
which Levenberg–Marquardt only accepts where it lowers the cost (before, the next lobe started from the
unrefined start: grace needed 8 lobes and missed 1 %, now 4 meet it). With ``nonnegative=True`` (the
lobes a physical radiance) the amplitudes projected out are the non-negative least-squares ones
(Lawson & Hanson's active set inside the residual, :func:`_nnls`), the Jacobian that of their free set.
Refining every number at once with the amplitudes as squares, as before, took 2249 Levenberg–Marquardt
steps over the 10 sample probes where this takes 1276, and one lobe more on four of them. K is chosen by the data: the smallest K whose mean irradiance error meets
the tolerance, up to ``max_lobes``. The refinement reads every other row and every fourth column of the
64 × 32 fit grid (``fitting.lighting_models.REFINEMENT_STRIDE``); the tolerance is judged on all of it.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from . import _traced, _varpro
from .lighting import _luminance
from .sh import to_device

#: Gauss–Legendre nodes of the irradiance integral (resolves lobes up to λ ≈ MAX_SHARPNESS)
NODES = 128
MAX_SHARPNESS = 400.0
MIN_SHARPNESS = 0.05
INITIAL_SHARPNESS = 4.0
#: the table the fit interpolates: TABLE_ANGLES values of s = sin(α/2) (uniform, so fine where cos α → 1 and
#: sharp lobes change fastest) × TABLE_SHARPNESS values of ln λ
TABLE_ANGLES = 513
TABLE_SHARPNESS = 161
#: Levenberg–Marquardt's stopping rule for the refinement: optimistix's Cauchy test under the RMS norm, so
#: it stops when the parameters (scale 1: unit axes, the sharpness phase, amplitudes over the mean
#: irradiance) and the residual (the irradiance over its mean) each moved by under ~1e-4 RMS on the last
#: step: 1 % of the 1 % tolerance. The max norm with an absolute 1e-6 held every residual element that
#: fits well to 1e-6, and ran the 10 probes' refinements to 1.5–3× the steps for the same errors
REFINE_RTOL = 1e-4
REFINE_ATOL = 1e-4
REFINE_MAX_STEPS = 100


@functools.lru_cache(maxsize=1)
def _nodes() -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(NODES)
    theta = (x + 1.0) * (math.pi / 4.0)
    weights = w * (math.pi / 4.0) * 2.0 * math.pi * np.cos(theta) * np.sin(theta)
    return theta, weights


def exact_irradiance(cos_alpha, sharpness) -> np.ndarray:
    """``E(α; λ)/a`` (module doc) by quadrature, NumPy, for arrays that broadcast."""
    import scipy.special

    theta, weights = _nodes()
    ca = np.clip(np.asarray(cos_alpha, np.float64), -1.0, 1.0)[..., None]
    sa = np.sqrt(np.maximum(1.0 - ca ** 2, 0.0))
    lam = np.asarray(sharpness, np.float64)[..., None]
    integrand = scipy.special.i0e(lam * sa * np.sin(theta)) * np.exp(lam * (ca * np.cos(theta) + sa * np.sin(theta) - 1.0))
    return integrand @ weights


#: the table's ln λ axis: the first knot and the knot spacing (``TABLE_SHARPNESS`` knots from MIN to MAX)
LOG_SHARPNESS_FIRST = math.log(MIN_SHARPNESS)
LOG_SHARPNESS_STEP = (math.log(MAX_SHARPNESS) - LOG_SHARPNESS_FIRST) / (TABLE_SHARPNESS - 1)


def sharpness_row(sharpness):
    """The table row coordinate of λ (fractional, 0 at MIN_SHARPNESS), clipped to the table: NumPy or JAX."""
    xp = jnp if isinstance(sharpness, jax.Array) else np
    return (xp.log(xp.clip(sharpness, MIN_SHARPNESS, MAX_SHARPNESS)) - LOG_SHARPNESS_FIRST) / LOG_SHARPNESS_STEP


@functools.lru_cache(maxsize=1)
def _table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(cos α knots (A,), ln λ knots (S,), E (S, A))``: the exact irradiance on the interpolation grid."""
    s = np.linspace(0.0, 1.0, TABLE_ANGLES)
    cos_knots = 1.0 - 2.0 * s ** 2                     # from 1 (α = 0) down to −1 (α = π)
    log_knots = np.linspace(math.log(MIN_SHARPNESS), math.log(MAX_SHARPNESS), TABLE_SHARPNESS)
    values = exact_irradiance(cos_knots[None, :], np.exp(log_knots)[:, None])
    for a in (cos_knots, log_knots, values):
        a.setflags(write=False)
    return cos_knots, log_knots, values


def _lookup(cos_alpha, sharpness, values):
    """The bilinear lookup of :func:`lobe_irradiance` in ``values`` (:func:`_table`'s third array) and its two
    partial derivatives ``(E, ∂E/∂cos α, ∂E/∂λ)`` (zero where an argument is clipped to the table). The
    knots are computed, not read: ``cos α_i = 1 − 2 (i / (A − 1))²``, ``ln λ_j`` uniform."""
    c = jnp.clip(cos_alpha, -1.0, 1.0)
    s = jnp.sqrt(jnp.maximum((1.0 - c) * 0.5, 0.0))
    i = jnp.clip(jnp.floor(s * (TABLE_ANGLES - 1)).astype(jnp.int32), 0, TABLE_ANGLES - 2)
    s0, s1 = i / (TABLE_ANGLES - 1), (i + 1) / (TABLE_ANGLES - 1)
    c0, c1 = 1.0 - 2.0 * s0 * s0, 1.0 - 2.0 * s1 * s1
    wa = (c - c0) / (c1 - c0)
    lam = jnp.clip(sharpness, MIN_SHARPNESS, MAX_SHARPNESS)
    u = sharpness_row(lam)
    j = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, TABLE_SHARPNESS - 2)
    wl = u - j
    v = values
    v00, v01, v10, v11 = v[j, i], v[j, i + 1], v[j + 1, i], v[j + 1, i + 1]
    top = v00 + (v01 - v00) * wa
    bottom = v10 + (v11 - v10) * wa
    value = top + (bottom - top) * wl
    d_cos = ((v01 - v00) + ((v11 - v10) - (v01 - v00)) * wl) / (c1 - c0)
    d_cos = jnp.where(jnp.abs(cos_alpha) <= 1.0, d_cos, 0.0)
    d_lam = jnp.where((sharpness >= MIN_SHARPNESS) & (sharpness <= MAX_SHARPNESS),
                      (bottom - top) / (LOG_SHARPNESS_STEP * lam), 0.0)
    return value, d_cos, d_lam


@jax.custom_jvp
def _lobe_irradiance(cos_alpha, sharpness, values):
    return _lookup(cos_alpha, sharpness, values)[0]


@_lobe_irradiance.defjvp
def _lobe_irradiance_jvp(primals, tangents):
    # The derivative from the same four table entries as the value: without this rule forward mode
    # batches the gathers once per tangent (a Jacobian of 32 parameters: 2.9 ms on 512 normals × 8 lobes,
    # 2.4 ms with it). The table is data, not differentiated.
    value, d_cos, d_lam = _lookup(*primals)
    return value, d_cos * tangents[0] + d_lam * tangents[1]


def table_values() -> np.ndarray:
    """The table :func:`lobe_irradiance` reads, ``(TABLE_SHARPNESS, TABLE_ANGLES)`` float64: pass it into a
    jitted function as an argument (as a constant, 660 kB of it slows XLA's compilation by seconds)."""
    return _table()[2]


def lobe_irradiance(cos_alpha, sharpness, values=None):
    """``E(α; λ)/a`` for arrays that broadcast: bilinear in (cos α, ln λ) on :func:`_table` (JAX, differentiable).

    The cell is found from ``s = sin(α/2)``; within it the weights are linear in ``cos α`` itself, so the
    derivative is finite where a normal meets the axis. The derivatives are the bilinear interpolant's
    own (a custom JVP that reuses the value's table reads).
    """
    cos_alpha, sharpness = jnp.broadcast_arrays(jnp.asarray(cos_alpha, float), jnp.asarray(sharpness, float))
    values = jnp.asarray(table_values() if values is None else values, cos_alpha.dtype)
    return _lobe_irradiance(cos_alpha, sharpness, values)


#: the sharpness map of the refinement, ``ln λ(φ) = LOG_SHARPNESS_MID + LOG_SHARPNESS_HALF · sin φ``: periodic,
#: so that λ reaches either end of the table at a finite φ (±π/2) where its derivative is 0. A sigmoid's
#: tail made a lobe heading for a point light (a sun: λ → 400) crawl: on wells, 150 steps of which the
#: last 130 moved the cost by 1e-5 of itself
LOG_SHARPNESS_MID = 0.5 * (math.log(MIN_SHARPNESS) + math.log(MAX_SHARPNESS))
LOG_SHARPNESS_HALF = 0.5 * (math.log(MAX_SHARPNESS) - math.log(MIN_SHARPNESS))


def _unpack(params):
    axes, phase = params
    axes = axes / jnp.linalg.norm(axes, axis=-1, keepdims=True)
    return axes, jnp.exp(LOG_SHARPNESS_MID + LOG_SHARPNESS_HALF * jnp.sin(phase))


def design(normals, axes, sharpness, values=None):
    """``(M, K)``: column k is lobe k's irradiance per unit amplitude at each normal (``values``: the table,
    :func:`table_values`, read when None)."""
    return lobe_irradiance(normals @ axes.T, jnp.broadcast_to(sharpness, (normals.shape[0], axes.shape[0])), values)


def _design_and_partials(params, normals, active, values):
    """The masked design ``a (M, K)`` (:func:`design`, times ``active``) and its partial derivatives
    ``(M, K, 4)``: lobe k's column depends on its own four numbers only,

        ∂a_mk/∂r_k = E_c(c_mk, λ_k) (n_m − c_mk μ_k) / |r_k|,     ∂a_mk/∂ℓ_k = E_λ(c_mk, λ_k) λ'(ℓ_k),

    with ``μ_k = r_k/|r_k|`` the axis of the raw 3-vector ``r_k``, ``c_mk = n_m·μ_k``, λ(ℓ) the periodic map
    of :func:`_unpack` (``λ' = λ · LOG_SHARPNESS_HALF · cos ℓ``), and ``E_c``, ``E_λ`` the table's own
    derivatives (:func:`_lookup`)."""
    raw, phase = params
    length = jnp.linalg.norm(raw, axis=-1, keepdims=True)
    axes = raw / length
    sharpness = jnp.exp(LOG_SHARPNESS_MID + LOG_SHARPNESS_HALF * jnp.sin(phase))
    cos_alpha = normals @ axes.T
    value, d_cos, d_lam = _lookup(cos_alpha, jnp.broadcast_to(sharpness, cos_alpha.shape), values)
    d_axes = (d_cos * active)[:, :, None] * (normals[:, None, :] - cos_alpha[:, :, None] * axes[None]) / length[None]
    d_phase = d_lam * active * (sharpness * LOG_SHARPNESS_HALF * jnp.cos(phase))
    return value * active, jnp.concatenate([d_axes, d_phase[:, :, None]], axis=-1)


#: the gauge rows' weight (:func:`_gauge`), against residuals of order 1 (the target over its mean)
GAUGE_WEIGHT = 1.0


def _gauge(params, data):
    """Rows that make the Jacobian full rank without moving the fit: ``|r_k|² − 1`` for an active lobe (its
    residual ignores the raw axis's length) and ``r_k − ŷ``, ``ℓ_k`` for an inactive one (padding,
    which the residual ignores): each is 0 at the start (:func:`fit_lobes` starts unit axes and pads
    with ŷ, ℓ = 0) and at a minimum, so the
    solution is unchanged, and Levenberg–Marquardt's damped normal equations stay positive definite as
    the damping goes to 0 (what lets them be solved by Cholesky)."""
    active = data[2]
    raw, phase = params
    idle = 1.0 - active
    return jnp.concatenate([GAUGE_WEIGHT * active * (jnp.sum(raw * raw, axis=-1) - 1.0),
                            GAUGE_WEIGHT * (idle[:, None] * (raw - jnp.asarray([0.0, 1.0, 0.0], raw.dtype))).reshape(-1),
                            GAUGE_WEIGHT * idle * phase])


#: the amplitudes' ridge: 1e-9 of the Gram matrix's mean diagonal (two lobes on one axis are collinear)
AMPLITUDE_RIDGE = 1e-9


def _finite_design(params, data):
    """:func:`_design_and_partials` zeroed where a trial step (an axis through zero) made it non-finite, and
    whether it was finite: such a step is given a huge residual, which Levenberg–Marquardt rejects."""
    normals, _, active, values = data
    a, d = _design_and_partials(params, normals, active, values)
    finite = jnp.all(jnp.isfinite(a)) & jnp.all(jnp.isfinite(d))
    return jnp.where(finite, a, 0.0), jnp.where(finite, d, 0.0), finite


def _vp_residual_and_jacobian(params, data):
    """Variable projection with its exact Jacobian (:func:`fitting._varpro.residual_and_jacobian`): the
    amplitudes solved for the lobes, ridged by :data:`AMPLITUDE_RIDGE`."""
    target, active = data[1], data[2]
    a, d, finite = _finite_design(params, data)
    r, jac = _varpro.residual_and_jacobian(a, d, target, active, AMPLITUDE_RIDGE, jnp.maximum(jnp.sum(active), 1.0))
    return jnp.where(finite, r, 1e6), jnp.where(finite, jac, 0.0)


def _nnls(gram, rhs, active):
    """``argmin_{x ≥ 0} ½ xᵀGx − hᵀx`` over the lobes that ``active`` marks (the others: 0), and its free
    set: Lawson & Hanson's active-set method (1974) on the normal equations, K ≤ 8 unknowns, each
    subproblem a Cholesky solve on the free set. Returns ``(x (K,), free (K,) bool)``."""
    k = rhs.shape[0]
    allowed = active > 0.5
    tolerance = 1e-12 * (jnp.max(jnp.abs(rhs)) + 1e-300)

    def solve(free):
        both = free[:, None] & free[None, :]
        g = jnp.where(both, gram, 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
        return jnp.where(free, jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(g), jnp.where(free, rhs, 0.0)), 0.0)

    def outer_cond(state):
        x, free, it = state
        w = rhs - gram @ x
        return (it < 3 * k) & jnp.any(allowed & ~free & (w > tolerance))

    def outer_body(state):
        x, free, it = state
        w = rhs - gram @ x
        j = jnp.argmax(jnp.where(allowed & ~free, w, -jnp.inf))
        free = free.at[j].set(True)

        def inner_cond(inner):
            x, free, z, n = inner
            return (n < k) & jnp.any(free & (z <= 0.0))

        def inner_body(inner):
            x, free, z, n = inner
            blocking = free & (z <= 0.0)
            ratio = jnp.where(blocking, x / jnp.where(blocking, x - z, 1.0), jnp.inf)
            alpha = jnp.clip(jnp.min(ratio), 0.0, 1.0)
            x = x + alpha * (z - x)
            free = free & ~(blocking & (ratio <= alpha))    # the unknowns the step took to 0 leave
            x = jnp.where(free, x, 0.0)
            return x, free, solve(free), n + 1

        x, free, z, _ = jax.lax.while_loop(inner_cond, inner_body, (x, free, solve(free), 0))
        return jnp.where(free, z, 0.0), free, it + 1

    x0, free0 = jnp.zeros(k, gram.dtype), jnp.zeros(k, bool)
    x, free, _ = jax.lax.while_loop(outer_cond, outer_body, (x0, free0, 0))
    return x, free


def _nonnegative_vp_residual_and_jacobian(params, data):
    """Variable projection under ``amplitudes ≥ 0``: per channel, the amplitudes are the non-negative
    least-squares ones (:func:`_nnls`), and the residual and its Jacobian are the variable projection's on
    their free set (:func:`fitting._varpro.residual_and_jacobian`; exact wherever the free set does not
    change, which is everywhere but on a set of measure zero)."""
    target, active = data[1], data[2]
    a, d, finite = _finite_design(params, data)
    count = jnp.maximum(jnp.sum(active), 1.0)
    gram = a.T @ a
    gram = gram + AMPLITUDE_RIDGE * jnp.trace(gram) / count * jnp.eye(gram.shape[0], dtype=gram.dtype)

    def channel(b):
        _, free = _nnls(gram, a.T @ b, active)
        keep = free.astype(a.dtype)
        r, jac = _varpro.residual_and_jacobian(a * keep, d * keep[None, :, None], b[:, None], keep,
                                               AMPLITUDE_RIDGE, count)
        return r[:, 0], jac[:, 0]

    r, jac = jax.vmap(channel, in_axes=1, out_axes=1)(target)                 # (M, C), (M, C, 4K)
    return jnp.where(finite, r, 1e6), jnp.where(finite, jac, 0.0)


def _flatten_tangent(tangents):
    raw, phase = tangents
    return jnp.concatenate([raw, phase[:, None]], axis=-1).reshape(-1)


#: the residuals Levenberg–Marquardt refines (module doc): the lobes with the amplitudes projected out, and
#: every number at once with the amplitudes as squares (the non-negative family)
_residual = _varpro.with_jacobian(_vp_residual_and_jacobian, _flatten_tangent, _gauge)
_nonnegative_residual = _varpro.with_jacobian(_nonnegative_vp_residual_and_jacobian, _flatten_tangent, _gauge)


#: the trust region's update (optimistix's ClassicalTrustRegion): a step is accepted where the cost falls by
#: at least ``TRUST_LOW`` of the linear model's prediction, and the region grows by ``TRUST_GROW`` where it
#: falls by ``TRUST_HIGH`` of it. optimistix's Levenberg–Marquardt grows it only at 0.99: on this large-
#: residual problem (K lobes never fit exactly) the damping then stayed high and the steps short
TRUST_HIGH, TRUST_LOW, TRUST_GROW, TRUST_SHRINK = 0.99, 0.01, 3.5, 0.25


class _LevenbergMarquardt(optx.AbstractGaussNewton):
    """Levenberg–Marquardt (damped Gauss–Newton steps in a classical trust region) with the trust region's
    constants of :data:`TRUST_HIGH` …; the damped steps solved by Cholesky on the normal equations."""

    rtol: float
    atol: float
    norm: object = optx.rms_norm
    descent: optx.DampedNewtonDescent = optx.DampedNewtonDescent(linear_solver=lx.Normal(lx.Cholesky()))
    search: optx.ClassicalTrustRegion = optx.ClassicalTrustRegion(
        high_cutoff=TRUST_HIGH, low_cutoff=TRUST_LOW, high_constant=TRUST_GROW, low_constant=TRUST_SHRINK)
    verbose: object = lambda **kwargs: None  # noqa: E731 - optimistix calls it with the step's numbers


def _refine_impl(residual, params0, normals, target, active, values, max_steps):
    """Levenberg–Marquardt on ``residual`` (:data:`_residual` or :data:`_nonnegative_residual`); the lobes are
    padded to a bucket and masked by ``active`` so that few compilations serve every K. The damped steps
    are solved by Cholesky on the normal equations (:func:`_gauge` keeps them positive definite):
    float64, 4K–8K unknowns, the damping bounded below: half the cost of a QR of the tall Jacobian.
    Returns ``(parameters, converged, steps)``, the result code compared here (traced: a comparison
    outside would compile an eager operation each time)."""
    solver = _LevenbergMarquardt(rtol=REFINE_RTOL, atol=REFINE_ATOL)
    sol = optx.least_squares(residual, solver, params0, args=(normals, target, active, values),
                             max_steps=max_steps, throw=False)
    return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


_refine = jax.jit(_refine_impl, static_argnums=(0, 6))


@jax.jit
def _refine_lobes(raw, phase, normals, target, active, values):
    """:func:`_refine_impl` of :data:`_residual` at the default step budget, on flat array arguments and
    without static ones, so that :func:`fitting._traced.call` keeps its traced program on disk (tracing and
    lowering one lobe bucket's refinement took 0.7–0.9 s in every new process, the XLA cache
    notwithstanding)."""
    return _refine_impl(_residual, (raw, phase), normals, target, active, values, REFINE_MAX_STEPS)


@jax.jit
def _refine_nonnegative_lobes(raw, phase, normals, target, active, values):
    """:func:`_refine_lobes` of :data:`_nonnegative_residual`."""
    return _refine_impl(_nonnegative_residual, (raw, phase), normals, target, active, values, REFINE_MAX_STEPS)


def _sharpness_parameter(lam: float) -> float:
    """The inverse of :func:`_unpack`'s map, in (−π/2, π/2)."""
    return math.asin(min(1.0, max(-1.0, (math.log(lam) - LOG_SHARPNESS_MID) / LOG_SHARPNESS_HALF)))


def _amplitudes(a: np.ndarray, b: np.ndarray, nonnegative: bool) -> np.ndarray:
    if nonnegative:
        import scipy.optimize

        return np.stack([scipy.optimize.nnls(a, b[:, c])[0] for c in range(b.shape[1])], axis=1)
    return np.linalg.lstsq(a, b, rcond=None)[0]


#: the lobe counts the refinement is compiled for: K lobes are padded to the next of these (masked),
#: so that at most three compilations serve K = 1..8 and a small K does not pay for eight lobes
#: (padding every K to 8 made each Levenberg–Marquardt step about twice as slow at K = 2–3)
LOBE_BUCKETS = (2, 4, 8)


def _bucket(k: int) -> int:
    return next((b for b in LOBE_BUCKETS if b >= k), k)


def design_numpy(normals, axes, sharpness) -> np.ndarray:
    """:func:`design` in NumPy (the same formula; outside a traced function, so that no eager JAX
    operation compiles for each new lobe count)."""
    normals, axes = np.asarray(normals, np.float64), np.asarray(axes, np.float64).reshape(-1, 3)
    c = np.clip(normals @ axes.T, -1.0, 1.0)
    s = np.sqrt(np.maximum((1.0 - c) * 0.5, 0.0))
    i = np.clip(np.floor(s * (TABLE_ANGLES - 1)).astype(np.int64), 0, TABLE_ANGLES - 2)
    s0, s1 = i / (TABLE_ANGLES - 1), (i + 1) / (TABLE_ANGLES - 1)
    c0, c1 = 1.0 - 2.0 * s0 * s0, 1.0 - 2.0 * s1 * s1
    wa = (c - c0) / (c1 - c0)
    u = sharpness_row(np.broadcast_to(np.asarray(sharpness, np.float64), c.shape))
    j = np.clip(np.floor(u).astype(np.int64), 0, TABLE_SHARPNESS - 2)
    wl = u - j
    v = table_values()
    top = v[j, i] + (v[j, i + 1] - v[j, i]) * wa
    bottom = v[j + 1, i] + (v[j + 1, i + 1] - v[j + 1, i]) * wa
    return top + (bottom - top) * wl


def _unpack_numpy(axes, phase):
    axes = np.asarray(axes, np.float64)
    axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    return axes, np.exp(LOG_SHARPNESS_MID + LOG_SHARPNESS_HALF * np.sin(np.asarray(phase, np.float64)))


def fit_lobes(normals: np.ndarray, target: np.ndarray, max_lobes: int, *, nonnegative: bool = False,
              enough=None, max_steps: int = REFINE_MAX_STEPS
              ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, bool, int]]:
    """Greedy SG fits of 1, 2, … lobes to ``target (M, C)`` irradiance at ``normals (M, 3)`` (module doc).

    Returns one ``(axes (K, 3), sharpness (K,), amplitudes (K, C), converged, LM steps)`` per K, stopping at
    ``max_lobes`` or as soon as ``enough(fit)`` says a fit is good enough. ``converged``: the refinement
    met its stopping rule within ``max_steps`` Levenberg–Marquardt steps (otherwise its last iterate is
    kept all the same). The axes and sharpness are
    refined with the amplitudes projected out (:data:`_residual`), and the amplitudes are then the least-
    squares ones at those lobes; with ``nonnegative`` the projected amplitudes are the non-negative least-
    squares ones inside the refinement too (:data:`_nonnegative_residual`; refining with free amplitudes
    and only then solving them non-negatively needed 8 lobes where 4 do on pedestrian_overpass).
    """
    scale = float(np.mean(np.abs(target))) or 1.0
    b = np.asarray(target, np.float64) / scale
    normals = np.asarray(normals, np.float64)
    fits = []
    axes, sharp = np.zeros((0, 3)), np.zeros(0)
    amps = np.zeros((0, b.shape[1]))
    with jax.enable_x64(True):
        n, b_jax = to_device(normals), to_device(b)
        table = to_device(table_values())
        for k in range(1, max_lobes + 1):
            under = _luminance(b) - _luminance(design_numpy(normals, axes, sharp) @ amps)
            axes = np.vstack([axes, normals[int(np.argmax(under))]])
            sharp = np.append(sharp, INITIAL_SHARPNESS)
            # padded to a bucket of lobes (inactive ones: +y, phase 0, amplitude 0, masked out and held
            # there by the gauge rows, _gauge): few compilations
            pad = _bucket(k)
            axes_p = np.vstack([axes, np.tile([0.0, 1.0, 0.0], (pad - k, 1))])
            phases = np.append([_sharpness_parameter(float(l)) for l in sharp], np.zeros(pad - k))
            params0 = (to_device(axes_p), to_device(phases))
            mask = to_device(np.arange(pad) < k, np.float64)
            if max_steps == REFINE_MAX_STEPS:
                program = _refine_nonnegative_lobes if nonnegative else _refine_lobes
                value, successful, steps = _traced.call(program, *params0, n, b_jax, mask, table)
            else:
                residual = _nonnegative_residual if nonnegative else _residual
                value, successful, steps = _refine(residual, params0, n, b_jax, mask, table, max_steps)
            refined = [v[:k] for v in _unpack_numpy(*value[:2])]
            finite = all(np.all(np.isfinite(v)) for v in refined)
            ok = bool(successful) and finite
            if finite:  # Levenberg–Marquardt only accepts steps that lower the cost: its last iterate is
                axes, sharp = refined  # better than the start even where the step budget ran out
            amps = _amplitudes(design_numpy(normals, axes, sharp), b, nonnegative)
            fits.append((axes.copy(), sharp.copy(), amps * scale, ok, int(steps)))
            if enough is not None and enough(fits[-1]):
                break
    return fits


def evaluate(normals, axes, sharpness, amplitudes) -> np.ndarray:
    """The lobes' irradiance at ``normals (M, 3)``: ``(M, C)`` float64."""
    return design_numpy(normals, axes, sharpness) @ np.asarray(amplitudes)
