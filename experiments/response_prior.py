"""``response_prior``: learn the bundled DoRF response prior and its hyperparameters (training curves only).

Rebuilds ``fitting/data/dorf_prior.npz`` from the even-indexed DoRF curves
(:data:`experiments._brackets.TRAIN`); the odd ones are never read here.

The even curves are split once more, into :data:`FOLDS` folds (every fifth
even curve): the brackets of a fold's curves are fitted with a prior learned
from the other folds only, so that β, λ and κ are tuned on curves the prior
has not seen, as a test curve will be, and every even curve serves once.

1. **Candidate priors**: per fold, :func:`fitting.learn_response_prior`
   (factor analysis) on the even curves outside the fold, with the number of
   factors that 5-fold held-out log-likelihood picks and with each of
   :data:`FACTOR_CANDIDATES`.
2. **β and λ** of each candidate, learned rather than hand-set: one bracket
   per curve and bracket shape is simulated (the shapes of
   :data:`experiments._brackets.CONFIGS`; the scene alternating between the
   two of :data:`SCENES` and the noise between 0.5 and 2 codes from curve to
   curve, so that every combination has a quarter of the curves); the
   statistics ``(H/N, h/N)`` of each bracket's green channel are
   assembled once per candidate, with the data weights of the candidate's
   fold prior (:meth:`fitting.ResponsePrior.weight_table`, the inverse of
   each code's expected variance in ln units); then ``θ = (b₀, b₁, b₂, b₃, ln λ)`` of
   ``ln β = b₀ + b₁ ln s + b₂ ln J + b₃ ln σ̂`` (σ̂ the bracket's own residual
   level, :func:`fitting._prior.strength_features`) minimises the mean over brackets of the
   log curve error (gauge-free ln RMS over well-observed codes) of the MAP
   curve, each bracket solved with its fold's prior. BFGS starts from
   :data:`INITIAL` with the intercept ``b₀`` that a coarse search picks. The gradient flows through the solve by implicit differentiation
   (:func:`fitting._prior.map_curve_jax`, lineax), the minimiser is Optimistix
   BFGS (at most 30 steps). The mean of the *log* error weighs every bracket shape alike.
3. **The number of factors**: the candidate with the lowest cross-validated loss.
4. **κ**, the posterior scale: the 95 % band ``±1.96 √κ σ_g`` should cover the
   true curve at 95 % of the training brackets' well-observed codes; κ is the
   squared 95th percentile of ``|ĝ − g| / (1.96 σ_g)``.
5. **The bundled prior**: factor analysis with the chosen number of factors on
   every even curve, with the θ and κ learned above.

(Until 2026-12-18 the hyperparameters were tuned on 10 even curves held out of
one prior: on the held-out odd curves that β was 3–10 times too strong for
3 and 5 exposures two stops apart.)

``--quick`` tries one candidate and writes the prior only to the output folder;
the full run also installs it as the package's bundled prior.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

import irradiance

from . import _brackets
from ._common import Result, log_progress, markdown_table, new_figure, save_figure, write_report

NAME = "response_prior"
#: Folds of the even curves: fold f holds TRAIN[f::FOLDS] (101 curves × 6 bracket shapes = 606
#: training brackets).
FOLDS = 5
SCENES = _brackets.SCENES[:2]
#: The quick run: every 25th even curve, two folds.
QUICK_CURVES = _brackets.TRAIN[::25]
#: Numbers of factors tried beside the log-likelihood choice (12 lost to 20 in every earlier run).
FACTOR_CANDIDATES = (20,)
NOISES = (0.5, 2.0)
#: θ = (b₀, b₁, b₂, b₃, ln λ) where BFGS starts; b₀ is then set by a coarse search (:data:`INTERCEPTS`).
#: b₃ = 2: with the slope weights a residual σ̂ measures the code noise, and the prior's weight relative
#: to the data grows as its variance.
INITIAL = (0.0, 0.0, 0.0, 2.0, math.log(1e-6))
#: Intercepts b₀ tried before BFGS starts (the scale of β depends on how the equations are weighted).
INTERCEPTS = tuple(range(-30, 11, 2))
#: The data weights the bundled prior is tuned with (:meth:`fitting.ResponsePrior.weight_table`).
DATA_WEIGHTS = "slope"


def _training_set(curves, scenes, noises, configs, folds, candidates):
    """Per bracket: the green channel's ``(H/N, h/N, σ̂)`` under each candidate's data weights, and labels.

    ``candidates[k][fold]`` is the prior with ``k`` factors that the fold's brackets are solved with; its
    slope weights (:meth:`fitting.ResponsePrior.weight_table`) depend on the prior, so each bracket is
    assembled once per candidate (module doc).
    """
    from fitting._prior import bracket_residual
    from fitting.response import Prepared, prior_weights

    rows = []
    for ci, curve in enumerate(curves):
        for si, scene in [(ci % len(scenes), scenes[ci % len(scenes)])]:
            for noise in [noises[(ci // len(scenes)) % len(noises)]]:
                for count, stops in configs:
                    seed = 1000 * curve + 10 * si + int(noise * 2)
                    stack, truth = _brackets.bracket(scene, curve, count, stops, noise, seed)
                    prep = Prepared(stack, "all", 0, None, None)
                    stats = {}
                    for k, fold_priors in candidates.items():
                        weights = prior_weights(prep, fold_priors[folds[curve]])
                        eq = prep.normal_equations(1, weights=weights)
                        n = max(eq.count, 1.0)
                        stats[k] = {"H": eq.H / n, "h": eq.h / n,
                                    "residual": bracket_residual(eq, prep.R, prep.anchor, prep.log_times)}
                    rows.append({"stats": stats, "mask": _brackets.observed_codes(stack, 1, truth),
                                 "truth": truth.log_exposure[:, 1], "log_times": prep.log_times,
                                 "count": count, "stops": stops, "noise": noise, "curve": curve,
                                 "fold": folds[curve],
                                 "scene": scene, "R": prep.R, "anchor": prep.anchor})
    return rows


def _select(rows, k):
    """The rows with candidate ``k``'s statistics at the top level (``H``, ``h``, ``residual``)."""
    return [{**{key: v for key, v in r.items() if key != "stats"}, **r["stats"][k]} for r in rows]


