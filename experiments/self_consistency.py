"""Experiment ``self_consistency``: how low can the Memorial bracket's self-consistency residual go?

Issue #3 asks that the merged Memorial radiance's median self-consistency
residual ``|g(Z_ij) − ln Δt_j − ln E_i|`` be at most 0.06 stops in every
channel. This experiment measures what bounds it: the curve is sonda's default
all-pixel Debevec fit (``fitting.recover_response``), the metric is
:func:`fitting._consistency.self_consistency` (plain median over the
equations the merge used, and weighted by the merge's weights), and the merge
varies:

- weighting: ``hat`` (Debevec & Malik), ``gaussian`` (Robertson et al.),
  ``noise`` (code noise σ = 1 told), and ``empirical``: the inverse of each
  code's measured mean squared residual (bias² + variance, three
  re-weightings), the best a per-code weight can do on these data;
- the merge's code range: the calibrated range ``[21, 254]``, then narrowed
  to leave out the toe and shoulder codes, where the residual is biased,
  and the range :func:`fitting._consistency.consistent_code_range` chooses
  from the per-code median residual (the calibrate CLI's merge: codes off by
  more than 0.05 stops are left out).

The chosen range is also checked where the truth is known: brackets simulated
through DoRF curve 80 over quarry_01 (×4 downsampled), 7 exposures 1 stop
apart and 5 exposures 2 stops apart, at three noise levels; error = RMS of
``ln Ê − ln E`` (median removed) over the pixels the true curve can merge.

The noise floor: per channel, the median ``|r|`` over mid-grey codes 60–200 in
the three longest exposures (where most pixels are well exposed) — a residual
no weighting can remove, since ``E_i`` is itself the mean of the same noisy
observations (for K equal observations of noise σ, ``|r|`` has median
≈ 0.674 σ √(1 − 1/K)). For context OpenCV's Robertson calibration and merge
are scored by the same metric.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import fitting
import irradiance
from fitting._consistency import calibrated_code_range, merge_bracket, residuals, weighted_median
from irradiance import camera
from irradiance.merge import merge_weights

from ._common import Result, fmt, have, log_progress, markdown_table, new_figure, save_figure, write_report

NAME = "self_consistency"
RANGES = ((21, 254), (24, 240), (26, 235), (30, 230))
MID = (60, 200)


def _empirical(stack, response, lo, hi, rounds=3):
    """Merge with per-code weights 1/MSE(z) (MSE of the residual at code z, re-estimated ``rounds`` times)."""
    n, (h, w, c) = stack.count, stack.shape
    weights = merge_weights(response, "hat", min_code=lo, max_code=hi)
    out = np.empty((h * w, c), np.float32)
    tables = np.zeros_like(weights)
    for ch in range(c):
        g = response.log_exposure[:, ch]
        z = stack.images[..., ch].reshape(n, -1)
        y = g[z] - stack.log_times[:, None]
        wt = weights[:, ch]
        count = np.bincount(z.ravel(), minlength=response.levels).astype(np.float64)
        for _ in range(rounds + 1):
            wz = wt[z]
            x = (wz * y).sum(axis=0) / np.maximum(wz.sum(axis=0), 1e-300)
            r2 = (y - x[None, :]) ** 2
            mse = np.bincount(z.ravel(), r2.ravel(), minlength=response.levels) / np.maximum(count, 1.0)
            inside = (np.arange(response.levels) >= lo) & (np.arange(response.levels) <= hi) & (count > 0)
            wt = np.where(inside, 1.0 / np.maximum(mse, 1e-8), 0.0)
            wt /= wt.max()
        out[:, ch] = np.exp(x)
        tables[:, ch] = wt
    return out.reshape(h, w, c), tables


def _scores(stack, response, radiance, weights, lo, hi):
    """Plain median and merge-weighted median |r| (stops) per channel over codes in [lo, hi]."""
    plain, weighted = [], []
    for ch in range(stack.shape[-1]):
        z, r = residuals(stack, response, radiance, ch)
        use = (z >= lo) & (z <= hi)
        a = np.abs(r[use])
        plain.append(float(np.median(a)))
        weighted.append(weighted_median(a, weights[:, ch][z[use]]))
    return plain, weighted


def _opencv_robertson(stack):
    import cv2

    images = [im[..., ::-1].copy() for im in stack.images]
    times = stack.times.astype(np.float32)
    crf = cv2.createCalibrateRobertson().process(images, times)
    hdr = cv2.createMergeRobertson().process(images, times, crf)[..., ::-1]
    crf = crf[:, 0, ::-1].astype(np.float64)
    g = np.log(np.where(crf > 0, crf, np.nan))
    for c in range(3):
        ok = np.isfinite(g[:, c])
        g[:, c] = np.interp(np.arange(256), np.flatnonzero(ok), g[ok, c])
    return irradiance.Response(g - g[128], 8, stack.channels, "opencv-robertson"), np.maximum(hdr, 1e-30)


def run(out: Path, *, quick: bool = False) -> Result:
    start = time.perf_counter()
    stack = irradiance.load_stack(irradiance.sample_data("memorial"))
    response = fitting.recover_response(stack)
    calibrated = calibrated_code_range(response)
    def merge_row(lo, hi, weighting, label):
        if weighting == "empirical":
            radiance, weights = _empirical(stack, response, lo, hi, rounds=1 if quick else 3)
        else:
            noise = 1.0 if weighting == "noise" else 0.0
            radiance = irradiance.merge(stack, response, weighting=weighting, min_code=lo, max_code=hi,
                                        code_noise=noise)
            weights = merge_weights(response, weighting, min_code=lo, max_code=hi, code_noise=noise)
        plain, weighted = _scores(stack, response, radiance, weights, lo, hi)
        blue = stack.images[..., 2]
        dark_share = float(np.mean(blue[(blue >= lo) & (blue <= hi)] < 40))
        return (label, weighting, *plain, *weighted, dark_share)

    rows = []
    ranges = RANGES[:2] if quick else RANGES
    for lo, hi in ranges:
        for weighting in ("hat", "gaussian", "noise", "empirical"):
            rows.append(merge_row(lo, hi, weighting, f"[{lo}, {hi}]"))
        log_progress(NAME, f"range [{lo}, {hi}] done")
    chosen_range = tuple(merge_bracket(stack, response)[1]["merge_code_range"])
    if chosen_range not in ranges:
        for weighting in ("hat", "noise"):
            rows.append(merge_row(*chosen_range, weighting, f"[{chosen_range[0]}, {chosen_range[1]}] (consistent range)"))

    # the consistent range against ground truth
    truth_rows = []
    scene = irradiance.read_hdr(irradiance.sample_data("equirect", "quarry_01_1k.hdr"))[::4, ::4]
    dorf = irradiance.load_dorf(bit_depth=8)[80]
    for stops, count in ((1.0, 7), (2.0, 5)):
        times = camera.bracket_times(center=1.0 / float(np.median(scene)), stops=stops, count=count)
        for noise in ((0.5, 2.0) if quick else (0.0, 0.5, 2.0)):
            sim = camera.simulate_bracket(scene, times, dorf, code_noise=noise, seed=1)
            fit = fitting.recover_response(sim)
            _, mask = irradiance.merge(sim, dorf, return_mask=True)
            ok = np.all(mask == 0, axis=-1)
            errs = []
            for tolerance in (None, 0.05):
                est, info = merge_bracket(sim, fit, tolerance=tolerance)
                d = (np.log(est) - np.log(scene))[ok]
                d -= np.median(d)
                errs += [f"[{info['merge_code_range'][0]}, {info['merge_code_range'][1]}]",
                         float(np.sqrt(np.mean(d * d)))]
            truth_rows.append((f"{count} × {stops:g} stops", noise, *errs))
    log_progress(NAME, "ground truth done")

    # noise floor: mid-grey codes in the three longest exposures
    hat = merge_weights(response, "hat", min_code=calibrated[0], max_code=calibrated[1])
    radiance = irradiance.merge(stack, response, min_code=calibrated[0], max_code=calibrated[1])
    floor_rows, code_rows = [], []
    for ch, name in enumerate(stack.channels):
        z, r = residuals(stack, response, radiance, ch)
        long = slice(stack.count - 3, stack.count)
        mid = (z[long] >= MID[0]) & (z[long] <= MID[1])
        floor_rows.append((name, float(np.median(np.abs(r[long][mid]))), int(mid.sum()),
                           float(np.mean((z >= calibrated[0]) & (z <= calibrated[1]) & (z < 40))
                                 / np.mean((z >= calibrated[0]) & (z <= calibrated[1])))))
        for code in (21, 25, 30, 40, 60, 100, 150, 200, 240, 250, 254):
            m = z == code
            if m.any():
                code_rows.append((name, code, int(m.sum()), float(np.median(r[m])), float(np.median(np.abs(r[m])))))
    peer_rows = []
    if have("cv2"):
        rob, hdr = _opencv_robertson(stack)
        plain, weighted = _scores(stack, rob, hdr, hat, *calibrated)
        peer_rows.append(("OpenCV Robertson (its curve and merge)", *plain, *weighted))
    plain, weighted = _scores(stack, response, radiance, hat, *calibrated)
    peer_rows.append(("sonda default (hat, calibrated range)", *plain, *weighted))

    best_b = min(rows, key=lambda r: r[7])
    best_accurate = min((r for r in rows if r[1] in ("hat", "noise")), key=lambda r: r[7])
    floor_b = next(r for r in floor_rows if r[0] == "B")
    findings = (f"B's merge-weighted median is {fmt(peer_rows[-1][6])} stops with a hat merge over the solve's "
                f"range {list(calibrated)}; over {len(rows)} merges the least is {fmt(best_b[7])} (weighting {best_b[1]}, "
                f"codes {best_b[0]}), but with the weightings that are accurate on simulated ground truth (hat told "
                f"σ, noise: merge.md) it stays at ≥ {fmt(best_accurate[7])} ({best_accurate[1]}, {best_accurate[0]}); "
                f"the Gaussian weights that score lower are the least accurate there, so they are not made the "
                f"default to pass this metric. B's plain median is at best {fmt(min(r[4] for r in rows))}. The noise "
                f"floor of B at mid-grey codes {MID[0]}–{MID[1]} in the longest exposures is {fmt(floor_b[1])} stops "
                f"(R {fmt(floor_rows[0][1])}, G {fmt(floor_rows[1][1])}), and {floor_b[3]:.0%} of B's merged "
                f"equations sit at codes below 40, where |r| is 0.1–0.4 stops: Memorial's blue channel is about "
                f"1.6× noisier than R and G, and its residual sits at that floor")
    if len(peer_rows) == 2:
        findings += f"; OpenCV Robertson scores B {fmt(peer_rows[0][3])} plain / {fmt(peer_rows[0][6])} weighted"
    cr = [r for r in rows if "consistent" in r[0] and r[1] == "hat"]
    if cr:
        findings += (f". The calibrate CLI now merges over the codes whose median residual is within 0.05 stops "
                     f"({cr[0][0].split(' ')[0]} {cr[0][0].split(' ')[1]}): hat-weighted {fmt(cr[0][5])}/"
                     f"{fmt(cr[0][6])}/{fmt(cr[0][7])}, plain {fmt(cr[0][2])}/{fmt(cr[0][3])}/{fmt(cr[0][4])} "
                     f"(R/G/B), so R and G meet 0.06 on both measures and B does not")
    best = min(truth_rows, key=lambda r: r[5] / r[3])
    findings += (f"; against simulated ground truth the chosen range changes the merge's error by "
                 f"{min(r[5] - r[3] for r in truth_rows):+.3g} to {max(r[5] - r[3] for r in truth_rows):+.3g} ln "
                 f"RMS (best {fmt(best[3])} → {fmt(best[5])} at {best[0]}, {best[1]} codes of noise)")
    findings += "."

    fig, axes = new_figure(1, 2, (11, 4))
    for ch, name in enumerate(stack.channels):
        pts = [(r[1], r[3]) for r in code_rows if r[0] == name]
        axes[0, 0].plot(*zip(*pts), "o-", color={"R": "tab:red", "G": "tab:green", "B": "tab:blue"}[name], label=name)
        pts = [(r[1], r[4]) for r in code_rows if r[0] == name]
        axes[0, 1].plot(*zip(*pts), "o-", color={"R": "tab:red", "G": "tab:green", "B": "tab:blue"}[name], label=name)
    axes[0, 0].set_title("median residual (bias) per code, stops")
    axes[0, 1].set_title("median |residual| per code, stops")
    for ax in axes[0]:
        ax.set_xlabel("code")
        ax.legend()
    plot = save_figure(fig, out, NAME)

    sections = [
        ("Merges (stops; 'weighted' = weighted by that merge's own weights)",
         markdown_table(["codes", "weighting", "median R", "median G", "median B", "weighted R", "weighted G",
                         "weighted B", "B equations at codes < 40"], rows)),
        ("The consistent range against ground truth (DoRF 80 over quarry_01)",
         markdown_table(["bracket", "code noise", "calibrated range", "ln error RMS", "consistent range",
                         "ln error RMS"], truth_rows)),
        ("Noise floor (mid-grey codes, three longest exposures)",
         markdown_table(["channel", "median |r| (stops)", "equations", "share of merged equations at codes < 40"],
                        floor_rows)),
        ("Per code (default merge)", markdown_table(["channel", "code", "equations", "median r", "median |r|"],
                                                    code_rows)),
        ("Peers, calibrated range, hat-weighted", markdown_table(
            ["method", "median R", "median G", "median B", "weighted R", "weighted G", "weighted B"], peer_rows)),
    ]
    setup = __doc__.split("\n\n", 1)[1] + f"\n\nCalibrated merge range: {list(calibrated)}."
    path = write_report(out, NAME, title="Memorial self-consistency: weighting × code range, and the noise floor",
                        setup=setup, sections=sections, findings=findings, quick=quick,
                        elapsed_s=time.perf_counter() - start)
    return Result(NAME, path, plot, findings, rows)
