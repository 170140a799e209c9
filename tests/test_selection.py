"""Choices of the response solve: ``fitting._smoothness`` (λ from the exposure spacing), model='auto'.

Ground truth: simulated DoRF brackets (half a code of noise) at two spacings, the test suite's
(8 exposures 1 stop apart) and the response experiment's (5 exposures 2 stops apart).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import irradiance
from irradiance import InputError, camera

from fitting import _debevec, _smoothness
from fitting.response import Prepared

FIXED_GRID = tuple(np.logspace(-3, 2, 11))


def _box(image, factor):
    h, w, c = image.shape
    x = np.asarray(image[: h // factor * factor, : w // factor * factor], np.float64)
    return x.reshape(h // factor, factor, w // factor, factor, c).mean(axis=(1, 3))


def _curve_error(curves, truth, stack, *, min_count=20, trim=2):
    """Gauge-free RMS of ĝ − g (ln) pooled over channels, codes seen ≥ 20 times, 2 end codes trimmed."""
    diffs = []
    for c in range(truth.channel_count):
        seen = np.bincount(stack.images[..., c].ravel(), minlength=truth.levels) >= min_count
        seen[:trim] = seen[truth.levels - trim:] = False
        diffs.append((curves[:, c] - truth.log_exposure[:, c])[seen])
    d = np.concatenate(diffs)
    return float(np.sqrt(np.mean((d - d.mean()) ** 2)))


def _errors(stack, truth, lams):
    prep = Prepared(stack, "all", 0, None, None)
    eqs = [prep.statistics(ch) for ch in range(prep.channel_count)]
    out = []
    for lam in lams:
        c = np.stack([_debevec.solve_normal(eq, prep.R, lam, prep.anchor) for eq in eqs], axis=1)
        out.append(_curve_error(prep.basis.matrix() @ c, truth, stack))
    return prep, out


def _suite_bracket(data_dir):
    # tests/test_recover_response.py's set-up: royal_esplanade ::4, 8 exposures 1 stop apart
    radiance = irradiance.read_hdr(data_dir / "equirect" / "royal_esplanade_1k.hdr")[::4, ::4]
    times = 2.0 ** np.arange(-4, 4) / np.median(radiance) / 8
    truth = irradiance.load_dorf()[80]
    return camera.simulate_bracket(radiance, times, truth, code_noise=0.5, seed=80), truth


def _experiment_bracket(data_dir):
    # experiments/response.py's first bracket: quarry_01 box ×8, 5 exposures 2 stops apart, DoRF 20
    radiance = _box(irradiance.read_hdr(data_dir / "equirect" / "quarry_01_1k.hdr"), 8)
    times = camera.bracket_times(center=1.0 / float(np.median(radiance)), stops=2.0, count=5)
    truth = irradiance.load_dorf()[20]
    return camera.simulate_bracket(radiance, times, truth, code_noise=0.5, seed=0), truth


@pytest.mark.parametrize("make", [_suite_bracket, _experiment_bracket], ids=["1-stop x8", "2-stop x5"])
def test_auto_smoothness_is_near_the_best_fixed_lambda(data_dir, make):
    stack, truth = make(data_dir)
    lam = _smoothness.auto_smoothness(np.log(stack.times))
    _, fixed = _errors(stack, truth, FIXED_GRID)
    _, (auto,) = _errors(stack, truth, [lam])
    # the brief's target: within 1.5x of the oracle λ of a half-decade grid (measured 1.08x and ~1.1x)
    assert auto <= 1.5 * min(fixed)
    # and far better than the old default where the spacing is wide (measured ~0.024 vs 0.098)
    if _smoothness.spacing_stops(np.log(stack.times)) > 1.5:
        _, (old,) = _errors(stack, truth, [0.03])
        assert auto < 0.5 * old


def test_auto_smoothness_rule_and_errors():
    t1 = np.log(2.0 ** np.arange(5))
    assert _smoothness.spacing_stops(t1) == pytest.approx(1.0)
    assert _smoothness.auto_smoothness(t1) == pytest.approx(_smoothness.REFERENCE_SMOOTHNESS)
    # λ ∝ s^6: two stops is 64 times one stop (module doc)
    assert _smoothness.auto_smoothness(2 * t1) == pytest.approx(64 * _smoothness.REFERENCE_SMOOTHNESS)
    # unsorted times and a repeated exposure: the median of the positive steps
    assert _smoothness.spacing_stops(t1[[3, 0, 1, 1, 2, 4]]) == pytest.approx(1.0)
    # clipped to the solver's well-conditioned range
    assert _smoothness.auto_smoothness(10 * t1) == _smoothness.SMOOTHNESS_RANGE[1]
    assert _smoothness.auto_smoothness(0.01 * t1) == _smoothness.SMOOTHNESS_RANGE[0]
    with pytest.raises(InputError, match="same"):
        _smoothness.auto_smoothness(np.log([0.1, 0.1, 0.1]))
    with pytest.raises(InputError, match="at least 2"):
        _smoothness.auto_smoothness([math.nan, 0.0])


def test_data_misfit_cannot_see_the_periodic_mode():
    """Why λ is not chosen from held-out residuals: with equal exposure ratios k, the curve
    g + p(g) with p of period ln k has exactly the data misfit of g, however large p is."""
    levels, k = 256, 4.0
    g = lambda c: 2.2 * np.log((c + 0.5) / levels)          # a gamma curve over continuous codes
    g_inv = lambda x: levels * np.exp(x / 2.2) - 0.5
    rng = np.random.default_rng(0)
    t = np.log(k) * np.arange(3)
    ln_e = rng.uniform(g(5.0), g(250.0) - t[-1], 2000)
    codes = g_inv(ln_e[:, None] + t[None, :])               # noise-free codes of 3 exposures

    def misfit(curve):
        y = curve(codes) - t[None, :]                       # per-pixel spread of ĝ(Z) − ln Δt
        return float(((y - y.mean(axis=1, keepdims=True)) ** 2).sum())

    def periodic(period):
        return lambda c: g(c) + 0.2 * np.sin(2 * np.pi * g(c) / period)

    z = np.arange(5, 251, dtype=float)
    error = np.sqrt(np.mean((periodic(np.log(k))(z) - g(z)) ** 2))
    assert error > 0.1                                       # a 0.14 ln RMS curve error ...
    # ... invisible to the data: float64 rounding only (measured 2e-27; terms are O(1))
    assert misfit(periodic(np.log(k))) < 1e-20
    assert misfit(periodic(0.7 * np.log(k))) > 10.0         # another period is seen at once (111)


def test_tolerant_choice_widens_the_one_se_rule():
    from fitting._selection import SELECTION_TOLERANCE, one_standard_error, tolerant_choice

    rows = [{"model": "emor", "complexity": 25, "cv_error": 1.00, "cv_se": 0.01},
            {"model": "polynomial", "complexity": 3, "cv_error": 1.25, "cv_se": 0.02},
            {"model": "gamma", "complexity": 1, "cv_error": 2.00, "cv_se": 0.05},
            {"model": "emor", "complexity": 2, "cv_error": math.inf, "cv_se": math.inf}]
    assert one_standard_error(rows)[1]["complexity"] == 25           # SE alone: the flexible model
    best, chosen, threshold = tolerant_choice(rows)
    assert best["complexity"] == 25 and threshold == pytest.approx(SELECTION_TOLERANCE)
    assert chosen["model"] == "polynomial"                            # 1.25 ≤ 1.3 × best
    rows[0]["cv_se"] = 1.5                                            # a wide SE still wins
    assert tolerant_choice(rows)[2] == pytest.approx(2.5) and tolerant_choice(rows)[1]["model"] == "gamma"


@pytest.mark.slow  # ~40 s of auto cross-validation plus six reference fits on 2 cores
def test_auto_is_near_the_oracle_on_a_two_stop_bracket(data_dir):
    import fitting

    stack, truth = _experiment_bracket(data_dir)
    err = lambda r: _curve_error(r.log_exposure, truth, stack)
    oracle = min(err(fitting.recover_response(stack, **kw)) for kw in (
        {"smoothness": 0.003}, {"smoothness": 0.03}, {"smoothness": 0.3}, {"model": "gamma"},
        {"model": "polynomial", "degree": 4}, {"model": "emor", "components": 5}))
    auto = fitting.recover_response(stack, model="auto")
    # the brief's target, on experiments/response.py's oracle set (measured: polynomial 4, 1.0x)
    assert err(auto) <= 1.5 * oracle
