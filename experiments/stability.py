"""Experiment 6, ``stability``: the library at its extremes, one row per case.

Each case runs the public API on an extreme input and records its outcome:

* ``ok``: it returned a finite result, and the detail gives its error against
  the known truth;
* ``clear-error``: it refused with an :class:`irradiance.InputError` (or its
  subclass ``fitting.SolveError``) whose message is quoted;
* ``FAIL``: anything else — a NaN/Inf in the result, a result far from the truth
  where one is well defined, any other exception (a traceback instead of a
  clear message), an error where a result was expected (or the reverse), or
  no answer within the case's time limit (``hang``).

Cases run one at a time in a watchdog thread (:func:`experiments._common.call_with_timeout`)
with a time limit, so a hang is recorded and the run goes on. Inputs are small
synthetic scenes with a known answer (radiance ramps photographed by the
simulated camera, band-limited spherical functions), seeded.

``--quick`` runs a subset (about a minute; part of the test suite).
"""

from __future__ import annotations

import dataclasses
import math
import time
import traceback
from pathlib import Path
from typing import Callable

import numpy as np

import irradiance
from irradiance import InputError, Response, Stack, camera, encodings

from ._common import SEED, Result, call_with_timeout, log_progress, markdown_table, new_figure, save_figure, write_report

NAME = "stability"
TIME_LIMIT_S = 120.0


class Fail(Exception):
    """A case produced a wrong answer (NaN, or far from the truth)."""


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    expected: str          # human-readable expected behaviour
    expect: str            # "ok", "error" or "either"
    fn: Callable[[], tuple[str, float | None]]
    quick: bool = False
    group: str = ""


# --------------------------------------------------------------------------- helpers
def _finite(name: str, array) -> np.ndarray:
    a = np.asarray(array)
    if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise Fail(f"{name}: {bad} of {a.size} values are NaN/Inf")
    return a


def _ramp(dynamic_range: float, width: int = 256, height: int = 4, channels: int = 3) -> np.ndarray:
    """Radiance growing geometrically from 1 to ``dynamic_range`` along the columns, (H, W, C)."""
    e = np.exp(np.linspace(0.0, math.log(dynamic_range), width))
    ramp = np.broadcast_to(e[None, :, None], (height, width, channels)).astype(np.float64)
    tint = np.array([1.0, 0.9, 0.8])[:channels]
    return np.ascontiguousarray(ramp * tint)


def _cover_times(dynamic_range: float, stops: float = 2.0) -> np.ndarray:
    """Exposure times 2 stops apart that put every radiance of the ramp mid-range in some exposure."""
    span = math.log2(dynamic_range)
    count = int(math.ceil(span / stops)) + 3
    centre = 1.0 / math.sqrt(dynamic_range)  # geometric mean of the ramp at the middle code
    return camera.bracket_times(center=centre, stops=stops, count=count)


def _merge_error(radiance, stack, response, **kw) -> tuple[str, float]:
    est, mask = irradiance.merge(stack, response, return_mask=True, **kw)
    _finite("merged radiance", est)
    if np.any(est <= 0):
        raise Fail(f"merged radiance has {int(np.count_nonzero(est <= 0))} non-positive values")
    valid = mask == 0
    if not np.any(valid):
        return f"no usable pixel (mask values {sorted(set(np.unique(mask).tolist()))}); finite", None
    d = np.abs(np.log(est[valid]) - np.log(np.asarray(radiance, np.float64)[valid]))
    med = float(np.median(d))
    if med > 0.05:  # quantisation of an 8-bit curve gives ~1 %: 5 % means the merge is wrong
        raise Fail(f"median |ln error| {med:.3g} over {valid.mean():.0%} usable values (expected < 0.05)")
    return f"median |ln error| {med:.2g}, max {d.max():.2g}, {valid.mean():.0%} usable", med


def _curve_error(response: Response, truth: Response, stack: Stack) -> float:
    from .response import curve_error

    # every observed code but the two end codes: the small test brackets see most codes only a few times
    return curve_error(response.log_exposure, truth.log_exposure, stack, min_count=1, trim=1)


