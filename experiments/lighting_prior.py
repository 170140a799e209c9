"""Lighting from part of the sphere, with and without the learned prior, leave-one-probe-out.

Probes: the 21 lat-longs of ``data/lighting_probes`` (128 × 64; the sample probes and 11 Poly
Haven HDRIs, ``data/README.md``). For each probe, a prior is learned from the other 20 alone
(:func:`fitting.learn_lighting_prior` with its own leave-one-probe-out choice of components and
data weight: the held-out probe is in neither the prior nor its tuning). Observations
(:func:`fitting.observation_masks`): the upper hemisphere (a sky-only capture), a 90° view facing
−Z (a photograph; also averaged over four headings), and the sphere without a 30° cone around the
nadir (the photographer masked out). Error: the mean full-sphere irradiance error relative to the
mean (:func:`fitting.irradiance_error`, 32 × 16 normals) against the brute-force irradiance of the
whole probe, of

* **prior, completed**: the probe completed by the posterior median
  (:func:`fitting.complete_probe`), brute-force irradiance;
* **prior, SH 2**: ``fit_lighting(..., mask, prior, order=2)``, the order-2 SH a renderer uploads;
* **no prior**: order-2 SH fitted to the observed pixels by :func:`fitting.fit_sh`, the best of three
  Laplacian strengths (``λ = 1e-3, 1e-2, 1e-1``, ``p = 1``), chosen per probe with the truth (an
  oracle: the best today's tools can do).

Calibration: the share of normals whose true irradiance (luminance) lies within the 95 % band
(±1.96 σ) of ``fit_lighting``'s posterior (``LightingFit.irradiance_sigma``), over the probes.

What is and is not held out: every number the prior learns (its mean, covariance, components,
data weights and posterior scale) comes from the other 20 probes. The model's design was not: the
log field, its order 6 and the geometric-mean cross-validation score were chosen while looking at
leave-one-out figures on these same 21 probes (a radiance-SH prior, order 4 and an arithmetic score
were tried and read worse), and no probe outside them has tested the choice. The same holds for
inverse lighting: its data weight per pixel, the photo rendered from the field's whole irradiance and
the ball among the tuning photos were chosen while looking at the bunny's and the box's
leave-one-out figures here (the weight's value is tuned on held-out training probes only). Read the
figures as cross-validated, not as a fresh test set's.

Inverse lighting: a photo of a white object under each held-out probe (1 % noise), order-2
lighting by :func:`fitting.inverse_lighting` with the held-out prior (its data weight per pixel
tuned on the other probes' simulated photos of a box corner and of a ball, never of the bunny) and
without (the best of ``λ = 1e-4, 1e-2, 1``, chosen with the truth). Objects: a box's corner (its
+X, +Y and +Z faces: three normals) and the Stanford bunny seen from +Z (its front-facing vertex
normals stand for the pixels; no self-shadowing). For the bunny also order 6, the prior's own
order, with the prior and without it (oracle λ), the best prior-free fit of any order 2..6
(order and λ both chosen with the truth), and the best of those prior-free fits truncated to
order 2 (a higher-order fit's first nine coefficients can beat the order-2 fit).

What the observations leave undetermined, two bounds that use the truth: for the 90° views, the error
of the best *uniform* lighting (a constant irradiance, the median of the true one: the exposure known
exactly, no direction), split by whether the probe's brightest pixel (its sun or lamp) is inside the
view; for inverse lighting, the error of the order-2 SH fitted by least squares to the whole sphere's
brute-force irradiance (``fitting.lighting_models.fit_family("sh2", ...)``), which no order-2 answer
from a photo can beat.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

import irradiance
from irradiance import probe

from ._common import Result, log_progress, markdown_table, new_figure, save_figure, write_report

NAME = "lighting_prior"
TASKS = (("upper", 0.0), ("view90", 0.0), ("view90", 0.25), ("view90", 0.5), ("view90", 0.75), ("photographer", 0.0))
STRENGTHS = (1e-3, 1e-2, 1e-1)
TARGETS = {"upper": (0.10, 0.20), "view90": (0.35, None)}
#: the bunny's inverse lighting beyond order 2: both fits at the prior's own order, and the prior-free orders
#: the oracle picks its best from
HIGH_ORDER, FREE_ORDERS = 6, (2, 3, 4, 5, 6)
#: the prior-free inverse fits' Laplacian strengths (the oracle picks the best with the truth)
INVERSE_STRENGTHS = (1e-4, 1e-2, 1.0)


def _probes():
    folder = Path(irradiance.sample_data("lighting_probes"))
    return [(p.stem, irradiance.read_hdr(p)) for p in sorted(folder.glob("*.hdr"))]


def _no_prior_error(image, observed, truth, normals):
    from fitting import fit_sh, irradiance_error, irradiance_sh
    from fitting.sh import eval_sh

    h, w = image.shape[:2]
    dirs = probe.directions(h, w, "equirect")[observed]
    omega = probe.solid_angle(h, w, "equirect")[observed]
    best = np.inf
    for lam in STRENGTHS:
        c = fit_sh(dirs, image[observed], 2, weights=omega, regularization=lam, laplacian_power=1.0)
        model = eval_sh(irradiance_sh(c), normals.astype(np.float32))
        best = min(best, irradiance_error(model, truth)["mean"])
    return best


def _bunny_normals() -> np.ndarray:
    """The unit normals a camera on +Z sees on the Stanford bunny: its front-facing vertex normals."""
    from render.mesh import load_mesh

    mesh = load_mesh(irradiance.sample_data("meshes", "bunny.obj"), materials=False)
    n = np.asarray(mesh.normals, np.float64)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    return n[n[:, 2] > 0.05]


def _inverse(image, prior, normals, pixel_normals, order: int = 2, free_orders: tuple = ()):
    """Irradiance errors of inverse lighting from a white object's photo (``pixel_normals``, 1 % noise): with the
    prior at ``order``, without it at ``order`` (the best of :data:`INVERSE_STRENGTHS`, picked with the truth),
    without it at the best of ``order`` and ``free_orders`` (order and strength picked with the truth), and that
    best prior-free fit's lighting truncated to order 2 (the best over orders and strengths)."""
    from fitting import eval_sh, inverse_lighting, irradiance_error, irradiance_sh

    h, w = image.shape[:2]
    dirs = probe.directions(h, w, "equirect").reshape(-1, 3)
    omega = probe.solid_angle(h, w, "equirect").reshape(-1)
    radiance = image.reshape(-1, 3).astype(np.float64)
    photo = (np.maximum(pixel_normals @ dirs.T, 0.0) * omega) @ radiance / np.pi
    photo = photo * (1.0 + 0.01 * np.random.default_rng(1).standard_normal(photo.shape))
    truth = (np.maximum(normals @ dirs.T, 0.0) * omega) @ radiance

    def error(fit):
        return irradiance_error(eval_sh(irradiance_sh(fit.coefficients), normals.astype(np.float32)), truth)["mean"]

    with_prior = error(inverse_lighting(pixel_normals, photo, order, prior=prior))
    fits = {o: [inverse_lighting(pixel_normals, photo, o, regularization=lam) for lam in INVERSE_STRENGTHS]
            for o in sorted({order, *free_orders})}
    without = {o: min(error(f) for f in fs) for o, fs in fits.items()}
    truncated = min(error(dataclasses.replace(f, coefficients=f.coefficients[:9])) for fs in fits.values() for f in fs)
    return with_prior, without[order], min(without.values()), truncated


