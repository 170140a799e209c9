"""Parametric response models (gamma, Mitsunaga–Nayar polynomial, inverse EMoR) and model='auto'."""

from __future__ import annotations

import math

import numpy as np
import pytest

import irradiance
from irradiance import Response, camera

import fitting
from fitting import _parametric

from test_recover_response import _curve_error, _radiance, _times


def test_least_squares_form_reproduces_the_quadratic(rng):
    """|A g − b|² equals (gᵀHg − 2hᵀg)/N up to a constant, for any g (PSD H with null vector 1)."""
    x = rng.normal(size=(30, 8))
    x -= x.mean(axis=1, keepdims=True)
    H = x.T @ x
    h = H @ rng.normal(size=8)
    A, b = _parametric.least_squares_form(H, h, 10.0)
    g1, g2 = rng.normal(size=8), rng.normal(size=8)
    q = lambda g: (g @ H @ g - 2 * h @ g) / 10.0
    r = lambda g: float(np.sum((A @ g - b) ** 2))
    assert r(g1) - r(g2) == pytest.approx(q(g1) - q(g2), rel=1e-9)  # float64 eigen-decomposition


def test_inverse_emor_basis_is_the_published_table():
    grid, g0, h = _parametric.inverse_emor()
    assert grid.shape == g0.shape == (1024,) and h.shape == (25, 1024)
    assert grid[0] == 0.0 and grid[-1] == pytest.approx(1.0)
    assert g0[0] == pytest.approx(0.0, abs=1e-6) and g0[-1] == pytest.approx(1.0, abs=1e-6)
    # principal components: orthogonal rows (to the precision of the printed table)
    gram = h @ h.T
    assert np.max(np.abs(gram - np.diag(np.diag(gram)))) < 1e-3 * np.max(np.diag(gram))


def test_parametric_models_recover_their_own_family(data_dir):
    radiance = _radiance(data_dir)
    stack = camera.simulate_bracket(radiance, _times(radiance), Response.gamma(1.8), code_noise=0.5)
    r = fitting.recover_response(stack, model="gamma")
    for ch in "RGB":
        assert abs(r.parameters["channels"][ch]["gamma"] - 1.8) < 0.01  # 8-bit quantisation
    coeffs = [0.0, 0.3, 0.9, -0.2]  # Mitsunaga–Nayar polynomial, Σ c = 1
    truth = Response.polynomial(coeffs)
    stack = camera.simulate_bracket(radiance, _times(radiance), truth, code_noise=0.5)
    r = fitting.recover_response(stack, model="polynomial", degree=3)
    np.testing.assert_allclose(r.parameters["channels"]["G"]["coefficients"], coeffs, atol=0.03)
    emor = fitting.recover_response(stack, model="emor", components=8)
    assert _curve_error(emor, truth, stack) < 0.05


def test_one_standard_error_rule():
    from fitting._selection import one_standard_error

    rows = [{"model": "gamma", "complexity": 1, "cv_error": 1.05, "cv_se": 0.02},
            {"model": "emor", "complexity": 25, "cv_error": 1.00, "cv_se": 0.06},
            {"model": "debevec", "complexity": 40, "cv_error": 1.20, "cv_se": 0.01},
            {"model": "emor", "complexity": 3, "cv_error": math.inf, "cv_se": math.inf}]
    best, chosen, threshold = one_standard_error(rows)
    assert best["complexity"] == 25 and threshold == pytest.approx(1.06)
    assert chosen["model"] == "gamma"  # within one SE of the best and simplest
    rows[0]["cv_error"] = 1.07
    assert one_standard_error(rows)[1]["complexity"] == 25


@pytest.mark.slow  # compiles three batched Levenberg–Marquardt solvers (~1–2 min on 2 cores)
def test_auto_prefers_simple_models_with_few_code_values():
    """A scene of six flat patches has few distinct codes: auto must not pick a big model."""
    patches = np.repeat(np.array([0.05, 0.13, 0.3, 0.45, 0.8, 1.7]), 40 * 40 // 6 + 1)[: 40 * 40]
    radiance = np.repeat(patches.reshape(40, 40)[..., None], 3, axis=2).astype(np.float32)
    stack = camera.simulate_bracket(radiance, [0.25, 0.5, 1.0, 2.0], Response.gamma(2.2),
                                    code_noise=0.5, seed=0)
    r = fitting.recover_response(stack, model="auto", folds=4)
    sel = r.diagnostics["model_selection"]
    assert len(sel["candidates"]) == 1 + 7 + 5 + 1  # gamma, 7 polynomial degrees, 5 EMoR K, Debevec at λ_auto
    assert math.isfinite(sel["best"]["cv_error"])  # failed candidates are reported as None
    assert sel["chosen"]["complexity"] <= 5
    assert not (r.model == "emor" and r.parameters["channels"]["G"]["components"] == 25)




def test_emor_on_memorial_converges_to_a_physical_curve(data_dir):
    # Memorial's usable codes stop at 21 (a pedestal below): without the monotonicity hinge, LM ran the
    # 5 EMoR coefficients of R and G off to ~1e13 (f⁻¹ < 0 below the usable range) and never converged
    stack = irradiance.load_stack(data_dir / "memorial")
    r = fitting.recover_response(stack, model="emor", components=5, samples=20000)
    assert r.model == "emor" and all(0 < n < 200 for n in r.diagnostics["solver_steps"].values())
    tables = _parametric.model_tables("emor", _parametric.brightness(np.arange(256), 256))
    for name in stack.channels:
        theta = np.asarray(r.parameters["channels"][name]["coefficients"])
        mask = _parametric.parameter_mask("emor", 5)
        f = _parametric._inverse_response("emor", np.pad(theta, (0, mask.size - theta.size)), mask, tables, xp=np)
        # the hinge is a soft penalty: what it leaves is small next to f⁻¹ ∈ [0, 1] (measured: f⁻¹ down to
        # −0.0027 at codes 0–6, below the usable range; the unconstrained fit reached −3.6e9)
        assert f.min() > -5e-3 and np.diff(f).min() > -5e-3
        lo, hi = r.diagnostics["code_range"][name]
        # g = ln f⁻¹ rises over the usable codes (to the hinge's softness: measured −5e-4 ln at worst)
        assert np.diff(r.log_exposure[lo:hi + 1, stack.channels.index(name)]).min() > -2e-3