def _recover(stack, truth, **kw) -> tuple[str, float]:
    from fitting.response import recover_response

    r = recover_response(stack, **kw)
    _finite("recovered g", r.log_exposure)
    err = _curve_error(r, truth, stack)
    if not math.isfinite(err):
        raise Fail(f"curve error is {err}")
    return f"curve error {err:.3g} ln RMS ({r.model})", err


def _normal_bracket(bit_depth: int = 8, count: int = 5, stops: float = 2.0, seed: int = SEED):
    truth = irradiance.load_dorf(bit_depth=bit_depth)[80] if bit_depth != 8 else _dorf8()
    radiance = _ramp(2.0 ** (stops * (count - 1) + 6), width=128, height=8)
    times = _cover_times(2.0 ** (stops * (count - 1) + 6), stops)[:count]
    times = camera.bracket_times(center=float(np.exp(np.mean(np.log(times)))), stops=stops, count=count)
    noise = 0.5 * 2.0 ** (bit_depth - 8)
    stack = camera.simulate_bracket(radiance, times, truth, code_noise=noise, seed=seed)
    return radiance, stack, truth


_DORF8 = []


def _dorf8():
    if not _DORF8:
        _DORF8.append(irradiance.load_dorf(bit_depth=8)[80])
    return _DORF8[0]


# --------------------------------------------------------------------------- cases
def _dr_merge(r):
    def fn():
        radiance = _ramp(r)
        response = Response.srgb(8)
        stack = camera.simulate_bracket(radiance, _cover_times(r), response, seed=SEED)
        return _merge_error(radiance, stack, response)
    return fn


def _dr_recover(r):
    def fn():
        radiance = _ramp(r, width=256, height=4)
        truth = _dorf8()
        stack = camera.simulate_bracket(radiance, _cover_times(r), truth, code_noise=0.5, seed=SEED)
        return _recover(stack, truth)
    return fn


def _long_short(kind):
    def fn():
        times = np.geomspace(1 / 8000, 30.0, 10)  # 17.9 stops, ~2 stops apart
        r = float(times[-1] / times[0]) * 4
        radiance = _ramp(r, width=512) * (1.0 / math.sqrt(times[0] * times[-1]) / math.sqrt(r))
        truth = _dorf8()
        stack = camera.simulate_bracket(radiance, times, truth, code_noise=0.5 if kind == "recover" else 0.0,
                                        seed=SEED)
        if kind == "merge":
            return _merge_error(radiance, stack, truth)
        return _recover(stack, truth)
    return fn


def _one_exposure(kind):
    def fn():
        radiance, stack, truth = _normal_bracket()
        one = stack.subset([2])
        if kind == "recover":
            return _recover(one, truth)
        est, mask = irradiance.merge(one, truth, return_mask=True)
        _finite("merged radiance", est)
        valid = mask == 0
        d = np.abs(np.log(est[valid]) - np.log(radiance[valid]))
        return f"{valid.mean():.0%} usable, median |ln error| {np.median(d):.2g}; the rest bounded", float(np.median(d))
    return fn


def _two_one_ev(model):
    def fn():
        truth = _dorf8()
        radiance = _ramp(2.0 ** 6, width=256, height=8)
        times = camera.bracket_times(center=1 / 8.0, stops=1.0, count=2)
        stack = camera.simulate_bracket(radiance, times, truth, code_noise=0.5, seed=SEED)
        if model == "merge":
            return _merge_error(radiance, stack, truth)
        return _recover(stack, truth, model=model)
    return fn


def _uniform_codes(code, kind):
    def fn():
        images = np.full((3, 8, 16, 3), code, np.uint8)
        stack = Stack(images, np.array([1 / 100, 1 / 25, 1 / 6.25]), 8)
        truth = _dorf8()
        if kind == "recover":
            return _recover(stack, truth)
        est, mask = irradiance.merge(stack, truth, return_mask=True)
        _finite("merged radiance", est)
        want = irradiance.merge.__globals__["MASK_SATURATED" if code == 255 else "MASK_BLACK"]
        if not np.all(mask == want):
            raise Fail(f"mask should be {want} everywhere; got values {np.unique(mask).tolist()}")
        bound = "lower" if code == 255 else "upper"
        return f"finite {bound} bound {float(est.flat[0]):.3g} everywhere, mask {want}", None
    return fn


