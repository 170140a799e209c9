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

The fit (:func:`fit_sg`) is greedy and refined: a lobe is added at the normal where the irradiance is
most under-predicted, the amplitudes are solved by linear least squares (or non-negative least
squares, ``nonnegative=True``, so that the lobes are a physical radiance), and every axis, sharpness
and amplitude is refined by Optimistix Levenberg–Marquardt on the irradiance residual (amplitudes
through a softplus when non-negative). K is chosen by the data: the smallest K whose mean irradiance
error meets the tolerance, up to ``max_lobes``.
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


def _unpack(params, nonnegative: bool):
    axes, log_sharpness, amplitudes = params
    axes = axes / jnp.linalg.norm(axes, axis=-1, keepdims=True)
    sharpness = MIN_SHARPNESS + (MAX_SHARPNESS - MIN_SHARPNESS) * jax.nn.sigmoid(log_sharpness)
    if nonnegative:
        amplitudes = jax.nn.softplus(amplitudes)
    return axes, sharpness, amplitudes


def design(normals, axes, sharpness):
    """``(M, K)``: column k is lobe k's irradiance per unit amplitude at each normal."""
    return lobe_irradiance(normals @ axes.T, jnp.broadcast_to(sharpness, (normals.shape[0], axes.shape[0])))


def _residual(params, data, nonnegative):
    normals, target, active = data
    axes, sharpness, amplitudes = _unpack(params, nonnegative)
    return design(normals, axes, sharpness) @ (amplitudes * active[:, None]) - target


@functools.partial(jax.jit, static_argnums=(4,))
def _refine(params0, normals, target, active, nonnegative):
    """Levenberg–Marquardt on every lobe parameter; the lobes are padded to ``max_lobes`` and masked by
    ``active`` so that one compilation serves every K."""
    residual = functools.partial(_residual, nonnegative=nonnegative)
    sol = optx.least_squares(residual, optx.LevenbergMarquardt(rtol=1e-6, atol=1e-8), params0,
                             args=(normals, target, active), max_steps=100, throw=False)
    return sol.value, sol.result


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
              enough=None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, bool]]:
    """Greedy SG fits of 1, 2, … lobes to ``target (M, C)`` irradiance at ``normals (M, 3)`` (module doc).

    Returns one ``(axes (K, 3), sharpness (K,), amplitudes (K, C), converged)`` per K, stopping at
    ``max_lobes`` or as soon as ``enough(fit)`` says a fit is good enough.
    """
    scale = float(np.mean(np.abs(target))) or 1.0
    b = np.asarray(target, np.float64) / scale
    fits = []
    axes, sharp, amps = np.zeros((0, 3)), np.zeros(0), np.zeros((0, b.shape[1]))
    pad = max_lobes
    with jax.enable_x64(True):
        n = jnp.asarray(normals, jnp.float64)
        for k in range(1, max_lobes + 1):
            under = _luminance(b) - _luminance(np.asarray(design(n, jnp.asarray(axes), jnp.asarray(sharp))) @ amps)
            axes = np.vstack([axes, normals[int(np.argmax(under))]])
            sharp = np.append(sharp, INITIAL_SHARPNESS)
            amps = _amplitudes(np.asarray(design(n, jnp.asarray(axes), jnp.asarray(sharp))), b, nonnegative)
            # padded to max_lobes (inactive lobes: +y, λ = INITIAL, no amplitude) for one compilation
            axes_p = np.vstack([axes, np.tile([0.0, 1.0, 0.0], (pad - k, 1))])
            sharp_p = np.append(sharp, np.full(pad - k, INITIAL_SHARPNESS))
            amps_p = np.vstack([amps, np.zeros((pad - k, b.shape[1]))])
            if nonnegative:  # softplus⁻¹, amplitudes kept off zero so the refinement can move them
                amps_p = np.log(np.expm1(np.maximum(amps_p, 1e-3)))
            active = np.arange(pad) < k
            params0 = (jnp.asarray(axes_p), jnp.asarray([_sharpness_parameter(float(l)) for l in sharp_p]),
                       jnp.asarray(amps_p))
            value, result = _refine(params0, n, jnp.asarray(b), jnp.asarray(active, jnp.float64), nonnegative)
            refined = [np.asarray(v)[:k] for v in _unpack(value, nonnegative)]
            ok = bool(result == optx.RESULTS.successful) and all(np.all(np.isfinite(v)) for v in refined)
            if ok:  # a failed refinement keeps the greedy start for the next lobe
                axes, sharp, amps = refined
            fits.append((axes.copy(), sharp.copy(), amps * scale, ok))
            if enough is not None and enough(fits[-1]):
                break
    return fits


def evaluate(normals, axes, sharpness, amplitudes) -> np.ndarray:
    """The lobes' irradiance at ``normals (M, 3)``: ``(M, C)`` float64."""
    with jax.enable_x64(True):
        a = np.asarray(design(jnp.asarray(normals, jnp.float64), jnp.asarray(axes), jnp.asarray(sharpness)))
    return a @ np.asarray(amplitudes)
