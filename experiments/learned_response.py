"""``learned_response``: the learned DoRF prior on held-out curves and on Memorial subsets.

Held-out DoRF (the odd rows, :data:`experiments._brackets.TEST`; never used to
learn the prior or its hyperparameters): every bracket shape of
:data:`experiments._brackets.CONFIGS` (2 to 11 exposures, 1 to 3 stops apart)
over three scenes, at half a code and at two codes of noise; curve error as in
:mod:`experiments._brackets` (ln RMS over well-observed, resolvable codes,
each channel's gauge removed, the channels pooled). Methods: ``debevec`` (λ from the
spacing), ``debevec`` with ``prior="dorf"`` (MAP), ``emor`` K = 5 (whose basis
was learned from all of DoRF, so it has seen the test curves) without and with
the prior (the Gaussian the prior induces on its coefficients), OpenCV's
``CalibrateDebevec`` (70 random samples, its defaults) and
``CalibrateRobertson`` on the same 8-bit images, and ``auto`` (every candidate
cross-validated; slow, so on :data:`AUTO_CURVES` × the first scene × half a
code only). Coverage: the share of well-observed codes whose error (gauge
removed) lies within the prior fit's 95 % band.

Memorial (Debevec & Malik's bracket): subsets against the full 16-exposure
Debevec result, median |Δ ln E| per channel over the pixels that exposure #8
(0-based, shortest first) sees within codes 30–220 in every channel, after
removing each channel's median offset (a global scale is the gauge). The
*floor* row merges the subset with the full bracket's own curve: what is left
is the noise of merging fewer exposures, which no curve fitted to the subset
can remove.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import irradiance

from . import _brackets
from ._common import Result, log_progress, markdown_table, new_figure, save_figure, write_report
from .response import curve_error

NAME = "learned_response"
CONFIGS = _brackets.CONFIGS
NOISES = (0.5, 2.0)
AUTO_CURVES = _brackets.TEST[::50]
MEMORIAL_SUBSETS = ((6, 8, 10), (7, 9), (5, 7, 9, 11, 13), tuple(range(16)))


def _methods():
    return (("debevec", {}), ("prior (MAP)", {"prior": "dorf"}), ("emor 5", {"model": "emor", "components": 5}),
            ("emor 5 + prior", {"model": "emor", "components": 5, "prior": "dorf"}),
            ("OpenCV Debevec", {"opencv": "debevec"}), ("OpenCV Robertson", {"opencv": "robertson"}),
            ("auto", {"model": "auto"}))


def _opencv_curve(stack, which: str) -> np.ndarray:
    """ln f⁻¹ per code and channel from OpenCV's calibration of the same 8-bit images (RGB order)."""
    import cv2

    make = cv2.createCalibrateDebevec if which == "debevec" else cv2.createCalibrateRobertson
    images = [np.ascontiguousarray(im[..., ::-1]) for im in stack.images]
    crf = make().process(images, np.asarray(stack.times, np.float32))
    return np.log(np.maximum(crf[:, 0, ::-1].astype(np.float64), 1e-12))


def _fit_curve(stack, kw):
    import fitting

    if "opencv" in kw:
        return None, _opencv_curve(stack, kw["opencv"])
    r = fitting.recover_response(stack, **kw)
    return r, r.log_exposure


def _coverage(response, truth, stack) -> tuple[int, int]:
    post = response.diagnostics["posterior"]["sigma_g"]
    hits = total = 0
    for ch, name in enumerate(response.channels):
        m = _brackets.observed_codes(stack, ch, truth)
        d = response.log_exposure[:, ch] - truth.log_exposure[:, ch]
        d = d - d[m].mean()
        hits += int(np.sum(np.abs(d[m]) <= 1.96 * np.asarray(post[name])[m]))
        total += int(m.sum())
    return hits, total