def _noisy_clipped(saturated: bool):
    """A scene beyond the bracket at either end, photographed with half a code of noise.

    Noise turns some clipped readings into 254 (or 1). Told the noise
    (``code_noise``), merge must censor them: the merged value must respect the
    bound the bracket gives, at least the shortest exposure's saturation level
    (or at most the longest exposure's black level, read as code ≤ 2 = 4σ),
    within 10 %. (Not told the noise, no merge can tell a noisy 254 from a real
    one: that limit is inherent.)
    """
    def fn():
        truth = _dorf8()
        times = camera.bracket_times(center=1 / 8, stops=2.0, count=5)
        radiance = np.full((16, 16, 3), 1e4 if saturated else 1e-6)
        stack = camera.simulate_bracket(radiance, times, truth, code_noise=0.5, seed=SEED)
        est, mask = irradiance.merge(stack, truth, code_noise=0.5, return_mask=True)
        _finite("merged radiance", est)
        g = truth.log_exposure[:, 0]
        if saturated:
            bound = math.exp(g[-1]) / times[0]
            wrong = est < 0.9 * bound
            what = f"below the lower bound {bound:.3g} (min {est.min():.3g})"
        else:
            bound = math.exp(g[2]) / times[-1]
            wrong = est > 1.1 * bound
            what = f"above the upper bound {bound:.3g} (max {est.max():.3g})"
        if np.any(wrong):
            raise Fail(f"{int(wrong.sum())} of {wrong.size} values {what}, "
                       f"{int(np.count_nonzero(wrong & (mask == 0)))} of them masked usable; codes seen "
                       f"{np.unique(stack.images).tolist()}")
        return f"every value respects the bound {bound:.3g}", None
    return fn


def _smoothness(lam):
    def fn():
        _, stack, truth = _normal_bracket()
        return _recover(stack, truth, smoothness=lam)
    return fn


def _sixteen_bit(kind):
    def fn():
        radiance, stack, truth = _normal_bracket(bit_depth=16)
        if kind == "merge":
            return _merge_error(radiance, stack, truth)
        return _recover(stack, truth)
    return fn


def _band_limited(order, seed=SEED):
    """Random SH coefficients of ``order`` (3 channels) and the function's values at directions."""
    rng = np.random.default_rng(seed)
    return rng.standard_normal(((order + 1) ** 2, 3))


def _sh_fit(order):
    def fn():
        from fitting import sh as fsh

        coeffs = _band_limited(order)
        dirs = fsh.fibonacci_directions(max(4 * (order + 1) ** 2, 64))
        basis = np.asarray(fsh.sh_basis(dirs, order), np.float64)
        values = basis @ coeffs
        fitted = fsh.fit_sh(dirs, values, order)
        _finite("fit_sh coefficients", fitted)
        err = float(np.max(np.abs(fitted - coeffs)))
        # float32 basis (sh_basis in the directions' dtype is float64 here): 1e-6 relative is float32's
        # reach; fit_sh solves in float64
        if err > 1e-4:
            raise Fail(f"fit_sh at order {order} misses the coefficients by {err:.3g}")
        return f"coefficients within {err:.2g} (max abs)", err
    return fn


def _sh_project(order):
    def fn():
        from fitting import lighting as fl
        from fitting import sh as fsh

        h = 64
        dirs = irradiance.probe.directions(h, 2 * h, "equirect").reshape(-1, 3)
        x, y, z = dirs.T
        radiance = np.stack([1.5 + 0.5 * x, 1.5 + 0.4 * y * z + 0.3 * y, 1.2 + 0.3 * x * y + 0.2 * z], -1)
        envmap = radiance.reshape(h, 2 * h, 3).astype(np.float32)
        c = fsh.project_sh(envmap, order)
        _finite("project_sh", c)
        e = fsh.eval_sh(fsh.irradiance_sh(c), fl.normal_grid().astype(np.float32))
        _finite("eval_sh", e)
        ref = fl.brute_force_irradiance(envmap)
        err = fl.irradiance_error(e, ref)["mean"]
        if order >= 2 and err > 5e-3:  # the test function is band-limited to l = 2: only quadrature error remains
            raise Fail(f"order {order}: irradiance error {err:.3g} for a band-2 function")
        return f"irradiance error {err:.2g} (mean) for a band-limited function", err
    return fn


