"""irradiance.camera: determinism, noise statistics in code units, clipping, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from irradiance import InputError, Response, Stack, camera


def _ramp(h: int = 200, w: int = 200) -> np.ndarray:
    """A smooth radiance ramp whose noise-free codes take every fractional position."""
    e = np.exp(np.linspace(np.log(0.2), np.log(3.0), h * w)).reshape(h, w, 1)
    return np.repeat(e, 3, axis=2)


def test_bracket_times():
    t = camera.bracket_times(1 / 60, 2.0, 5)
    np.testing.assert_allclose(t, np.array([1 / 16, 1 / 4, 1, 4, 16]) / 60, rtol=1e-15)
    assert camera.bracket_times(0.5, 1.0, 1).tolist() == [0.5]
    with pytest.raises(InputError, match="stops=0.0"):
        camera.bracket_times(1.0, 0.0, 3)
    with pytest.raises(InputError, match="center=-1.0"):
        camera.bracket_times(-1.0, 1.0, 3)


def test_same_seed_same_stack_and_other_seed_differs():
    radiance = _ramp(40, 50)
    times = camera.bracket_times(1 / 8, 1.0, 3)
    kwargs = dict(full_well=2000.0, read_noise=3.0, code_noise=0.5)
    a = camera.simulate_bracket(radiance, times, Response.srgb(), seed=11, **kwargs)
    b = camera.simulate_bracket(radiance, times, Response.srgb(), seed=11, **kwargs)
    c = camera.simulate_bracket(radiance, times, Response.srgb(), seed=12, **kwargs)
    assert isinstance(a, Stack) and a.images.dtype == np.uint8 and a.bit_depth == 8
    np.testing.assert_array_equal(a.images, b.images)
    assert not np.array_equal(a.images, c.images)
    np.testing.assert_array_equal(a.times, times)
    raw_a = camera.simulate_raw_bracket(radiance, times, seed=5)
    raw_b = camera.simulate_raw_bracket(radiance, times, seed=5)
    assert raw_a.linear and raw_a.images.dtype == np.float32
    np.testing.assert_array_equal(raw_a.images, raw_b.images)


def test_noise_free_codes_are_the_rounded_forward_response():
    response = Response.gamma(2.2)
    radiance = _ramp(30, 30)
    stack = camera.simulate_bracket(radiance, [0.5, 1.0], response)
    expected = np.clip(np.floor(response.forward(np.log(radiance * 0.5)) + 0.5), 0, 255)
    np.testing.assert_array_equal(stack.images[0], expected)


def test_half_a_code_of_noise_measures_as_requested():
    """code_noise=0.5: the quantised code minus the continuous code has variance 0.5² + 1/12."""
    response = Response.srgb()
    radiance = _ramp()
    stack = camera.simulate_bracket(radiance, [1.0], response, code_noise=0.5, seed=3)
    continuous = response.forward(np.log(radiance))
    inside = (continuous > 5) & (continuous < 250)  # away from clipping
    residual = stack.images[0][inside] - continuous[inside]
    n = residual.size
    expected = np.sqrt(0.25 + 1 / 12)  # Sheppard: rounding adds 1/12 (exact to ~1e-4 for σ = 0.5)
    # std of a sample std: σ/sqrt(2n) ≈ 0.1 % for n ≈ 1e5 → 5σ = 0.5 %; the mean: 5σ/sqrt(n)
    assert np.std(residual) == pytest.approx(expected, rel=0.005)
    assert abs(np.mean(residual)) < 5 * expected / np.sqrt(n)


def test_shot_and_read_noise_in_electrons():
    """Linear 16-bit camera with full_well = 65535 e⁻: one code per electron."""
    response = Response.linear(bit_depth=16)
    x_sat = np.exp(response.log_exposure[-1, 0])
    mean_electrons = 1000.0
    radiance = np.full((100, 100, 3), mean_electrons / 65535 * x_sat)
    shot = camera.simulate_bracket(radiance, [1.0], response, full_well=65535.0, seed=0)
    codes = shot.images[0].astype(np.float64)
    assert shot.images.dtype == np.uint16
    n = codes.size  # 30 000 samples
    # Poisson: mean = variance = 1000 e⁻ = 1000 codes (+ 1/12 from rounding). 5σ bounds:
    # mean ± 5·sqrt(1000/n); std ± 5·std/sqrt(2n)
    assert codes.mean() == pytest.approx(mean_electrons, abs=5 * np.sqrt(mean_electrons / n))
    expected_std = np.sqrt(mean_electrons + 1 / 12)
    assert codes.std() == pytest.approx(expected_std, rel=5 / np.sqrt(2 * n))
    both = camera.simulate_bracket(radiance, [1.0], response, full_well=65535.0, read_noise=20.0, seed=0)
    expected_std = np.sqrt(mean_electrons + 20.0 ** 2 + 1 / 12)
    assert both.images[0].std() == pytest.approx(expected_std, rel=5 / np.sqrt(2 * n))
    gaussian = camera.simulate_bracket(radiance, [1.0], response, full_well=65535.0, poisson=False, seed=0)
    assert gaussian.images[0].std() == pytest.approx(np.sqrt(mean_electrons + 1 / 12), rel=5 / np.sqrt(2 * n))


def test_clipping_at_both_ends():
    radiance = np.array([[[0.0, 1e-9, 1e9]]])
    stack = camera.simulate_bracket(radiance, [1.0], Response.srgb(), code_noise=3.0, seed=0)
    assert stack.images[0, 0, 0, 0] == 0 and stack.images[0, 0, 0, 2] == 255
    raw = camera.simulate_raw_bracket(np.array([[[0.0, 0.5, 5.0]]]), [1.0], read_noise=0.0, seed=0)
    assert raw.images[0, 0, 0, 0] == 0.0 and raw.images[0, 0, 0, 2] == 1.0
    # 5000 electrons quantised to 14 bits: within shot noise (sqrt(5000)/1e4 = 0.7 %) of 0.5
    assert raw.images[0, 0, 0, 1] == pytest.approx(0.5, abs=5 * 0.007)


def test_saturated_pixels_read_the_top_code_exactly():
    """A clipped highlight has no noise below white (the camera clips after its noise); just below
    saturation the noise stays, so the top codes are not contaminated by the saturated pixels."""
    response = Response.srgb()
    radiance = np.concatenate([np.full((50, 50, 3), 50.0), np.full((50, 50, 3), 0.97)], axis=0)
    stack = camera.simulate_bracket(radiance, [1.0], response, code_noise=1.0, seed=1)
    assert np.all(stack.images[0, :50] == 255)                  # 50× over white: every pixel reads 255
    near = stack.images[0, 50:].astype(np.float64)            # sRGB(0.97) = 251.1: noisy around it
    assert 0.8 < near.std() < 1.3 and near.max() <= 255 and near.min() < 250
    # a camera whose white level is above its clip: noise below white on the clipped highlight
    noisy = camera.simulate_bracket(radiance, [1.0], response, code_noise=1.0, noisy_clipping=True, seed=1)
    top = noisy.images[0, :50].astype(np.float64)
    assert 0.2 < np.mean(top < 255) < 0.5 and top.min() >= 250   # half the noise is clipped off above


def test_bad_inputs():
    good = np.ones((4, 4, 3))
    response = Response.srgb()
    with pytest.raises(InputError, match="radiance holds 1 non-finite value"):
        bad = good.copy()
        bad[0, 0, 0] = np.nan
        camera.simulate_bracket(bad, [1.0], response)
    with pytest.raises(InputError, match="radiance has negative values"):
        camera.simulate_bracket(-good, [1.0], response)
    with pytest.raises(InputError, match=r"times must be positive seconds; got \[0.1, -1.0\]"):
        camera.simulate_bracket(good, [0.1, -1.0], response)
    with pytest.raises(InputError, match="times must be positive"):
        camera.simulate_raw_bracket(good, [0.0])
    with pytest.raises(InputError, match="radiance has 3 channels but the response has 2"):
        camera.simulate_bracket(good, [1.0], Response.srgb(channels=2))
    with pytest.raises(InputError, match="bit_depth=10 but the response is 8-bit"):
        camera.simulate_bracket(good, [1.0], response, bit_depth=10)
    with pytest.raises(InputError, match="read_noise is in electrons: give full_well"):
        camera.simulate_bracket(good, [1.0], response, read_noise=2.0)
    with pytest.raises(InputError, match="code_noise=-0.5"):
        camera.simulate_bracket(good, [1.0], response, code_noise=-0.5)