def _features(rows):
    from fitting._prior import strength_features

    return np.array([strength_features(r["log_times"], r["residual"]) for r in rows])


def learn_hyperparameters(priors, rows, *, max_steps: int = 60):
    """BFGS on the mean log curve error through the MAP solve (module doc); returns θ and a log.

    ``priors[f]`` is the prior that fold ``f``'s brackets are solved with.
    """
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    from fitting._prior import map_curve_jax, null_space

    R = rows[0]["R"]
    anchor = rows[0]["anchor"]
    folds = sorted(priors)
    mus, Ps = zip(*(priors[f].coefficient_prior(_code_basis()) for f in folds))
    with jax.enable_x64(True):
        Q = jnp.asarray(null_space(anchor))
        H = jnp.asarray(np.stack([r["H"] for r in rows]))
        h = jnp.asarray(np.stack([r["h"] for r in rows]))
        mask = jnp.asarray(np.stack([r["mask"] for r in rows]).astype(np.float64))
        truth = jnp.asarray(np.stack([r["truth"] for r in rows]))
        feats = jnp.asarray(_features(rows))
        Rj, muj, Pj = jnp.asarray(R), jnp.asarray(np.stack(mus)), jnp.asarray(np.stack(Ps))
        which = jnp.asarray([folds.index(r["fold"]) for r in rows])

        def errors(theta):
            beta = jnp.exp(feats @ theta[:4])
            lam = jnp.exp(theta[4])
            c = jax.vmap(lambda Hk, hk, bk, f: map_curve_jax(Hk, hk, Rj, lam, bk, muj[f], Pj[f], Q))(
                H, h, beta, which)
            d = (c - truth) * mask
            cnt = mask.sum(axis=1)
            mean = d.sum(axis=1) / cnt
            return jnp.sqrt(((d - mean[:, None] * mask) ** 2).sum(axis=1) / cnt)

        def loss(theta, _):
            return jnp.mean(jnp.log(errors(theta) + 1e-4))

        starts = []
        for b0 in INTERCEPTS:
            t = jnp.asarray((float(b0),) + tuple(INITIAL[1:]))
            starts.append((float(loss(t, None)), b0))
        theta0 = jnp.asarray((float(min(starts)[1]),) + tuple(INITIAL[1:]))
        start = float(loss(theta0, None))
        solver = optx.BFGS(rtol=1e-4, atol=1e-5)
        sol = optx.minimise(loss, solver, theta0, max_steps=max_steps, throw=False)
        theta = np.asarray(sol.value)
        ok = sol.result == optx.RESULTS.successful
        final = float(loss(sol.value, None))
        if not np.isfinite(final) or final > start:
            theta, final = np.asarray(theta0), start
        errs = np.asarray(errors(jnp.asarray(theta)))
        errs0 = np.asarray(errors(theta0))
    return theta, {"start_loss": start, "final_loss": final, "converged": bool(ok),
                   "steps": int(sol.stats["num_steps"]), "errors": errs, "errors_initial": errs0}


