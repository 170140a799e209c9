"""A response prior learned from measured curves: :class:`ResponsePrior`, :func:`learn_response_prior`.

**The model.** Camera curves are not arbitrary: the 201 measured curves of DoRF
(Grossberg & Nayar 2003) span a low-dimensional family. The prior is a
Gaussian over the anchored log inverse response on *normalised brightness*
``b = z/(levels − 1)`` (one prior for every bit depth)::

    g(b) = ln max(f⁻¹(b), ε) − ln f⁻¹(½),     f⁻¹(1) = 1,   ε = FLOOR = 10⁻⁵
    g ~ N(μ, W Wᵀ + Ψ),   μ, ψ = diag Ψ: (M,),   W: (M, k)

on a grid of ``M = GRID`` brightness values: a *factor analysis* model
(Rubin & Thayer 1982, "EM algorithms for ML factor analysis", Psychometrika
47; Bishop, *PRML*, 2006, §12.2.4) — a low-rank part ``W`` for the shapes that
cameras share and a per-brightness residual variance ``ψ(b)``. Factor analysis
is used rather than PCA because it is invariant to the scale of each
coordinate: in the darkest codes ``ln f⁻¹`` varies by several units between
cameras (pedestals, toes), and PCA of raw ``ln f⁻¹`` spends its components on
them (the prior then hurts); factor analysis puts that spread into ``ψ(b)``, so
the prior is weak exactly where the cameras disagree and the data decide there.
:func:`learn_response_prior` chooses ``k`` by K-fold cross-validation of the
held-out log-likelihood over the training curves. That criterion is dominated
by the darkest codes, where the curves spread most, so the bundled prior's
``k`` is chosen instead by what it is for: the curve error of MAP fits on
validation curves left out of the prior (``python -m experiments response_prior``).

**As a term of the Debevec–Malik problem.** At a solve's basis (``g = Φc``,
:mod:`fitting._knots`) the prior is evaluated at the coefficients' code
positions (exact for per-code unknowns and linear hats, the control points of
a cubic B-spline approximately) and re-anchored at ``z_mid``, giving ``μ_c`` and
the precision ``P_c = (W_c W_cᵀ + Ψ_c)⁻¹``. The MAP curve minimises::

    (1/N) Σ ω r²  +  λ cᵀRc  +  β (c − μ_c)ᵀ P_c (c − μ_c),     aᵀc = 0

— still quadratic, so still one linear solve (:func:`map_solve`). The data
weights ω are the prior's own (:meth:`ResponsePrior.weight_table`): the inverse
of an equation's expected variance in ln units, ``1/E[g′(z)²]`` under the prior,
since code noise becomes ``g′(z)·σ_z`` of ln E; Debevec & Malik's hat weight
gives a dark code on a steep toe as much say as a bright code a hundred times
more precise. (Priors saved before 2026-12-23 were tuned with the hat weights and
keep them: ``data_weights="hat"``.) ``β`` is the
prior's strength relative to the normalised data term, learned offline with
``λ`` on simulated brackets of validation curves that the prior was learned
without (``python -m experiments response_prior``), as
``ln β = b₀ + b₁ ln s + b₂ ln J + b₃ ln σ̂`` (``s`` the exposure spacing in
stops, ``J`` the number of exposures, ``σ̂`` the bracket's own residual level:
:func:`strength_features`). Read as a posterior, the objective is
``−(β/2)·ln p(c | data)`` with the learned prior exact and ``β`` the data's
effective variance per normalised equation, so the posterior covariance is
``Σ_c = κ β Q (Qᵀ M Q)⁻¹ Qᵀ`` (``M`` the system matrix, ``Q`` a basis of the
gauge-fixed subspace) with ``κ`` (``posterior_scale``) calibrated on the
validation brackets so that 95 % bands cover the truth at 95 % of codes.

A prior is data, not code: :meth:`ResponsePrior.save` writes a ``.npz``
(``allow_pickle=False``) with the arrays, the hyperparameters and what it was
learned from; :meth:`ResponsePrior.dorf` loads the bundled one, learned from
the even-indexed DoRF curves only (the odd ones are the test set).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from irradiance import InputError, Response

from ._model_file import json_default, load_model, save_model

__all__ = ["ResponsePrior", "learn_response_prior", "resolve_prior", "GRID", "FLOOR"]

#: Samples of normalised brightness b ∈ [0, 1] on which a prior is defined (DoRF's own resolution).
GRID = 1024
#: Floor ε of f⁻¹ (normalised, f⁻¹(1) = 1) before the log: a black pedestal has f⁻¹ = 0 (module doc).
FLOOR = 1e-5
#: Least residual variance ψ(b) (ln² units): at b = ½ every anchored curve is 0, and a zero
#: variance would make the precision infinite there.
MIN_NOISE = 1e-6
#: Data weightings of the MAP solve (:meth:`ResponsePrior.weight_table`).
DATA_WEIGHTS = ("slope", "hat")
#: Width of the slope weights' taper at each end of a channel's valid codes (share of the code range).
WEIGHT_TAPER = 8 / 255
#: Candidate numbers of factors for ``components="auto"``.
COMPONENT_CANDIDATES = (2, 4, 6, 8, 10, 12, 16, 20)
#: EM iterations of the factor analysis (it stops earlier when the log-likelihood settles).
EM_ITERATIONS = 600
FORMAT = "sonda.response_prior"
FORMAT_VERSION = 1
BUNDLED = Path(__file__).resolve().parent / "data" / "dorf_prior.npz"


def _grid() -> np.ndarray:
    return np.linspace(0.0, 1.0, GRID)


def _anchored_log(inverse: np.ndarray) -> np.ndarray:
    """``ln max(f⁻¹, ε) − ln f⁻¹(½)`` on the grid, rows are curves (f⁻¹ normalised to f⁻¹(1) = 1)."""
    g = np.log(np.maximum(inverse, FLOOR))
    mid = np.array([np.interp(0.5, _grid(), row) for row in g])
    return g - mid[:, None]


def curves_from_dorf(irradiance: np.ndarray, brightness: np.ndarray) -> np.ndarray:
    """DoRF's ``(I, B)`` rows (``B = f(I)``, both in [0, 1]) as anchored log inverses on the grid."""
    from irradiance.response import _invert_monotone, _monotone_envelope

    b = _grid()
    rows = []
    for i_row, b_row in zip(np.asarray(irradiance, np.float64), np.asarray(brightness, np.float64)):
        order = np.argsort(i_row, kind="stable")
        env = _monotone_envelope(np.clip(b_row[order], 0.0, 1.0))
        rows.append(_invert_monotone(np.clip(i_row[order], 0.0, 1.0), env, b))
    return _anchored_log(np.array(rows))