def run(out: Path, *, quick: bool = False) -> Result:
    from fitting import (brute_force_irradiance, complete_probe, fit_lighting, irradiance_error,
                         learn_lighting_prior, normal_grid, observation_masks)
    from fitting import lighting_models as lm
    from fitting.lighting import LUMINANCE_WEIGHTS

    start = time.perf_counter()
    probes = _probes()
    if quick:
        probes = probes[::3]
    names = [n for n, _ in probes]
    normals = normal_grid()
    rows = []      # probe, task, heading, completed, sh2, no prior, coverage
    views = []     # probe, heading, brightest pixel in view, completed, best uniform lighting
    floors = []    # probe, order-2 SH fitted to the whole sphere's irradiance
    chosen = []
    inverse_rows = []   # probe, box corner with prior, without (oracle λ), bunny with, without
    bunny = _bunny_normals()
    for name, image in probes:
        others = [img for n, img in probes if n != name]
        prior = learn_lighting_prior(others, names=[n for n in names if n != name],
                                     components=8 if quick else "auto", beta=100.0 if quick else "auto",
                                     inverse_beta=1e4 if quick else "auto")
        chosen.append((name, prior.components, prior.beta, prior.posterior_scale, prior.info["inverse_beta"]))
        h, w = image.shape[:2]
        masks = observation_masks(probe.directions(h, w, "equirect"))
        for task, heading in TASKS:
            view = np.roll(image, int(round(heading * w)), axis=1)
            truth = brute_force_irradiance(view, normals)
            observed = masks[task]
            completion = complete_probe(view, observed, prior)
            completed = irradiance_error(brute_force_irradiance(completion.image, normals), truth)["mean"]
            fit = fit_lighting(view, order=2, mask=observed, prior=prior)
            sh2 = irradiance_error(fit.irradiance_at(normals), truth)["mean"]
            sigma = fit.irradiance_sigma(normals) @ LUMINANCE_WEIGHTS
            miss = np.abs(fit.irradiance_at(normals) @ LUMINANCE_WEIGHTS - truth @ LUMINANCE_WEIGHTS)
            coverage = float(np.mean(miss <= 1.96 * sigma))
            rows.append((name, task, heading, completed, sh2, _no_prior_error(view, observed, truth, normals),
                         coverage))
            if task == "view90":
                luminance = view @ LUMINANCE_WEIGHTS
                lit = bool(observed.reshape(-1)[int(np.argmax(luminance))])
                true_y = truth @ LUMINANCE_WEIGHTS
                uniform = float(np.mean(np.abs(true_y - np.median(true_y))) / np.mean(true_y))
                views.append((name, heading, "yes" if lit else "no", completed, uniform))
        inverse_rows.append((name, *_inverse(image, prior, normals, np.eye(3))[:2],
                             *_inverse(image, prior, normals, bunny)[:2],
                             *_inverse(image, prior, normals, bunny, HIGH_ORDER, FREE_ORDERS)))
        floors.append(lm.fit_family("sh2", lm.references(image)).error["mean"])
        log_progress(NAME, f"{name}: prior of {prior.components} components, beta {prior.beta:g}")

    def pick(task, col, heading=None):
        return np.array([r[col] for r in rows if r[1] == task and (heading is None or r[2] == heading)])

    summary = []
    for task, heading, label in (("upper", 0.0, "upper hemisphere"), ("view90", 0.0, "90° view facing −Z"),
                                 ("view90", None, "90° view, 4 headings"), ("photographer", 0.0,
                                                                           "all but a 30° nadir cone")):
        summary.append((label, float(np.median(pick(task, 3, heading))), float(np.max(pick(task, 3, heading))),
                        float(np.median(pick(task, 4, heading))), float(np.max(pick(task, 4, heading))),
                        float(np.median(pick(task, 5, heading))), float(np.max(pick(task, 5, heading))),
                        float(np.median(pick(task, 6, heading)))))
    up, v0 = summary[0], summary[1]
    inv_prior = np.array([r[1] for r in inverse_rows])
    inv_plain = np.array([r[2] for r in inverse_rows])
    bun_prior = np.array([r[3] for r in inverse_rows])
    bun_plain = np.array([r[4] for r in inverse_rows])
    bun_prior_high = np.array([r[5] for r in inverse_rows])
    bun_plain_high = np.array([r[6] for r in inverse_rows])
    bun_plain_best = np.array([r[7] for r in inverse_rows])
    bun_plain_truncated = np.array([r[8] for r in inverse_rows])
    bounds = []
    for label, flag in (("brightest pixel in the view", "yes"), ("brightest pixel outside it", "no")):
        picked = [v for v in views if v[2] == flag]
        if picked:
            bounds.append((label, len(picked), float(np.median([v[3] for v in picked])),
                           float(np.median([v[4] for v in picked]))))
    bounds.append(("every 90° view", len(views), float(np.median([v[3] for v in views])),
                   float(np.median([v[4] for v in views]))))
    out_of_view = next((b for b in bounds if b[0] == "brightest pixel outside it"), None)
    floor = float(np.median(floors))
    findings = (f"Leave-one-probe-out over {len(probes)} probes, the prior learned from the other "
                f"{len(probes) - 1}. Upper hemisphere: median {up[1]:.3f}, worst {up[2]:.3f} of the mean irradiance "
                f"with the prior (completed probe; order-2 SH {up[3]:.3f} / {up[4]:.3f}) against {up[5]:.3f} / "
                f"{up[6]:.3f} without (oracle-tuned Laplacian); targets ≤ 0.10 / ≤ 0.20. A 90° view facing −Z: "
                f"median {v0[1]:.3f} (SH 2 {v0[3]:.3f}) against {v0[5]:.3f} without; target ≤ 0.35. The 95 % "
                f"band of the posterior covers the true irradiance at a median {100 * up[7]:.0f} % of the normals "
                f"(upper) and {100 * v0[7]:.0f} % (90° view). Inverse lighting from a photo of a box corner: "
                f"median {np.median(inv_prior):.3f} with the prior against {np.median(inv_plain):.3f} without "
                f"(better on {int(np.sum(inv_prior < inv_plain))}/{len(inverse_rows)} probes); of the bunny's "
                f"{len(bunny)} front-facing normals: {np.median(bun_prior):.3f} with, {np.median(bun_plain):.3f} "
                f"without (target: halved), and {np.median(bun_plain_truncated):.3f} for a prior-free fit of higher "
                f"order truncated to order 2 (order and λ picked with the truth). Bounds that use the truth: where the brightest pixel is outside a 90° "
                f"view ({out_of_view[1] if out_of_view else 0} of {len(views)} views), the prior's median is "
                f"{out_of_view[2] if out_of_view else float('nan'):.3f} and the best uniform lighting, exposure "
                f"known exactly, {out_of_view[3] if out_of_view else float('nan'):.3f}: the view does not say where "
                f"the sun is. The order-2 SH fitted to the whole sphere's irradiance errs by a median {floor:.3f}, "
                f"so halving the bunny's {np.median(bun_plain):.3f} asks for {np.median(bun_plain) / 2:.3f}; on "
                f"{int(np.sum(bun_plain / 2 < np.asarray(floors)))}/{len(floors)} probes half the prior-free error "
                f"is below that probe's own whole-sphere order-2 error, which no order-2 answer beats. At the "
                f"prior's order {HIGH_ORDER} the bunny's error is {np.median(bun_prior_high):.4f} with the prior "
                f"against {np.median(bun_plain_high):.4f} without (oracle λ; better on "
                f"{int(np.sum(bun_prior_high < bun_plain_high))}/{len(inverse_rows)} probes, a median ratio of "
                f"{np.median(bun_prior_high / bun_plain_high):.2f}), and the best prior-free fit of any order "
                f"{FREE_ORDERS[0]}..{FREE_ORDERS[-1]}, order and λ both picked with the truth, errs "
                f"{np.median(bun_plain_best):.4f} (the prior better on "
                f"{int(np.sum(bun_prior_high < bun_plain_best))}/{len(inverse_rows)}, median ratio "
                f"{np.median(bun_prior_high / bun_plain_best):.2f}).")
    sections = [
        ("Median and worst over probes", markdown_table(
            ["observed", "prior: completed, median", "worst", "prior: SH 2, median", "worst",
             "no prior (oracle λ), median", "worst", "95 % band coverage (median)"], summary)),
        ("What a 90° view leaves undetermined (bounds that use the truth)", markdown_table(
            ["views", "count", "prior: completed, median", "best uniform lighting (exposure known), median"],
            bounds)),
        ("Hyperparameters chosen per held-out probe (from the other probes only)", markdown_table(
            ["held out", "components", "beta", "posterior scale", "inverse beta"], chosen)),
        ("Inverse lighting from a photo of a white object", markdown_table(
            ["held out", "box corner: with the prior", "without (oracle λ)", "bunny: with the prior",
             "without (oracle λ)", f"bunny, order {HIGH_ORDER}: with the prior",
             f"order {HIGH_ORDER}: without (oracle λ)",
             f"best of orders {FREE_ORDERS[0]}..{FREE_ORDERS[-1]} without (oracle order and λ)",
             "without, any order truncated to order 2 (oracle)",
             "order 2 fitted to the whole sphere"],
            [row + (f,) for row, f in zip(inverse_rows, floors)])),
        ("Every probe × observation", markdown_table(
            ["probe", "observed", "heading (turns)", "prior: completed", "prior: SH 2", "no prior", "coverage"],
            rows)),
    ]
    fig, axes = new_figure(1, 2, (12, 4))
    for ax, (task, heading, title) in zip(axes[0], (("upper", 0.0, "upper hemisphere"),
                                                     ("view90", 0.0, "90° view facing −Z"))):
        x = np.arange(len(probes))
        ax.bar(x - 0.2, pick(task, 3, heading), width=0.4, label="prior (completed)")
        ax.bar(x + 0.2, pick(task, 5, heading), width=0.4, label="no prior (oracle λ)")
        target = TARGETS[task][0]
        ax.axhline(target, color="k", lw=0.8, ls="--", label=f"median target {target}")
        ax.set_yscale("log")
        ax.set_xticks(x, names if not quick else names, rotation=60, ha="right", fontsize=7)
        ax.set_title(title)
        ax.set_ylabel("mean irradiance error")
        ax.legend(fontsize=7)
    plot = save_figure(fig, out, NAME)
    path = write_report(out, NAME, title="Lighting from part of the sphere: the learned prior, leave-one-probe-out",
                        setup=__doc__.split("\n\n", 1)[1], sections=sections, findings=findings, quick=quick,
                        elapsed_s=time.perf_counter() - start)
    return Result(NAME, path, plot, findings, rows)
