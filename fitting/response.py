"""Recover a camera response from an exposure bracket: :func:`recover_response`.

Models (``model=``):

- ``"debevec"``: Debevec & Malik (1997), non-parametric ``g`` at every code
  (8-bit) or on ``knots`` spline knots (10–16-bit, RAW), with second-difference
  smoothness λ; one exact linear solve after eliminating the per-pixel
  irradiances (:mod:`fitting._debevec`). Optionally monotone.
- ``"gamma"``: ``g(z) = γ ln(z/z_mid)``: linear in γ, one linear solve.
- ``"polynomial"``: Mitsunaga & Nayar (1999): ``f⁻¹(b) = Σ_n c_n bⁿ``, fitted
  with Levenberg–Marquardt (Optimistix); refines the exposure ratios too.
- ``"emor"``: Grossberg & Nayar (2004) inverse EMoR ``f⁻¹ = g0 + Σ_k c_k h_k``
  with ``components`` K coefficients, Levenberg–Marquardt.
- ``"auto"``: choose the model, its order and λ by K-fold cross-validation over
  held-out pixels with the one-standard-error rule (:mod:`fitting._selection`).

All solves run in float64 (``jax.enable_x64`` locally) whatever the caller's
setting; results are NumPy. The recovered :class:`irradiance.Response` carries
``diagnostics``: per-channel residuals (RMS and median, ln units and stops),
the number of pixels and equations used, the condition number of the solved
system, the timings (with compile time shown separately) and, for
``"auto"``, every candidate's validation error.

Gauge: ``g(z_mid) = 0`` exactly, ``z_mid = levels // 2``.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any

import numpy as np

from irradiance import InputError, Response, Stack

from . import _debevec, _knots, _sampling
from ._debevec import SolveError, hat_weight

__all__ = ["recover_response", "DEFAULT_SMOOTHNESS", "SolveError"]

#: Default λ of the normalised objective (module doc of :mod:`fitting._debevec`).
#: Chosen from a sweep λ ∈ {0.003, 0.01, 0.03} over 21 DoRF curves simulated over
#: royal_esplanade (128×256, 8 exposures, half a code of noise): median curve
#: error 0.019 / 0.017 / 0.014 ln. Debevec & Malik's λ is this times the number
#: of equations (OpenCV's λ = 10 at 70 samples × 16 exposures is ours ≈ 0.009).
DEFAULT_SMOOTHNESS = 0.03

MODELS = ("debevec", "gamma", "polynomial", "emor", "auto")


class _Timer:
    def __init__(self):
        self.times: dict[str, float] = {}

    def __call__(self, name: str):
        timer = self

        class _Span:
            def __enter__(self_inner):
                self_inner.t0 = time.perf_counter()

            def __exit__(self_inner, *exc):
                timer.times[name] = timer.times.get(name, 0.0) + time.perf_counter() - self_inner.t0

        return _Span()


def _check_stack(stack) -> Stack:
    if not isinstance(stack, Stack):
        raise InputError(f"stack must be an irradiance.Stack; got {type(stack).__name__} "
                         "(load one with irradiance.load_stack)")
    if stack.count < 2:
        raise InputError(f"the bracket has {stack.count} exposure; calibration needs at least 2 "
                         "differently exposed images")
    return stack


def _check_smoothness(smoothness) -> float:
    try:
        lam = float(smoothness)
    except (TypeError, ValueError):
        raise InputError(f"smoothness={smoothness!r}; give a number λ ≥ 0") from None
    if not math.isfinite(lam) or lam < 0:
        raise InputError(f"smoothness={smoothness!r}; give a finite λ ≥ 0 (e.g. {DEFAULT_SMOOTHNESS})")
    return lam


@functools.lru_cache(maxsize=8)
def _hat_smoothness(basis) -> np.ndarray:
    """``R`` of :meth:`fitting._knots.Basis.smoothness_operator` with the hat weight (cached, read-only)."""
    R = basis.smoothness_operator(lambda u: hat_weight(np, u, basis.levels))
    R.flags.writeable = False
    return R


class Prepared:
    """The data a solve works on: chosen pixels' codes, weights and the basis (NumPy).

    Per channel the weight of a code is ``ω(z) = w(z)²`` for ``lo < z < hi``
    (0 for end, noise-floor and saturated codes), and a pixel's equations count
    only where it is *usable* in that channel (≥ 2 weighted exposures).

    The bracket is held as one exposure-major ``(J, P)`` plane per channel over
    *all* pixels (:func:`fitting._sampling.channel_planes`) with each pixel's
    run of weighted exposures (:func:`fitting._sampling.plane_runs`); the
    per-code Debevec statistics are assembled from them directly
    (:meth:`code_statistics`). ``pixels`` are the chosen pixels (every usable
    one for ``samples="all"``); ``channel_codes(ch)`` / ``channel_weights(ch)``
    give their (P, J) arrays and ``codes`` / ``omega`` the (P, J, C) stacks,
    built on first use (spline bases, parametric refinement, exposure
    refinement).
    """

    def __init__(self, stack: Stack, samples, seed: int, knots, interpolation):
        self.stack = stack
        self.seed = int(seed)
        self._stats: dict = {}
        samples = _sampling.check_samples(samples)
        planes, levels = _sampling.channel_planes(stack)
        self.levels = levels
        self.log_times = np.log(stack.times)
        self.lo, self.hi = _sampling.planes_valid_range(planes, levels)
        self.weight_table = _sampling.weight_tables(self.lo, self.hi, levels)     # (C, levels)
        runs = _sampling.planes_runs(planes, self.weight_table)
        usable_all = [r[0] >= 2 for r in runs]                                     # per channel (P_all,)
        any_usable = np.logical_or.reduce(usable_all)
        usable_idx = np.flatnonzero(any_usable)
        if isinstance(samples, str):
            self.pixels = usable_idx
        else:
            self.pixels = _sampling.select_from_planes(planes, self.lo, self.hi, usable_idx, levels,
                                                       samples, seed)
        if self.pixels.size == 0:
            raise InputError(
                "no pixel of the bracket is well exposed (codes strictly between the end codes) "
                "in two or more exposures; add exposures that overlap"
            )
        self.total_pixels = planes[0].shape[1]
        # "all": the planes themselves (pixels unusable in every channel add nothing); else the subset
        self._all = isinstance(samples, str)
        if self._all:
            self._planes, self._runs = planes, runs
        else:
            self._planes = [np.take(pl, self.pixels, axis=1) for pl in planes]   # C order (not [:, idx])
            self._runs = [tuple(r[self.pixels] for r in run) for run in runs]
        self.usable = np.stack([u[self.pixels] for u in usable_all], axis=1)         # (P, C)
        self._channel_codes: dict = {}
        self._codes = None
        self._omega = None
        self._weights: dict = {}
        self._tables: dict = {}          # key -> (C, levels) weight table other than the hat (use_weights)
        self.weight_moments: dict = {}   # ch -> (Σ_i W_i, Σ_i W_i²): the hat's, else the solve's weights
        self.basis = _knots.make_basis(levels, knots, interpolation)
        self.channels = stack.channels
        anchor_idx, anchor_val = self.basis.entries(np.array([levels // 2]))
        self.anchor = np.zeros(self.basis.size)
        np.add.at(self.anchor, anchor_idx[0], anchor_val[0])
        self.R = _hat_smoothness(self.basis)

    @property
    def channel_count(self) -> int:
        return len(self._planes)

    def pixel_rows(self, rows=None) -> np.ndarray:
        """Columns of the held planes of the chosen pixels (or of ``pixels[rows]``)."""
        base = self.pixels if self._all else np.arange(self.pixels.size)
        return base if rows is None else base[rows]

    def plane(self, ch: int, rows=None) -> np.ndarray:
        """(J, P) exposure-major codes of channel ``ch`` of the chosen pixels (or of ``pixels[rows]``)."""
        if rows is None and not self._all:
            return self._planes[ch]
        return np.take(self._planes[ch], self.pixel_rows(rows), axis=1)   # C order, unlike [:, idx]

    def plane_row(self, ch: int, exposure: int) -> np.ndarray:
        """(P,) codes of one exposure of channel ``ch`` for the chosen pixels."""
        row = self._planes[ch][exposure]
        return row.take(self.pixels) if self._all else row

    def channel_codes(self, ch: int) -> np.ndarray:
        """(P, J) codes of channel ``ch``, cached."""
        if ch not in self._channel_codes:
            self._channel_codes[ch] = np.ascontiguousarray(self.plane(ch).T)
        return self._channel_codes[ch]

    def use_weights(self, key: str, table: np.ndarray) -> str:
        """Register a ``(C, levels)`` per-code weight table under ``key`` for the statistics below.

        It must be positive exactly where the hat table is (the pixels' runs of weighted exposures
        were found from that support); ``None`` as a key always means the hat table.
        """
        table = np.asarray(table, np.float64)
        if table.shape != self.weight_table.shape or not np.array_equal(table > 0, self.weight_table > 0):
            raise ValueError("a weight table must have the hat table's shape and support")
        if key not in self._tables:
            self._tables[key] = table
        return key

    def table(self, weights: str | None = None) -> np.ndarray:
        return self.weight_table if weights is None else self._tables[weights]

    def channel_weights(self, ch: int, weights: str | None = None) -> np.ndarray:
        """(P, J) weights ω of channel ``ch`` (0 for unusable codes and pixels), cached."""
        if (ch, weights) not in self._weights:
            om = self.table(weights)[ch].take(self.channel_codes(ch).astype(np.intp))
            om[~self.usable[:, ch]] = 0.0
            self._weights[ch, weights] = om
        return self._weights[ch, weights]

    @property
    def codes(self) -> np.ndarray:
        """(P, J, C) codes of the chosen pixels."""
        if self._codes is None:
            self._codes = np.stack([self.channel_codes(ch) for ch in range(self.channel_count)], axis=2)
        return self._codes

    @property
    def omega(self) -> np.ndarray:
        """(P, J, C) weights ω of the chosen pixels."""
        if self._omega is None:
            self._omega = np.stack([self.channel_weights(ch) for ch in range(self.channel_count)], axis=2)
        return self._omega

    def entries(self, ch: int, rows=None):
        z = self.channel_codes(ch) if rows is None else self.channel_codes(ch)[rows]
        idx, val = self.basis.entries(z)
        om = self.channel_weights(ch) if rows is None else self.channel_weights(ch)[rows]
        return idx.astype(np.int32), val.astype(np.float64), om

    def normal_equations(self, ch: int, rows=None, log_times=None, weights: str | None = None
                         ) -> "_debevec.NormalEquations":
        return self.statistics(ch, None, rows, log_times, weights)

    def code_statistics(self, log_times=None, weights: str | None = None) -> list:
        """Per-code statistics of every channel (:func:`fitting._debevec.assemble_planes`, cached).

        ``weights``: a table registered with :meth:`use_weights` (default the hat weights).
        """
        key = ("code-planes", None if log_times is None else np.asarray(log_times).tobytes(), weights)
        if key not in self._stats:
            lt = self.log_times if log_times is None else log_times
            per_channel = _debevec.assemble_planes(self._planes, self.table(weights), lt, self._runs)
            self._stats[key] = [eq for ((eq, _),) in per_channel]
            # W_i does not depend on the times; the hat's moments win where both weightings were assembled
            for ch, ((_, moments),) in enumerate(per_channel):
                if weights is None or ch not in self.weight_moments:
                    self.weight_moments[ch] = moments
        return self._stats[key]

    def labelled_statistics(self, basis, labels: np.ndarray, n_labels: int, weights: str | None = None
                            ) -> list[list]:
        """``[ch][label]`` statistics of the chosen pixels grouped by ``labels`` (P,) (folds)."""
        labels = np.asarray(labels)
        if basis.kind == "code" and basis.size == self.levels:
            if self._all:
                full = np.zeros(self.total_pixels, np.int32)
                full[self.pixels] = labels
                labels = full
            per_channel = _debevec.assemble_planes(self._planes, self.table(weights), self.log_times,
                                                   self._runs, labels=labels, n_labels=n_labels)
            return [[eq for eq, _ in per_label] for per_label in per_channel]
        rows = [np.flatnonzero(labels == lbl) for lbl in range(n_labels)]
        return [[self.statistics(ch, basis, rows=r, weights=weights) for r in rows]
                for ch in range(self.channel_count)]

    def statistics(self, ch: int, basis=None, rows=None, log_times=None, weights: str | None = None
                   ) -> "_debevec.NormalEquations":
        """Eliminated statistics of channel ``ch`` over ``basis`` (default the solve's), cached."""
        basis = self.basis if basis is None else basis
        if rows is None and basis.kind == "code" and basis.size == self.levels:
            return self.code_statistics(log_times, weights)[ch]
        key = (ch, basis, None if rows is None else hash(np.asarray(rows).tobytes()),
               None if log_times is None else hash(np.asarray(log_times).tobytes()), weights)
        if key not in self._stats:
            z = self.channel_codes(ch) if rows is None else self.channel_codes(ch)[rows]
            om = self.channel_weights(ch, weights)
            om = om if rows is None else om[rows]
            # one unknown per code: φ = e_Z, no (P, J) index/value arrays needed
            idx, val = (z[:, :, None], None) if basis.kind == "code" else basis.entries(z)
            lt = self.log_times if log_times is None else log_times
            self._stats[key] = _debevec.assemble(idx, val, om, lt, basis.size)
        return self._stats[key]


#: The residual median is taken over an evenly strided subset of at most this many pixels.
RESIDUAL_PIXELS = 1 << 16


def _residual_stats(g: np.ndarray, codes: np.ndarray, omega: np.ndarray, log_times: np.ndarray) -> dict:
    """Per-pixel-eliminated residuals ``r_ij = g(Z_ij) − t_j − x_i`` over equations with ω > 0.

    ``codes``/``omega`` are exposure-major ``(J, P)``; ``x_i`` is the ω-weighted
    mean of ``g(Z_ij) − t_j`` (pixels without weight have no equations). The
    caller passes at most ``RESIDUAL_PIXELS`` pixels (an evenly strided,
    deterministic subset of the solve's pixels); ``equations`` counts them.
    """
    y = g.take(codes)
    y -= log_times[:, None]
    W = omega.sum(axis=0)
    x = (omega * y).sum(axis=0) / np.where(W > 0, W, 1.0)
    y -= x[None, :]                                          # r_ij
    w_total = float(W.sum())
    rms = float(np.sqrt((omega * y * y).sum() / max(w_total, 1e-300)))
    r = np.abs(y[omega > 0])
    med = float(np.median(r)) if r.size else 0.0
    return {"weighted_rms_ln": rms if r.size else 0.0, "median_abs_ln": med,
            "median_abs_stops": med / math.log(2.0), "equations": int(r.size)}


def _finish(prep: Prepared, curves: np.ndarray, model: str, parameters: dict, smoothness,
            diagnostics: dict, timer: _Timer, log_times=None) -> Response:
    lt = prep.log_times if log_times is None else log_times
    step = -(-prep.pixels.size // RESIDUAL_PIXELS)
    rows = np.arange(0, prep.pixels.size, step)

    def residuals(ch):
        z = prep.plane(ch, rows).astype(np.intp)   # intp: NumPy's uint8 fancy indexing is ~10x slower
        om = prep.weight_table[ch].take(z) * prep.usable[rows, ch][None, :]
        return _residual_stats(curves[:, ch], z, om, lt)

    per_channel = dict(zip(prep.channels, _debevec.parallel_map(residuals, range(prep.channel_count))))
    diagnostics = dict(diagnostics)
    diagnostics["residuals"] = per_channel
    diagnostics["pixels_used"] = int(prep.pixels.size)
    diagnostics["pixels_total"] = int(prep.total_pixels)
    # Kish effective sample size of the pixel weights W_i = Σ_j ω_ij, per channel
    moments = [prep.weight_moments.get(ch) for ch in range(prep.channel_count)]
    for ch, mom in enumerate(moments):
        if mom is None:
            w_pix = prep.channel_weights(ch).sum(axis=1)
            moments[ch] = (float(w_pix.sum()), float((w_pix ** 2).sum()))
    diagnostics["effective_samples"] = {
        name: float(moments[ch][0] ** 2 / max(moments[ch][1], 1e-300))
        for ch, name in enumerate(prep.channels)}
    diagnostics["basis"] = {"kind": prep.basis.kind, "size": prep.basis.size}
    # usable codes (inclusive) after excluding end codes, noise floor and saturation
    diagnostics["code_range"] = {name: [int(prep.lo[ch]) + 1, int(prep.hi[ch]) - 1]
                                 for ch, name in enumerate(prep.channels)}
    diagnostics["timings_s"] = {k: round(v, 6) for k, v in timer.times.items()}
    curves = curves - curves[prep.levels // 2][None, :]   # exact anchor g(z_mid) = 0
    return Response(curves, prep.stack.bit_depth, prep.channels, model, parameters,
                    smoothness, diagnostics)


def _debevec_fit(prep: Prepared, smoothness: float, monotone: bool, timer: _Timer,
                 log_times=None) -> tuple[np.ndarray, list, list]:
    """Per-channel coefficients, condition numbers, cached normal equations."""
    coefs, conds, eqs = [], [], []
    if prep.basis.kind == "code" and prep.basis.size == prep.levels:
        with timer("assemble"):  # every channel at once (work units on the thread pool)
            prep.code_statistics(log_times)
    for ch in range(prep.channel_count):
        with timer("assemble"):
            eq = prep.normal_equations(ch, log_times=log_times)
        with timer("solve"):
            if monotone:
                from ._monotone import solve_monotone

                c = solve_monotone(eq, prep.R, smoothness, prep.anchor, prep.basis)
            else:
                c = _debevec.solve_normal(eq, prep.R, smoothness, prep.anchor)
        with timer("diagnose"):
            conds.append(_debevec.condition_number(eq, prep.R, smoothness, prep.anchor))
        coefs.append(c)
        eqs.append(eq)
    return np.stack(coefs, axis=1), conds, eqs


def recover_response(stack: Stack, *, model: str = "debevec", smoothness: float | str | None = None,
                     samples: int | str = "all", seed: int = 0, monotone: bool = False,
                     knots: int | None = None, interpolation: str | None = None,
                     refine_exposures: bool = False, degree: int | None = None,
                     components: int | None = None, folds: int = 5, prior=None) -> Response:
    """Recover the response ``g(z) = ln(E·Δt)`` of the camera that took ``stack``.

    Args:
        stack: the bracket (:class:`irradiance.Stack`), ≥ 2 exposures; 8–16-bit
            codes, or linear RAW-like data (quantised to its bit depth).
        model: ``"debevec"`` (default), ``"gamma"``, ``"polynomial"``,
            ``"emor"`` or ``"auto"`` (module doc).
        smoothness: λ of the normalised Debevec–Malik objective
            (:mod:`fitting._debevec`), or ``"auto"``/None (the default): λ from
            the bracket's exposure spacing s in stops, ``0.03·s⁶``
            (:mod:`fitting._smoothness`: the data misfit cannot choose λ for
            equally spaced brackets; :data:`DEFAULT_SMOOTHNESS` = 0.03 at 1 stop).
        samples: ``"all"`` usable pixels (default), or a number of pixels
            chosen by stratified seeded sampling (:mod:`fitting._sampling`).
        seed: seed of the sampling and of the cross-validation folds.
        monotone: constrain ``g`` to be non-decreasing (Debevec model;
            active-set solve, :mod:`fitting._monotone`).
        knots: number of spline coefficients for ``"debevec"``; None means one
            unknown per code up to 8 bits and 64 knots above.
        interpolation: ``"linear"`` or ``"cubic"`` (B-spline) between knots.
        refine_exposures: also estimate the true exposure times (ratios) when
            the given ones are nominal; the shortest exposure is held fixed
            (:mod:`fitting._exposures`). The refined times are in
            ``parameters["exposure_times"]``.
        degree: polynomial degree N for ``"polynomial"`` (default 4).
        components: EMoR coefficients K for ``"emor"`` (default 5).
        folds: cross-validation folds for ``"auto"``.
        prior: a learned response prior for ``"debevec"`` (and as a candidate
            of ``"auto"``): ``"dorf"`` (the bundled one, learned from the
            even-indexed DoRF curves), a :class:`fitting.ResponsePrior`, a
            ``.npz`` path, or None/``"none"``. The solve becomes the MAP curve
            of :mod:`fitting._prior` (still one linear solve), its equations
            weighted by the inverse of their expected variance under the prior
            (:meth:`fitting.ResponsePrior.weight_table`); its strength β
            and λ are the prior's learned hyperparameters unless ``smoothness``
            is given. Every Debevec fit reports its posterior ``σ_g`` per code
            in ``diagnostics["posterior"]``. With ``"gamma"``, ``"polynomial"``
            or ``"emor"`` the model's coefficients get the Gaussian that the
            prior's curves induce on them (MAP, same β).

    Returns:
        :class:`irradiance.Response` with ``g(z_mid) = 0`` and diagnostics.

    Raises:
        InputError: bad stack or options. SolveError: the data cannot determine
        the curve (the message says what to change).
    """
    stack = _check_stack(stack)
    if model not in MODELS:
        raise InputError(f"model={model!r}; choose one of {', '.join(MODELS)}")
    from ._prior import resolve_prior

    prior = resolve_prior(prior)
    if prior is not None and monotone:
        raise InputError("monotone=True is not available with a prior; the prior's curves are already "
                         "monotone in the mean: drop one of the two")
    seed = int(seed)
    timer = _Timer()
    with timer("prepare"):
        prep = Prepared(stack, samples, seed, knots, interpolation)
    if model == "auto":
        from ._selection import select_model

        return select_model(prep, smoothness=smoothness, folds=folds, seed=seed, timer=timer,
                            finish=_finish, refine_exposures=refine_exposures, prior=prior)
    if model in ("gamma", "polynomial", "emor"):
        from . import _parametric

        return _parametric.fit(prep, model, timer=timer, finish=_finish, degree=degree,
                               components=components, refine_exposures=refine_exposures, prior=prior)
    if smoothness is None or (isinstance(smoothness, str) and smoothness == "auto"):
        from ._smoothness import auto_smoothness

        lam = prior.smoothness if prior is not None else auto_smoothness(prep.log_times)
    else:
        lam = _check_smoothness(smoothness)
    return fit_debevec(prep, lam, monotone=monotone, refine_exposures=refine_exposures, timer=timer,
                       prior=prior)


def prior_weights(prep: Prepared, prior) -> str | None:
    """The key of ``prior``'s data weights in ``prep`` (:meth:`fitting.ResponsePrior.weight_table`).

    None for a prior learned with the hat weights (``data_weights="hat"``, priors saved before 2026-12-23).
    """
    if prior.data_weights == "hat":
        return None
    key = f"prior-{id(prior)}"
    if key in prep._tables:
        return key
    return prep.use_weights(key, prior.weight_table(prep.lo, prep.hi, prep.levels))


def _prior_fit(prep: Prepared, lam: float, prior, timer: _Timer, log_times=None):
    """MAP coefficients, posterior covariances and condition numbers per channel (:mod:`fitting._prior`)."""
    from ._debevec import single_blas_thread
    from ._prior import bracket_residual, map_solve, null_space

    lt = prep.log_times if log_times is None else log_times
    with timer("prior"):
        mu, P = prior.coefficient_prior(prep.basis)
        weights = prior_weights(prep, prior)
    if prep.basis.kind == "code" and prep.basis.size == prep.levels:
        with timer("assemble"):
            prep.code_statistics(log_times, weights)
    coefs, covs, conds, betas = [], [], [], []
    for ch in range(prep.channel_count):
        with timer("assemble"):
            eq = prep.normal_equations(ch, log_times=log_times, weights=weights)
        n = max(eq.count, 1.0)
        with timer("solve"):
            beta = prior.strength(lt, bracket_residual(eq, prep.R, prep.anchor, lt))
            # no equations (exposures that do not overlap): the posterior is the prior, μ itself; the
            # smoothness term regularises a data fit and would otherwise bend μ
            c, inv = map_solve(eq.H / n, eq.h / n, prep.R, lam if eq.count > 0 else 0.0, beta, mu, P,
                               prep.anchor)
        scale = prior.hyperparameters["posterior_scale"] * beta
        coefs.append(c)
        betas.append(beta)
        covs.append(scale * inv)
        with timer("diagnose"), single_blas_thread():  # one thread: the same bytes whatever the machine
            # on the gauge-fixed subspace: inv has an exact zero along the anchor, whose rounding
            # (±1e-22, thread-dependent) must not decide which eigenvalue counts as the smallest
            Q = null_space(prep.anchor)
            d = np.linalg.eigvalsh(Q.T @ inv @ Q)
            conds.append(float(d[-1] / d[0]) if d[0] > 0 else math.inf)
    return np.stack(coefs, axis=1), covs, conds, dict(zip(prep.channels, betas))


def _posterior(prep: Prepared, covs: list, kind: str, extra: dict) -> dict:
    from ._prior import code_std

    sigma = {name: np.round(code_std(prep.basis, cov), 7).tolist()
             for name, cov in zip(prep.channels, covs)}
    return {"kind": kind, "sigma_g": sigma, **extra}


def _flat_posterior(prep: Prepared, coefs: np.ndarray, eqs: list, lam: float) -> list:
    """Posterior covariances without a prior: ``ŝ²/N_eff · Q (Qᵀ(H/N + λR)Q)⁻¹ Qᵀ`` per channel.

    ``ŝ²`` is the data term's weighted residual variance per equation and
    ``N_eff = N − P`` (each pixel's ln E uses one degree of freedom); the
    smoothness term acts as an (improper) Gaussian prior.
    """
    import scipy.linalg

    from ._prior import null_space

    Q = null_space(prep.anchor)
    covs = []
    for ch, eq in enumerate(eqs):
        n = max(eq.count, 1.0)
        c = coefs[:, ch]
        s2 = max(eq.energy(c), 0.0) / n
        A = Q.T @ (eq.H / n + lam * prep.R) @ Q
        try:
            cho = scipy.linalg.cho_factor(0.5 * (A + A.T), lower=True, check_finite=False)
            inv = Q @ scipy.linalg.cho_solve(cho, Q.T, check_finite=False)
        except np.linalg.LinAlgError:
            inv = np.full((Q.shape[0], Q.shape[0]), np.inf)
        n_eff = max(eq.count - prep.pixels.size, 1.0)
        covs.append(s2 / n_eff * inv)
    return covs


def fit_debevec(prep: Prepared, lam: float, *, monotone: bool = False, refine_exposures: bool = False,
                timer: _Timer | None = None, prior=None) -> Response:
    timer = timer or _Timer()
    parameters: dict[str, Any] = {"knots": prep.basis.size, "interpolation": prep.basis.kind}
    log_times = None
    diagnostics: dict[str, Any] = {}
    if refine_exposures:
        from ._exposures import refine_debevec

        with timer("refine_exposures"):
            log_times, info = refine_debevec(prep, lam)
        parameters["exposure_times"] = np.exp(log_times).tolist()
        diagnostics["exposure_refinement"] = info
    if prior is not None:
        coefs, covs, conds, beta = _prior_fit(prep, lam, prior, timer, log_times)
        parameters["prior"] = {"components": prior.components, "strength": beta,
                               "source": prior.info.get("source", "learned")}
        diagnostics["posterior"] = _posterior(prep, covs, "MAP with the learned prior", {
            "strength": beta, "posterior_scale": prior.hyperparameters["posterior_scale"]})
    else:
        coefs, conds, eqs = _debevec_fit(prep, lam, monotone, timer, log_times=log_times)
        with timer("diagnose"):
            diagnostics["posterior"] = _posterior(
                prep, _flat_posterior(prep, coefs, eqs, lam),
                "least squares with the smoothness term as a Gaussian prior", {})
    curves = prep.basis.matrix() @ coefs
    diagnostics["condition_number"] = dict(zip(prep.channels, conds))
    diagnostics["monotone"] = bool(monotone)
    return _finish(prep, curves, "debevec", parameters, lam, diagnostics, timer, log_times)