def _code_basis():
    from fitting import _knots

    return _knots.make_basis(256, None, None)


def calibrate_scale(priors, rows, theta) -> tuple[float, np.ndarray]:
    """κ with 95 % coverage of the training truth (module doc); returns κ and the ratios."""
    from fitting._prior import map_solve

    gaussians = {f: p.coefficient_prior(_code_basis()) for f, p in priors.items()}
    feats = _features(rows)
    ratios = []
    for r, f in zip(rows, feats):
        mu, P = gaussians[r["fold"]]
        beta = math.exp(float(f @ theta[:4]))
        c, inv = map_solve(r["H"], r["h"], r["R"], math.exp(theta[4]), beta, mu, P, r["anchor"])
        sigma = np.sqrt(np.maximum(np.diag(beta * inv), 1e-30))
        m = r["mask"]
        d = c - r["truth"]
        d = d - d[m].mean()
        ratios.append(np.abs(d[m]) / (1.96 * sigma[m]))
    ratios = np.concatenate(ratios)
    return float(np.quantile(ratios, 0.95) ** 2), ratios


def run(out: Path, *, quick: bool = False) -> Result:
    import fitting
    from fitting._prior import BUNDLED

    t0 = time.perf_counter()
    out = Path(out)
    mat = irradiance.sample_data("crf", "dorf", "201_CRF_data.mat")
    curves = QUICK_CURVES if quick else _brackets.TRAIN
    n_folds = 2 if quick else FOLDS
    folds = {c: i % n_folds for i, c in enumerate(_brackets.TRAIN)}
    fallback = dict(fitting._prior.FALLBACK_HYPERPARAMETERS, data_weights=DATA_WEIGHTS)
    log_progress(NAME, f"learning the candidate priors of {n_folds} folds of the even DoRF curves")
    candidates: dict = {}      # k → {fold: prior without that fold's curves}
    auto = None                # the log-likelihood choice of k, made on the first fold's training curves
    for f in range(n_folds):
        held = sorted(set(_brackets.TEST) | {c for c in _brackets.TRAIN if folds[c] == f})
        if auto is None:
            auto = fitting.learn_response_prior(mat, exclude=held, hyperparameters=fallback)
            assert all(int(n.split("[")[1].rstrip("]")) % 2 == 0 for n in auto.info["names"])
            candidates[auto.components] = {f: auto}
        for k in sorted({auto.components, *(() if quick else FACTOR_CANDIDATES)}):
            if f not in candidates.setdefault(k, {}):
                candidates[k][f] = fitting.learn_response_prior(mat, components=k, exclude=held,
                                                                hyperparameters=fallback)
    scenes = SCENES
    log_progress(NAME, f"simulating {len(curves) * len(_brackets.CONFIGS)} training brackets")
    rows_all = _training_set(curves, scenes, NOISES, _brackets.CONFIGS, folds, candidates)
    fits = {}
    for k, fold_priors in sorted(candidates.items()):
        log_progress(NAME, f"{k} factors: learning β and λ by BFGS through the solve")
        fits[k] = learn_hyperparameters(fold_priors, _select(rows_all, k), max_steps=30)
    best = min(fits, key=lambda k: fits[k][1]["final_loss"])
    theta, log = fits[best]
    rows = _select(rows_all, best)
    kappa, ratios = calibrate_scale(candidates[best], rows, theta)
    hyper = {"log_strength": [float(v) for v in theta[:4]], "smoothness": float(math.exp(theta[4])),
             "posterior_scale": kappa, "data_weights": DATA_WEIGHTS}
    log_progress(NAME, f"the bundled prior: {best} factors on every even curve")
    final = fitting.learn_response_prior(mat, components=best, exclude=_brackets.TEST, hyperparameters=hyper)
    assert all(int(n.split("[")[1].rstrip("]")) % 2 == 0 for n in final.info["names"])
    info = dict(final.info)
    info.update(source="DoRF 201_CRF_data.mat, even rows (0-based); odd rows held out",
                component_selection=auto.info["component_selection"],
                hyperparameter_training={"curves": list(curves), "folds": n_folds, "scenes": list(scenes),
                                         "noise_codes": list(NOISES),
                                         "configs": [list(c) for c in _brackets.CONFIGS],
                                         "brackets": len(rows), "loss": "mean ln(curve error + 1e-4)",
                                         "factor_candidates": {str(k): {"start_loss": f[1]["start_loss"],
                                                                        "final_loss": f[1]["final_loss"]}
                                                               for k, f in fits.items()},
                                         "start_loss": log["start_loss"], "final_loss": log["final_loss"],
                                         "bfgs_steps": log["steps"], "converged": log["converged"]})
    prior = fitting.ResponsePrior(final.mean, final.loadings, final.noise, hyper, info)
    out.mkdir(parents=True, exist_ok=True)
    if quick:
        prior.save(out / "dorf_prior.npz", overwrite=True)
    else:
        BUNDLED.parent.mkdir(parents=True, exist_ok=True)
        prior.save(BUNDLED, overwrite=True)

    # tables: per bracket shape, initial vs learned training error
    shape_rows = []
    for count, stops in _brackets.CONFIGS:
        for noise in NOISES:
            sel = [i for i, r in enumerate(rows) if r["count"] == count and r["stops"] == stops
                   and r["noise"] == noise]
            e0, e1 = log["errors_initial"][sel], log["errors"][sel]
            beta = float(np.median([math.exp(float(f @ theta[:4])) for f in _features([rows[i] for i in sel])]))
            shape_rows.append([f"{count} × {stops:g} stops", noise, beta, float(np.median(e0)),
                               float(np.max(e0)), float(np.median(e1)), float(np.max(e1))])
    table = markdown_table(["bracket", "noise (codes)", "learned β (median)", "median (initial θ)",
                            "worst (initial θ)", "median (learned)", "worst (learned)"], shape_rows)
    sel_table = markdown_table(["factors k", "held-out log-likelihood", "SE"],
                               [[r["components"], r["heldout_loglik"], r["heldout_se"]]
                                for r in auto.info["component_selection"]])
    k_table = markdown_table(["factors k", "validation loss (initial θ)", "validation loss (learned θ)",
                              "median error (learned)", "worst (learned)"],
                             [[k, f[1]["start_loss"], f[1]["final_loss"], float(np.median(f[1]["errors"])),
                               float(np.max(f[1]["errors"]))] for k, f in sorted(fits.items())])
    fig, axes = new_figure(1, 2, size=(11, 4))
    b = prior.brightness
    ax = axes[0][0]
    ax.plot(b, prior.mean, color="k", label="mean μ(b)")
    ax.fill_between(b, prior.mean - 2 * prior.std(), prior.mean + 2 * prior.std(), alpha=0.25, label="±2σ")
    ax.set_ylim(-8, 2)
    ax.set_xlabel("normalised brightness b")
    ax.set_ylabel("g(b) = ln f⁻¹(b) − ln f⁻¹(½)")
    ax.legend()
    ax.set_title(f"DoRF prior: {prior.components} factors")
    ax = axes[0][1]
    ax.hist(np.minimum(ratios, 4), bins=60, color="tab:blue")
    ax.axvline(1.0, color="k", linestyle="--")
    ax.set_xlabel("|ĝ − g| / (1.96 σ_g), training brackets (after κ)")
    ax.set_title(f"κ = {kappa:.3g}")
    plot = save_figure(fig, out, NAME)
    findings = (f"{prior.components} factors (lowest cross-validated loss of {sorted(fits)}) explain "
                f"{100 * info['variance_explained']:.2f} % of the training curves' variance; BFGS through the "
                f"solve took the mean log cross-validated error from {log['start_loss']:.3f} to {log['final_loss']:.3f} "
                f"in {log['steps']} steps: ln β = {theta[0]:.2f} + {theta[1]:.2f} ln s + {theta[2]:.2f} ln J "
                f"+ {theta[3]:.2f} ln σ̂, "
                f"λ = {math.exp(theta[4]):.3g}; posterior scale κ = {kappa:.3g}.")
    setup = (__doc__.split("\n\n", 1)[1]).strip()
    sections = [("Cross-validated training error by bracket shape (green channel, ln RMS)", table),
                ("Number of factors: cross-validated loss of each candidate", k_table),
                ("Held-out log-likelihood of the factor analysis (the first candidate)", sel_table)]
    md = write_report(out, NAME, title="Learning the DoRF response prior (training curves only)",
                      setup=setup, sections=sections, findings=findings, quick=quick,
                      elapsed_s=time.perf_counter() - t0)
    return Result(NAME, md, plot, findings, shape_rows)
