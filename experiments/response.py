"""Experiment 1, ``response``: what samples, λ, knots, model and bit depth cost and buy in response recovery.

Ground truth: brackets simulated by :func:`irradiance.camera.simulate_bracket`
over real HDR radiance maps (``data/equirect``, box-downsampled) through
measured DoRF curves (Grossberg & Nayar 2003, :func:`irradiance.load_dorf`):
5 exposures 2 stops apart centred so that the median radiance lands on the
middle code, Gaussian code noise of half an 8-bit code (scaled with the bit
depth, so every bit depth sees the same analogue noise), seeded.

Error of a recovered curve ``ĝ`` against the truth ``g``: the RMS of ``ĝ − g``
after removing each channel's mean (the gauge: a constant in g is a scale of
that channel's radiance), in ln units, pooled over the channels, over the codes observed at
least 20 times in the bracket without the two end codes at each end (the
metric of ``tests/test_recover_response.py``; for b > 8 bits, codes seen
``max(1, 20 / 2^(b−8))`` times and ``2 · 2^(b−8)`` end codes trimmed); beside it the same over
*every* observed code but 0 and the top one, where the rarely seen codes of
the toe and shoulder, set by the smoothness term, dominate.

The λ sweep has one more row, ``auto (0.03·s⁶)``: λ from the bracket's median
exposure spacing s in stops (:mod:`fitting._smoothness`), passed as ``smoothness``.

Sweeps, one factor at a time around the default (8-bit, ``samples="all"``,
λ = ``fitting.response.DEFAULT_SMOOTHNESS``, ``model="debevec"``): samples,
λ, knots (12-bit data), model, bit depth. Each point is the median over the
(curve, scene) brackets; times are the median single-fit wall time after a
warm-up fit of the same model and bit depth (so JIT compilation is excluded
unless a fit recompiles on every call).
``model="auto"`` (timed cold: its first call compiles) is compared, on the
first and the last bracket, with the oracle: the candidate of a fixed set
(Debevec λ ∈ {0.003, 0.03, 0.3}, gamma, polynomial degree 4, EMoR K = 5)
with the lowest *true* error, which a real calibration cannot know.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import numpy as np

import irradiance
from irradiance import camera

from ._common import SEED, Result, downsample, log_progress, markdown_table, new_figure, save_figure, write_report

NAME = "response"

SCENES_FULL = ("quarry_01_1k.hdr", "pedestrian_overpass_1k.hdr")
CURVES_FULL = (20, 140)
SCENES_QUICK = ("quarry_01_1k.hdr",)
CURVES_QUICK = (80,)

SAMPLES = (70, 300, 1000, 3000, "all")
SMOOTHNESS = (1e-3, 1e-2, 3e-2, 1e-1, 1.0, 10.0)
KNOTS = (8, 16, 32, 64, 128, 256)
BIT_DEPTHS = (8, 10, 12, 14, 16)
MODELS = (("debevec", {}), ("gamma", {}), ("polynomial", {"degree": 4}), ("emor", {"components": 5}))
ORACLE = (("debevec", {"smoothness": 0.003}), ("debevec", {"smoothness": 0.03}), ("debevec", {"smoothness": 0.3}),
          ("gamma", {}), ("polynomial", {"degree": 4}), ("emor", {"components": 5}))


@functools.lru_cache(maxsize=None)
def _dorf(bit_depth: int, index: int):
    return irradiance.load_dorf(bit_depth=bit_depth)[index]


@functools.lru_cache(maxsize=None)
def _scene(name: str, factor: int) -> np.ndarray:
    return downsample(irradiance.read_hdr(irradiance.sample_data("equirect", name)), factor)


def _bracket(scene: str, curve: int, bit_depth: int, factor: int, seed: int):
    radiance = _scene(scene, factor)
    truth = _dorf(bit_depth, curve)
    times = camera.bracket_times(center=1.0 / float(np.median(radiance)), stops=2.0, count=5)
    noise = 0.5 * 2.0 ** (bit_depth - 8)
    stack = camera.simulate_bracket(radiance, times, truth, code_noise=noise, seed=seed)
    return stack, truth


def curve_error(recovered: np.ndarray, truth: np.ndarray, stack, *, min_count: int = 20, trim: int = 2,
                max_step: float | None = None) -> float:
    """Gauge-free RMS of ``ĝ − g`` (ln units) over the codes observed in ``stack`` (module doc).

    Codes seen at least ``min_count`` times, without the ``trim`` end codes at
    each end (the metric of tests/test_recover_response.py: rarer codes are set
    by the smoothness term, and clipped noise biases the end codes for any
    estimator); ``min_count=1, trim=1`` takes every observed code but 0 and the top.
    Each channel's gauge (its best constant offset) is removed on its own, as
    in tests/test_recover_response.py: a response is known only up to one
    scale per channel (white balance is a separate step), so an offset between
    channels is not a curve error. The squared deviations are then pooled over
    the channels. ``max_step``: only codes where the true curve changes by less
    than that (ln) per code (:data:`experiments._brackets.RESOLVABLE_STEP`).
    """
    levels = truth.shape[0]
    diffs = []
    for c in range(truth.shape[1]):
        seen = np.bincount(stack.images[..., c].reshape(-1), minlength=levels) >= min_count
        if max_step is not None:
            seen &= np.abs(np.gradient(truth[:, c])) < max_step
        seen[:trim] = False
        seen[levels - trim:] = False
        d = recovered[seen, c] - truth[seen, c]
        if d.size:
            diffs.append(d - d.mean())
    d = np.concatenate(diffs) if diffs else np.zeros(0)
    return float(np.sqrt(np.mean(d ** 2))) if d.size else float("nan")


def _label(model: str, options: dict, response=None) -> str:
    if response is not None and model == "auto":
        chosen = response.model
        params = response.parameters
        channel = next(iter(params.get("channels", {}).values()), params) if isinstance(params, dict) else {}
        if chosen == "polynomial":
            return f"polynomial {channel.get('degree', '?')}"
        if chosen == "emor":
            return f"emor {channel.get('components', '?')}"
        if chosen == "debevec":
            return f"debevec λ={response.smoothness:g}" if response.smoothness is not None else "debevec"
        return chosen
    if model == "debevec":
        lam = options.get("smoothness")
        return "debevec" + (f" λ={lam:g}" if lam is not None else "")
    if model == "polynomial":
        return f"polynomial {options.get('degree', 4)}"
    if model == "emor":
        return f"emor {options.get('components', 5)}"
    return model


class _Runner:
    """Fits with a per-configuration warm-up; results cached by (bracket, options)."""

    def __init__(self):
        self.warm: set = set()
        self.cache: dict = {}
        self.every: dict = {}
        self.last_every = None

    def fit(self, key, stack, truth, warm=True, **options):
        from fitting.response import recover_response

        cache_key = (key, tuple(sorted(options.items())))
        if cache_key in self.cache:
            self.last_every = self.every[cache_key]
            return self.cache[cache_key]
        # one warm-up per model and bit depth absorbs JIT compilation (a fit that still
        # recompiles on every call shows it in its time)
        config = (stack.bit_depth, options.get("model", "debevec"))
        try:
            if warm and config not in self.warm:
                recover_response(stack, seed=SEED, **options)
                self.warm.add(config)
            start = time.perf_counter()
            response = recover_response(stack, seed=SEED, **options)
            elapsed = time.perf_counter() - start
            scale = 1 << max(stack.bit_depth - 8, 0)
            # 20 samples per 8-bit code: a code of a b-bit curve is 2^(b-8) times rarer
            main = curve_error(response.log_exposure, truth.log_exposure, stack, min_count=max(1, 20 // scale),
                               trim=2 * scale)
            every = curve_error(response.log_exposure, truth.log_exposure, stack, min_count=1, trim=1)
            out = (main, elapsed, response, None)
            self.every[cache_key] = every
        except Exception as exc:  # noqa: BLE001 - recorded in the table: a missing model or a refusal
            out = (None, None, None, f"{type(exc).__name__}: {exc}")
            self.every[cache_key] = None
        self.cache[cache_key] = out
        self.last_every = self.every[cache_key]
        return out


def _median(values):
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def _auto_smoothness_row(runner, combos, brackets):
    """λ from the exposure spacing (:func:`fitting._smoothness.auto_smoothness`, λ = 0.03·s⁶) per bracket."""
    from fitting._smoothness import auto_smoothness

    errs, times, every, used = [], [], [], set()
    for scene, curve in combos:
        stack, truth = brackets[(scene, curve, 8)]
        lam = auto_smoothness(np.log(stack.times))
        used.add(f"{lam:.3g}")
        err, t, _, note = runner.fit((scene, curve, 8), stack, truth, smoothness=lam)
        errs.append(err)
        every.append(runner.last_every)
        times.append(t)
    return ("λ", "auto (0.03·s⁶)", 8, _median(errs), max((e for e in errs if e is not None), default=None),
            _median(times), f"λ = {', '.join(sorted(used))}", _median(every))


def run(out: Path, *, quick: bool = False) -> Result:
    start_all = time.perf_counter()
    scenes = SCENES_QUICK if quick else SCENES_FULL
    curves = CURVES_QUICK if quick else CURVES_FULL
    factor = 16 if quick else 8
    samples = (70, 1000, "all") if quick else SAMPLES
    lams = (1e-3, 3e-2, 10.0) if quick else SMOOTHNESS
    knots = (16, 64) if quick else KNOTS
    depths = (8, 12) if quick else BIT_DEPTHS
    oracle_set = ORACLE[1:2] + ORACLE[3:] if quick else ORACLE
    runner = _Runner()
    combos = [(s, c) for s in scenes for c in curves]
    brackets = {}
    for i, (scene, curve) in enumerate(combos):
        for bits in sorted(set(depths) | {8, 12}):
            brackets[(scene, curve, bits)] = _bracket(scene, curve, bits, factor, SEED + i)
    height, width = _scene(scenes[0], factor).shape[:2]

    def sweep(label, values, bits, make_options):
        rows = []
        for value in values:
            errs, times, notes, every = [], [], set(), []
            for scene, curve in combos:
                stack, truth = brackets[(scene, curve, bits)]
                err, t, _, note = runner.fit((scene, curve, bits), stack, truth, **make_options(value))
                errs.append(err)
                every.append(runner.last_every)
                times.append(t)
                if note:
                    notes.add(note)
            rows.append((label, value, bits, _median(errs), max((e for e in errs if e is not None), default=None),
                         _median(times), "; ".join(sorted(notes)) or "", _median(every)))
        log_progress(NAME, f"{label} sweep done")
        return rows

    rows = []
    rows += sweep("samples", samples, 8, lambda v: {"samples": v})
    rows += sweep("λ", lams, 8, lambda v: {"smoothness": v})
    rows.append(_auto_smoothness_row(runner, combos, brackets))
    rows += sweep("knots (12-bit)", knots, 12, lambda v: {"knots": v})
    depth_rows = []
    for bits in depths:
        errs, times, notes, every = [], [], set(), []
        for scene, curve in combos:
            stack, truth = brackets[(scene, curve, bits)]
            err, t, _, note = runner.fit((scene, curve, bits), stack, truth)
            errs.append(err)
            every.append(runner.last_every)
            times.append(t)
            if note:
                notes.add(note)
        depth_rows.append(("bit depth", bits, bits, _median(errs),
                           max((e for e in errs if e is not None), default=None), _median(times),
                           "; ".join(sorted(notes)), _median(every)))
    rows += depth_rows
    log_progress(NAME, "bit-depth sweep done")
    model_rows = []
    for model, options in MODELS:
        errs, times, notes, every = [], [], set(), []
        for scene, curve in combos:
            stack, truth = brackets[(scene, curve, 8)]
            err, t, _, note = runner.fit((scene, curve, 8), stack, truth, model=model, **options)
            errs.append(err)
            every.append(runner.last_every)
            times.append(t)
            if note:
                notes.add(note)
        model_rows.append(("model", _label(model, options), 8, _median(errs),
                           max((e for e in errs if e is not None), default=None), _median(times),
                           "; ".join(sorted(notes)), _median(every)))
    rows += model_rows
    log_progress(NAME, "model sweep done")

    # auto against the oracle: on the first and last bracket only (one auto call takes minutes here)
    auto_rows = []
    auto_combos = [] if quick else list(dict.fromkeys([combos[0], combos[-1]]))
    for scene, curve in auto_combos:
        stack, truth = brackets[(scene, curve, 8)]
        cands = []
        for model, options in oracle_set:
            err, t, _, note = runner.fit((scene, curve, 8), stack, truth, model=model, **options)
            if err is not None:
                cands.append((err, _label(model, options)))
        best_err, best_label = min(cands) if cands else (None, "–")
        err, t, response, note = runner.fit((scene, curve, 8), stack, truth, model="auto", warm=False)
        chosen = _label("auto", {}, response) if response is not None else (note or "–")
        ratio = err / best_err if err is not None and best_err else None
        auto_rows.append((scene.replace("_1k.hdr", ""), curve, best_label, best_err, chosen, err, ratio, t))
        log_progress(NAME, f"auto on {scene} / DoRF {curve}: {chosen} in {t if t is None else round(t)} s")
        if response is not None:
            model_rows.append(("model", f"auto → {chosen}", 8, err, err, t, f"{scene.replace('_1k.hdr', '')}, "
                                                                             f"DoRF {curve}", runner.last_every))
    rows += [r for r in model_rows if r[1].startswith("auto")]

    # plot
    fig, axes = new_figure(2, 3, (13, 7))
    panels = [("samples", "samples", False), ("λ", "λ (normalised)", True), ("knots (12-bit)", "knots", True),
              ("bit depth", "bit depth", False)]
    for ax, (label, xlabel, logx) in zip(axes.flat, panels):
        pts = [(r[1], r[3]) for r in rows if r[0] == label and r[3] is not None
               and (not isinstance(r[1], str) or r[1] == "all")]   # the auto-λ row is not a grid point
        if not pts:
            continue
        xs = [(width * height if p[0] == "all" else p[0]) for p in pts]
        ax.plot(xs, [p[1] for p in pts], "o-")
        ax.set_xlabel(xlabel + (" ('all' = every pixel)" if label == "samples" else ""))
        ax.set_ylabel("curve error (ln RMS)")
        if logx or label == "samples":
            ax.set_xscale("log")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    ax = axes[1, 1]
    ok = [r for r in model_rows if r[3] is not None]
    ax.bar([r[1] for r in ok], [r[3] for r in ok])
    ax.set_yscale("log")
    ax.set_ylabel("curve error (ln RMS)")
    ax.tick_params(axis="x", rotation=30)
    ax.set_title("model (8-bit)")
    ax = axes[1, 2]
    scene, curve = combos[0]
    stack, truth = brackets[(scene, curve, 8)]
    _, _, resp, _ = runner.fit((scene, curve, 8), stack, truth)
    z = np.arange(256)
    ax.plot(z, truth.log_exposure[:, 1], "k-", label=f"DoRF {curve} (truth)")
    if resp is not None:
        ax.plot(z, resp.log_exposure[:, 1], "r--", label="debevec, all pixels")
    ax.set_xlabel("code z")
    ax.set_ylabel("g(z) = ln(E·Δt)")
    ax.legend()
    ax.set_title(f"{scene.replace('_1k.hdr', '')}, green")
    plot = save_figure(fig, out, NAME)

    # report
    table = markdown_table(["sweep", "value", "bits", "median error (ln RMS)", "worst error", "median time (s)",
                            "note", "median error, every observed code"], rows)
    auto_table = markdown_table(["scene", "DoRF curve", "oracle's choice", "oracle error", "auto's choice",
                                 "auto error", "auto / oracle", "auto time (s)"], auto_rows)
    default_err = next((r[3] for r in rows if r[0] == "samples" and r[1] == "all"), None)
    best_model = min(ok, key=lambda r: r[3]) if ok else None
    auto_ok = [r for r in auto_rows if r[6] is not None]
    default_every = next((r[7] for r in rows if r[0] == "samples" and r[1] == "all"), None)
    findings = (f"with every pixel, the default Debevec solve is {default_err:.3g} ln RMS from the DoRF truth over "
                f"the well-observed codes ({default_every:.3g} over every observed code; 8-bit, half a code of "
                f"noise; median over {len(combos)} brackets)"
                if default_err is not None else "the default solve failed")
    auto_lam = next((r for r in rows if r[0] == "λ" and r[1] == "auto (0.03·s⁶)" and r[3] is not None), None)
    if auto_lam is not None:
        findings += f"; λ from the exposure spacing ({auto_lam[6]}) gives {auto_lam[3]:.3g}"
    if best_model is not None:
        findings += f"; the best model here is {best_model[1]} ({best_model[3]:.3g})"
    if auto_ok:
        findings += (f"; auto's error is {np.median([r[6] for r in auto_ok]):.2g}× the oracle's (median)")
    elif quick:
        findings += "; model='auto' is not run with --quick (one call takes minutes here)"
    else:
        findings += "; model='auto' did not run (see the table's note)"
    findings += "."
    setup = (__doc__.split("\n\n", 1)[1] +
             f"\n\nBrackets: scenes {', '.join(scenes)} downsampled ×{factor} to {width}×{height} "
             f"({width * height} pixels), DoRF curves {', '.join(map(str, curves))}, seed {SEED} + bracket index.")
    path = write_report(out, NAME, title="Response recovery: samples, λ, knots, model and bit depth",
                        setup=setup, sections=[("Sweeps", table), ("model='auto' against the oracle", auto_table)],
                        findings=findings, quick=quick, elapsed_s=time.perf_counter() - start_all)
    return Result(NAME, path, plot, findings, rows)