def curves_from_responses(responses: Sequence[Response]) -> np.ndarray:
    """Each channel of each :class:`Response` as an anchored log inverse on the grid."""
    rows = []
    for r in responses:
        b = np.arange(r.levels, dtype=np.float64) / (r.levels - 1)
        b[0] = 0.5 / (r.levels - 1)            # code 0 at half a code (irradiance.response)
        for ch in range(r.channel_count):
            g = r.log_exposure[:, ch] - r.log_exposure[-1, ch]    # f⁻¹(1) = 1
            rows.append(np.exp(np.interp(_grid(), b, g)))
    return _anchored_log(np.array(rows))


def _read_source(source) -> tuple[np.ndarray, list[str]]:
    """``(curves, names)`` of one source: a DoRF ``.mat``, a ``response.json``, a folder of them."""
    path = Path(source)
    if path.is_dir():
        files = sorted(path.rglob("*.json"))
        if not files:
            raise InputError(f"{path}: no response .json file in this folder (or below); give "
                             "files written by `python -m fitting calibrate`")
        responses = [Response.load(f) for f in files]
        names = [f"{f}:{ch}" for f, r in zip(files, responses) for ch in r.channels]
        return curves_from_responses(responses), names
    if not path.exists():
        raise InputError(f"{path}: no such file or folder; give DoRF's 201_CRF_data.mat, response "
                         ".json files or a folder of them")
    if path.suffix.lower() == ".mat":
        from irradiance import dorf_curves

        irr, bright = dorf_curves(path)
        return curves_from_dorf(irr, bright), [f"{path.name}[{i}]" for i in range(irr.shape[0])]
    if path.suffix.lower() == ".json":
        r = Response.load(path)
        return curves_from_responses([r]), [f"{path}:{ch}" for ch in r.channels]
    raise InputError(f"{path}: not a curve source; give a DoRF .mat file, a response .json or a folder")


def _curve_matrix(curves) -> tuple[np.ndarray, list[str]]:
    """Training curves as an ``(n, GRID)`` matrix of anchored log inverses, and their names."""
    if isinstance(curves, np.ndarray):
        arr = np.asarray(curves, np.float64)
        if arr.ndim != 2 or arr.shape[1] != GRID:
            raise InputError(f"curves has shape {arr.shape}; give ({GRID},)-sample anchored log inverse "
                             "curves as rows, Response objects, or files")
        return arr, [f"row {i}" for i in range(arr.shape[0])]
    if isinstance(curves, (str, os.PathLike)):
        curves = [curves]
    items = list(curves)
    if not items:
        raise InputError("curves is empty; give measured curves to learn from")
    if all(isinstance(c, Response) for c in items):
        names = [f"curve {i}:{ch}" for i, r in enumerate(items) for ch in r.channels]
        return curves_from_responses(items), names
    mats, names = [], []
    for item in items:
        if isinstance(item, Response):
            mats.append(curves_from_responses([item]))
            names += [f"response:{ch}" for ch in item.channels]
        elif isinstance(item, (str, os.PathLike)):
            m, n = _read_source(item)
            mats.append(m)
            names += n
        else:
            raise InputError(f"cannot learn a prior from {type(item).__name__}; give Response objects, "
                             "a DoRF .mat file, response .json files or folders")
    return np.concatenate(mats, axis=0), names


