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
exactly inside the residual), then solved by linear least squares. With ``nonnegative=True`` (the
lobes a physical radiance) every number is refined at once, the amplitudes as squares, started from
non-negative least squares. K is chosen by the data: the smallest K whose mean irradiance error meets
the tolerance, up to ``max_lobes``. The fit reads every other row and column of the 64 × 32 fit grid.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .lighting import _luminance

#: Gauss–Legendre nodes of the irradiance integral (resolves lobes up to λ ≈ MAX_SHARPNESS)
NODES = 128
MAX_SHARPNESS = 400.0
MIN_SHARPNESS = 0.05
INITIAL_SHARPNESS = 4.0
#: the table the fit interpolates: TABLE_ANGLES values of s = sin(α/2) (uniform, so fine where cos α → 1 and
#: sharp lobes change fastest) × TABLE_SHARPNESS values of ln λ
TABLE_ANGLES = 513
TABLE_SHARPNESS = 161
#: Levenberg–Marquardt's stopping rule for the refinement (optimistix's Cauchy test on the parameters, whose
#: scale is 1: unit axes, logit sharpness, amplitudes over the mean irradiance: a change of 1e-4 moves the
#: irradiance far less than the 1 % tolerance; 1e-6 gave the same errors in 1.5–2× the steps) and its budget
REFINE_RTOL = 1e-4
REFINE_ATOL = 1e-6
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


def _unpack(params):
    axes, sharpness_logit = params
    axes = axes / jnp.linalg.norm(axes, axis=-1, keepdims=True)
    sharpness = MIN_SHARPNESS + (MAX_SHARPNESS - MIN_SHARPNESS) * jax.nn.sigmoid(sharpness_logit)
    return axes, sharpness


def design(normals, axes, sharpness, values=None):
    """``(M, K)``: column k is lobe k's irradiance per unit amplitude at each normal (``values``: the table,
    :func:`table_values`, read when None)."""
    return lobe_irradiance(normals @ axes.T, jnp.broadcast_to(sharpness, (normals.shape[0], axes.shape[0])), values)


def _projected_amplitudes(a, target, active):
    """The least-squares amplitudes of the active columns of ``a`` (inactive ones: 0): the K × K normal
    equations, ridged by 1e-9 of the Gram matrix's mean diagonal (two lobes on one axis are collinear),
    solved by LU. Inside the residual, so plain ``jnp.linalg.solve``: lineax's checks would raise on a
    rejected trial step's NaN."""
    a = a * active[None, :]
    gram = a.T @ a
    ridge = 1e-9 * jnp.trace(gram) / jnp.maximum(jnp.sum(active), 1.0)
    gram = gram + jnp.diag(1.0 - active) + ridge * jnp.eye(gram.shape[0], dtype=gram.dtype)
    return jnp.linalg.solve(gram, a.T @ target)


def _residual(params, data):
    """Variable projection (Golub & Pereyra 1973): the amplitudes are linear, so for given axes and
    sharpness they are solved exactly, and Levenberg–Marquardt sees ``(I − A A⁺) b`` over the 4 K
    nonlinear numbers alone."""
    normals, target, active, values = data
    axes, sharpness = _unpack(params)
    a = design(normals, axes, sharpness, values)
    # a trial step through a zero axis makes the design non-finite: that step is given a huge residual,
    # which Levenberg–Marquardt rejects, and the solve below never sees a NaN
    finite = jnp.all(jnp.isfinite(a))
    a = jnp.where(finite, a, 0.0)
    residual = (a * active[None, :]) @ _projected_amplitudes(a, target, active) - target
    return jnp.where(finite, residual, 1e6)


@functools.partial(jax.jit, static_argnums=0)
def _refine(residual, params0, normals, target, active, values):
    """Levenberg–Marquardt on ``residual`` (:func:`_residual` or :func:`_joint_residual`); the lobes are
    padded to ``max_lobes`` and masked by ``active`` so that one compilation serves every K."""
    sol = optx.least_squares(residual, optx.LevenbergMarquardt(rtol=REFINE_RTOL, atol=REFINE_ATOL), params0,
                             args=(normals, target, active, values), max_steps=REFINE_MAX_STEPS, throw=False)
    return sol.value, sol.result, sol.stats["num_steps"]


