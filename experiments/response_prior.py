"""``response_prior``: learn the bundled DoRF response prior and its hyperparameters (training curves only).

Rebuilds ``fitting/data/dorf_prior.npz`` from the even-indexed DoRF curves
(:data:`experiments._brackets.TRAIN`); the odd ones are never read here.

The even curves are split once more: :data:`VALIDATION_CURVES` (10 of them)
are left out of the prior while its hyperparameters are learned, so that β,
λ and κ are tuned on curves the prior has not seen, as a test curve will be.

1. **Candidate priors**: :func:`fitting.learn_response_prior` (factor analysis)
   on the even curves without the validation ones, with the number of factors
   that 5-fold held-out log-likelihood picks and with each of
   :data:`FACTOR_CANDIDATES`.
2. **β and λ** of each candidate, learned rather than hand-set: validation
   brackets are simulated from the validation curves (× 2 scenes × the bracket
   shapes of :data:`experiments._brackets.CONFIGS` × noise of 0.5 and 2
   codes); the statistics ``(H/N, h/N)`` of each bracket's green channel are
   assembled once; then ``θ = (b₀, b₁, b₂, b₃, ln λ)`` of
   ``ln β = b₀ + b₁ ln s + b₂ ln J + b₃ ln σ̂`` (σ̂ the bracket's own residual
   level, :func:`fitting._prior.strength_features`) minimises the mean over brackets of the
   log curve error (gauge-free ln RMS over well-observed codes) of the MAP
   curve. The gradient flows through the solve by implicit differentiation
   (:func:`fitting._prior.map_curve_jax`, lineax), the minimiser is Optimistix
   BFGS (at most 30 steps). The mean of the *log* error weighs every bracket shape alike.
3. **The number of factors**: the candidate with the lowest validation loss.
4. **κ**, the posterior scale: the 95 % band ``±1.96 √κ σ_g`` should cover the
   true curve at 95 % of the validation brackets' well-observed codes; κ is the
   squared 95th percentile of ``|ĝ − g| / (1.96 σ_g)``.
5. **The bundled prior**: factor analysis with the chosen number of factors on
   every even curve, with the θ and κ learned above.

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
#: Curves that tune the hyperparameters, left out of the candidate priors: 10 even rows spread over
#: DoRF (× 2 scenes × 6 bracket shapes × 2 noise levels = 240 brackets).
VALIDATION_CURVES = _brackets.TRAIN[1::10]
VALIDATION_CURVES_QUICK = VALIDATION_CURVES[::3]
#: Numbers of factors tried beside the log-likelihood choice.
FACTOR_CANDIDATES = (12, 20)
NOISES = (0.5, 2.0)
INITIAL = (math.log(3e-7), 1.5, 0.0, 0.0, math.log(1e-3))


def _training_set(curves, scenes, noises, configs):
    """Per bracket: ``(H/N, h/N, mask, truth g, log_times)`` of the green channel, and labels."""
    from fitting._prior import bracket_residual
    from fitting.response import Prepared

    rows = []
    for ci, curve in enumerate(curves):
        for si, scene in enumerate(scenes):
            for noise in noises:
                for count, stops in configs:
                    seed = 1000 * curve + 10 * si + int(noise * 2)
                    stack, truth = _brackets.bracket(scene, curve, count, stops, noise, seed)
                    prep = Prepared(stack, "all", 0, None, None)
                    eq = prep.code_statistics()[1]
                    n = max(eq.count, 1.0)
                    residual = bracket_residual(eq, prep.R, prep.anchor, prep.log_times)
                    rows.append({"H": eq.H / n, "h": eq.h / n, "mask": _brackets.observed_codes(stack, 1, truth),
                                 "truth": truth.log_exposure[:, 1], "log_times": prep.log_times, "residual": residual,
                                 "count": count, "stops": stops, "noise": noise, "curve": curve,
                                 "scene": scene, "R": prep.R, "anchor": prep.anchor})
    return rows


def _features(rows):
    from fitting._prior import strength_features

    return np.array([strength_features(r["log_times"], r["residual"]) for r in rows])


def learn_hyperparameters(prior, rows, *, max_steps: int = 60):
    """BFGS on the mean log curve error through the MAP solve (module doc); returns θ and a log."""
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    from fitting._prior import map_curve_jax, null_space

    R = rows[0]["R"]
    anchor = rows[0]["anchor"]
    mu, P = prior.coefficient_prior(_code_basis())
    with jax.enable_x64(True):
        Q = jnp.asarray(null_space(anchor))
        H = jnp.asarray(np.stack([r["H"] for r in rows]))
        h = jnp.asarray(np.stack([r["h"] for r in rows]))
        mask = jnp.asarray(np.stack([r["mask"] for r in rows]).astype(np.float64))
        truth = jnp.asarray(np.stack([r["truth"] for r in rows]))
        feats = jnp.asarray(_features(rows))
        Rj, muj, Pj = jnp.asarray(R), jnp.asarray(mu), jnp.asarray(P)

        def errors(theta):
            beta = jnp.exp(feats @ theta[:4])
            lam = jnp.exp(theta[4])
            c = jax.vmap(lambda Hk, hk, bk: map_curve_jax(Hk, hk, Rj, lam, bk, muj, Pj, Q))(H, h, beta)
            d = (c - truth) * mask
            cnt = mask.sum(axis=1)
            mean = d.sum(axis=1) / cnt
            return jnp.sqrt(((d - mean[:, None] * mask) ** 2).sum(axis=1) / cnt)

        def loss(theta, _):
            return jnp.mean(jnp.log(errors(theta) + 1e-4))

        theta0 = jnp.asarray(INITIAL)
        start = float(loss(theta0, None))
        solver = optx.BFGS(rtol=1e-4, atol=1e-5)
        sol = optx.minimise(loss, solver, theta0, max_steps=max_steps, throw=False)
        theta = np.asarray(sol.value)
        ok = sol.result == optx.RESULTS.successful
        final = float(loss(sol.value, None))
        if not np.isfinite(final) or final > start:
            theta, final = np.asarray(INITIAL), start
        errs = np.asarray(errors(jnp.asarray(theta)))
        errs0 = np.asarray(errors(theta0))
    return theta, {"start_loss": start, "final_loss": final, "converged": bool(ok),
                   "steps": int(sol.stats["num_steps"]), "errors": errs, "errors_initial": errs0}


def _code_basis():
    from fitting import _knots

    return _knots.make_basis(256, None, None)


def calibrate_scale(prior, rows, theta) -> tuple[float, np.ndarray]:
    """κ with 95 % coverage of the training truth (module doc); returns κ and the ratios."""
    from fitting._prior import map_solve

    mu, P = prior.coefficient_prior(_code_basis())
    feats = _features(rows)
    ratios = []
    for r, f in zip(rows, feats):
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
    curves = VALIDATION_CURVES_QUICK if quick else VALIDATION_CURVES
    held = sorted(set(_brackets.TEST) | set(curves))
    fallback = fitting._prior.FALLBACK_HYPERPARAMETERS
    log_progress(NAME, "learning the candidate priors from the even DoRF curves without the validation ones")
    auto = fitting.learn_response_prior(mat, exclude=held, hyperparameters=fallback)
    assert all(int(n.split("[")[1].rstrip("]")) % 2 == 0 for n in auto.info["names"])
    candidates = {auto.components: auto}
    for k in () if quick else FACTOR_CANDIDATES:
        if k not in candidates:
            candidates[k] = fitting.learn_response_prior(mat, components=k, exclude=held, hyperparameters=fallback)
    scenes = _brackets.SCENES[:2]
    log_progress(NAME, f"simulating {len(curves) * len(scenes) * len(NOISES) * len(_brackets.CONFIGS)} "
                       "validation brackets")
    rows = _training_set(curves, scenes, NOISES, _brackets.CONFIGS)
    fits = {}
    for k, candidate in sorted(candidates.items()):
        log_progress(NAME, f"{k} factors: learning β and λ by BFGS through the solve")
        fits[k] = learn_hyperparameters(candidate, rows, max_steps=30)
    best = min(fits, key=lambda k: fits[k][1]["final_loss"])
    theta, log = fits[best]
    base = candidates[best]
    kappa, ratios = calibrate_scale(base, rows, theta)
    hyper = {"log_strength": [float(v) for v in theta[:4]], "smoothness": float(math.exp(theta[4])),
             "posterior_scale": kappa}
    log_progress(NAME, f"the bundled prior: {best} factors on every even curve")
    final = fitting.learn_response_prior(mat, components=best, exclude=_brackets.TEST, hyperparameters=hyper)
    assert all(int(n.split("[")[1].rstrip("]")) % 2 == 0 for n in final.info["names"])
    info = dict(final.info)
    info.update(source="DoRF 201_CRF_data.mat, even rows (0-based); odd rows held out",
                component_selection=auto.info["component_selection"],
                hyperparameter_training={"validation_curves": list(curves), "scenes": list(scenes),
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
    ax.set_xlabel("|ĝ − g| / (1.96 σ_g), validation brackets (after κ)")
    ax.set_title(f"κ = {kappa:.3g}")
    plot = save_figure(fig, out, NAME)
    findings = (f"{prior.components} factors (lowest validation loss of {sorted(fits)}) explain "
                f"{100 * info['variance_explained']:.2f} % of the training curves' variance; BFGS through the "
                f"solve took the mean log validation error from {log['start_loss']:.3f} to {log['final_loss']:.3f} "
                f"in {log['steps']} steps: ln β = {theta[0]:.2f} + {theta[1]:.2f} ln s + {theta[2]:.2f} ln J "
                f"+ {theta[3]:.2f} ln σ̂, "
                f"λ = {math.exp(theta[4]):.3g}; posterior scale κ = {kappa:.3g}.")
    setup = (__doc__.split("\n\n", 1)[1]).strip()
    sections = [("Validation error by bracket shape (green channel, ln RMS)", table),
                ("Number of factors: validation loss of each candidate", k_table),
                ("Held-out log-likelihood of the factor analysis (the first candidate)", sel_table)]
    md = write_report(out, NAME, title="Learning the DoRF response prior (training curves only)",
                      setup=setup, sections=sections, findings=findings, quick=quick,
                      elapsed_s=time.perf_counter() - t0)
    return Result(NAME, md, plot, findings, shape_rows)