# ----------------------------------------------------------------------------
# Factor analysis (EM)
# ----------------------------------------------------------------------------
def _fa_loglik(D: np.ndarray, W: np.ndarray, psi: np.ndarray) -> float:
    """Mean Gaussian log-likelihood of the centred rows ``D`` under ``N(0, WWᵀ + diag ψ)`` (Woodbury)."""
    n, d = D.shape
    k = W.shape[1]
    Wp = W / psi[:, None]
    Mk = np.eye(k) + W.T @ Wp
    L = np.linalg.cholesky(Mk)
    logdet = float(np.sum(np.log(psi)) + 2.0 * np.sum(np.log(np.diag(L))))
    Dp = D / psi
    proj = np.linalg.solve(L, (D @ Wp).T)                      # (k, n)
    quad = np.sum(D * Dp, axis=1) - np.sum(proj * proj, axis=0)
    return float(np.mean(-0.5 * (quad + logdet + d * math.log(2.0 * math.pi))))


def factor_analysis(D: np.ndarray, k: int, *, iterations: int = EM_ITERATIONS, tol: float = 1e-9):
    """Maximum-likelihood factor analysis of centred rows ``D`` (n, d) by EM: ``(W (d, k), ψ (d,))``.

    Rubin & Thayer (1982) EM: with ``G = (I + Wᵀ Ψ⁻¹ W)⁻¹`` the posterior of the
    factors is ``E[z|x] = G Wᵀ Ψ⁻¹ x``, ``E[zzᵀ|x] = G + E[z]E[z]ᵀ``; the M step
    is ``W = (Σ x E[z]ᵀ)(Σ E[zzᵀ])⁻¹``, ``ψ = diag(S − W Σ E[z]xᵀ / n)``, floored
    at :data:`MIN_NOISE`. Initialised from the top-k principal components
    (deterministic: the result depends only on ``D``).
    """
    n, d = D.shape
    S_diag = np.mean(D * D, axis=0)
    _, s, vt = np.linalg.svd(D, full_matrices=False)
    k = int(min(k, vt.shape[0]))
    W = vt[:k].T * (s[:k] / math.sqrt(n))
    psi = np.maximum(S_diag - np.sum(W * W, axis=1), MIN_NOISE)
    previous = -math.inf
    for it in range(iterations):
        Wp = W / psi[:, None]
        G = np.linalg.inv(np.eye(k) + W.T @ Wp)
        Ez = D @ Wp @ G                                        # (n, k)
        Ezz = n * G + Ez.T @ Ez
        XZ = D.T @ Ez                                          # (d, k)
        W = np.linalg.solve(Ezz.T, XZ.T).T
        psi = np.maximum(S_diag - np.sum(W * XZ, axis=1) / n, MIN_NOISE)
        if it % 20 == 19:
            ll = _fa_loglik(D, W, psi)
            if ll - previous < tol * max(1.0, abs(ll)):
                break
            previous = ll
    # sign convention (deterministic output): each factor's largest entry positive
    signs = np.sign(W[np.argmax(np.abs(W), axis=0), np.arange(k)])
    return W * np.where(signs == 0, 1.0, signs), psi


def _cv_components(G: np.ndarray, candidates, folds: int, seed: int) -> tuple[int, list[dict]]:
    """Number of factors with the best mean held-out log-likelihood (K-fold over curves)."""
    n = G.shape[0]
    order = np.random.default_rng(seed).permutation(n)
    split = np.array_split(order, folds)
    rows = []
    for k in candidates:
        if k >= n - n // folds - 1:
            continue
        scores = []
        for held in split:
            train = np.setdiff1d(order, held)
            mu = G[train].mean(axis=0)
            W, psi = factor_analysis(G[train] - mu, k)
            scores.append(_fa_loglik(G[held] - mu, W, psi))
        rows.append({"components": int(k), "heldout_loglik": float(np.mean(scores)),
                     "heldout_se": float(np.std(scores, ddof=1) / math.sqrt(folds))})
    if not rows:
        raise InputError(f"learning a prior needs more curves: {n} given, at least {max(4, folds + 2)}")
    best = max(rows, key=lambda r: r["heldout_loglik"])
    # the smallest model within one standard error of the best (one-SE rule)
    eligible = [r for r in rows if r["heldout_loglik"] >= best["heldout_loglik"] - best["heldout_se"]]
    return min(r["components"] for r in eligible), rows


