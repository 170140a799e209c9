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


def lobe_irradiance(cos_alpha, sharpness):
    """``E(α; λ)/a`` for arrays that broadcast: bilinear in (cos α, ln λ) on :func:`_table` (JAX, differentiable).

    The cell is found from ``s = sin(α/2)``, under ``stop_gradient``; within it the weights are linear in
    ``cos α`` itself, so the derivative is finite where a normal meets the axis.
    """
    cos_knots, log_knots, values = _table()
    c = jnp.clip(cos_alpha, -1.0, 1.0)
    s = jax.lax.stop_gradient(jnp.sqrt(jnp.maximum((1.0 - c) * 0.5, 0.0)))
    i = jnp.clip(jnp.floor(s * (TABLE_ANGLES - 1)).astype(jnp.int32), 0, TABLE_ANGLES - 2)
    c0, c1 = jnp.asarray(cos_knots)[i], jnp.asarray(cos_knots)[i + 1]
    wa = (c - c0) / (c1 - c0)
    u = (jnp.log(jnp.clip(sharpness, MIN_SHARPNESS, MAX_SHARPNESS)) - log_knots[0]) / (log_knots[1] - log_knots[0])
    j = jnp.clip(jnp.floor(jax.lax.stop_gradient(u)).astype(jnp.int32), 0, TABLE_SHARPNESS - 2)
    wl = u - j
    v = jnp.asarray(values)
    top = v[j, i] * (1 - wa) + v[j, i + 1] * wa
    bottom = v[j + 1, i] * (1 - wa) + v[j + 1, i + 1] * wa
    return top * (1 - wl) + bottom * wl


def _unpack(params):
    axes, sharpness_logit = params
    axes = axes / jnp.linalg.norm(axes, axis=-1, keepdims=True)
    sharpness = MIN_SHARPNESS + (MAX_SHARPNESS - MIN_SHARPNESS) * jax.nn.sigmoid(sharpness_logit)
    return axes, sharpness


def design(normals, axes, sharpness):
    """``(M, K)``: column k is lobe k's irradiance per unit amplitude at each normal."""
    return lobe_irradiance(normals @ axes.T, jnp.broadcast_to(sharpness, (normals.shape[0], axes.shape[0])))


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
    normals, target, active = data
    axes, sharpness = _unpack(params)
    a = design(normals, axes, sharpness)
    # a trial step through a zero axis makes the design non-finite: that step is given a huge residual,
    # which Levenberg–Marquardt rejects, and the solve below never sees a NaN
    finite = jnp.all(jnp.isfinite(a))
    a = jnp.where(finite, a, 0.0)
    residual = (a * active[None, :]) @ _projected_amplitudes(a, target, active) - target
    return jnp.where(finite, residual, 1e6)


@functools.partial(jax.jit, static_argnums=0)
def _refine(residual, params0, normals, target, active):
    """Levenberg–Marquardt on ``residual`` (:func:`_residual` or :func:`_joint_residual`); the lobes are
    padded to ``max_lobes`` and masked by ``active`` so that one compilation serves every K."""
    sol = optx.least_squares(residual, optx.LevenbergMarquardt(rtol=REFINE_RTOL, atol=REFINE_ATOL), params0,
                             args=(normals, target, active), max_steps=REFINE_MAX_STEPS, throw=False)
    return sol.value, sol.result, sol.stats["num_steps"]


def _joint_residual(params, data):
    """All of a lobe's numbers at once, the amplitudes as squares so that they stay ≥ 0 (the non-negative
    family, where projecting out least-squares amplitudes could make them negative). Squares rather than
    a softplus: an amplitude that wants to be 0 reaches it at a finite parameter instead of drifting
    towards −∞ (on pedestrian_overpass: 4 lobes and 2 s against 7 lobes, 4.6 s and no convergence)."""
    normals, target, active = data
    axes_raw, sharpness_logit, amplitudes_raw = params
    axes, sharpness = _unpack((axes_raw, sharpness_logit))
    return design(normals, axes, sharpness) @ (jnp.square(amplitudes_raw) * active[:, None]) - target


def _sharpness_parameter(lam: float) -> float:
    """The inverse of :func:`_unpack`'s sigmoid map."""
    p = (lam - MIN_SHARPNESS) / (MAX_SHARPNESS - MIN_SHARPNESS)
    return math.log(p / (1.0 - p))


def _amplitudes(a: np.ndarray, b: np.ndarray, nonnegative: bool) -> np.ndarray:
    if nonnegative:
        import scipy.optimize

        return np.stack([scipy.optimize.nnls(a, b[:, c])[0] for c in range(b.shape[1])], axis=1)
    return np.linalg.lstsq(a, b, rcond=None)[0]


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
    fits = []
    axes, sharp = np.zeros((0, 3)), np.zeros(0)
    amps = np.zeros((0, b.shape[1]))
    pad = max_lobes
    with jax.enable_x64(True):
        n = jnp.asarray(normals, jnp.float64)
        for k in range(1, max_lobes + 1):
            under = _luminance(b) - _luminance(np.asarray(design(n, jnp.asarray(axes), jnp.asarray(sharp))) @ amps)
            axes = np.vstack([axes, normals[int(np.argmax(under))]])
            sharp = np.append(sharp, INITIAL_SHARPNESS)
            # padded to max_lobes (inactive lobes: +y, λ = INITIAL, masked out) for one compilation
            axes_p = np.vstack([axes, np.tile([0.0, 1.0, 0.0], (pad - k, 1))])
            sharp_p = np.append(sharp, np.full(pad - k, INITIAL_SHARPNESS))
            active = np.arange(pad) < k
            params0 = (jnp.asarray(axes_p), jnp.asarray([_sharpness_parameter(float(l)) for l in sharp_p]))
            mask = jnp.asarray(active, jnp.float64)
            if nonnegative:
                start = _amplitudes(np.asarray(design(n, jnp.asarray(axes), jnp.asarray(sharp))), b, True)
                start = np.vstack([start, np.zeros((pad - k, b.shape[1]))])
                # square roots, kept off zero so that the refinement can move them
                params0 += (jnp.asarray(np.sqrt(np.maximum(start, 1e-3))),)
                value, result, steps = _refine(_joint_residual, params0, n, jnp.asarray(b), mask)
            else:
                value, result, steps = _refine(_residual, params0, n, jnp.asarray(b), mask)
            refined = [np.asarray(v)[:k] for v in _unpack(value[:2])]
            ok = bool(result == optx.RESULTS.successful) and all(np.all(np.isfinite(v)) for v in refined)
            if ok:  # a failed refinement keeps the greedy start for the next lobe
                axes, sharp = refined
            if nonnegative and ok:
                amps = np.square(np.asarray(value[2]))[:k]
            else:
                amps = _amplitudes(np.asarray(design(n, jnp.asarray(axes), jnp.asarray(sharp))), b, nonnegative)
            fits.append((axes.copy(), sharp.copy(), amps * scale, ok, int(steps)))
            if enough is not None and enough(fits[-1]):
                break
    return fits


def evaluate(normals, axes, sharpness, amplitudes) -> np.ndarray:
    """The lobes' irradiance at ``normals (M, 3)``: ``(M, C)`` float64."""
    with jax.enable_x64(True):
        a = np.asarray(design(jnp.asarray(normals, jnp.float64), jnp.asarray(axes), jnp.asarray(sharpness)))
    return a @ np.asarray(amplitudes)