def _lighting_prior(case):
    """The learned lighting prior at the extremes: exposure, a one-pixel view, a dark view."""
    def fn():
        import fitting

        image = irradiance.read_hdr(irradiance.sample_data("lighting_probes", "venice_sunset.hdr"))
        h, w = image.shape[:2]
        masks = fitting.observation_masks(irradiance.probe.directions(h, w, "equirect"))
        upper = masks["upper"]
        if case == "black":
            dark = image.copy()
            dark[upper] = 0.0
            fitting.complete_probe(dark, upper, "default")
            return "accepted", None
        if case == "one pixel":
            mask = np.zeros((h, w), bool)
            mask[h // 4, w // 2] = True
            done = fitting.complete_probe(image, mask, "default")
            _finite("completion", done.image)
            return f"completed from 1 pixel; mean radiance {float(done.image.mean()):.3g}", float(done.image.mean())
        base = fitting.complete_probe(image, upper, "default").image
        worst = 0.0
        for scale in (1e-30, 1e30):
            scaled = fitting.complete_probe((scale * image).astype(np.float32), upper, "default").image / scale
            _finite("completion", scaled)
            worst = max(worst, float(np.max(np.abs(scaled - base) / np.maximum(base, 1e-3 * base.mean()))))
        if worst > 1e-3:
            raise Fail(f"the completion at exposure 1e±30 is {worst:.2g} (relative) from the one at 1")
        return f"1e-30 and 1e30 × the probe: completion scales, {worst:.1g} relative", worst
    return fn


def _sh_bad_order(order):
    def fn():
        from fitting import sh as fsh

        fsh.project_sh(np.ones((8, 16, 3), np.float32), order)
        return "accepted", None
    return fn


def _x64(kind):
    def fn():
        import jax

        def compute():
            if kind == "recover":
                from fitting.response import recover_response

                _, stack, _ = _normal_bracket()
                return recover_response(stack).log_exposure
            if kind == "fit_sh":
                from fitting import sh as fsh

                coeffs = _band_limited(8)
                dirs = fsh.fibonacci_directions(400)
                values = np.asarray(fsh.sh_basis(dirs.astype(np.float32), 8), np.float64) @ coeffs
                return fsh.fit_sh(dirs, values, 8)
            if kind == "merge":
                radiance, stack, truth = _normal_bracket()
                return irradiance.merge(stack, truth)
            if kind == "lighting":
                from fitting import lighting as fl

                env = irradiance.read_hdr(irradiance.sample_data("probes", "grace.hdr"))
                return fl.fit_lighting(env, order=4).irradiance
            raise AssertionError(kind)

        with jax.enable_x64(False):
            a = np.asarray(compute(), np.float64)
        with jax.enable_x64(True):
            b = np.asarray(compute(), np.float64)
        _finite("float32 caller", a)
        _finite("float64 caller", b)
        scale = max(float(np.max(np.abs(b))), 1e-30)
        diff = float(np.max(np.abs(a - b))) / scale
        if diff > 1e-4:  # float32 resolves 6e-8; 1e-4 of the largest value means a float32 path lost digits
            raise Fail(f"float32 and float64 callers differ by {diff:.3g} of the largest value")
        return f"float32 vs float64 caller: max difference {diff:.2g} of the largest value", diff
    return fn


def _encoding(fmt, value):
    def fn():
        rgb = np.array([[value, value * 0.5, value * 0.25]], np.float64)
        if fmt == "RGBE":
            back = encodings.decode_rgbe(encodings.encode_rgbe(rgb))
            bound = 1 / 129
        elif fmt == "LogLuv":
            back = encodings.decode_logluv32(encodings.encode_logluv32(rgb))
            bound = 0.01  # 0.135 % in Y plus ±1/820 in u'v' moves a channel by up to ~1 % of the maximum
        elif fmt == "half":
            bits = encodings.float_to_half_bits(rgb)
            back = encodings.half_bits_to_float(bits)
            bound = 2.0 ** -11
        else:
            raise AssertionError(fmt)
        back = _finite(f"{fmt} decode", back).astype(np.float64)
        if np.all(back == 0):
            return "flushed to exact 0 (below the format's range, documented)", 0.0
        # the documented bounds are relative to the pixel's largest channel (a channel far below it keeps
        # fewer bits: RGBE shares one exponent, LogLuv one luminance)
        rel = float(np.max(np.abs(back - rgb)) / np.max(rgb))
        if rel > bound:
            raise Fail(f"{fmt} round trip of {value:g}: relative error {rel:.3g} > bound {bound:.3g}")
        return f"round trip within {rel:.2g} (bound {bound:.2g})", rel
    return fn


def _write_hdr(suffix, value, **options):
    def fn():
        import tempfile

        image = np.full((4, 4, 3), value, np.float32)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"extreme{suffix}"
            irradiance.write_hdr(path, image, **options)
            back = _finite(f"read back {suffix}", irradiance.read_hdr(path)).astype(np.float64)
        if np.all(back == 0):
            return "written; reads back as exact 0 (below the format's range)", 0.0
        rel = float(np.max(np.abs(back - value) / value))
        if rel > 1 / 129:
            raise Fail(f"{suffix} round trip of {value:g}: relative error {rel:.3g}")
        return f"round trip within {rel:.2g}", rel
    return fn


def _nan_input(where):
    def fn():
        if where == "merge radiance map (camera)":
            bad = np.ones((4, 4, 3))
            bad[0, 0, 0] = np.nan
            camera.simulate_bracket(bad, [1.0, 2.0], _dorf8())
        elif where == "project_sh":
            from fitting import sh as fsh

            bad = np.ones((8, 16, 3), np.float32)
            bad[0, 0, 0] = np.nan
            c = fsh.project_sh(bad, 2)
            _finite("project_sh of a NaN probe", c)
        elif where == "encode_rgbe":
            encodings.encode_rgbe(np.array([[np.nan, 1.0, 1.0]]))
        return "accepted", None
    return fn


def cases() -> list[Case]:
    c: list[Case] = []
    add = c.append
    for r, q in ((1e2, False), (1e4, False), (1e6, False), (1e8, True)):
        add(Case(f"merge, dynamic range {r:.0e}:1", "finite radiance, median |ln error| < 0.05 where usable", "ok",
                 _dr_merge(r), q, "dynamic range"))
    for r, q in ((1e2, False), (1e4, True), (1e6, False), (1e8, False)):
        add(Case(f"recover, dynamic range {r:.0e}:1", "finite curve (error reported) or a clear error", "either",
                 _dr_recover(r), q, "dynamic range"))
    add(Case("merge, exposures 1/8000 s … 30 s", "finite radiance, median |ln error| < 0.05", "ok",
             _long_short("merge"), True, "exposure times"))
    add(Case("recover, exposures 1/8000 s … 30 s", "finite curve or a clear error", "either",
             _long_short("recover"), False, "exposure times"))
    add(Case("recover, one exposure", "clear error (needs ≥ 2 exposures)", "error", _one_exposure("recover"), True,
             "exposure count"))
    add(Case("merge, one exposure", "finite radiance (clipped pixels bounded)", "ok", _one_exposure("merge"), True,
             "exposure count"))
    add(Case("recover, two exposures 1 EV apart", "finite curve or a clear error", "either", _two_one_ev("debevec"),
             True, "exposure count"))
    add(Case("recover gamma, two exposures 1 EV apart", "finite curve or a clear error", "either",
             _two_one_ev("gamma"), False, "exposure count"))
    add(Case("merge, two exposures 1 EV apart", "finite radiance, median |ln error| < 0.05", "ok",
             _two_one_ev("merge"), False, "exposure count"))
    add(Case("recover, every pixel saturated", "clear error", "error", _uniform_codes(255, "recover"), True,
             "clipping"))
    add(Case("merge, every pixel saturated", "finite lower bound, mask 1 everywhere", "ok",
             _uniform_codes(255, "merge"), True, "clipping"))
    add(Case("merge, every pixel saturated, half a code of noise", "told σ: values ≥ 0.9 × the "
             "shortest exposure's saturation bound", "ok", _noisy_clipped(True), False, "clipping"))
    add(Case("recover, every pixel black", "clear error", "error", _uniform_codes(0, "recover"), True, "clipping"))
    add(Case("merge, every pixel black", "finite upper bound, mask 2 everywhere", "ok", _uniform_codes(0, "merge"),
             True, "clipping"))
    add(Case("merge, every pixel black, half a code of noise", "told σ: values ≤ 1.1 × the longest "
             "exposure's black bound",
             "ok", _noisy_clipped(False), False, "clipping"))
    for lam, q in ((1e-6, True), (1e-3, False), (1.0, False), (1e3, False), (1e6, True), (0.0, False)):
        add(Case(f"recover, λ = {lam:g}", "finite curve or a clear error", "either", _smoothness(lam), q, "λ"))
    add(Case("recover, 16-bit input", "finite curve (64 knots)", "ok", _sixteen_bit("recover"), True, "bit depth"))
    add(Case("merge, 16-bit input", "finite radiance, median |ln error| < 0.05", "ok", _sixteen_bit("merge"), False,
             "bit depth"))
    for order, q in ((0, True), (1, False), (2, False), (8, False), (16, False), (20, True)):
        add(Case(f"fit_sh, order {order}", "band-limited function recovered to 1e-4", "ok", _sh_fit(order), q,
                 "SH order"))
    for order, q in ((0, False), (2, True), (20, True)):
        add(Case(f"project_sh + irradiance, order {order}", "finite; < 0.5 % error from order 2 on", "ok",
                 _sh_project(order), q, "SH order"))
    for order in (-1, 2.5):
        add(Case(f"project_sh, order {order}", "clear error", "error", _sh_bad_order(order), True, "SH order"))
    add(Case("lighting prior, probe × 1e-30 and × 1e30", "the completion scales with the probe (to 1e-3)", "ok",
             _lighting_prior("exposure"), False, "lighting prior"))
    add(Case("lighting prior, one observed pixel", "finite completion (the prior's mean lighting)", "ok",
             _lighting_prior("one pixel"), True, "lighting prior"))
    add(Case("lighting prior, the observed half black", "clear error (no light to infer from)", "error",
             _lighting_prior("black"), True, "lighting prior"))
    for kind, q in (("recover", True), ("fit_sh", True), ("merge", False), ("lighting", False)):
        add(Case(f"{kind}: float32 vs float64 caller", "same answer (to 1e-4 of the largest value)", "ok", _x64(kind),
                 q, "precision"))
    for fmt, value, expect, q in (("RGBE", 1e-20, "ok", True), ("RGBE", 65504.0 * 2, "ok", True),
                                  ("RGBE", 1e30, "ok", False), ("RGBE", 1e39, "error", True),
                                  ("LogLuv", 1e-20, "ok", True), ("LogLuv", 65504.0 * 2, "ok", True),
                                  ("LogLuv", 1e20, "error", False),
                                  ("half", 1e-20, "ok", True), ("half", 65504.0, "ok", True),
                                  ("half", 65504.0 * 2, "error", True)):
        expected = {"ok": "round trip within the documented bound, or flushed to 0 below the range",
                    "error": "clear error (beyond the format's range)"}[expect]
        add(Case(f"{fmt} at {value:g}", expected, expect, _encoding(fmt, value), q, "encodings"))
    for suffix, value, options, expect in ((".hdr", 1e-20, {}, "ok"), (".hdr", 1e30, {}, "ok"),
                                           (".exr", 1e5, {"pixel_type": "half"}, "error"),
                                           (".exr", 1e-20, {"pixel_type": "float"}, "ok"),
                                           (".exr", 1e30, {"pixel_type": "float"}, "ok")):
        label = f"write_hdr {suffix}{' ' + options['pixel_type'] if options else ''} at {value:g}"
        add(Case(label, "round trip, or a clear error beyond the format's range", expect,
                 _write_hdr(suffix, value, **options), False, "encodings"))
    for where in ("merge radiance map (camera)", "project_sh", "encode_rgbe"):
        add(Case(f"NaN input: {where}", "clear error", "error", _nan_input(where), where != "project_sh",
                 "NaN input"))
    return c


# --------------------------------------------------------------------------- running
def classify(case: Case, status: str, value, limit: float) -> tuple[str, str, float | None]:
    """``(outcome, detail, number)`` of one case from the watchdog's ``(status, value)``."""
    if status == "hang":
        return "FAIL", f"hang: no answer within {limit:g} s", None
    if status == "raised":
        exc = value
        if isinstance(exc, Fail):
            return "FAIL", str(exc), None
        if isinstance(exc, InputError):
            msg = " ".join(str(exc).split())
            if case.expect == "ok":
                return "FAIL", f"refused a valid input: {type(exc).__name__}: {msg}", None
            return "clear-error", f"{type(exc).__name__}: {msg}", None
        where = traceback.extract_tb(exc.__traceback__)[-1]
        return "FAIL", (f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]} "
                        f"(at {Path(where.filename).name}:{where.lineno})"), None
    detail, number = value if isinstance(value, tuple) else (str(value), None)
    if case.expect == "error":
        return "FAIL", f"accepted an input it should refuse: {detail}", number
    return "ok", detail, number


