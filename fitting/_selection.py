"""``model="auto"``: choose the response model and its order by cross-validation.

The pixels are split into ``folds`` seeded folds, grouped by scene value
(:func:`_folds`; K-fold cross-validation over samples, Hastie, Tibshirani & Friedman, *The Elements of Statistical
Learning*, 2nd ed., §7.10). Because the eliminated statistics of
:mod:`fitting._debevec` are sums over pixels, the training statistics of fold
f are ``total − fold_f`` and the validation error of a curve on the held-out
pixels is exact and cheap: ``E_f(g) = gᵀH_f g − 2h_fᵀg + κ_f``, the weighted
squared residual of the held-out pixels with each one's own ``ln E`` fitted
(the residual does not depend on the gauge). Errors are summed over the
channels and divided by the held-out equations. All fold statistics come from
one labelled pass over the pixels (:meth:`fitting.response.Prepared.labelled_statistics`).

**Cost.** Each parametric candidate is first fitted to each channel's
statistics of all pixels, warm-started at the channel's fit of the previous
(lower) order of the same family (its parameters padded with zeros); each
fold's fit then starts at that full-data fit. One compiled
Levenberg–Marquardt program serves every order of both LM families
(:func:`fitting._parametric.fit_one`), and the fits run one at a time (a
``vmap`` over folds makes every fold iterate as long as the slowest one).
On Memorial this takes the selection from ~32 s to ~7.5 s warm with the same
validation errors (to ~1e-10) and the same choice.

Candidates: ``gamma``; ``emor`` with K ∈ :data:`EMOR_COMPONENTS`;
``polynomial`` with degree ∈ :data:`POLY_DEGREES`; ``debevec`` over a λ grid
(or the given λ). Complexity is the parameter count (gamma 1, EMoR K,
polynomial N − 1) and, for Debevec, the effective degrees of freedom
``tr((H + λR)⁻¹H)`` of the smoother. The choice is the least complex candidate
whose mean validation error is within one standard error (over the folds) of
the best one (the one-SE rule, ibid. §7.10.1) *or* within
:data:`SELECTION_TOLERANCE` times it, whichever is wider, so a bracket that
cannot tell models apart (few distinct code values) gets a simple one. The
relative tolerance is needed because the held-out misfit is biased towards
flexible models (:data:`SELECTION_TOLERANCE`); Debevec's λ is not searched but
taken from the exposure spacing (:func:`fitting._smoothness.auto_smoothness`),
since the misfit cannot see the curve's unconstrained periodic mode.
"""

from __future__ import annotations

import math

import numpy as np

from irradiance import InputError

from . import _debevec, _parametric
from ._smoothness import auto_smoothness

EMOR_COMPONENTS = (1, 2, 3, 5, 8, 12, 25)
POLY_DEGREES = (2, 3, 4, 6, 8)


