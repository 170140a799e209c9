"""Real SH: basis against closed forms and SciPy, projection, fits, windows, irradiance."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
from scipy.special import sph_harm_y

import fitting
from fitting import sh
from irradiance import InputError, probe


def gauss_sphere(n_theta, n_phi):
    """Gauss–Legendre in z × uniform in φ: exact for polynomials of degree < 2 n_theta, n_phi."""
    z, wz = np.polynomial.legendre.leggauss(n_theta)
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    s = np.sqrt(1 - zz**2)
    d = np.stack([s * np.cos(pp), s * np.sin(pp), zz], -1).reshape(-1, 3)
    w = (wz[:, None] * np.full(n_phi, 2 * np.pi / n_phi)[None]).ravel()
    return d, w


def test_basis_is_float32_and_orthonormal_to_order_20():
    assert not jax.config.jax_enable_x64  # the tests run as a user would
    d, w = gauss_sphere(24, 48)  # exact for the degree-40 products of order-20 pairs
    y = np.asarray(fitting.sh_basis(d.astype(np.float32), 20))
    assert y.dtype == np.float32 and y.shape == (len(d), 441)
    gram = (y.astype(np.float64) * w[:, None]).T @ y
    # float32 basis values (~1e-7 relative) summed over 1152 nodes: ~1e-6; the issue asks 1e-4.
    assert np.abs(gram - np.eye(441)).max() < 1e-4


def test_low_bands_match_closed_forms():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    x, y, z = d.T
    got = np.asarray(fitting.sh_basis(d.astype(np.float32), 2))
    expected = np.stack([
        np.full_like(x, 0.282095), 0.488603 * y, 0.488603 * z, 0.488603 * x,
        1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z * z - 1), 1.092548 * x * z,
        0.546274 * (x * x - y * y),
    ], -1)
    # Six-digit constants: 1e-6 relative, plus float32 rounding.
    np.testing.assert_allclose(got, expected, atol=3e-6)


def test_matches_scipy_to_order_20():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    got = np.asarray(fitting.sh_basis(d.astype(np.float32), 20))
    theta = np.arccos(np.clip(d[:, 2], -1, 1))
    phi = np.arctan2(d[:, 1], d[:, 0])
    worst = 0.0
    for l in range(21):
        for m in range(-l, l + 1):
            c = sph_harm_y(l, abs(m), theta, phi)  # includes the Condon–Shortley (−1)^m
            ref = c.real if m == 0 else math.sqrt(2) * (-1) ** m * (c.real if m > 0 else c.imag)
            worst = max(worst, np.abs(got[:, l * (l + 1) + m] - ref).max())
    # |Y| ≤ √((2l+1)/4π) ≈ 1.8 at l = 20; float32 recurrence: ~1e-5 observed (5 ulp of 1.8).
    assert worst < 5e-5


def test_project_sh_recovers_known_coefficients():
    rng = np.random.default_rng(2)
    coeffs = rng.normal(size=(16, 3))
    coeffs[0] += 5
    h, w = 64, 128
    d = probe.directions(h, w).reshape(-1, 3)
    image = fitting.eval_sh(coeffs, d).reshape(h, w, 3)
    got = fitting.project_sh(image, 3)
    # Midpoint quadrature on a 64×128 lat-long of a degree-3 function: error ~(π/64)² · 1e-2.
    np.testing.assert_allclose(got, coeffs, atol=2e-3)
    assert got.shape == (16, 3)


def test_separable_latlong_projection_equals_the_plain_sum():
    rng = np.random.default_rng(7)
    image = rng.gamma(0.5, size=(32, 64, 3)).astype(np.float32)
    image[5, 40] = 500.0  # a sun: every band matters
    d = probe.directions(32, 64).reshape(-1, 3)
    weighted = image.reshape(-1, 3).astype(np.float64) * probe.solid_angle(32, 64).reshape(-1, 1)
    for order in (0, 3, 12):
        plain = sh.project_weighted(d, weighted, order)  # Σ_i Y_k(ω_i) L_i Ω_i, block by block
        # Same quadrature summed in another order, both float32: agreement to ~1e-6 of the largest.
        np.testing.assert_allclose(fitting.project_sh(image, order), plain, atol=3e-6 * np.abs(plain).max())


def test_separable_latlong_evaluation_equals_eval_sh_at_the_pixel_directions():
    """eval_sh_latlong (the separable sums run backwards) is eval_sh at probe.directions, to float32
    rounding, at every order the fits use and down to a one-row map; 1-D coefficients give (H, 2H)."""
    rng = np.random.default_rng(11)
    for order in (0, 1, 2, 5, 16):
        coeffs = rng.normal(size=((order + 1) ** 2, 3))
        for height in (1, 9, 64):
            plain = fitting.eval_sh(coeffs, probe.directions(height, 2 * height).reshape(-1, 3))
            got = fitting.eval_sh_latlong(coeffs, height)
            assert got.shape == (height, 2 * height, 3) and got.dtype == np.float32
            np.testing.assert_allclose(got.reshape(-1, 3), plain, atol=3e-6 * np.abs(plain).max())
    # One channel alone against the same channel of three: float32 sums in another order (XLA
    # vectorises a (N,) and an (N, 3) layout differently), so a few ulps of the largest value.
    single = fitting.eval_sh_latlong(coeffs[:, 1], 8)
    three = fitting.eval_sh_latlong(coeffs, 8)[..., 1]
    np.testing.assert_allclose(single, three, rtol=0, atol=3e-6 * np.abs(three).max())
    for bad, message in ((0, "positive whole number"), (2.5, "positive whole number"), (True, "positive whole")):
        with pytest.raises(InputError, match=message):
            fitting.eval_sh_latlong(coeffs, bad)
    with pytest.raises(InputError, match="coefficients"):
        fitting.eval_sh_latlong(np.full((9, 3), np.nan), 8)
    with pytest.raises(InputError):
        fitting.eval_sh_latlong(np.ones((8, 3)), 8)  # not a square number of coefficients


@pytest.mark.parametrize("mapping,shape", [("cube", (32, 32)), ("angular", (128, 128)), ("cross_horizontal", (96, 128))])
def test_project_sh_any_mapping(mapping, shape):
    coeffs = np.zeros((9, 1))
    coeffs[0], coeffs[2], coeffs[6] = 3.0, 1.0, 0.5
    d = probe.directions(*shape, mapping)
    image = fitting.eval_sh(coeffs, d.reshape(-1, 3)).reshape(*d.shape[:-1], 1)
    got = fitting.project_sh(image, 2, mapping)
    # Exact solid angles; the midpoint rule over the pixels leaves ~1e-3 at these sizes.
    np.testing.assert_allclose(got[:, 0], coeffs[:, 0], atol=5e-3)


def test_irradiance_coefficients_closed_form():
    a = fitting.clamped_cosine_coefficients(8)
    np.testing.assert_allclose(a[:5], [math.pi, 2 * math.pi / 3, math.pi / 4, 0, -math.pi / 24], rtol=1e-14)
    assert a[5] == 0 and a[7] == 0
    np.testing.assert_allclose(a[6], math.pi / 64, rtol=1e-14)
    # Against numerical Legendre projection of max(0, cos): Â_l = 2π ∫ max(0, t) P_l(t) dt.
    t, wt = np.polynomial.legendre.leggauss(200)
    t, wt = (t + 1) / 2, wt / 2  # [0, 1]
    for l in range(9):
        pl = np.polynomial.legendre.Legendre.basis(l)(t)
        np.testing.assert_allclose(a[l], 2 * np.pi * np.sum(wt * t * pl), atol=1e-13)


def test_irradiance_of_a_point_light_matches_the_cosine_law():
    # A delta light of power 1 from s has L_k = Y_k(s); its irradiance is max(0, n·s).
    s = np.array([[0.3, 0.8, -0.52]])
    s /= np.linalg.norm(s)
    coeffs = np.asarray(fitting.sh_basis(s.astype(np.float32), 20)).T.astype(np.float64)
    e = fitting.irradiance_sh(coeffs)
    rng = np.random.default_rng(3)
    n = rng.normal(size=(400, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    got = fitting.eval_sh(e, n)[:, 0]
    cos = n @ s[0]
    away = np.abs(cos) > 0.2  # the truncated series converges slowly only near the terminator
    # Truncation at l = 20: Â_l ~ l^(-5/2) → remainder ~ 1e-3 away from the kink.
    np.testing.assert_allclose(got[away], np.maximum(cos[away], 0), atol=3e-3)


def test_fit_sh_full_sphere_equals_projection():
    d = probe.directions(32, 64).reshape(-1, 3)
    omega = probe.solid_angle(32, 64).ravel()
    rng = np.random.default_rng(4)
    truth = rng.normal(size=(25, 2))
    values = fitting.eval_sh(truth, d)
    got = fitting.fit_sh(d, values, 4, weights=omega)
    # Exact least squares of an order-4 function (float32 samples): ~1e-6.
    np.testing.assert_allclose(got, truth, atol=1e-4)
    assert got.dtype == np.float64


def test_fit_sh_from_one_hemisphere_needs_and_accepts_regularisation():
    rng = np.random.default_rng(5)
    d = rng.normal(size=(3000, 3))
    d[:, 1] = np.abs(d[:, 1])  # upper hemisphere only
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    truth = np.zeros((9, 3))
    truth[0] = 2.0
    truth[2] = 0.7  # Y_10 ∝ z
    values = fitting.eval_sh(truth, d)
    exact = fitting.fit_sh(d, values, 2)
    np.testing.assert_allclose(exact, truth, atol=1e-3)  # noise-free order-2 data: identifiable
    with pytest.raises(InputError, match="regularization"):
        fitting.fit_sh(d[:10], values[:10], 6)  # 10 samples, 49 unknowns
    reg = fitting.fit_sh(d[:10], values[:10], 6, regularization=1e-3, laplacian_power=2)
    assert np.all(np.isfinite(reg))
    # The Laplacian-power penalty damps the high bands it cannot see.
    assert np.abs(reg[36:]).max() < np.abs(reg[:4]).max()


def test_fit_sh_tikhonov_shrinks_towards_zero():
    d = probe.directions(16, 32).reshape(-1, 3)
    values = np.ones((len(d), 1))
    small = fitting.fit_sh(d, values, 2, regularization=0.0)
    large = fitting.fit_sh(d, values, 2, regularization=1e4)
    assert abs(small[0, 0] - math.sqrt(4 * math.pi)) < 1e-3 * math.sqrt(4 * math.pi)
    assert 0 < large[0, 0] < 0.1 * small[0, 0]


def _point_light_irradiance_coeffs(order):
    s = np.array([[0.0, 1.0, 0.0]], np.float32)
    return np.asarray(fitting.sh_basis(s, order)).T.astype(np.float64)


def test_windows_and_deringing():
    coeffs = _point_light_irradiance_coeffs(2)
    n = sh.fibonacci_directions(20000)
    raw = fitting.eval_sh(fitting.irradiance_sh(coeffs), n)
    assert raw.min() < -0.01 * raw.mean()  # order-2 irradiance of a delta has a negative lobe (−0.04)
    some = np.random.default_rng(6).uniform(1, 2, size=(9, 3))
    hann = fitting.window_sh(some, "hann")
    np.testing.assert_allclose(hann[0], some[0])  # w_0 = 1
    np.testing.assert_allclose(hann[1:4] / some[1:4], 0.5 * (1 + math.cos(math.pi / 3)))
    lanczos = fitting.window_sh(some, "lanczos")
    np.testing.assert_allclose(lanczos[4:] / some[4:], np.sinc(2 / 3))
    dering, factors, lam = fitting.window_sh(coeffs, "dering", target="irradiance", return_factors=True)
    assert lam > 0 and factors[0] == 1 and np.all(np.diff(factors) < 0)
    windowed = fitting.eval_sh(fitting.irradiance_sh(dering), n)  # 20000 directions, not the 8192 it used
    assert windowed.min() > -1e-4 * windowed.mean()  # no negative lobe left (float32 rounding)
    # The smallest λ that does it: a tenth less leaves a negative lobe.
    weaker = coeffs * (1 / (1 + 0.5 * lam * (sh.band_of_index(2) * (sh.band_of_index(2) + 1)) ** 2))[:, None]
    assert fitting.eval_sh(fitting.irradiance_sh(weaker), n).min() < 0


def test_dering_radiance_of_a_point_light_at_order_8():
    coeffs = _point_light_irradiance_coeffs(8)
    out = fitting.window_sh(coeffs, "dering")
    values = fitting.eval_sh(out, sh.fibonacci_directions(30000))
    assert values.min() > -1e-3 * values.max()  # rounding-level dips between check points only


def test_errors():
    with pytest.raises(InputError, match="order"):
        fitting.sh_basis(np.zeros((2, 3)), -1)
    with pytest.raises(InputError, match=r"\(L\+1\)²"):
        fitting.eval_sh(np.zeros((5, 3)), np.zeros((2, 3)))
    with pytest.raises(InputError, match="window"):
        fitting.window_sh(np.zeros((4, 3)), "gauss")
    with pytest.raises(InputError, match="unit vectors"):
        fitting.fit_sh(np.ones((20, 3)), np.ones((20, 3)), 1)
    with pytest.raises(InputError, match="non-finite"):
        fitting.fit_sh(np.tile([[0.0, 1, 0]], (4, 1)), np.array([[np.nan]] * 4), 0)
    with pytest.raises(InputError, match="width = 2"):
        fitting.project_sh(np.ones((8, 8, 3)), 2)


def test_basis_array_is_the_basis_at_its_order_from_two_programs_per_size_class():
    """basis_array slices a bucketed evaluation (order 4 or 16, rows padded): the values of sh_basis at
    the order asked for, and every order and size up to 2048 directions shares two compiled programs."""
    rng = np.random.default_rng(3)
    sizes = (1, 100, 512, 1668, 2048, 9000)
    dirs = {n: (lambda v: v / np.linalg.norm(v, axis=1, keepdims=True))(rng.normal(size=(n, 3))) for n in sizes}
    for n in sizes[:5]:
        for order in (0, 1, 2, 4, 16):
            got = sh.basis_array(dirs[n], order)
            with jax.enable_x64(True):
                want = np.asarray(sh._basis_jit(jax.device_put(dirs[n]), order), np.float64)
            assert got.shape == (n, (order + 1) ** 2) and got.dtype == np.float64
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    before = sh._basis_jit._cache_size()
    for n in sizes[:5]:
        for order in (3, 5, 6, 8):
            sh.basis_array(dirs[n], order)
    assert sh._basis_jit._cache_size() == before            # no new program for new orders or sizes
    big = sh.basis_array(dirs[9000], 3)                      # above the bucket: evaluated as asked
    assert big.shape == (9000, 16)
    with pytest.raises(InputError, match="expected"):
        sh.basis_array(np.zeros((4, 2)), 2)