def run_cases(selected: list[Case], limit: float) -> list[tuple]:
    rows = []
    for case in selected:
        t0 = time.perf_counter()
        status, value = call_with_timeout(case.fn, limit)
        outcome, detail, number = classify(case, status, value, limit)
        seconds = time.perf_counter() - t0
        rows.append((case.group, case.name, case.expected, outcome, detail, number, seconds))
        log_progress(NAME, f"{outcome:11s} {case.name} ({seconds:.1f} s)")
    return rows


def run(out: Path, *, quick: bool = False) -> Result:
    start_all = time.perf_counter()
    selected = [c for c in cases() if c.quick or not quick]
    limit = 60.0 if quick else TIME_LIMIT_S
    rows = run_cases(selected, limit)

    counts = {k: sum(r[3] == k for r in rows) for k in ("ok", "clear-error", "FAIL")}
    fig, axes = new_figure(1, 1, (9, max(4, 0.22 * len(rows))))
    ax = axes[0, 0]
    colours = {"ok": "tab:green", "clear-error": "tab:blue", "FAIL": "tab:red"}
    for i, r in enumerate(rows):
        x = r[5] if isinstance(r[5], float) and r[5] > 0 else 1e-12
        ax.barh(i, math.log10(x) + 13 if r[3] == "ok" else 1, color=colours[r[3]])
    ax.set_yticks(range(len(rows)), [r[1] for r in rows], fontsize=6)
    ax.invert_yaxis()
    ax.set_xlabel("log10(error) + 13 for ok rows (error 0 → 1); clear errors and failures at 1")
    ax.set_title(f"stability: {counts['ok']} ok (green), {counts['clear-error']} clear errors (blue), "
                 f"{counts['FAIL']} FAIL (red)")
    plot = save_figure(fig, out, NAME)

    table = markdown_table(["group", "case", "expected behaviour", "outcome", "detail", "time (s)"],
                           [(r[0], r[1], r[2], r[3], r[4], r[6]) for r in rows])
    fails = [r for r in rows if r[3] == "FAIL"]
    findings = (f"{len(rows)} cases: {counts['ok']} ok, {counts['clear-error']} clear errors, "
                f"{counts['FAIL']} FAIL" + (" (" + "; ".join(r[1] for r in fails) + ")" if fails else "") + ".")
    path = write_report(out, NAME, title="Stability at the extremes", setup=__doc__.split("\n\n", 1)[1] +
                        f"\n\nTime limit per case: {limit:g} s.", sections=[("Cases", table)], findings=findings,
                        quick=quick, elapsed_s=time.perf_counter() - start_all)
    return Result(NAME, path, plot, findings, rows)
