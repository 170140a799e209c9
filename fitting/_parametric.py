"""Parametric response models fitted through the eliminated Debevec–Malik statistics.

Every model gives ``g_θ(z) = ln f⁻¹_θ(b)`` at the normalised brightness
``b = z/(levels − 1)`` (code 0 at half a code, as in :mod:`irradiance.response`):

- ``gamma``: ``f⁻¹(b) = b^γ``, so ``g = γ ln b`` — linear in γ: one lineax solve.
- ``polynomial``: Mitsunaga & Nayar (1999, Eq. 4) ``f⁻¹(b) = Σ_{n=1..N} c_n bⁿ``
  with ``Σ c_n = 1`` (their ``f⁻¹(1) = 1``; ``c_0 = 0``), Levenberg–Marquardt.
- ``emor``: the inverse EMoR of Grossberg & Nayar (2004, §5)
  ``f⁻¹(b) = g0(b) + Σ_{k=1..K} c_k h_k(b)`` (``irradiance/data/invemor.txt``),
  Levenberg–Marquardt. (Coefficients of the *inverse* basis: not those of
  :meth:`irradiance.Response.emor`, which takes the forward basis.)

**Why the fits are cheap.** Eliminating the per-pixel ``ln E_i`` leaves the
data term as a quadratic in the curve values (:mod:`fitting._debevec`):
``E(g) = gᵀHg − 2hᵀg + κ`` with ``H`` (K×K) over a fine basis (one unknown per
code up to 10 bits, else 1024 linear knots). With ``H = VΛVᵀ`` it is the least
squares ``|A g − b|² + const`` with ``A = Λ^½Vᵀ``, ``b = Λ^{-½}Vᵀh`` — K
residuals instead of one per pixel and exposure — so Gauss–Newton/LM on any
model costs ``O(K²)`` per step whatever the number of pixels, and
cross-validation folds are differences of statistics.

**Exposure refinement** (Mitsunaga & Nayar 1999 §4 refine the ratios
together with the polynomial): the statistics are assembled over ``(g, t)``
jointly (``t = ln Δt`` as unknowns, :func:`fitting._exposures.joint_statistics`)
and ``t = t_nominal + N δ`` where the columns of ``N`` span the ratio changes
that keep the shortest exposure fixed and do not rescale the log-time axis
(the exponential ambiguity ``f⁻¹ → (f⁻¹)^γ, t → γt`` of Grossberg & Nayar
2003 cannot be resolved from the images).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from irradiance import InputError

from ._debevec import SolveError, single_blas_thread

MAX_DEGREE = 10
MAX_COMPONENTS = 25
_EPS = 1e-6  # floor of f⁻¹ before the log: keeps g finite where a trial curve dips to 0

#: Weight of the hinge residuals ``min(f⁻¹(b₀), 0)`` and ``min(f⁻¹(b_{i+1}) − f⁻¹(b_i), 0)`` over every
#: sample b_i of the curve: zero for a physical (positive, non-decreasing) inverse response, so it
#: does not bias one. Without it, where the usable codes stop short of the ends (Memorial: 21–254),
#: combinations of EMoR curves that bend f⁻¹ below the usable range let LM run off to infinity
#: (K = 5 on Memorial's R and G: θ ~ 10¹³, f⁻¹ < 0 at code 3, no convergence in 200 steps).
MONOTONE_WEIGHT = 1.0


# ----------------------------------------------------------------------------
# Model curves
# ----------------------------------------------------------------------------
def brightness(codes: np.ndarray, levels: int) -> np.ndarray:
    """``b = z/(levels − 1)`` with code 0 moved to half a code (irradiance.response convention)."""
    b = np.asarray(codes, dtype=np.float64) / (levels - 1)
    return np.where(np.asarray(codes) <= 0, 0.5 / (levels - 1), b)


@functools.lru_cache(maxsize=1)
def inverse_emor() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(B, g0, H)`` of the inverse EMoR: brightness grid (1024,), mean inverse curve, (25, 1024) basis."""
    from irradiance._data import PACKAGE_DATA

    path = Path(PACKAGE_DATA) / "invemor.txt"
    blocks: dict[str, list[float]] = {}
    current = None
    for line in path.read_text().splitlines():
        if "=" in line:
            current, line = (s.strip() for s in line.split("=", 1))
            blocks[current] = []
        if current is not None and line.strip():
            blocks[current].extend(float(v) for v in line.split())
    names = ["B", "g0"] + [f"hinv({k})" for k in range(1, 26)]
    if any(len(blocks.get(n, [])) != 1024 for n in names):
        raise InputError(f"{path}: expected blocks {names[:3]}… of 1024 numbers; reinstall sonda")
    return (np.array(blocks["B"]), np.array(blocks["g0"]),
            np.array([blocks[f"hinv({k})"] for k in range(1, 26)]))