def _joint_residual(params, data):
    """All of a lobe's numbers at once, the amplitudes as squares so that they stay ≥ 0 (the non-negative
    family, where projecting out least-squares amplitudes could make them negative). Squares rather than
    a softplus: an amplitude that wants to be 0 reaches it at a finite parameter instead of drifting
    towards −∞ (on pedestrian_overpass: 4 lobes and 2 s against 7 lobes, 4.6 s and no convergence)."""
    normals, target, active, values = data
    axes_raw, sharpness_logit, amplitudes_raw = params
    axes, sharpness = _unpack((axes_raw, sharpness_logit))
    return design(normals, axes, sharpness, values) @ (jnp.square(amplitudes_raw) * active[:, None]) - target


def _sharpness_parameter(lam: float) -> float:
    """The inverse of :func:`_unpack`'s sigmoid map."""
    p = (lam - MIN_SHARPNESS) / (MAX_SHARPNESS - MIN_SHARPNESS)
    return math.log(p / (1.0 - p))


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


def _unpack_numpy(axes, sharpness_logit):
    axes = np.asarray(axes, np.float64)
    axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    return axes, MIN_SHARPNESS + (MAX_SHARPNESS - MIN_SHARPNESS) / (1.0 + np.exp(-np.asarray(sharpness_logit)))


def fit_lobes(normals: np.ndarray, target: np.ndarray, max_lobes: int, *, nonnegative: bool = False,
              enough=None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, bool, int]]:
    """Greedy SG fits of 1, 2, … lobes to ``target (M, C)`` irradiance at ``normals (M, 3)`` (module doc).

    Returns one ``(axes (K, 3), sharpness (K,), amplitudes (K, C), converged, LM steps)`` per K, stopping at
    ``max_lobes`` or as soon as ``enough(fit)`` says a fit is good enough. The axes and sharpness are
    refined with the amplitudes projected out (:func:`_residual`), and the amplitudes are then the least-
    squares ones at those lobes; with ``nonnegative`` every number is refined at once, the amplitudes
    as squares (:func:`_joint_residual`; projecting them out, then non-negative least squares, needed 8
    lobes where the joint fit needs 4 on pedestrian_overpass).
    """
    scale = float(np.mean(np.abs(target))) or 1.0
    b = np.asarray(target, np.float64) / scale
    normals = np.asarray(normals, np.float64)
    fits = []
    axes, sharp = np.zeros((0, 3)), np.zeros(0)
    amps = np.zeros((0, b.shape[1]))
    with jax.enable_x64(True):
        n, b_jax = jnp.asarray(normals), jnp.asarray(b)
        table = jnp.asarray(table_values())
        for k in range(1, max_lobes + 1):
            under = _luminance(b) - _luminance(design_numpy(normals, axes, sharp) @ amps)
            axes = np.vstack([axes, normals[int(np.argmax(under))]])
            sharp = np.append(sharp, INITIAL_SHARPNESS)
            # padded to a bucket of lobes (inactive ones: +y, λ = INITIAL, masked out): few compilations
            pad = _bucket(k)
            axes_p = np.vstack([axes, np.tile([0.0, 1.0, 0.0], (pad - k, 1))])
            sharp_p = np.append(sharp, np.full(pad - k, INITIAL_SHARPNESS))
            params0 = (jnp.asarray(axes_p), jnp.asarray([_sharpness_parameter(float(l)) for l in sharp_p]))
            mask = jnp.asarray(np.arange(pad) < k, jnp.float64)
            if nonnegative:
                start = _amplitudes(design_numpy(normals, axes, sharp), b, True)
                start = np.vstack([start, np.zeros((pad - k, b.shape[1]))])
                # square roots, kept off zero so that the refinement can move them
                params0 += (jnp.asarray(np.sqrt(np.maximum(start, 1e-3))),)
                value, result, steps = _refine(_joint_residual, params0, n, b_jax, mask, table)
            else:
                value, result, steps = _refine(_residual, params0, n, b_jax, mask, table)
            refined = [v[:k] for v in _unpack_numpy(*value[:2])]
            ok = bool(result == optx.RESULTS.successful) and all(np.all(np.isfinite(v)) for v in refined)
            if ok:  # a failed refinement keeps the greedy start for the next lobe
                axes, sharp = refined
            if nonnegative and ok:
                amps = np.square(np.asarray(value[2]))[:k]
            else:
                amps = _amplitudes(design_numpy(normals, axes, sharp), b, nonnegative)
            fits.append((axes.copy(), sharp.copy(), amps * scale, ok, int(steps)))
            if enough is not None and enough(fits[-1]):
                break
    return fits


def evaluate(normals, axes, sharpness, amplitudes) -> np.ndarray:
    """The lobes' irradiance at ``normals (M, 3)``: ``(M, C)`` float64."""
    return design_numpy(normals, axes, sharpness) @ np.asarray(amplitudes)