def _folds(codes: np.ndarray, folds: int, seed: int, *, width: int = 8) -> list[np.ndarray]:
    """Pixel folds grouped by scene value: the channel-mean code of the middle exposure in bins
    of ``width`` codes (8-bit scale). Random pixel folds leak when a scene repeats one value
    (flat patches, sky): every held-out pixel then has twins in training, and a curve that
    memorises each code looks perfect. Groups go to folds in seeded random order, balancing
    the pixel count; a bin holding more than a fold's share is split at random.

    ``codes``: (P, J, C) codes of the pixels (see :func:`folds_of_values` for the core)."""
    n, j, _ = codes.shape
    levels_scale = max(1, (int(codes.max(initial=1)) + 1) // 256)
    return folds_of_values(codes[:, j // 2, :].mean(axis=1), levels_scale, folds, seed, width=width)


def folds_of_values(middle: np.ndarray, levels_scale: int, folds: int, seed: int, *, width: int = 8
                    ) -> list[np.ndarray]:
    """:func:`_folds` from the (P,) channel-mean middle-exposure code of each pixel."""
    n = middle.shape[0]
    key = (middle // (width * levels_scale)).astype(np.int64)
    rng = np.random.default_rng(seed)
    groups = [np.flatnonzero(key == k) for k in np.unique(key)]
    share = -(-n // folds)
    pieces = []
    for g in groups:
        g = rng.permutation(g)
        pieces.extend(g[i:i + share] for i in range(0, g.size, share))
    out: list[list[np.ndarray]] = [[] for _ in range(folds)]
    sizes = np.zeros(folds, np.int64)
    for i in rng.permutation(len(pieces)):
        f = int(np.argmin(sizes))
        out[f].append(pieces[i])
        sizes[f] += pieces[i].size
    return [np.sort(np.concatenate(o)) if o else np.zeros(0, np.int64) for o in out]


def _prep_folds(prep, folds: int, seed: int) -> list[np.ndarray]:
    """:func:`_folds` of a :class:`fitting.response.Prepared` from its exposure-major planes."""
    j = prep.log_times.size
    middle = np.stack([prep.plane_row(ch, j // 2) for ch in range(prep.channel_count)], axis=1).mean(axis=1)
    levels_scale = 1
    if prep.levels > 256:  # the 8-bit scale of the codes' maximum (as _folds): only above 8 bits
        top = max(int(prep.plane(ch).max(initial=1)) for ch in range(prep.channel_count))
        levels_scale = max(1, (top + 1) // 256)
    return folds_of_values(middle, levels_scale, folds, seed)


def one_standard_error(results: list[dict]) -> tuple[dict, dict, float]:
    """``(best, chosen, threshold)``: the least complex candidate within one SE of the best."""
    best = min(results, key=lambda r: r["cv_error"])
    if not math.isfinite(best["cv_error"]):
        raise _debevec.SolveError("no candidate model could be fitted in cross-validation; "
                                  "give more exposures that overlap")
    threshold = best["cv_error"] + best["cv_se"]
    eligible = [r for r in results if r["cv_error"] <= threshold]
    chosen = min(eligible, key=lambda r: (r["complexity"], r["cv_error"]))
    return best, chosen, threshold


#: Relative tolerance of the choice: the least complex candidate whose validation error is within
#: this factor of the best (or within one SE, whichever is wider). Measured on simulated DoRF
#: brackets (experiments/response.py): the held-out misfit keeps falling with model freedom
#: (EMoR 25 below EMoR 5, Debevec λ = 0.001 lowest) while the true error rises — systematic
#: effects (quantisation, noise clipped at the end codes, weights of noisy codes) are absorbed by
#: directions the data barely constrain (:mod:`fitting._smoothness`). The SE over folds measures
#: only sampling noise; these effects are the same in every fold. 1.3 picks polynomial 4
#: (0.0042 ln, the oracle) on quarry/DoRF 20 and EMoR 12 (0.035; oracle EMoR 5 0.028) on
#: pedestrian_overpass/DoRF 140, where the one-SE rule picked EMoR 25 / Debevec λ = 0.001.
SELECTION_TOLERANCE = 1.3


def tolerant_choice(results: list[dict], factor: float = SELECTION_TOLERANCE) -> tuple[dict, dict, float]:
    """``(best, chosen, threshold)``: the least complex candidate with validation error ≤
    ``max(best + SE, factor · best)`` (the one-SE rule widened by a relative tolerance)."""
    best, _, threshold = one_standard_error(results)
    threshold = max(threshold, factor * best["cv_error"])
    eligible = [r for r in results if r["cv_error"] <= threshold]
    chosen = min(eligible, key=lambda r: (r["complexity"], r["cv_error"]))
    return best, chosen, threshold


def _train(total, held):
    train = total - held
    return train.H, train.h, train.count


def select_model(prep, *, smoothness, folds: int, seed: int, timer, finish, refine_exposures: bool,
                 prior=None):
    from .response import _check_smoothness

    if isinstance(folds, bool) or not isinstance(folds, (int, np.integer)) or folds < 2:
        raise InputError(f"folds={folds!r}; give at least 2 cross-validation folds")
    n = prep.pixels.size
    if n < 2 * folds:
        raise InputError(f"model='auto' needs at least {2 * folds} usable pixels for {folds}-fold "
                         f"cross-validation; the bracket has {n}. Choose a model instead")
    fine = _parametric.fine_basis(prep.levels)
    split = _prep_folds(prep, int(folds), seed)
    if any(rows.size == 0 for rows in split):
        raise InputError(f"the bracket has too few distinct scene values for {folds}-fold "
                         "cross-validation; give fewer folds or choose a model")
    labels = np.zeros(n, np.int32)
    for f, rows in enumerate(split):
        labels[rows] = f
    # The data misfit cannot choose λ (it always prefers the smallest: fitting._smoothness), so the
    # Debevec candidate takes λ from the exposure spacing unless one is given.
    lams = ((auto_smoothness(prep.log_times),) if smoothness is None or smoothness == "auto"
            else (_check_smoothness(smoothness),))
    with timer("assemble"):
        fold_stats = {}  # (basis, ch) -> list of per-fold statistics (one labelled pass per basis)
        for basis in {prep.basis, fine}:
            per_channel = prep.labelled_statistics(basis, labels, len(split))
            for ch in range(prep.channel_count):
                fold_stats[basis, ch] = per_channel[ch]
        totals = {key: sum(v[1:], v[0]) for key, v in fold_stats.items()}

    knots_b = _parametric.brightness(np.clip(fine.knot_codes(), 0, prep.levels - 1), prep.levels)
    candidates = [("gamma", 1)] + [("emor", k) for k in EMOR_COMPONENTS] + \
                 [("polynomial", d) for d in POLY_DEGREES] + [("debevec", lam) for lam in lams]
    if prior is not None:
        prior_lam = prior.smoothness if smoothness is None or smoothness == "auto" else lams[0]
        candidates.append(("prior", prior_lam))
    results = []
    with timer("cross_validation"):
        # least-squares forms of every channel's total and (channel, fold) training set
        channels = range(prep.channel_count)
        with _debevec.single_blas_thread():
            total_lsq = [_parametric.least_squares_form(totals[fine, ch].H, totals[fine, ch].h,
                                                        totals[fine, ch].count) for ch in channels]
            train_lsq = {(ch, f): _parametric.least_squares_form(*_train(totals[fine, ch], held))
                         for ch in channels for f, held in enumerate(fold_stats[fine, ch])}
        previous = {}  # model -> per-channel θ of the last (lower) order: warm start of the next
        for model, order in candidates:
            errors = np.zeros(len(split))
            counts = np.zeros(len(split))
            dof = []
            failure = None
            if model == "prior":
                from ._prior import bracket_residual, map_solve
                from .response import prior_weights

                mu_c, P_c = prior.coefficient_prior(prep.basis)
                weights = prior_weights(prep, prior)
                # fitted under the prior's data weights, scored on held-out pixels like every candidate
                if weights is None:
                    prior_folds = [fold_stats[prep.basis, ch] for ch in channels]
                else:
                    prior_folds = prep.labelled_statistics(prep.basis, labels, len(split), weights)
                for ch in channels:
                    total = sum(prior_folds[ch][1:], prior_folds[ch][0])
                    n_t = max(total.count, 1.0)
                    beta = prior.strength(prep.log_times,
                                          bracket_residual(total, prep.R, prep.anchor, prep.log_times))
                    _, inv = map_solve(total.H / n_t, total.h / n_t, prep.R, order, beta, mu_c, P_c,
                                       prep.anchor)
                    dof.append(float(np.trace(inv @ (total.H / n_t))))
                    for f, held in enumerate(fold_stats[prep.basis, ch]):
                        train = total - prior_folds[ch][f]
                        n_f = max(train.count, 1.0)
                        try:
                            c, _ = map_solve(train.H / n_f, train.h / n_f, prep.R, order, beta, mu_c, P_c,
                                             prep.anchor)
                            errors[f] += max(held.energy(c), 0.0)
                        except _debevec.SolveError as exc:
                            errors[f] += math.inf
                            failure = str(exc)
                        counts[f] += held.count
            elif model == "debevec":
                for ch in channels:
                    total = totals[prep.basis, ch]
                    dof.append(_debevec.effective_parameters(total, prep.R, order, prep.anchor))
                    for f, held in enumerate(fold_stats[prep.basis, ch]):
                        try:
                            c = _debevec.solve_normal(total - held, prep.R, order, prep.anchor)
                            errors[f] += max(held.energy(c), 0.0)
                        except _debevec.SolveError as exc:
                            errors[f] += math.inf
                            failure = str(exc)
                        counts[f] += held.count
            else:
                tables = _parametric.model_tables(model, knots_b)
                mask = _parametric.parameter_mask(model, order)
                starts = []
                for ch in channels:  # the channel's fit on all pixels: the folds start there
                    theta, ok = _parametric.fit_one(model, order, *total_lsq[ch], tables,
                                                    theta0=previous.get(model, [None] * prep.channel_count)[ch])
                    if not ok or not np.all(np.isfinite(theta)):
                        failure = f"the fit on all pixels of channel {prep.channels[ch]} did not converge"
                        theta = np.zeros_like(theta) if not np.all(np.isfinite(theta)) else theta
                    starts.append(theta)
                previous[model] = starts
                for ch in channels:
                    for f, held in enumerate(fold_stats[fine, ch]):
                        theta, ok = _parametric.fit_one(model, order, *train_lsq[ch, f], tables,
                                                        theta0=starts[ch])
                        if ok:
                            g = np.asarray(_parametric.model_curve(model, theta, mask, tables, xp=np))
                            errors[f] += max(held.energy(g), 0.0)
                        else:
                            errors[f] += math.inf
                            failure = failure or f"fold {f} of channel {prep.channels[ch]} did not converge"
                        counts[f] += held.count
            per_fold = errors / np.maximum(counts, 1.0)
            complexity = float(np.mean(dof)) if model == "debevec" else \
                float(_parametric.parameter_count(model, order))
            finite = np.all(np.isfinite(per_fold))
            mean = float(per_fold.mean()) if finite else math.inf
            se = float(per_fold.std(ddof=1) / math.sqrt(len(split))) if finite else math.inf
            complexity = float(np.mean(dof)) if model == "prior" else complexity
            row = {"model": model, "order" if model not in ("debevec", "prior") else "smoothness": order,
                   "complexity": round(complexity, 3), "cv_error": mean, "cv_se": se}
            if failure is not None:   # recorded and skipped, never raised (a failed candidate)
                row.update(cv_error=math.inf, cv_se=math.inf, failed=failure)
            results.append(row)
    best, chosen, threshold = tolerant_choice(results)
    selection = {"rule": f"one-standard-error or within {SELECTION_TOLERANCE}x of the best",
                 "folds": int(folds), "seed": int(seed),
                 "candidates": results, "best": {k: best[k] for k in best},
                 "chosen": {k: chosen[k] for k in chosen}, "threshold": threshold}
    # the chosen candidate, refitted on all pixels; one whose final fit fails is recorded and the
    # next eligible one (least complex first, then the rest by validation error) is taken
    eligible = sorted((r for r in results if r["cv_error"] <= threshold),
                      key=lambda r: (r["complexity"], r["cv_error"]))
    rest = sorted((r for r in results if r["cv_error"] > threshold and math.isfinite(r["cv_error"])),
                  key=lambda r: r["cv_error"])
    response = None
    for candidate in eligible + rest:
        try:
            response = _refit(prep, candidate, timer=timer, finish=finish, prior=prior,
                              refine_exposures=refine_exposures)
        except _debevec.SolveError as exc:
            candidate["failed"] = f"final fit: {exc}"
            continue
        chosen = candidate
        break
    if response is None:
        raise _debevec.SolveError("no candidate model could be fitted to this bracket; give more "
                                  "exposures that overlap or choose model='debevec'")
    selection["chosen"] = {k: chosen[k] for k in chosen}
    diagnostics = dict(response.diagnostics)
    selection["candidates"] = results
    diagnostics["model_selection"] = selection
    diagnostics["timings_s"] = {k: round(v, 6) for k, v in timer.times.items()}
    return type(response)(response.log_exposure, response.bit_depth, response.channels, response.model,
                          response.parameters, response.smoothness, diagnostics)


def _refit(prep, candidate: dict, *, timer, finish, prior, refine_exposures: bool):
    """Fit the chosen candidate on all pixels (raises SolveError when it does not converge)."""
    from .response import fit_debevec

    model = candidate["model"]
    if model in ("debevec", "prior"):
        return fit_debevec(prep, candidate["smoothness"], refine_exposures=refine_exposures, timer=timer,
                           prior=prior if model == "prior" else None)
    kw = {"degree": candidate["order"]} if model == "polynomial" else \
        {"components": candidate["order"]} if model == "emor" else {}
    return _parametric.fit(prep, model, timer=timer, finish=finish, refine_exposures=refine_exposures, **kw)