def _emor_tables(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    grid, g0, h = inverse_emor()
    return np.interp(b, grid, g0), np.stack([np.interp(b, grid, hk) for hk in h])


def model_tables(model: str, b: np.ndarray) -> np.ndarray:
    """Per-model constant tables over brightness samples ``b`` (NumPy), rows stacked."""
    if model == "gamma":
        return np.log(b)[None]
    if model == "polynomial":
        return np.stack([b ** n for n in range(1, MAX_DEGREE + 1)])
    g0, h = _emor_tables(b)
    return np.concatenate([g0[None], h])


def _inverse_response(model: str, theta, mask, tables, xp=jnp):
    """``f⁻¹_θ`` (linear) over the samples of ``tables`` for the polynomial and EMoR."""
    if model == "polynomial":
        c_high = theta * mask                              # c_2 … c_N (padded to MAX_DEGREE − 1)
        c = xp.concatenate([(1.0 - c_high.sum())[None], c_high])
        return c @ tables
    return tables[0] + (theta * mask) @ tables[1:]


def model_curve(model: str, theta, mask, tables, xp=jnp):
    """``g_θ`` over the samples of ``tables``; ``mask`` switches parameters on (padding keeps one compile)."""
    if model == "gamma":
        return theta[0] * tables[0]
    return xp.log(xp.maximum(_inverse_response(model, theta, mask, tables, xp), _EPS))


def initial_theta(model: str) -> np.ndarray:
    if model == "gamma":
        return np.array([2.2])
    if model == "polynomial":
        return np.zeros(MAX_DEGREE - 1)
    return np.zeros(MAX_COMPONENTS)


def parameter_mask(model: str, order: int) -> np.ndarray:
    if model == "gamma":
        return np.ones(1)
    if model == "polynomial":
        return (np.arange(2, MAX_DEGREE + 1) <= order).astype(np.float64)
    return (np.arange(1, MAX_COMPONENTS + 1) <= order).astype(np.float64)


def parameter_count(model: str, order: int) -> int:
    return 1 if model == "gamma" else (order - 1 if model == "polynomial" else order)


def check_order(model: str, degree, components) -> int:
    if model == "polynomial":
        n = 4 if degree is None else degree
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_DEGREE:
            raise InputError(f"degree={degree!r}; give a polynomial degree 1..{MAX_DEGREE}")
        return int(n)
    if model == "emor":
        k = 5 if components is None else components
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= MAX_COMPONENTS:
            raise InputError(f"components={components!r}; give 0..{MAX_COMPONENTS} EMoR coefficients")
        return int(k)
    return 1


def parameters_of(model: str, theta: np.ndarray, order: int) -> dict:
    theta = np.asarray(theta, dtype=np.float64)
    if model == "gamma":
        return {"gamma": float(theta[0])}
    if model == "polynomial":
        high = theta[: order - 1]
        return {"coefficients": [0.0, float(1.0 - high.sum()), *map(float, high)], "degree": order}
    return {"basis": "invemor", "coefficients": [float(v) for v in theta[:order]], "components": order}


# ----------------------------------------------------------------------------
# Least-squares form of the eliminated statistics
# ----------------------------------------------------------------------------
def least_squares_form(H: np.ndarray, h: np.ndarray, count: float) -> tuple[np.ndarray, np.ndarray]:
    """``(A, b)`` with ``|A g − b|² = (gᵀHg − 2hᵀg)/N + const`` (eigen-decomposition, module doc).

    ``A`` is square (K × K): rows of numerically zero eigenvalues are zero, so
    that statistics of different pixel sets batch together.
    """
    n = max(count, 1.0)
    lam, vec = np.linalg.eigh(0.5 * (H + H.T) / n)
    keep = lam > lam.max(initial=0.0) * 1e-13
    root = np.sqrt(np.where(keep, lam, 1.0))
    A = np.where(keep[:, None], root[:, None] * vec.T, 0.0)
    b = np.where(keep, (vec.T @ (h / n)) / root, 0.0)
    return A, b


@functools.partial(jax.jit, static_argnames=("model",))
def _lm_fit(theta0, mask, tables, basis_at, A, b, t_nom, t_basis, prior_root, prior_mean, *, model: str):
    """Levenberg–Marquardt on ``r = A·[Φ g_θ ; t_nom + N δ] − b`` (Optimistix, implicit adjoint).

    ``prior_root`` ``(k, k)`` and ``prior_mean`` ``(k,)`` add the rows ``√β S^{-½}(θ − m)`` of a
    Gaussian coefficient prior (:func:`fitting._prior.coefficient_gaussian`); zeros for none.
    """
    k = theta0.shape[0]

    def residual(y, args):
        theta, delta = y[:k], y[k:]
        g = basis_at @ model_curve(model, theta, mask, tables)
        v = jnp.concatenate([g, t_nom + t_basis @ delta])
        # f⁻¹ must be positive and non-decreasing at every sample, observed or not (MONOTONE_WEIGHT)
        f = _inverse_response(model, theta, mask, tables)
        hinge = jnp.minimum(jnp.concatenate([f[:1], jnp.diff(f)]), 0.0)
        return jnp.concatenate([A @ v - b, math.sqrt(MONOTONE_WEIGHT) * hinge, prior_root @ (theta - prior_mean)])

    y0 = jnp.concatenate([theta0, jnp.zeros(t_basis.shape[1], theta0.dtype)])
    solver = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-10)
    sol = optx.least_squares(residual, solver, y0, max_steps=200, throw=False)
    r = residual(sol.value, None)[: b.shape[0]]
    return sol.value, sol.result == optx.RESULTS.successful, jnp.sum(r * r), sol.stats["num_steps"]


