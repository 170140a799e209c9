"""Experiment 2, ``merge``: weighting × number of exposures × noise → radiance error and time, beside peers.

Ground truth: the real HDR ``data/equirect/quarry_01_1k.hdr`` (a sunlit quarry,
box-downsampled) photographed by :func:`irradiance.camera.simulate_bracket`
through the measured DoRF curve 80 (8-bit), N exposures 2 stops apart centred
on the median radiance, seeded. Every method gets the same codes, the same
exposure times and the *true* response (``exp(g)`` for the peers, which take
the linear inverse response), so only the merge differs.

Noise levels: ``quantisation`` (rounding only), ``code 0.5`` (Gaussian code
noise σ = 0.5 code before rounding), ``shot+read`` (Poisson photon noise with a
5000-electron full well, 3 e⁻ read noise, plus σ = 0.5 code). The camera's
clipped highlights read noisy too (``noisy_clipping=True``: its white level
above its clip), the case the noise-aware merge censors.

Error: over the pixels that sonda's mask calls usable in every channel (at
least one exposure between the black and saturated codes: the same pixels for
every method), ``d = ln Ê − ln E`` with its median removed (colour-hdri scales
by the photographic exposure ``N²/(t·S)``, so only the shape of the radiance
is compared), reported as its RMS and its 99th percentile ``|d|``, in ln units
(0.01 ≈ 1 %), and its median. Non-finite outputs are counted apart. Times: the median of 3
calls after a warm-up call, at the experiment's size, then on the full
1024 × 512 scene.

Methods: ``sonda`` = :func:`irradiance.merge` with ``weighting`` hat /
gaussian / noise (the noise weights told the simulated σ and full well);
``OpenCV Debevec`` / ``OpenCV Robertson`` = ``cv2.createMergeDebevec()`` /
``createMergeRobertson()`` ``.process(images, times, response)``;
``colour-hdri`` = ``colour_hdri.image_stack_to_HDRI`` with
``weighting_function_Debevec1997`` (skipped with a note when not installed:
``pip install -e '.[experiments]'``). With code noise, sonda hat is run both
without and with ``code_noise=σ`` ("told σ"; the noise weights are always
told): told, merge censors the codes within 3σ of either end, since a pixel
saturated in every exposure reads 254 in ~16 % of its exposures at σ = 0.5.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

import irradiance
from irradiance import camera

from ._common import SEED, Result, downsample, have, log_progress, markdown_table, new_figure, save_figure, time_call, write_report

NAME = "merge"
SCENE = "quarry_01_1k.hdr"
CURVE = 80
EXPOSURES = (2, 3, 5, 7)
NOISES = {
    "quantisation": dict(code_noise=0.0),
    "code 0.5": dict(code_noise=0.5),
    "shot+read": dict(code_noise=0.5, full_well=5000.0, read_noise=3.0),
}
WEIGHTINGS = ("hat", "gaussian", "noise")


def _error(estimate: np.ndarray, truth: np.ndarray, usable: np.ndarray) -> dict:
    est = np.asarray(estimate, np.float64)
    finite = np.isfinite(est) & (est > 0)
    bad = int(np.count_nonzero(~finite[usable]))
    sel = usable[..., None] & finite
    d = np.log(est[sel]) - np.log(np.asarray(truth, np.float64)[sel])
    if d.size == 0:
        return {"rms": None, "p99": None, "median": None, "bad": bad}
    d = d - np.median(d)
    return {"rms": float(np.sqrt(np.mean(d * d))), "p99": float(np.quantile(np.abs(d), 0.99)),
            "median": float(np.median(np.abs(d))), "bad": bad}


def _opencv(stack, response, kind: str):
    import cv2

    crf = np.exp(response.log_exposure).astype(np.float32).reshape(response.levels, 1, -1)
    images = [np.ascontiguousarray(im) for im in stack.images]
    times = stack.times.astype(np.float32)
    merger = cv2.createMergeDebevec() if kind == "debevec" else cv2.createMergeRobertson()
    return lambda: merger.process(images, times, crf)


def _colour_hdri(stack, response):
    import colour_hdri

    crf = np.exp(response.log_exposure)
    levels = response.levels

    def merge():
        image_stack = colour_hdri.ImageStack()
        for im, t in zip(stack.images, stack.times):
            meta = colour_hdri.Metadata(f_number=8.0, exposure_time=float(t), iso=100.0)
            image_stack.append(colour_hdri.Image(data=im.astype(np.float64) / (levels - 1), metadata=meta))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with np.errstate(all="ignore"):
                return colour_hdri.image_stack_to_HDRI(image_stack, colour_hdri.weighting_function_Debevec1997,
                                                       crf)
    return merge


def _methods(stack, response, noise: dict):
    methods = {}
    for w in WEIGHTINGS:
        kw = {}
        if w == "noise":
            kw = {"code_noise": noise.get("code_noise", 0.0), "full_well": noise.get("full_well")}
        methods[f"sonda {w}"] = (lambda w=w, kw=kw: irradiance.merge(stack, response, weighting=w, **kw))
    sigma = noise.get("code_noise", 0.0)
    if sigma > 0:
        # told the noise, merge censors codes within 3σ of either end (a clipped reading that noise
        # moved off the end code is a bound, not a measurement)
        methods["sonda hat, told σ"] = (lambda: irradiance.merge(stack, response, weighting="hat", code_noise=sigma))
    if have("cv2"):
        methods["OpenCV Debevec"] = _opencv(stack, response, "debevec")
        methods["OpenCV Robertson"] = _opencv(stack, response, "robertson")
    if have("colour_hdri"):
        methods["colour-hdri"] = _colour_hdri(stack, response)
    return methods


def run(out: Path, *, quick: bool = False) -> Result:
    start_all = time.perf_counter()
    factor = 8 if quick else 4
    exposures = (3, 5) if quick else EXPOSURES
    noises = {k: NOISES[k] for k in (("code 0.5",) if quick else NOISES)}
    repeats = 1 if quick else 3
    full = irradiance.read_hdr(irradiance.sample_data("equirect", SCENE))
    radiance = downsample(full, factor)
    response = irradiance.load_dorf(bit_depth=8)[CURVE]
    centre = 1.0 / float(np.median(radiance))
    rows = []
    notes = []
    if not have("colour_hdri"):
        notes.append("colour-hdri is not installed (pip install -e '.[experiments]'): its rows are missing.")
    for n in exposures:
        times = camera.bracket_times(center=centre, stops=2.0, count=n)
        for noise_name, noise in noises.items():
            stack = camera.simulate_bracket(radiance, times, response, seed=SEED + n, noisy_clipping=True, **noise)
            _, mask = irradiance.merge(stack, response, return_mask=True)
            usable = np.all(mask == 0, axis=-1)
            for method, fn in _methods(stack, response, noise).items():
                seconds, est = time_call(fn, repeats=repeats, warmup=1)
                err = _error(est, radiance, usable)
                rows.append((n, noise_name, method, err["rms"], err["median"], err["p99"], err["bad"], seconds,
                             float(usable.mean())))
        log_progress(NAME, f"{n} exposures done")

    # timing at the full size
    timing_rows = []
    times5 = camera.bracket_times(center=1.0 / float(np.median(full)), stops=2.0, count=5)
    big = full if not quick else downsample(full, 2)
    stack = camera.simulate_bracket(big, times5, response, code_noise=0.5, noisy_clipping=True, seed=SEED)
    for method, fn in _methods(stack, response, NOISES["code 0.5"]).items():
        if method in ("sonda gaussian", "sonda noise") or "told" in method:
            continue
        seconds, _ = time_call(fn, repeats=repeats, warmup=1)
        timing_rows.append((f"{big.shape[1]}×{big.shape[0]}", 5, method, seconds,
                            big.shape[0] * big.shape[1] / seconds / 1e6))
    log_progress(NAME, "timing done")

    # plot: error vs exposures per method (code 0.5 noise), and per noise (5 exposures)
    fig, axes = new_figure(1, 3, (15, 4.2))
    methods = sorted({r[2] for r in rows}, key=lambda m: (not m.startswith("sonda"), m))
    ref_noise = "code 0.5"
    for m in methods:
        pts = [(r[0], r[3]) for r in rows if r[2] == m and r[1] == ref_noise and r[3] is not None]
        if pts:
            axes[0, 0].plot(*zip(*pts), "o-", label=m)
    axes[0, 0].set_xlabel("exposures (2 stops apart)")
    axes[0, 0].set_ylabel("ln error RMS (scale removed)")
    axes[0, 0].set_yscale("log")
    axes[0, 0].set_title(f"noise: {ref_noise}")
    axes[0, 0].legend(fontsize=7)
    n_ref = 5 if 5 in exposures else exposures[-1]
    width = 0.8 / max(len(methods), 1)
    for i, m in enumerate(methods):
        vals = [next((r[3] for r in rows if r[0] == n_ref and r[1] == k and r[2] == m), None) for k in noises]
        xs = [j + i * width for j in range(len(noises))]
        axes[0, 1].bar(xs, [v if v is not None else 0 for v in vals], width, label=m)
    axes[0, 1].set_xticks([j + 0.4 - width / 2 for j in range(len(noises))], list(noises))
    axes[0, 1].set_yscale("log")
    axes[0, 1].set_ylabel("ln error RMS")
    axes[0, 1].set_title(f"{n_ref} exposures")
    axes[0, 2].barh([r[2] for r in timing_rows], [r[3] for r in timing_rows])
    axes[0, 2].set_xlabel("seconds (median)")
    axes[0, 2].set_title(f"merge time, {timing_rows[0][0]}, 5 exposures" if timing_rows else "time")
    plot = save_figure(fig, out, NAME)

    table = markdown_table(["exposures", "noise", "method", "ln error RMS", "median |ln error|", "p99 |ln error|",
                            "non-finite",
                            "time (s)", "usable pixels"], rows)
    ttable = markdown_table(["size", "exposures", "method", "time (s)", "Mpixel/s"], timing_rows)

    def best(noise_name, n):
        cand = [r for r in rows if r[0] == n and r[1] == noise_name and r[3] is not None]
        return min(cand, key=lambda r: r[3]) if cand else None

    sonda_hat = [r for r in rows if r[2] == "sonda hat" and r[1] == "code 0.5" and r[0] == n_ref]
    b = best("code 0.5", n_ref)
    findings = ""
    if sonda_hat and b:
        findings = (f"with {n_ref} exposures and half a code of noise sonda's hat merge is {sonda_hat[0][3]:.3g} "
                    f"ln RMS from the truth; the best method there is {b[2]} ({b[3]:.3g})")
    st = {r[2]: r[3] for r in timing_rows}
    if "sonda hat" in st and "OpenCV Debevec" in st:
        findings += (f"; at {timing_rows[0][0]} sonda takes {st['sonda hat']:.3g} s against OpenCV Debevec's "
                     f"{st['OpenCV Debevec']:.3g} s")
        if "colour-hdri" in st:
            findings += f" and colour-hdri's {st['colour-hdri']:.3g} s"
    told = {r[2]: r[3] for r in rows if r[0] == n_ref and r[1] == "code 0.5" and r[2].startswith("sonda")}
    if told.get("sonda hat") is not None and told.get("sonda hat, told σ") is not None:
        findings += (f"; not told the noise, sonda hat takes saturated readings that noise moved to 254 as valid "
                     f"({told['sonda hat']:.3g}); told σ (code_noise) it censors them ({told['sonda hat, told σ']:.3g}, "
                     f"noise weights {told.get('sonda noise', float('nan')):.3g})")
    findings += "."
    setup = __doc__.split("\n\n", 1)[1] + (f"\n\nSize: {radiance.shape[1]}×{radiance.shape[0]} "
                                          f"(×{factor} downsampled), seed {SEED} + exposure count. "
                                          + " ".join(notes))
    path = write_report(out, NAME, title="Merging: weighting × exposures × noise, beside OpenCV and colour-hdri",
                        setup=setup, sections=[("Accuracy", table), ("Speed at the full size", ttable)],
                        findings=findings, quick=quick, elapsed_s=time.perf_counter() - start_all)
    return Result(NAME, path, plot, findings, rows)
