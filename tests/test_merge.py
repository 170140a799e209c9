"""irradiance.merge: agreement with a plain reference loop, recovery within the noise, clipped pixels, RAW."""

from __future__ import annotations

import numpy as np
import pytest

import irradiance
from irradiance import InputError, Response, Stack, camera, merge, merge_weights
from irradiance.merge import MASK_BLACK, MASK_CLIPPED_BOTH, MASK_SATURATED, MASK_VALID, _merge_codes, _tables


def reference_merge(stack: Stack, response: Response, weights: np.ndarray) -> np.ndarray:
    """Debevec & Malik (1997) Eq. 6, written as plainly as possible (log E; NaN where no weight)."""
    channels = np.arange(stack.shape[-1])
    g = response.log_exposure
    num = np.zeros(stack.shape)
    den = np.zeros(stack.shape)
    for z, log_t in zip(stack.images, stack.log_times):
        w = weights[z, channels]
        num += w * (g[z, channels] - log_t)
        den += w
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den


@pytest.fixture(scope="module")
def scene(data_dir) -> np.ndarray:
    """A real radiance map (Poly Haven quarry, 1024×512) subsampled to 256×128."""
    return irradiance.read_hdr(data_dir / "equirect" / "quarry_01_1k.hdr")[::4, ::4].astype(np.float64)


@pytest.mark.parametrize("weighting", ["hat", "gaussian", "noise"])
def test_merge_agrees_with_a_reference_loop(scene, weighting):
    response = Response.emor([0.4, -0.1, 0.05])
    times = camera.bracket_times(1 / 8, 2.0, 5)
    stack = camera.simulate_bracket(scene, times, response, code_noise=0.5, seed=4)
    radiance = merge(stack, response, weighting=weighting)
    expected = reference_merge(stack, response, merge_weights(response, weighting))
    usable = np.isfinite(expected)
    assert usable.mean() > 0.99
    assert radiance.dtype == np.float32 and radiance.shape == scene.shape
    assert radiance.flags.writeable  # handed back from XLA without a copy, but an ordinary array
    # float32 tables and sums: |ln E| ≲ 20, so ~1e-6 absolute error; 1e-5 leaves a margin
    np.testing.assert_allclose(np.log(radiance[usable]), expected[usable], atol=1e-5, rtol=0)


def _merge_at_offset(offset):
    rng = np.random.default_rng(7)
    n, h, w, c = 3, 7, 11, 3
    buffer = np.empty(n * h * w * c + 128, dtype=np.uint8)
    shift = (-buffer.ctypes.data) % 64 + offset
    images = buffer[shift:shift + n * h * w * c].reshape(n, h, w, c)
    images[...] = rng.integers(0, 256, size=images.shape)
    stack = Stack(images.copy(), [0.01, 0.04, 0.16])
    response = Response.srgb()
    weights = merge_weights(response, "hat")
    tables = _tables(stack, response, weights, 1, 254)
    radiance, mask = _merge_codes(images, tables, 1, 254, True)
    return stack, response, weights, radiance, mask


@pytest.mark.parametrize("offset", [0, 1, 5, 17, 48, 63])
def test_any_buffer_alignment_gives_the_same_bytes(offset):
    """Where the stack lies in memory changes nothing: every pixel goes through the same kernel (an
    unaligned stack is copied to an aligned buffer), so the result is the aligned one, bit for bit."""
    stack, response, weights, radiance, mask = _merge_at_offset(offset)
    expected = reference_merge(stack, response, weights)
    usable = np.isfinite(expected)
    np.testing.assert_allclose(np.log(radiance[usable]), expected[usable], atol=1e-5, rtol=0)
    assert np.array_equal(mask == MASK_VALID, usable)
    _, _, _, aligned, aligned_mask = _merge_at_offset(0)
    assert radiance.tobytes() == aligned.tobytes() and np.array_equal(mask, aligned_mask)