# ----------------------------------------------------------------------------
# The prior
# ----------------------------------------------------------------------------
def strength_features(log_times, residual: float) -> np.ndarray:
    """``(1, ln s, ln J, ln σ̂)``: what the learned strength β depends on.

    ``s`` is the median exposure spacing in stops (≥ ¼), ``J`` the number of
    exposures and ``σ̂`` the bracket's own noise level: the weighted RMS
    residual per equation (ln units, ≥ 10⁻⁴) of the prior-free Debevec solve
    with λ from the spacing (:func:`fitting._smoothness.auto_smoothness`).
    """
    from ._smoothness import spacing_stops

    lt = np.asarray(log_times, np.float64).reshape(-1)
    return np.array([1.0, math.log(max(spacing_stops(lt), 0.25)), math.log(max(lt.size, 2)),
                     math.log(max(float(residual), 1e-4))])


#: ``σ̂`` where the bracket cannot measure it (no pixel well exposed in two exposures of the channel, or
#: too few to tie the prior-free curve down): its floor. With no data equations the MAP curve is the
#: prior's mean whatever β, so the value only has to be finite.
UNMEASURED_RESIDUAL = 1e-4


def bracket_residual(eq, R, anchor, log_times) -> float:
    """``σ̂`` of :func:`strength_features`: RMS residual of the prior-free solve of one channel.

    A channel whose exposures do not overlap (no equations, or a prior-free system that is singular even
    with 1000 × the usual λ) gets :data:`UNMEASURED_RESIDUAL`: the prior then carries the curve.
    """
    from ._debevec import SolveError, solve_normal
    from ._smoothness import auto_smoothness

    if eq.count <= 0:
        return UNMEASURED_RESIDUAL
    for scale in (1.0, 1e3):
        try:
            c = solve_normal(eq, R, scale * auto_smoothness(log_times), anchor)
        except SolveError:
            continue
        return math.sqrt(max(eq.energy(c), 0.0) / max(eq.count, 1.0))
    return UNMEASURED_RESIDUAL

#: Hyperparameters of a prior learned without training brackets of its own, used only when the bundled
#: prior is missing: :func:`learn_response_prior` copies the bundled prior's, which describe the data
#: term (how much a normalised equation is worth), not the curves, so they carry over to other curve sets.
FALLBACK_HYPERPARAMETERS = {"log_strength": [math.log(3e-7), 1.5, 0.0, 0.0], "smoothness": 1e-3,
                            "posterior_scale": 1.0}


