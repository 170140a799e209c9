"""``learned_response``: the learned DoRF prior on held-out curves and on Memorial subsets.

Held-out DoRF (the odd rows, :data:`experiments._brackets.TEST`; never used to
learn the prior or its hyperparameters): brackets of 2 × 3, 3 × 2, 5 × 2 and
11 × 1 stops over three scenes, half a code of noise; curve error as in
:mod:`experiments._brackets` (gauge-free ln RMS over well-observed codes, all
channels pooled). Methods: ``debevec`` (λ from the spacing), ``debevec`` with
``prior="dorf"`` (MAP), ``emor`` K = 5 (whose basis was learned from all of
DoRF, so it has seen the test curves). Coverage: the share of well-observed
codes whose error (gauge removed) lies within the prior fit's 95 % band.

Memorial (Debevec & Malik's bracket): subsets against the full 16-exposure
Debevec result, median |Δ ln E| per channel over the pixels that exposure #8
(0-based, shortest first) sees within codes 30–220 in every channel, after
removing each channel's median offset (a global scale is the gauge).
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
CONFIGS = ((2, 3.0), (3, 2.0), (5, 2.0), (11, 1.0))
MEMORIAL_SUBSETS = ((6, 8, 10), (7, 9), (5, 7, 9, 11, 13), tuple(range(16)))


def _methods():
    return (("debevec", {}), ("prior (MAP)", {"prior": "dorf"}), ("emor 5", {"model": "emor", "components": 5}))


def _coverage(response, truth, stack) -> tuple[int, int]:
    post = response.diagnostics["posterior"]["sigma_g"]
    hits = total = 0
    for ch, name in enumerate(response.channels):
        m = _brackets.observed_codes(stack, ch)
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
    for count, stops in CONFIGS:
        log_progress(NAME, f"{count} exposures {stops:g} stops apart")
        for curve in curves:
            for si, scene in enumerate(scenes):
                stack, truth = _brackets.bracket(scene, curve, count, stops, 0.5, 7000 + curve * 3 + si)
                for label, kw in _methods():
                    t = time.perf_counter()
                    try:
                        r = fitting.recover_response(stack, **kw)
                        e = curve_error(r.log_exposure, truth.log_exposure, stack)
                    except irradiance.InputError:
                        r, e = None, float("nan")
                    times.setdefault((count, stops, label), []).append(time.perf_counter() - t)
                    errors.setdefault((count, stops, label), []).append(e)
                    if r is not None and "prior" in kw:
                        h, n = _coverage(r, truth, stack)
                        c = cover.setdefault((count, stops), [0, 0])
                        c[0] += h
                        c[1] += n
    rows = []
    for (count, stops, label), e in errors.items():
        e = np.asarray(e)
        cov = cover.get((count, stops)) if label.startswith("prior") else None
        rows.append([f"{count} × {stops:g} stops", label, float(np.nanmedian(e)), float(np.nanmax(e)),
                     int(np.sum(~np.isfinite(e))), float(np.median(times[count, stops, label])),
                     (cov[0] / max(cov[1], 1)) if cov else None])
    table = markdown_table(["bracket", "method", "median error (ln)", "worst", "failed", "median time (s)",
                            "95 % band coverage"], rows)

    log_progress(NAME, "Memorial subsets")
    stack = irradiance.load_stack(irradiance.sample_data("memorial"))
    full = fitting.recover_response(stack)
    ref, _ = fitting.merge_bracket(stack, full)
    ok = np.all((stack.images[8] >= 30) & (stack.images[8] <= 220), axis=-1)
    mem_rows = []
    for idx in MEMORIAL_SUBSETS[:2] if quick else MEMORIAL_SUBSETS:
        sub = stack.subset(list(idx))
        for label, kw in _methods()[:2]:
            t = time.perf_counter()
            r = fitting.recover_response(sub, **kw)
            rad, _ = fitting.merge_bracket(sub, r)
            d = np.log(rad[ok]) - np.log(ref[ok])
            d = d - np.median(d, axis=0)
            med = np.median(np.abs(d), axis=0)
            mem_rows.append([",".join(map(str, idx)) if len(idx) < 16 else "all 16", label,
                             *[float(v) for v in med], time.perf_counter() - t])
    mem_table = markdown_table(["exposures", "method", "R", "G", "B", "time (s)"], mem_rows)

    fig, axes = new_figure(1, 1, size=(8, 4))
    ax = axes[0][0]
    labels = [m for m, _ in _methods()]
    for k, label in enumerate(labels):
        med = [np.nanmedian(errors[c, s, label]) for c, s in CONFIGS]
        ax.plot(range(len(CONFIGS)), med, marker="o", label=label)
    ax.set_xticks(range(len(CONFIGS)), [f"{c}×{s:g}" for c, s in CONFIGS])
    ax.set_yscale("log")
    ax.set_ylabel("median curve error (ln RMS), held-out DoRF")
    ax.legend()
    plot = save_figure(fig, out, NAME)
    med = {(c, s, l): float(np.nanmedian(errors[c, s, l])) for c, s in CONFIGS for l in labels}
    findings = ("held-out DoRF medians, debevec → prior: " + "; ".join(
        f"{c}×{s:g} {med[c, s, 'debevec']:.4f} → {med[c, s, 'prior (MAP)']:.4f}" for c, s in CONFIGS) + ".")
    md = write_report(out, NAME, title="The learned response prior: held-out DoRF curves and Memorial subsets",
                      setup=__doc__.split("\n\n", 1)[1].strip(),
                      sections=[("Held-out DoRF curves (odd rows)", table), ("Memorial subsets", mem_table)],
                      findings=findings, quick=quick, elapsed_s=time.perf_counter() - t0)
    return Result(NAME, md, plot, findings, rows)