def test_merge_recovers_the_radiance_within_its_noise(scene):
    """Half a code of noise: the error of each pixel is predicted by first-order error propagation.

    Each exposure's code carries noise of variance σ² = 0.5² + 1/12 (code noise plus
    rounding), so g(Z_i) carries g'(z_i)² σ², and the merge's error has standard deviation
    s = sqrt(Σ w_i² g'(z_i)²) σ / Σ w_i, evaluated at the noise-free codes z_i.
    """
    response = Response.srgb()
    times = camera.bracket_times(1 / 8, 2.0, 5)
    stack = camera.simulate_bracket(scene, times, response, code_noise=0.5, seed=1)
    radiance, mask = merge(stack, response, return_mask=True)
    assert np.all(mask == MASK_VALID)  # this scene fits the bracket

    channels = np.arange(3)
    clean = np.stack([np.clip(np.floor(response.forward(np.log(scene * t)) + 0.5), 0, 255) for t in times])
    clean = clean.astype(int)
    w = merge_weights(response, "hat")[clean, channels]
    slope = np.gradient(response.log_exposure, axis=0)[clean, channels]
    predicted = np.sqrt(np.sum(w ** 2 * slope ** 2, axis=0) * (0.25 + 1 / 12)) / np.sum(w, axis=0)
    error = np.log(radiance) - np.log(scene)
    normalised = error / predicted
    # ~98k samples: the RMS of a unit-variance error is 1 ± 0.5 %; the linearisation (codes that
    # noise pushes across the usable range, curvature of g) adds a few %: measured 1.03
    assert 0.9 < np.sqrt(np.mean(normalised ** 2)) < 1.15
    # Bias: codes that noise pushes past the cut-offs (0 and 255) are dropped, so a pixel with an
    # exposure near black keeps only its upward-noised samples: measured +0.16 s overall (0.15 %
    # in radiance), while pixels with no exposure within 2 codes of a cut-off are unbiased (0.02)
    continuous = np.stack([response.forward(np.log(scene * t)) for t in times])
    near_cutoff = np.any((continuous < 3) | (continuous > 252), axis=0)
    assert abs(np.mean(normalised[~near_cutoff])) < 0.08
    assert abs(np.mean(normalised)) < 0.25
    assert np.median(np.abs(error)) < 0.015  # ≈ 0.9 % in radiance (measured 0.0091)


def test_saturated_and_black_everywhere_get_bounds_and_flags():
    response = Response.srgb()
    times = np.array([1 / 64, 1 / 16, 1 / 4])
    # pixel 0: far too bright for the shortest exposure; pixel 1: far too dark for the longest;
    # pixel 2: an ordinary mid-tone
    scene = np.array([[[1e6, 1e6, 1e6], [1e-6, 1e-6, 1e-6], [2.0, 3.0, 4.0]]])
    stack = camera.simulate_bracket(scene, times, response)
    assert np.all(stack.images[:, 0, 0] == 255) and np.all(stack.images[:, 0, 1] == 0)
    radiance, mask = merge(stack, response, return_mask=True)
    assert np.all(np.isfinite(radiance)) and np.all(radiance > 0)
    np.testing.assert_array_equal(mask[0, 0], MASK_SATURATED)
    np.testing.assert_array_equal(mask[0, 1], MASK_BLACK)
    np.testing.assert_array_equal(mask[0, 2], MASK_VALID)
    g = response.log_exposure
    # the bounds: shortest exposure at the saturation code, longest at the black code (half a code)
    np.testing.assert_allclose(np.log(radiance[0, 0]), g[255] - np.log(times[0]), atol=1e-5)
    np.testing.assert_allclose(np.log(radiance[0, 1]), g[0] - np.log(times[-1]), atol=1e-5)
    assert np.all(radiance[0, 0] <= scene[0, 0]) and np.all(radiance[0, 1] >= scene[0, 1])
    # the ordinary pixel is not disturbed by the fallback weights (within rounding to codes)
    np.testing.assert_allclose(radiance[0, 2], scene[0, 2], rtol=0.03)


def test_pixel_clipped_at_both_ends_is_flagged_and_finite():
    # black in the short and saturated in the long exposure: only possible with a huge gap
    stack = Stack(np.array([[[[0, 3, 100]]], [[[255, 255, 100]]]], dtype=np.uint8), [0.001, 10.0])
    radiance, mask = merge(stack, Response.srgb(), return_mask=True)
    assert list(mask[0, 0]) == [MASK_CLIPPED_BOTH, MASK_VALID, MASK_VALID]
    assert np.all(np.isfinite(radiance)) and np.all(radiance > 0)


def test_min_and_max_code_exclude_codes():
    response = Response.srgb()
    stack = Stack(np.array([[[[10, 200, 250]]], [[[40, 250, 254]]]], dtype=np.uint8), [0.01, 0.04])
    radiance, mask = merge(stack, response, min_code=20, max_code=240, return_mask=True)
    g = response.log_exposure[:, 0]
    # channel 0 only from exposure 1 (code 10 < 20), channel 1 only from exposure 0 (250 > 240)
    assert np.log(radiance[0, 0, 0]) == pytest.approx(g[40] - np.log(0.04), abs=1e-5)
    assert np.log(radiance[0, 0, 1]) == pytest.approx(g[200] - np.log(0.01), abs=1e-5)
    assert mask[0, 0, 2] == MASK_SATURATED


def test_sixteen_bit_stack_against_the_reference():
    response = Response.gamma(2.0, bit_depth=12)
    rng = np.random.default_rng(5)
    images = rng.integers(0, 4096, size=(4, 9, 13, 3)).astype(np.uint16)
    stack = Stack(images, [0.1, 0.2, 0.4, 0.8], bit_depth=12)
    radiance = merge(stack, response, weighting="gaussian")
    expected = reference_merge(stack, response, merge_weights(response, "gaussian"))
    np.testing.assert_allclose(np.log(radiance), expected, atol=1e-5, rtol=0)