def run(out: Path, *, quick: bool = False) -> Result:
    import fitting

    t0 = time.perf_counter()
    curves = _brackets.TEST[::25] if quick else _brackets.TEST[::8]
    scenes = _brackets.SCENES[:1] if quick else _brackets.SCENES
    errors: dict = {}
    times: dict = {}
    cover: dict = {}
    configs = CONFIGS[::2] if quick else CONFIGS
    auto_curves = AUTO_CURVES[:1] if quick else AUTO_CURVES
    for noise in NOISES[:1] if quick else NOISES:
        for count, stops in configs:
            log_progress(NAME, f"{count} exposures {stops:g} stops apart, {noise:g} codes of noise")
            for curve in curves:
                for si, scene in enumerate(scenes):
                    seed = 7000 + curve * 3 + si + (0 if noise == 0.5 else 100000)
                    stack, truth = _brackets.bracket(scene, curve, count, stops, noise, seed)
                    for label, kw in _methods():
                        if label == "auto" and (noise != NOISES[0] or si or curve not in auto_curves):
                            continue
                        key = (count, stops, noise, label)
                        t = time.perf_counter()
                        try:
                            r, g = _fit_curve(stack, kw)
                            e = curve_error(g, truth.log_exposure, stack, max_step=_brackets.RESOLVABLE_STEP)
                        except irradiance.InputError:
                            r, e = None, float("nan")
                        times.setdefault(key, []).append(time.perf_counter() - t)
                        errors.setdefault(key, []).append(e)
                        if r is not None and label == "prior (MAP)":
                            h, n = _coverage(r, truth, stack)
                            c = cover.setdefault((count, stops, noise), [0, 0])
                            c[0] += h
                            c[1] += n
    rows = []
    for (count, stops, noise, label), e in errors.items():
        e = np.asarray(e)
        cov = cover.get((count, stops, noise)) if label == "prior (MAP)" else None
        rows.append([f"{count} × {stops:g} stops", noise, label, float(np.nanmedian(e)), float(np.nanmax(e)),
                     int(np.sum(~np.isfinite(e))), len(e), float(np.median(times[count, stops, noise, label])),
                     (cov[0] / max(cov[1], 1)) if cov else None])
    table = markdown_table(["bracket", "noise (codes)", "method", "median error (ln)", "worst", "failed",
                            "brackets", "median time (s)", "95 % band coverage"], rows)

    log_progress(NAME, "Memorial subsets")
    stack = irradiance.load_stack(irradiance.sample_data("memorial"))
    full = fitting.recover_response(stack)
    ref, _ = fitting.merge_bracket(stack, full)
    ok = np.all((stack.images[8] >= 30) & (stack.images[8] <= 220), axis=-1)
    mem_rows = []
    for idx in MEMORIAL_SUBSETS[:2] if quick else MEMORIAL_SUBSETS:
        sub = stack.subset(list(idx))
        for label, kw in (("the full bracket's curve (floor)", None), *_methods()[:2]):
            if kw is None and len(idx) == 16:
                continue
            t = time.perf_counter()
            r = full if kw is None else fitting.recover_response(sub, **kw)
            rad, _ = fitting.merge_bracket(sub, r)
            d = np.log(rad[ok]) - np.log(ref[ok])
            d = d - np.median(d, axis=0)
            med = np.median(np.abs(d), axis=0)
            mem_rows.append([",".join(map(str, idx)) if len(idx) < 16 else "all 16", label,
                             *[float(v) for v in med], time.perf_counter() - t])
    mem_table = markdown_table(["exposures", "method", "R", "G", "B", "time (s)"], mem_rows)

    fig, axes = new_figure(1, 1, size=(8, 4))
    ax = axes[0][0]
    labels = [m for m, _ in _methods() if m != "auto"]
    for k, label in enumerate(labels):
        med = [np.nanmedian(errors[c, s, NOISES[0], label]) for c, s in configs]
        ax.plot(range(len(configs)), med, marker="o", label=label)
    ax.set_xticks(range(len(configs)), [f"{c}×{s:g}" for c, s in configs])
    ax.set_yscale("log")
    ax.set_ylabel(f"median curve error (ln RMS), held-out DoRF, {NOISES[0]:g} codes of noise")
    ax.legend()
    plot = save_figure(fig, out, NAME)
    med = {(c, s, l): float(np.nanmedian(errors[c, s, NOISES[0], l])) for c, s in configs for l in labels}
    worst = {(c, s): float(np.nanmax(errors[c, s, NOISES[0], "prior (MAP)"])) for c, s in configs}
    findings = (f"held-out DoRF at {NOISES[0]:g} codes of noise, median debevec → prior (worst with the prior): "
                + "; ".join(f"{c}×{s:g} {med[c, s, 'debevec']:.4f} → {med[c, s, 'prior (MAP)']:.4f} "
                            f"({worst[c, s]:.4f})" for c, s in configs) + ".")
    floors = {r[0]: r[2:5] for r in mem_rows if r[1].endswith("(floor)")}
    if floors:
        findings += (" Memorial, median |Δ ln E| R/G/B against the full bracket, with the full bracket's own curve "
                     "(the floor of merging fewer exposures): " + "; ".join(
                         f"{k} {'/'.join(f'{v:.3f}' for v in floor)}" for k, floor in floors.items()) + ".")
    md = write_report(out, NAME, title="The learned response prior: held-out DoRF curves and Memorial subsets",
                      setup=__doc__.split("\n\n", 1)[1].strip(),
                      sections=[("Held-out DoRF curves (odd rows)", table), ("Memorial subsets", mem_table)],
                      findings=findings, quick=quick, elapsed_s=time.perf_counter() - t0)
    return Result(NAME, md, plot, findings, rows)
