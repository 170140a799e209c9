"""``response_limits``: what limits the learned prior on sparse brackets (3 and 5 exposures 2 stops apart).

The held-out brackets of :mod:`experiments.learned_response` (the odd DoRF rows of
:data:`experiments._brackets.TEST` ``[::8]`` × the three scenes, the same seeds),
fitted with the bundled prior (``prior="dorf"``, learned from the even rows only)
while one thing changes at a time:

* the code noise, from none to 2 codes (the shipped table's bracket has half a code);
* the bit depth, 8 or 10 bits, without noise (quantisation four times finer);
* the estimator: **the oracle** replaces the fit by the mean of the *true* ln X = ln E + ln Δt over
  the pixels that produced each code, E[ln X | Z = z]. It knows every pixel's exposure, which no
  calibration does; what it misses is what the codes themselves lose (quantisation and noise).

Curve error as everywhere (:func:`experiments.response.curve_error`, gauge-free ln RMS over the
well-observed, resolvable codes). Nothing here is learned from the held-out curves: they are
only simulated through. The gap between the prior's fit and the oracle is the part of the curve
that the exposures do not pin down: with exposures a fixed ratio apart, a curve is known only up to
the ambiguity that Grossberg & Nayar (2003, "What can be known about the radiometric response from
images?") describe, which the prior and the smoothness resolve, not the data.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import _brackets
from ._common import Result, log_progress, markdown_table, new_figure, save_figure, write_report
from .response import curve_error

NAME = "response_limits"
CONFIGS = ((3, 2.0), (5, 2.0))
NOISES = (0.0, 0.25, 0.5, 1.0, 2.0)
#: the bit depths compared without noise
BIT_DEPTHS = (8, 10)


def oracle_curve(stack, radiance: np.ndarray) -> np.ndarray:
    """``E[ln X | Z = z]`` per code and channel from the true exposures X = E·Δt (codes never seen: NaN)."""
    levels = 1 << stack.bit_depth
    out = np.full((levels, stack.images.shape[-1]), np.nan)
    for c in range(out.shape[1]):
        ln_x = np.concatenate([np.log(np.maximum(radiance[..., c] * t, 1e-30)).ravel() for t in stack.times])
        codes = np.concatenate([stack.images[j][..., c].ravel() for j in range(len(stack.times))]).astype(np.int64)
        count = np.bincount(codes, minlength=levels)
        total = np.bincount(codes, weights=ln_x, minlength=levels)
        out[:, c] = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return out


def _bracket(scene: str, curve: int, count: int, stops: float, noise: float, seed: int, bits: int):
    from irradiance import camera

    if bits == 8:
        return _brackets.bracket(scene, curve, count, stops, noise, seed)
    radiance = _brackets.scene(scene)
    truth = _brackets.dorf(curve, bits)
    times = camera.bracket_times(center=1.0 / float(np.median(radiance)), stops=stops, count=count)
    return camera.simulate_bracket(radiance, times, truth, code_noise=noise, seed=seed), truth


def run(out: Path, *, quick: bool = False) -> Result:
    import fitting

    t0 = time.perf_counter()
    prior = fitting.ResponsePrior.dorf()
    curves = _brackets.TEST[::25] if quick else _brackets.TEST[::8]
    scenes = _brackets.SCENES[:1] if quick else _brackets.SCENES
    cases = [(8, noise) for noise in (NOISES[::2] if quick else NOISES)] + [(bits, 0.0) for bits in BIT_DEPTHS[1:]]
    rows, errors = [], {}
    for count, stops in CONFIGS[:1] if quick else CONFIGS:
        for bits, noise in cases:
            log_progress(NAME, f"{count} exposures {stops:g} stops apart, {bits} bits, {noise:g} codes of noise")
            fit, oracle = [], []
            for curve in curves:
                for si, scene in enumerate(scenes):
                    seed = 7000 + curve * 3 + si  # learned_response's seeds at half a code
                    stack, truth = _bracket(scene, curve, count, stops, noise, seed, bits)
                    r = fitting.recover_response(stack, prior=prior)
                    fit.append(curve_error(r.log_exposure, truth.log_exposure, stack,
                                           max_step=_brackets.RESOLVABLE_STEP))
                    g = oracle_curve(stack, _brackets.scene(scene))
                    g = np.where(np.isfinite(g), g, truth.log_exposure)  # unseen codes are not scored
                    oracle.append(curve_error(g, truth.log_exposure, stack, max_step=_brackets.RESOLVABLE_STEP))
            errors[count, stops, bits, noise] = (np.asarray(fit), np.asarray(oracle))
            rows.append([f"{count} × {stops:g} stops", bits, noise, float(np.median(fit)), float(np.max(fit)),
                         float(np.median(oracle)), float(np.max(oracle)), len(fit)])
    table = markdown_table(["bracket", "bits", "noise (codes)", "prior (MAP): median", "worst",
                            "oracle E[ln X | z]: median", "worst", "brackets"], rows)

    fig, axes = new_figure(1, 1, size=(7, 4))
    ax = axes[0][0]
    for count, stops in CONFIGS[:1] if quick else CONFIGS:
        noises = [n for b, n in cases if b == 8]
        ax.plot(noises, [np.median(errors[count, stops, 8, n][0]) for n in noises], "o-",
                label=f"{count}×{stops:g}: prior (MAP)")
        ax.plot(noises, [np.median(errors[count, stops, 8, n][1]) for n in noises], "s--",
                label=f"{count}×{stops:g}: oracle E[ln X | z]")
    ax.axhline(0.006, color="grey", lw=0.8, ls=":", label="issue #11's target (0.006)")
    ax.set_xlabel("code noise (codes), 8 bits")
    ax.set_ylabel("median curve error (ln RMS), held-out DoRF")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    plot = save_figure(fig, out, NAME)
    first = CONFIGS[0]
    by = {(b, n): errors[(*first, b, n)] for b, n in cases}
    noises = [n for b, n in cases if b == 8]
    findings = (f"{first[0]} × {first[1]:g} stops, median curve error with the prior at "
                + ", ".join(f"{n:g}" for n in noises) + " codes of noise: "
                + ", ".join(f"{np.median(by[8, n][0]):.4f}" for n in noises)
                + "".join(f"; {b} bits without noise {np.median(by[b, 0.0][0]):.4f}" for b, n in cases if b != 8)
                + f". The oracle that knows every exposure: {np.median(by[8, 0.0][1]):.4f} without noise"
                + (f", {np.median(by[8, 0.5][1]):.4f} at half a code" if (8, 0.5) in by else "")
                + ". Without noise the prior's fit is far above the oracle: what the exposures leave undetermined, "
                  "not the noise, holds the sparse brackets above 0.006.")
    md = write_report(out, NAME, title="What limits the response prior on sparse brackets",
                      setup=__doc__.split("\n\n", 1)[1].strip(), sections=[("Curve error", table)],
                      findings=findings, quick=quick, elapsed_s=time.perf_counter() - t0)
    return Result(NAME, md, plot, findings, rows)