def test_single_exposure_and_tiny_images():
    response = Response.srgb()
    one = Stack(np.array([[[[0, 128, 255]]]], dtype=np.uint8), [0.5])
    radiance, mask = merge(one, response, return_mask=True)
    assert list(mask[0, 0]) == [MASK_BLACK, MASK_VALID, MASK_SATURATED]
    np.testing.assert_allclose(np.log(radiance[0, 0]), response.log_exposure[[0, 128, 255], 0] - np.log(0.5),
                               atol=1e-6)


def test_one_channel_response_serves_every_channel():
    grey = Response.srgb(channels=1)
    stack = Stack(np.array([[[[50, 100, 150]]], [[[90, 180, 230]]]], dtype=np.uint8), [0.01, 0.03])
    np.testing.assert_allclose(merge(stack, grey), merge(stack, Response.srgb()), rtol=1e-6)


# --- RAW-like linear stacks ---------------------------------------------------------------
def test_linear_merge_recovers_radiance_within_shot_and_read_noise():
    full_well, read_noise = 10_000.0, 5.0
    rng = np.random.default_rng(9)
    scene = np.exp(rng.uniform(np.log(0.05), np.log(50.0), size=(64, 64, 3)))
    times = camera.bracket_times(1 / 16, 2.0, 4)
    stack = camera.simulate_raw_bracket(scene, times, full_well=full_well, read_noise=read_noise,
                                        bit_depth=14, seed=2)
    radiance, mask = merge(stack, full_well=full_well, read_noise=read_noise, return_mask=True)
    assert np.all(mask == MASK_VALID)
    # inverse-variance merge: Var[E] = 1 / Σ_i w_i, w_i = Δt_i² / Var[X_i] over unclipped exposures,
    # Var[X_i] = X_i/F + (σ_r/F)² (+ the ADC's 1/12 step², negligible at 14 bits)
    x = scene[None] * times[:, None, None, None]
    w = np.where(x < 0.98, times[:, None, None, None] ** 2 / (x / full_well + (read_noise / full_well) ** 2), 0)
    predicted = 1 / np.sqrt(w.sum(axis=0))
    normalised = (radiance - scene) / predicted
    # 12 288 samples: RMS 1 ± 0.64 % (1σ of a sample std), so ±4σ ≈ ±2.6 %, plus ~2 % for samples
    # near 0.98 that noise moves across the clipping level (ignored by the prediction); measured
    # 1.005–1.016 over seeds 2–4
    assert 0.95 < np.sqrt(np.mean(normalised ** 2)) < 1.05
    assert abs(np.mean(normalised)) < 0.05  # 4σ of the mean of 12 288 unit-variance samples is 0.036


def test_linear_merge_bounds_saturated_and_black_pixels():
    times = np.array([0.01, 0.1])
    scene = np.array([[[1e4, 1e4, 1e4], [0.0, 0.0, 0.0], [3.0, 3.0, 3.0]]])
    stack = camera.simulate_raw_bracket(scene, times, full_well=1e4, read_noise=3.0, seed=0)
    radiance, mask = merge(stack, full_well=1e4, read_noise=3.0, return_mask=True)
    assert np.all(np.isfinite(radiance)) and np.all(radiance > 0)
    assert list(mask[0, :, 0]) == [MASK_SATURATED, MASK_BLACK, MASK_VALID]
    assert radiance[0, 0, 0] == pytest.approx(1.0 / times[0], rel=1e-6)  # white in the shortest: lower bound
    assert radiance[0, 1, 0] == pytest.approx(3.0 / 1e4 / times[-1], rel=1e-6)  # one read σ, longest exposure
    assert radiance[0, 2, 0] == pytest.approx(3.0, rel=0.03)  # ~ 3000 electrons: shot noise 1.8 %


# --- bad input -------------------------------------------------------------------------------
def test_bad_inputs_raise_input_error_with_the_fix():
    stack = Stack(np.zeros((2, 4, 4, 3), dtype=np.uint8), [0.1, 0.2])
    with pytest.raises(InputError, match="response is 10-bit but the stack is 8-bit"):
        merge(stack, Response.linear(bit_depth=10))
    with pytest.raises(InputError, match=r"response has 2 channels \('C0', 'C1'\) but the stack has 3"):
        merge(stack, Response.linear(channels=2))
    with pytest.raises(InputError, match="merge needs the stack's response"):
        merge(stack)
    with pytest.raises(InputError, match="weighting='box'; choose 'hat', 'gaussian' or 'noise'"):
        merge(stack, Response.srgb(), weighting="box")
    with pytest.raises(InputError, match="min_code=200 > max_code=100"):
        merge(stack, Response.srgb(), min_code=200, max_code=100)
    with pytest.raises(InputError, match="beyond float32 range"):
        merge(stack.with_times([1e40, 2e40]), Response.srgb())
    raw = Stack(np.zeros((2, 4, 4, 3), dtype=np.float32), [0.1, 0.2], linear=True)
    with pytest.raises(InputError, match="stack is linear \\(RAW\\): merge it without a response"):
        merge(raw, Response.srgb())
    with pytest.raises(InputError, match="must be an irradiance.Stack"):
        merge(np.zeros((2, 4, 4, 3), dtype=np.uint8), Response.srgb())
