"""fitting._consistency: per-code residual bias, the merge's code range, self-consistency.

Ground truth: brackets simulated through the measured DoRF curve 80 over a real HDRI
(quarry_01, which has clipped sun and deep shadow), where the true radiance is known.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import fitting
import irradiance
from fitting import _consistency
from irradiance import InputError, camera


@pytest.fixture(scope="module")
def noisy(data_dir):
    radiance = irradiance.read_hdr(data_dir / "equirect" / "quarry_01_1k.hdr")[::8, ::8]
    truth = irradiance.load_dorf(bit_depth=8)[80]
    times = camera.bracket_times(center=1.0 / float(np.median(radiance)), stops=1.0, count=7)
    # a camera whose clipped highlights read noisy (its white level above the sensor's clip): saturated
    # readings spread 2 codes below 255 and bias the top codes, the case the merge's range trims
    stack = camera.simulate_bracket(radiance, times, truth, code_noise=2.0, noisy_clipping=True, seed=1)
    response = fitting.recover_response(stack)
    return radiance, truth, stack, response


def _log_error(estimate, radiance, truth, stack):
    _, mask = irradiance.merge(stack, truth, return_mask=True)
    ok = np.all(mask == 0, axis=-1)
    d = (np.log(estimate) - np.log(radiance))[ok]
    d -= np.median(d)   # the curve's gauge: only the shape of E is compared
    return float(np.sqrt(np.mean(d * d)))


def test_code_bias_is_the_per_code_median(noisy):
    _, _, stack, response = noisy
    lo, hi = _consistency.calibrated_code_range(response)
    radiance = irradiance.merge(stack, response, min_code=lo, max_code=hi)
    bias = _consistency.code_bias(stack, response, radiance, lo, hi, min_count=50)
    n = stack.count
    for ch in range(3):
        z = stack.images[..., ch].reshape(n, -1)
        r = (response.log_exposure[:, ch][z] - stack.log_times[:, None]
             - np.log(radiance[..., ch].astype(np.float64).reshape(1, -1))) / math.log(2.0)
        for code in (lo, 60, 128, 200, hi):
            sel = r[z == code]
            if sel.size < 50:
                assert np.isnan(bias[code, ch])
                continue
            # one histogram bin is 4/1024 stops wide; the reported centre is that of the bin holding
            # the (lower) middle value
            lower_middle = np.sort(sel)[(sel.size - 1) // 2]
            assert abs(bias[code, ch] - lower_middle) <= 2.0 / 1024 + 1e-9
        assert np.all(np.isnan(bias[:lo, ch])) and np.all(np.isnan(bias[hi + 1:, ch]))


def test_consistent_range_trims_noisy_clipping_and_improves_the_merge(noisy):
    radiance, truth, stack, response = noisy
    lo, hi = _consistency.calibrated_code_range(response)
    wide = irradiance.merge(stack, response, min_code=lo, max_code=hi)
    merged, info = _consistency.merge_bracket(stack, response)
    lo2, hi2 = info["merge_code_range"]
    assert info["calibrated_code_range"] == [lo, hi]
    assert lo <= lo2 < 128 < hi2 <= hi and (lo2, hi2) != (lo, hi)
    # 2 codes of noise spread saturated readings below 255: the top codes are biased and dropped
    assert hi2 < 250
    before, after = _log_error(wide, radiance, truth, stack), _log_error(merged, radiance, truth, stack)
    # measured at this size 0.063 -> 0.055 ln RMS (at 4x the pixels 0.071 -> 0.054)
    assert after < 0.92 * before
    # and the merge's residual is consistent over its range: every judged code within the tolerance
    bias = _consistency.code_bias(stack, response, merged, lo2, hi2)
    assert np.nanmax(np.abs(bias[lo2:hi2 + 1])) <= _consistency.DEFAULT_TOLERANCE + 0.05


def test_noise_free_bracket_keeps_its_range(data_dir):
    radiance = irradiance.read_hdr(data_dir / "equirect" / "quarry_01_1k.hdr")[::8, ::8]
    truth = irradiance.load_dorf(bit_depth=8)[80]
    times = camera.bracket_times(center=1.0 / float(np.median(radiance)), stops=1.0, count=7)
    stack = camera.simulate_bracket(radiance, times, truth, seed=1)   # quantisation only
    response = fitting.recover_response(stack)
    lo, hi = _consistency.calibrated_code_range(response)
    _, info = _consistency.merge_bracket(stack, response)
    assert info["merge_code_range"] == [lo, hi]


def test_merge_bracket_options_and_errors(noisy):
    _, _, stack, response = noisy
    lo, hi = _consistency.calibrated_code_range(response)
    merged, info = _consistency.merge_bracket(stack, response, tolerance=None)
    assert info["merge_code_range"] == [lo, hi]
    np.testing.assert_array_equal(merged, irradiance.merge(stack, response, min_code=lo, max_code=hi))
    with pytest.raises(InputError, match="tolerance"):
        _consistency.merge_bracket(stack, response, tolerance=0.0)
    # a saved range is what calibrated_code_range returns (the merge CLI reads it back)
    saved = irradiance.Response(response.log_exposure, 8, response.channels, "debevec",
                                diagnostics={**response.diagnostics, "merge_code_range": [30, 220]})
    assert _consistency.calibrated_code_range(saved) == (30, 220)


def test_a_curve_that_disagrees_near_mid_grey_keeps_the_calibrated_range(noisy):
    _, _, stack, response = noisy
    lo, hi = _consistency.calibrated_code_range(response)
    # a curve off by 0.2 ln in a band round mid-grey (a mismatched response): its own residuals fail there
    g = response.log_exposure.copy()
    g[100:160] += 0.2
    g -= g[128]
    wrong = irradiance.Response(g, 8, response.channels, "debevec", diagnostics=response.diagnostics)
    merged, info = _consistency.merge_bracket(stack, wrong)
    assert info["merge_code_range"] == [lo, hi]
    assert "disagrees with this bracket" in info["note"] and "samples='all'" in info["note"]
    np.testing.assert_array_equal(merged, irradiance.merge(stack, wrong, min_code=lo, max_code=hi))