@dataclasses.dataclass(frozen=True, eq=False)
class ResponsePrior:
    """A Gaussian prior over anchored log inverse responses ``g(b)`` (module doc).

    Attributes:
        mean: ``(GRID,)`` μ(b) in ln units, 0 at b = ½.
        loadings: ``(GRID, k)`` factor loadings W.
        noise: ``(GRID,)`` residual variance ψ(b) (ln²).
        hyperparameters: ``log_strength`` ``[b₀, b₁, b₂, b₃]`` of
            ``ln β = b₀ + b₁ ln s + b₂ ln J + b₃ ln σ̂`` (:meth:`strength`),
            ``smoothness`` λ, and
            ``posterior_scale`` κ (module doc).
        info: what it was learned from (sources, curve names or indices,
            the component selection, variance explained).
    """

    mean: np.ndarray
    loadings: np.ndarray
    noise: np.ndarray
    hyperparameters: dict
    info: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        mean = np.array(self.mean, np.float64)
        W = np.array(self.loadings, np.float64)
        psi = np.array(self.noise, np.float64)
        if W.ndim == 1:
            W = W[:, None]
        if mean.shape != (GRID,) or W.ndim != 2 or W.shape[0] != GRID or psi.shape != (GRID,):
            raise InputError(f"a response prior needs mean ({GRID},), loadings ({GRID}, k) and noise "
                             f"({GRID},); got {mean.shape}, {W.shape}, {psi.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(W)) and np.all(np.isfinite(psi))):
            raise InputError("a response prior holds NaN or Inf; relearn it from finite curves")
        if np.any(psi <= 0):
            raise InputError("a response prior's residual variance must be positive everywhere")
        hp = dict(self.hyperparameters)
        try:
            ls = [float(v) for v in hp["log_strength"]]
            lam = float(hp["smoothness"])
            kappa = float(hp["posterior_scale"])
        except (KeyError, TypeError, ValueError):
            raise InputError("a response prior's hyperparameters need log_strength [b0, b1, b2, b3], "
                             "smoothness and posterior_scale") from None
        if len(ls) != 4 or not all(math.isfinite(v) for v in ls + [lam, kappa]) or lam < 0 or kappa <= 0:
            raise InputError(f"a response prior's hyperparameters are out of range: {hp}")
        weights = hp.get("data_weights", "hat")     # priors saved before 2026-12-23 were tuned with the hat
        if weights not in DATA_WEIGHTS:
            raise InputError(f"a response prior's data_weights is {weights!r}; expected one of "
                             f"{', '.join(DATA_WEIGHTS)}")
        for arr in (mean, W, psi):
            arr.setflags(write=False)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "loadings", W)
        object.__setattr__(self, "noise", psi)
        object.__setattr__(self, "hyperparameters",
                           {"log_strength": ls, "smoothness": lam, "posterior_scale": kappa,
                            "data_weights": weights})
        object.__setattr__(self, "info", json.loads(json.dumps(self.info, default=json_default)))

    # -- what it says ------------------------------------------------------------
    @property
    def components(self) -> int:
        return int(self.loadings.shape[1])

    @property
    def brightness(self) -> np.ndarray:
        """The grid of normalised brightness the prior is defined on."""
        return _grid()

    def std(self) -> np.ndarray:
        """``(GRID,)`` prior standard deviation of g(b) (ln units)."""
        return np.sqrt(np.sum(self.loadings ** 2, axis=1) + self.noise)

    def strength(self, log_times, residual: float) -> float:
        """β of the MAP objective for a bracket (module doc): ``exp(θ · features(log_times, residual))``."""
        return float(math.exp(float(np.dot(self.hyperparameters["log_strength"],
                                           strength_features(log_times, residual)))))

    @property
    def smoothness(self) -> float:
        return float(self.hyperparameters["smoothness"])

    @property
    def data_weights(self) -> str:
        """How the MAP solve weighs its equations: ``"slope"`` (:meth:`weight_table`) or ``"hat"``."""
        return str(self.hyperparameters["data_weights"])

    def expected_slope(self, b: np.ndarray) -> np.ndarray:
        """``E[(dg/db)²]`` under the prior at brightness ``b``: ``μ′(b)² + Σ_k W′_k(b)²`` (ln² per unit b)."""
        grid = _grid()
        d_mu = np.gradient(self.mean, grid)
        d_w = np.gradient(self.loadings, grid, axis=0)
        return np.interp(np.clip(b, 0.0, 1.0), grid, d_mu ** 2 + np.sum(d_w ** 2, axis=1))

    def weight_table(self, lo, hi, levels: int) -> np.ndarray:
        """``(C, levels)`` data weights of the MAP solve with ``data_weights="slope"``.

        An equation ``g(Z) = ln E + ln Δt`` errs by the code noise σ_z (read noise and
        rounding) times the curve's slope, so its variance in ln units is
        ``g′(z)² σ_z²``: a dark code on a steep toe is worth far less than a bright
        one, which Debevec & Malik's hat weight (1997, Eq. 4) does not know. With
        the curve unknown, its expected slope under the prior stands in::

            ω(z) = taper(z) / E[g′(z)²],   taper(z) = min(1, (z − lo)/T, (hi − z)/T),

        ``T`` = :data:`WEIGHT_TAPER` of the code range (clipping biases the codes next to
        the valid range's ends), normalised to a median of 1 over the valid codes,
        0 outside ``lo < z < hi`` (the hat table's support). On the held-out DoRF
        curves at half a code of noise, against the same prior tuned with the hat
        weights, median (worst) curve error: 2 exposures 3 stops apart 0.0195
        (0.054) → 0.0164 (0.041), 3 × 1 stop 0.0047 → 0.0028, 11 × 1 stop 0.0036 →
        0.0028; 3 × 2 stops stays at 0.010 (``python -m experiments learned_response``).
        """
        lo = np.asarray(lo).reshape(-1)
        hi = np.asarray(hi).reshape(-1)
        z = np.arange(levels, dtype=np.float64)
        inv = 1.0 / np.maximum(self.expected_slope(z / (levels - 1)), 1e-12)
        width = WEIGHT_TAPER * (levels - 1)
        rows = []
        for a, b in zip(lo, hi):
            inside = (z > a) & (z < b)
            row = np.where(inside, np.clip(np.minimum(z - a, b - z) / width, 0.0, 1.0) * inv, 0.0)
            if inside.any():
                row = row / np.median(row[inside])
            rows.append(row)
        return np.array(rows)

    def sample(self, count: int, *, seed: int = 0) -> np.ndarray:
        """``(count, GRID)`` curves drawn from the prior (seeded)."""
        rng = np.random.default_rng(seed)
        z = rng.standard_normal((int(count), self.components))
        e = rng.standard_normal((int(count), GRID)) * np.sqrt(self.noise)
        return self.mean + z @ self.loadings.T + e

    def log_likelihood(self, curves) -> np.ndarray:
        """Per-curve Gaussian log-likelihood of anchored log inverse curves (rows on the grid)."""
        G, _ = _curve_matrix(curves)
        return np.array([_fa_loglik((row - self.mean)[None], self.loadings, self.noise) for row in G])

    def response(self, bit_depth: int = 8, channels=3) -> Response:
        """The prior mean as a :class:`Response` (a camera's curve before any data)."""
        levels = 1 << int(bit_depth)
        mu, _, _ = self.at_codes(np.arange(levels, dtype=np.float64), levels)
        return Response(np.repeat(mu[:, None], channels if isinstance(channels, int) else len(channels), 1),
                        int(bit_depth), None if isinstance(channels, int) else tuple(channels), "prior mean")

    def at_codes(self, codes: np.ndarray, levels: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(μ, W, ψ)`` at code positions, re-anchored so that μ and W vanish at ``levels // 2``."""
        b = np.clip(np.asarray(codes, np.float64) / (levels - 1), 0.0, 1.0)
        b_mid = (levels // 2) / (levels - 1)
        grid = _grid()
        mu = np.interp(b, grid, self.mean) - np.interp(b_mid, grid, self.mean)
        W = np.stack([np.interp(b, grid, w) - np.interp(b_mid, grid, w) for w in self.loadings.T], axis=1)
        psi = np.maximum(np.interp(b, grid, self.noise), MIN_NOISE)
        return mu, W, psi

    def coefficient_prior(self, basis) -> tuple[np.ndarray, np.ndarray]:
        """``(μ_c, P_c)``: the prior mean and precision of a solve's coefficients (module doc)."""
        return _coefficient_prior(self, basis)

    # -- files ---------------------------------------------------------------------
    def save(self, path, *, overwrite: bool = False) -> Path:
        """Write the prior as ``.npz`` (``allow_pickle=False``), atomically; never overwrites unless asked."""
        header = {"format": FORMAT, "version": FORMAT_VERSION, "grid": GRID, "floor": FLOOR,
                  "hyperparameters": self.hyperparameters, "info": self.info}
        return save_model(path, {"mean": self.mean, "loadings": self.loadings, "noise": self.noise}, header,
                          what="response prior", overwrite=overwrite)

    @classmethod
    def load(cls, path) -> "ResponsePrior":
        """Read a prior written by :meth:`save` (no pickle)."""
        return _load(str(Path(path).resolve()))

    @classmethod
    def dorf(cls) -> "ResponsePrior":
        """The bundled prior, learned from the even-indexed DoRF curves (module doc)."""
        if not BUNDLED.exists():
            raise InputError(f"the bundled response prior {BUNDLED} is missing; rebuild it with "
                             "`python -m experiments response_prior`")
        return _load(str(BUNDLED))


@functools.lru_cache(maxsize=8)
def _load(path: str) -> ResponsePrior:
    arrays, header = load_model(path, ("mean", "loadings", "noise"), fmt=FORMAT, what="response prior")
    if header.get("version") != FORMAT_VERSION or header.get("grid") != GRID:
        raise InputError(f"{path}: response prior version {header.get('version')} / grid {header.get('grid')} "
                         f"is not this sonda's ({FORMAT_VERSION} / {GRID}); relearn it")
    try:
        return ResponsePrior(arrays["mean"], arrays["loadings"], arrays["noise"],
                             header.get("hyperparameters", {}), header.get("info", {}))
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


_COEF_CACHE: dict = {}


def _coefficient_prior(prior: ResponsePrior, basis) -> tuple[np.ndarray, np.ndarray]:
    key = (id(prior), basis)
    hit = _COEF_CACHE.get(key)
    if hit is not None and hit[0] is prior:
        return hit[1], hit[2]
    knots = basis.knot_codes()
    mu, W, psi = prior.at_codes(knots, basis.levels)
    # precision by Woodbury: (Ψ + WWᵀ)⁻¹ = Ψ⁻¹ − Ψ⁻¹W (I + WᵀΨ⁻¹W)⁻¹ WᵀΨ⁻¹
    Wp = W / psi[:, None]
    inner = np.eye(W.shape[1]) + W.T @ Wp
    P = np.diag(1.0 / psi) - Wp @ np.linalg.solve(inner, Wp.T)
    P = 0.5 * (P + P.T)
    mu.setflags(write=False)
    P.setflags(write=False)
    if len(_COEF_CACHE) > 16:
        _COEF_CACHE.clear()
    _COEF_CACHE[key] = (prior, mu, P)
    return mu, P


_GAUSSIAN_CACHE: dict = {}
#: Curves drawn from a prior to find the Gaussian it induces on a parametric model's coefficients.
COEFFICIENT_SAMPLES = 4000


def coefficient_gaussian(prior: ResponsePrior, model: str, order: int) -> tuple[np.ndarray, np.ndarray]:
    """``(S^{-½}, m)``: the Gaussian ``N(m, S)`` that ``prior`` induces on a parametric model's coefficients.

    :data:`COEFFICIENT_SAMPLES` curves drawn from the prior (seeded: the same
    answer every time) are turned into normalised inverse responses
    ``f⁻¹(b) = exp(g(b) − g(1))`` and projected by least squares on the model of
    :mod:`fitting._parametric` over ``b ∈ [1/255, 1]``: γ of ``ln f⁻¹ = γ ln b``;
    ``c₂…c_N`` of the polynomial ``f⁻¹ = b + Σ c_n (bⁿ − b)`` (Mitsunaga & Nayar
    1999, ``Σ c = 1`` eliminated); the first K inverse-EMoR coefficients
    (Grossberg & Nayar 2004). ``m`` and ``S`` are their mean and covariance
    (``S`` with a 10⁻⁸-relative ridge so ``S^{-½}``, the inverse Cholesky factor, exists).
    """
    from . import _parametric

    key = (id(prior), model, int(order))
    hit = _GAUSSIAN_CACHE.get(key)
    if hit is not None and hit[0] is prior:
        return hit[1], hit[2]
    n = _parametric.parameter_count(model, order)
    if n == 0:
        out = (np.zeros((0, 0)), np.zeros(0))
    else:
        b = _grid()
        keep = b >= 1.0 / 255.0
        g = prior.sample(COEFFICIENT_SAMPLES, seed=0)
        g = g - g[:, -1:]
        b = b[keep]
        g = g[:, keep]
        if model == "gamma":
            lb = np.log(b)
            coefs = (g @ lb / (lb @ lb))[:, None]
        elif model == "polynomial":
            rows = np.stack([b ** k - b for k in range(2, order + 1)], axis=1)
            coefs = np.linalg.lstsq(rows, (np.exp(g) - b).T, rcond=None)[0].T
        elif model == "emor":
            grid, g0, h = _parametric.inverse_emor()
            basis = np.stack([np.interp(b, grid, hk) for hk in h[:n]], axis=1)
            coefs = np.linalg.lstsq(basis, (np.exp(g) - np.interp(b, grid, g0)).T, rcond=None)[0].T
        else:
            raise InputError(f"no coefficient prior for model {model!r}")
        m = coefs.mean(axis=0)
        S = np.atleast_2d(np.cov(coefs, rowvar=False))
        S = S + 1e-8 * np.trace(S) / n * np.eye(n)
        L = np.linalg.cholesky(S)
        out = (np.linalg.inv(L), m)
    for arr in out:
        arr.setflags(write=False)
    if len(_GAUSSIAN_CACHE) > 32:
        _GAUSSIAN_CACHE.clear()
    _GAUSSIAN_CACHE[key] = (prior, *out)
    return out


def resolve_prior(prior) -> ResponsePrior | None:
    """``prior=`` of :func:`fitting.recover_response`: None/"none", "dorf", a path, or a prior."""
    if prior is None or isinstance(prior, ResponsePrior):
        return prior
    if isinstance(prior, str) and prior.lower() == "none":
        return None
    if isinstance(prior, str) and prior.lower() == "dorf":
        return ResponsePrior.dorf()
    if isinstance(prior, (str, os.PathLike)):
        return ResponsePrior.load(prior)
    raise InputError(f"prior={prior!r}; give 'dorf', 'none', a .npz path or a fitting.ResponsePrior")


def learn_response_prior(curves, *, components: int | str = "auto", folds: int = 5, seed: int = 0,
                         hyperparameters: dict | None = None, exclude: Sequence[int] = ()) -> ResponsePrior:
    """Learn a :class:`ResponsePrior` from measured curves (module doc).

    Args:
        curves: DoRF's ``201_CRF_data.mat`` (a path), ``response.json`` files,
            folders of them (a lab's own cameras), a list of
            :class:`irradiance.Response` (each channel is a curve), or an
            ``(n, GRID)`` array of anchored log inverse curves.
        components: number of factors k, or ``"auto"``: the smallest k within
            one standard error of the best ``folds``-fold held-out log-likelihood
            over :data:`COMPONENT_CANDIDATES`.
        folds, seed: the cross-validation over curves.
        hyperparameters: β, λ and κ of the MAP solve; default those of the
            bundled DoRF prior (they describe the data term, not the curves).
        exclude: row indices of ``curves`` to leave out (a held-out test set).

    Returns:
        The prior; ``info`` records the curves used, the selection table and
        the variance explained.
    """
    G, names = _curve_matrix(curves)
    keep = np.setdiff1d(np.arange(G.shape[0]), np.asarray(list(exclude), dtype=np.int64))
    G = G[keep]
    names = [names[i] for i in keep]
    if not np.all(np.isfinite(G)):
        raise InputError("a training curve is not finite; check the curve files")
    if G.shape[0] < 4:
        raise InputError(f"learning a prior needs at least 4 curves; got {G.shape[0]}")
    folds = int(folds)
    if folds < 2:
        raise InputError(f"folds={folds}; give at least 2")
    if components == "auto":
        k, table = _cv_components(G, COMPONENT_CANDIDATES, min(folds, G.shape[0]), int(seed))
    else:
        try:
            k = int(components)
        except (TypeError, ValueError):
            raise InputError(f"components={components!r}; give a number of factors or 'auto'") from None
        if not 1 <= k < G.shape[0]:
            raise InputError(f"components={k}; give 1 ≤ k < the number of curves ({G.shape[0]})")
        table = []
    mu = G.mean(axis=0)
    D = G - mu
    W, psi = factor_analysis(D, k)
    total = float(np.sum(D * D) / D.shape[0])
    explained = float(np.sum(W * W) / max(total, 1e-300))
    if hyperparameters is None:
        hyperparameters = (ResponsePrior.dorf().hyperparameters if BUNDLED.exists()
                           else dict(FALLBACK_HYPERPARAMETERS))
    info = {"curves": len(names), "names": names if len(names) <= 500 else names[:500],
            "kept_rows": keep.tolist(), "components": int(k), "component_selection": table,
            "variance_explained": explained, "floor": FLOOR}
    return ResponsePrior(mu, W, psi, hyperparameters, info)


# ----------------------------------------------------------------------------
# The MAP solve and its posterior
# ----------------------------------------------------------------------------
_NULL_CACHE: dict = {}


def null_space(anchor: np.ndarray) -> np.ndarray:
    """``Q`` (K, K − 1) with orthonormal columns and ``aᵀQ = 0``: the gauge-fixed subspace (cached)."""
    key = anchor.tobytes()
    hit = _NULL_CACHE.get(key)
    if hit is None:
        K = anchor.size
        q, _ = np.linalg.qr(np.column_stack([anchor / np.linalg.norm(anchor), np.eye(K)]))
        hit = np.ascontiguousarray(q[:, 1:K])
        hit.setflags(write=False)
        if len(_NULL_CACHE) > 16:
            _NULL_CACHE.clear()
        _NULL_CACHE[key] = hit
    return hit


def map_system(H_n, h_n, R, smoothness, strength, mu, P):
    """``(M, r)`` of the MAP objective ``cᵀMc − 2rᵀc`` (module doc), NumPy or jax.numpy."""
    M = H_n + smoothness * R + strength * P
    r = h_n + strength * (P @ mu)
    return 0.5 * (M + M.T), r


def map_curve_jax(H_n, h_n, R, smoothness, strength, mu, P, Q):
    """The MAP coefficients as a differentiable JAX function (lineax Cholesky; implicit gradients)."""
    import lineax as lx

    M, r = map_system(H_n, h_n, R, smoothness, strength, mu, P)
    A = Q.T @ M @ Q
    sol = lx.linear_solve(lx.MatrixLinearOperator(A, lx.positive_semidefinite_tag), Q.T @ r,
                          solver=lx.Cholesky())
    return Q @ sol.value


@functools.lru_cache(maxsize=1)
def _map_solve_jit():
    import jax
    import lineax as lx

    @jax.jit
    def solve(M, r, Q):
        A = Q.T @ M @ Q
        sol = lx.linear_solve(lx.MatrixLinearOperator(A, lx.positive_semidefinite_tag), Q.T @ r,
                              solver=lx.Cholesky(), throw=False)
        return Q @ sol.value, sol.result == lx.RESULTS.successful

    return solve


def map_solve(H_n: np.ndarray, h_n: np.ndarray, R: np.ndarray, smoothness: float, strength: float,
              mu: np.ndarray, P: np.ndarray, anchor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MAP coefficients ``c`` with ``aᵀc = 0``, and ``(QᵀMQ)⁻¹`` mapped back, ``Q (QᵀMQ)⁻¹ Qᵀ``.

    One Cholesky solve (lineax, float64) of the gauge-reduced system
    ``QᵀMQ q = Qᵀr``, ``c = Qq``: the prior breaks the constant null vector
    that the anchor trick of :func:`fitting._debevec.solve_normal` relies on,
    so the constraint is eliminated instead.
    """
    import jax
    import jax.numpy as jnp
    import scipy.linalg

    from ._debevec import SolveError, single_blas_thread

    Q = null_space(anchor)
    M, r = map_system(H_n, h_n, R, smoothness, strength, mu, P)
    with jax.enable_x64(True), single_blas_thread():
        c, ok = _map_solve_jit()(jnp.asarray(M), jnp.asarray(r), jnp.asarray(Q))
        c = np.asarray(c)
    if not bool(ok) or not np.all(np.isfinite(c)):
        raise SolveError("the response system with the prior is singular; check the prior file "
                         "(relearn it) or give a smoothness λ > 0")
    A = Q.T @ M @ Q
    with single_blas_thread():
        cho = scipy.linalg.cho_factor(0.5 * (A + A.T), lower=True, check_finite=False)
        inv_Q = scipy.linalg.cho_solve(cho, Q.T, check_finite=False)      # (K−1, K)
    return c, Q @ inv_Q


def code_std(basis, covariance: np.ndarray) -> np.ndarray:
    """``σ_g(z) = sqrt(diag(Φ Σ_c Φᵀ))`` at every code (Φ sparse: m entries per code)."""
    idx, val = basis.entries(np.arange(basis.levels))
    var = np.einsum("zi,zj,zij->z", val, val, covariance[idx[:, :, None], idx[:, None, :]])
    return np.sqrt(np.maximum(var, 0.0))