@jax.jit
def _linear_fit(M, v0, A, b):
    """One lineax solve of the linear least squares ``min_p |A (M p + v0) − b|²`` (QR, no normal equations)."""
    op = lx.MatrixLinearOperator(A @ M)
    sol = lx.linear_solve(op, b - A @ v0, solver=lx.QR(), throw=False)
    r = A @ (M @ sol.value + v0) - b
    return sol.value, sol.result == lx.RESULTS.successful, jnp.sum(r * r)


def _lm_form(model: str, order: int, tables: np.ndarray, theta0):
    """``(tables, mask, θ0)`` of the one Levenberg–Marquardt program both LM families share.

    Both are ``f = base + (θ·mask)·rows`` before the log: EMoR directly; the
    polynomial with ``Σ c_n = 1`` eliminated, ``f = b + Σ_{n≥2} c_n (bⁿ − b)``
    (rows padded with zeros to :data:`MAX_COMPONENTS`, masked off). So one
    compiled solver serves every order of both (the padded parameters have
    zero Jacobian columns: they never move and do not change the steps).
    """
    if model == "emor":
        th0 = initial_theta(model) if theta0 is None else np.asarray(theta0, np.float64)
        return tables, parameter_mask(model, order), th0
    b = tables[0]
    rows = np.zeros((MAX_COMPONENTS, b.size))
    rows[: MAX_DEGREE - 1] = tables[1:] - b[None, :]
    mask = np.zeros(MAX_COMPONENTS)
    mask[: MAX_DEGREE - 1] = parameter_mask(model, order)
    th0 = np.zeros(MAX_COMPONENTS)
    if theta0 is not None:
        th0[: MAX_DEGREE - 1] = theta0
    return np.concatenate([b[None], rows]), mask, th0


def _lm_theta(model: str, y: np.ndarray) -> np.ndarray:
    return y[: MAX_DEGREE - 1] if model == "polynomial" else y[:MAX_COMPONENTS]


