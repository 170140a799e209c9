"""Failures found by ``python -m experiments stability`` (experiments/results/stability.md), as tests.

Each test asserts the behaviour the library should have; while a fix is
pending it may be marked ``xfail(strict=True)`` (its ``reason`` holds the fix),
so the test fails (XPASS) the moment the fix lands and the marker is deleted.
``MERGE_CLIPPED_NOISE_FIX`` landed in irradiance/merge.py (``_code_range``).
"""

from __future__ import annotations

import math

import numpy as np

import irradiance
from irradiance import camera

MERGE_CLIPPED_NOISE_FIX = (
    "irradiance.merge takes a clipped reading that noise moved to code 254 (or 1) as valid, even when told the "
    "noise (code_noise=0.5): a pixel saturated in every exposure merges up to 260x below the shortest "
    "exposure's lower bound, a black one 1000x above the longest exposure's upper bound, and the mask calls "
    "them usable. Fix in irradiance/merge.py (_code_range / merge): when code_noise > 0, default "
    "min_code = 1 + ceil(3*code_noise) and max_code = levels - 2 - ceil(3*code_noise) for every weighting "
    "(a reading within 3 sigma of an end code is censored, not a measurement)"
)


def _bracket(level: float):
    truth = irradiance.load_dorf(bit_depth=8)[80]
    times = camera.bracket_times(center=1 / 8, stops=2.0, count=5)
    radiance = np.full((16, 16, 3), level)
    # half a code of Gaussian noise, as every real camera has: some clipped readings become 254 (or 1)
    stack = camera.simulate_bracket(radiance, times, truth, code_noise=0.5, seed=0)
    return stack, truth, times


def test_merge_of_a_saturated_scene_with_noise_respects_the_lower_bound():
    stack, truth, times = _bracket(1e4)  # 1e4 × 1/32 s is far above the saturation exposure exp(g(255)) ≈ 2.7
    assert set(np.unique(stack.images).tolist()) <= {253, 254, 255}
    radiance, mask = irradiance.merge(stack, truth, code_noise=0.5, return_mask=True)
    lower_bound = math.exp(truth.log_exposure[-1, 0]) / times[0]
    # 10 %: a reading of 254 in the shortest exposure sits one code (< 1 %) below the bound
    assert radiance.min() >= 0.9 * lower_bound
    # a value far below the bound must not be called usable
    assert not np.any((radiance < 0.9 * lower_bound) & (mask == 0))


def test_merge_of_a_black_scene_with_noise_respects_the_upper_bound():
    stack, truth, times = _bracket(1e-6)  # 1e-6 × 2 s is far below the exposure of code 1
    assert set(np.unique(stack.images).tolist()) <= {0, 1, 2}
    radiance, mask = irradiance.merge(stack, truth, code_noise=0.5, return_mask=True)
    # a reading of code ≤ 2 (within 4σ of black) in the longest exposure bounds E from above; the shorter
    # exposures' 1s and 2s are noise on black and must not pull E up (now: up to 0.55, 1000x the bound)
    upper_bound = math.exp(truth.log_exposure[2, 0]) / times[-1]
    assert radiance.max() <= 1.1 * upper_bound  # 10 %: float32 and the bound's own rounding