def fit_one(model: str, order: int, A: np.ndarray, b: np.ndarray, tables: np.ndarray,
            theta0: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
    """Fit one model to one least-squares form ``(A, b)`` (per-code samples), warm-started at ``θ0``.

    Returns ``(θ, ok)``; a failure is reported, not raised (cross-validation scores
    it as infinite error). Gamma is one lineax solve; the polynomial and EMoR share
    one compiled Levenberg–Marquardt program (:func:`_lm_form`).
    """
    with jax.enable_x64(True):
        if model == "gamma":
            M = jnp.asarray(tables[0][:, None])
            p, ok, _ = _linear_fit(M, jnp.zeros(tables.shape[1]), jnp.asarray(A), jnp.asarray(b))
            p = np.asarray(p)
            return p, bool(ok) and bool(np.all(np.isfinite(p)))
        if theta0 is not None and not np.all(np.isfinite(theta0)):
            theta0 = None
        lm_tables, mask, th0 = _lm_form(model, order, tables, theta0)
        empty_t, empty_n = np.zeros(0), np.zeros((0, 0))
        y, ok, _, _ = _lm_fit(jnp.asarray(th0), jnp.asarray(mask), jnp.asarray(lm_tables),
                              jnp.asarray(np.eye(A.shape[-1])), jnp.asarray(A), jnp.asarray(b),
                              jnp.asarray(empty_t), jnp.asarray(empty_n),
                              jnp.zeros((th0.size, th0.size)), jnp.zeros(th0.size), model="emor")
        y = _lm_theta(model, np.asarray(y))
    return y, bool(ok) and bool(np.all(np.isfinite(y)))


def fit_statistics(model: str, order: int, A: np.ndarray, b: np.ndarray, tables: np.ndarray,
                   basis_at: np.ndarray, t_nom: np.ndarray | None = None,
                   t_basis: np.ndarray | None = None, theta0: np.ndarray | None = None,
                   coefficient_prior: tuple[np.ndarray, np.ndarray] | None = None):
    """Fit one channel's model to least-squares statistics ``(A, b)``; returns ``(θ, δ, loss, steps)``.

    ``basis_at`` maps the model's samples to the statistics' coefficients
    (identity for per-code statistics). ``t_nom``/``t_basis`` are given when
    the exposure times are refined (``A`` then spans ``[g; t]``).
    ``coefficient_prior`` ``(√β S^{-½}, m)`` over the model's ``parameter_count`` coefficients adds
    ``β (θ − m)ᵀ S⁻¹ (θ − m)`` to the objective (MAP; :func:`fitting._prior.coefficient_gaussian`).
    """
    t_nom = np.zeros(0) if t_nom is None else np.asarray(t_nom, np.float64)
    t_basis = np.zeros((t_nom.size, 0)) if t_basis is None else np.asarray(t_basis, np.float64)
    with jax.enable_x64(True):
        if model == "gamma":  # linear in (γ, δ): one solve
            phi = basis_at @ tables[0]
            kg, kt = phi.size, t_nom.size
            M = np.zeros((kg + kt, 1 + t_basis.shape[1]))
            M[:kg, 0] = phi
            M[kg:, 1:] = t_basis
            v0 = np.concatenate([np.zeros(kg), t_nom])
            if coefficient_prior is not None:  # one more "equation" on γ: √β (γ − m)/σ_γ
                root, mean = (np.asarray(x, np.float64).reshape(-1) for x in coefficient_prior)
                M = np.vstack([M, np.eye(1, M.shape[1])])
                v0 = np.concatenate([v0, [0.0]])
                A = np.block([[A, np.zeros((A.shape[0], 1))], [np.zeros((1, A.shape[1])), root[:1, None]]])
                b = np.concatenate([b, root[:1] * mean[:1]])
            p, ok, loss = _linear_fit(jnp.asarray(M), jnp.asarray(v0), jnp.asarray(A), jnp.asarray(b))
            p, ok, loss, steps = np.asarray(p), bool(ok), float(loss), 1
            theta, delta = p[:1], p[1:]
        else:  # one compiled LM program for the polynomial and EMoR (_lm_form)
            lm_tables, lm_mask, th0 = _lm_form(model, order, tables, theta0)
            root = np.zeros((th0.size, th0.size))
            mean = np.zeros(th0.size)
            if coefficient_prior is not None:
                r, m = (np.asarray(x, np.float64) for x in coefficient_prior)
                n = m.size
                root[:n, :n] = r
                mean[:n] = m
            y, ok, loss, steps = _lm_fit(jnp.asarray(th0, jnp.float64), jnp.asarray(lm_mask),
                                         jnp.asarray(lm_tables), jnp.asarray(basis_at), jnp.asarray(A),
                                         jnp.asarray(b), jnp.asarray(t_nom), jnp.asarray(t_basis),
                                         jnp.asarray(root), jnp.asarray(mean), model="emor")
            y, ok, loss, steps = np.asarray(y), bool(ok), float(loss), int(steps)
            theta, delta = _lm_theta(model, y[: th0.size]), y[th0.size:]
    if not ok or not np.all(np.isfinite(theta)):
        raise SolveError(
            f"the {model} fit did not converge (Optimistix result not successful); try model='debevec', "
            "a lower degree/fewer components, or more exposures"
        )
    return theta, delta, loss, steps


def fine_basis(levels: int):
    """The basis parametric statistics are assembled on: per code up to 10 bits, else 1024 knots."""
    from ._knots import Basis

    return Basis("code", levels, levels) if levels <= 1024 else Basis("linear", levels, 1024)


def fit(prep, model: str, *, timer, finish, degree=None, components=None, refine_exposures=False,
        prior=None):
    """Fit ``model`` to every channel of a :class:`fitting.response.Prepared` bracket.

    With ``prior`` (a :class:`fitting.ResponsePrior`) the coefficients get the Gaussian that the
    prior's curves induce on them (:func:`fitting._prior.coefficient_gaussian`), weighted by the
    prior's learned strength β for the bracket (MAP).
    """
    from . import _exposures

    order = check_order(model, degree, components)
    basis = fine_basis(prep.levels)
    knots_b = brightness(np.clip(basis.knot_codes(), 0, prep.levels - 1), prep.levels)
    tables = model_tables(model, knots_b)
    basis_at = np.eye(basis.size)
    thetas, losses, steps_all = [], [], []
    diagnostics: dict = {}
    t_nom = prep.log_times
    log_times = None
    # with a prior, the equations carry the prior's data weights: its learned β is relative to them
    weights = None
    if prior is not None:
        from .response import prior_weights

        weights = prior_weights(prep, prior)
    with timer("assemble"):
        if refine_exposures:
            stats = [_exposures.joint_statistics(prep, ch, basis, weights=weights)
                     for ch in range(prep.channel_count)]
        else:
            stats = [prep.statistics(ch, basis, weights=weights) for ch in range(prep.channel_count)]
    t_basis = _exposures.ratio_basis(t_nom) if refine_exposures else None
    deltas = []
    gaussian, betas = None, {}
    if prior is not None:
        from ._prior import bracket_residual, coefficient_gaussian

        with timer("prior"):
            gaussian = coefficient_gaussian(prior, model, order)
    with timer("solve"):
        for ch, eq in enumerate(stats):
            with single_blas_thread():
                A, b = least_squares_form(eq.H, eq.h, eq.count)
            coef_prior = None
            if gaussian is not None:
                deq = prep.normal_equations(ch, weights=weights)
                beta = prior.strength(t_nom, bracket_residual(deq, prep.R, prep.anchor, t_nom))
                betas[prep.channels[ch]] = beta
                coef_prior = (math.sqrt(beta) * gaussian[0], gaussian[1])
            theta, delta, loss, steps = fit_statistics(
                model, order, A, b, tables, basis_at,
                t_nom if refine_exposures else None, t_basis, coefficient_prior=coef_prior)
            thetas.append(theta)
            deltas.append(delta)
            losses.append(loss)
            steps_all.append(steps)
    if refine_exposures:
        delta = np.mean(deltas, axis=0)  # one camera: the channels share the times
        log_times = t_nom + t_basis @ delta
        diagnostics["exposure_refinement"] = _exposures.describe(t_nom, log_times)
    codes_b = brightness(np.arange(prep.levels), prep.levels)
    all_tables = model_tables(model, codes_b)
    curves = np.stack([np.asarray(model_curve(model, np.asarray(th), parameter_mask(model, order),
                                              all_tables, xp=np)) for th in thetas], axis=1)
    per = [parameters_of(model, th, order) for th in thetas]
    parameters = {"channels": dict(zip(prep.channels, per))}
    if refine_exposures:
        parameters["exposure_times"] = np.exp(log_times).tolist()
    if prior is not None:
        parameters["prior"] = {"strength": betas, "source": prior.info.get("source", "learned"),
                               "kind": "Gaussian on the coefficients, from the prior's curves"}
    diagnostics["solver_steps"] = dict(zip(prep.channels, steps_all))
    diagnostics["objective"] = dict(zip(prep.channels, losses))
    return finish(prep, curves, model, parameters, None, diagnostics, timer, log_times)
