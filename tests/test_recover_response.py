"""fitting.recover_response: exactness of the eliminated solve, ground truth on simulated DoRF
brackets, differentiability, precision, sampling, selection, refinement and errors.

Tests run with JAX's default float32; the solver must still give float64 answers.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import irradiance
from irradiance import InputError, Response, Stack, camera

import fitting
from fitting import _debevec, _knots


def _radiance(data_dir, name="royal_esplanade_1k.hdr", step=8):
    return irradiance.read_hdr(data_dir / "equirect" / name)[::step, ::step]


def _times(radiance, count=8):
    # one stop apart, centred so the median pixel is mid-grey in the middle exposure
    return 2.0 ** np.arange(-count // 2, count - count // 2) / np.median(radiance) / 8


def _curve_error(response, truth, stack, *, min_count=20, trim=2, max_step=None):
    """Max over channels of the RMS of g − g_true (best constant offset) over the observed codes.

    Observed: codes seen at least ``min_count`` times in the bracket (rarer codes are set by the
    smoothness term, not by data); the ``trim`` end codes on each side are left out because
    half a code of noise clipped at 0 and 255 biases them for any estimator. With ``max_step``,
    only *resolvable* codes count: those where the true curve changes by less than ``max_step``
    (ln units) per code (see :data:`RESOLVABLE_STEP`).
    """
    worst = 0.0
    for c in range(truth.channel_count):
        count = np.bincount(stack.images[..., c].ravel(), minlength=truth.levels)
        seen = count >= min_count
        if max_step is not None:
            seen &= np.abs(np.gradient(truth.log_exposure[:, c])) < max_step
        seen[:trim] = seen[truth.levels - trim:] = False
        d = (response.log_exposure - truth.log_exposure)[seen, c]
        worst = max(worst, float(np.sqrt(np.mean((d - d.mean()) ** 2))))
    return worst


#: Codes where one code step of the true curve spans ≥ 0.2 ln (20 % of exposure) are beyond what
#: 8-bit codes resolve: there even an oracle that knows every pixel's true exposure X, taking
#: g(z) = E[ln X | Z = z], is off by 0.12–0.18 ln (quarry_01, codes 2–3 of DoRF curves 0 and 160,
#: steps 0.29–0.41 ln per code), so no estimator from codes meets 0.02 there. This leaves out
#: 6–15 of ~250 observed codes per case (the steep toes) and nothing else.
RESOLVABLE_STEP = 0.2


def test_eliminated_solve_equals_dense_least_squares(rng):
    """The Schur-eliminated Cholesky solve equals lstsq of the full stacked system (g and ln E)."""
    levels, p, j = 16, 40, 4
    ln_e = rng.uniform(-3, 0.5, p)
    t = np.log([0.25, 0.5, 1.0, 2.0])
    z = np.clip(np.round((levels - 1) * np.exp((ln_e[:, None] + t) / 2.2)), 0, levels - 1).astype(int)
    omega = _debevec.hat_weight(np, z.astype(float), levels) ** 2
    basis = _knots.Basis("code", levels, levels)
    idx, val = basis.entries(z)
    eq = _debevec.assemble(idx.astype(np.int32), val, omega, t, levels)
    R = basis.smoothness_operator(lambda u: _debevec.hat_weight(np, u, levels))
    anchor = np.eye(levels)[levels // 2]
    lam = 0.1
    c = _debevec.solve_normal(eq, R, lam, anchor)
    n = np.count_nonzero(omega)
    rows, rhs = [], []
    for i in range(p):
        for k in range(j):
            row = np.zeros(levels + p)
            row[z[i, k]], row[levels + i] = 1.0, -1.0
            rows.append(row * math.sqrt(omega[i, k] / n))
            rhs.append(t[k] * math.sqrt(omega[i, k] / n))
    ev, vec = np.linalg.eigh(R)
    for k in range(levels):
        row = np.zeros(levels + p)
        row[:levels] = math.sqrt(lam * max(ev[k], 0.0)) * vec[:, k]
        rows.append(row)
        rhs.append(0.0)
    row = np.zeros(levels + p)
    row[levels // 2] = 1e3
    rows.append(row)
    rhs.append(0.0)
    dense = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0][:levels]
    # float64 assembly and solve against float64 lstsq (condition ~1e4 here): agreement ~1e-12
    np.testing.assert_allclose(c, dense, atol=1e-8)


@pytest.mark.parametrize("kind", ["code", "linear", "cubic"])
def test_numpy_assembly_equals_jax_pair_form(rng, kind):
    """The NumPy assembly (runs of weighted exposures, bincount) equals the JAX pair form in float64."""
    levels, p, j = 64, 300, 6
    ln_e = rng.uniform(-4, 1.5, p)
    t = np.log(2.0 ** np.arange(j) / 8)
    z = np.clip(np.round((levels - 1) * np.exp((ln_e[:, None] + t) / 2.2) + rng.normal(0, 1, (p, j))),
                0, levels - 1).astype(np.uint8)
    omega = _debevec.hat_weight(np, z.astype(float), levels) ** 2
    omega[rng.random((p, j)) < 0.1] = 0.0  # holes: runs that are not contiguous
    basis = _knots.Basis(kind, levels, levels if kind == "code" else 12)
    idx, val = basis.entries(z)
    eq = _debevec.assemble(idx.astype(np.int32), val, omega, t, basis.size)
    with jax.enable_x64(True):
        H, h, k = _debevec._pair_sums(jnp.asarray(idx, jnp.int32), jnp.asarray(val, jnp.float64),
                                      jnp.asarray(omega), jnp.asarray(t), basis.size)
        H, h, k = 0.5 * (np.asarray(H) + np.asarray(H).T), np.asarray(h), float(k)
    scale = np.abs(H).max()
    # same sums in another order, float64: differences at rounding level (~1e-15 relative)
    np.testing.assert_allclose(eq.H, H, atol=1e-12 * scale)
    np.testing.assert_allclose(eq.h, h, atol=1e-12 * np.abs(h).max())
    assert eq.kappa == pytest.approx(k, rel=1e-12)
    if kind == "code":
        table = _debevec.hat_weight(np, np.arange(levels, dtype=float), levels) ** 2
        fast, _ = _debevec.assemble_codes(z, table, np.ones(p, bool), t)
        usable = (table[z] > 0).sum(axis=1) >= 2
        eq2 = _debevec.assemble(z[:, :, None], None, table[z] * usable[:, None], t, levels)
        np.testing.assert_allclose(fast.H, eq2.H, atol=1e-12 * scale)
        np.testing.assert_allclose(fast.h, eq2.h, atol=1e-12 * np.abs(h).max())
        assert fast.H @ np.ones(levels) == pytest.approx(np.zeros(levels), abs=1e-12 * scale)


def _dorf_case(data_dir, hdr, curve):
    truth = irradiance.load_dorf()[curve]
    radiance = _radiance(data_dir, hdr, step=4)
    stack = camera.simulate_bracket(radiance, _times(radiance), truth, code_noise=0.5, seed=curve)
    response = fitting.recover_response(stack)
    assert response.log_exposure[128].tolist() == [0.0, 0.0, 0.0]  # anchor exact
    return _curve_error(response, truth, stack, max_step=RESOLVABLE_STEP)


def test_dorf_ground_truth_fast(data_dir):
    """A measured DoRF curve, simulated 8-bit bracket with half a code of noise: ≤ 0.02 ln RMS
    over the observed, resolvable codes (:data:`RESOLVABLE_STEP`)."""
    assert _dorf_case(data_dir, "royal_esplanade_1k.hdr", 80) <= 0.02  # the accuracy target


@pytest.mark.slow
@pytest.mark.parametrize("hdr", ["royal_esplanade_1k.hdr", "quarry_01_1k.hdr"])
@pytest.mark.parametrize("curve", [0, 80, 160])
def test_dorf_ground_truth(data_dir, hdr, curve):
    assert _dorf_case(data_dir, hdr, curve) <= 0.02  # the accuracy target


def test_result_is_float64_and_same_under_x64(data_dir):
    radiance = _radiance(data_dir)
    stack = camera.simulate_bracket(radiance, _times(radiance), Response.gamma(2.2), code_noise=0.5)
    a = fitting.recover_response(stack)
    with jax.enable_x64(True):
        b = fitting.recover_response(stack)
    assert a.log_exposure.dtype == np.float64
    np.testing.assert_allclose(a.log_exposure, b.log_exposure, atol=1e-10)  # same float64 solve


@pytest.mark.parametrize("lam", [1e-3, 1e-1, 1e1, 1e4])
def test_smoothness_range_is_stable(data_dir, lam):
    radiance = _radiance(data_dir)
    truth = Response.gamma(2.2)
    stack = camera.simulate_bracket(radiance, _times(radiance), truth, code_noise=0.5)
    r = fitting.recover_response(stack, smoothness=lam)
    assert np.all(np.isfinite(r.log_exposure))
    cond = max(r.diagnostics["condition_number"].values())
    assert cond < 1e13  # float64 keeps ≥ 3 digits
    # even λ = 1e4 (nearly a straight line in the weighted sense) stays a sane curve
    mid = slice(60, 200)
    d = (r.log_exposure - truth.log_exposure)[mid, 1]
    assert np.sqrt(np.mean((d - d.mean()) ** 2)) < (0.02 if lam <= 10 else 0.3)


def test_diagnostics_and_sampling_are_deterministic(data_dir):
    radiance = _radiance(data_dir)
    stack = camera.simulate_bracket(radiance, _times(radiance), Response.srgb(), code_noise=0.5)
    a = fitting.recover_response(stack, samples=500, seed=3)
    b = fitting.recover_response(stack, samples=500, seed=3)
    c = fitting.recover_response(stack, samples=500, seed=4)
    assert a.log_exposure.tolist() == b.log_exposure.tolist()
    assert a.log_exposure.tolist() != c.log_exposure.tolist()
    d = a.diagnostics
    assert d["pixels_used"] == 500 and d["pixels_total"] == radiance.shape[0] * radiance.shape[1]
    assert set(d["residuals"]) == {"R", "G", "B"}
    assert all(0 < v <= 500 for v in d["effective_samples"].values())  # Kish size ≤ pixels
    assert {"prepare", "assemble", "solve"} <= set(d["timings_s"])
    full = fitting.recover_response(stack)
    assert full.diagnostics["pixels_used"] > 500


def test_stratified_sampling_covers_rare_codes(data_dir):
    from fitting._sampling import pixel_codes, select_pixels, valid_entries, valid_range

    radiance = _radiance(data_dir)
    stack = camera.simulate_bracket(radiance, _times(radiance), Response.srgb(), code_noise=0.5)
    codes, levels = pixel_codes(stack)
    lo, hi = valid_range(codes, levels)
    valid = valid_entries(codes, lo, hi)
    chosen = select_pixels(codes, valid, levels, 300, seed=0)
    uniform = np.random.default_rng(0).choice(codes.shape[0], 300, replace=False)
    bins = lambda rows: len(np.unique(codes[rows, -1, 1] // 8))  # code bins of the longest exposure
    assert bins(chosen) >= bins(uniform)


def test_grad_through_curve_matches_finite_differences():
    """jax.grad w.r.t. λ and the sample values (implicit differentiation of the lineax solve)."""
    levels = 32
    rng = np.random.default_rng(1)
    ln_e = rng.uniform(-2.5, 0.3, 60)
    t = np.log([0.25, 0.5, 1.0, 2.0])
    codes = np.clip((levels - 1) * np.exp((ln_e[:, None] + t) / 2.2) + rng.normal(0, 0.3, (60, 4)),
                    0.6, levels - 1.6)
    probe = rng.normal(size=levels)
    with jax.enable_x64(True):
        def loss(lam, z):
            return jnp.dot(fitting.debevec_curve(z, t, lam, levels=levels), probe)

        lam0 = 0.05
        z0 = jnp.asarray(codes)
        g_lam, g_z = jax.grad(loss, argnums=(0, 1))(lam0, z0)
        h = 1e-6
        fd_lam = (loss(lam0 + h, z0) - loss(lam0 - h, z0)) / (2 * h)
        e = np.zeros(codes.shape)
        e[7, 2] = 1.0
        fd_z = (loss(lam0, z0 + h * e) - loss(lam0, z0 - h * e)) / (2 * h)
    # central differences in float64: truncation ~h², round-off ~1e-16/h
    np.testing.assert_allclose(float(g_lam), float(fd_lam), rtol=1e-5)
    np.testing.assert_allclose(float(g_z[7, 2]), float(fd_z), rtol=1e-5)


def test_debevec_curve_matches_recover_response(data_dir):
    radiance = _radiance(data_dir, step=16)
    stack = camera.simulate_bracket(radiance, _times(radiance), Response.gamma(2.2), code_noise=0.5)
    r = fitting.recover_response(stack, smoothness=0.1)
    z = stack.images[..., 1].reshape(stack.count, -1).T.astype(np.float64)
    lo, hi = r.diagnostics["code_range"]["G"]
    w = _debevec.hat_weight(np, z, 256) ** 2 * ((z >= lo) & (z <= hi))
    w = w * ((w > 0).sum(axis=1, keepdims=True) >= 2)
    with jax.enable_x64(True):
        g = np.asarray(fitting.debevec_curve(z, stack.log_times, 0.1, weights=w))
    np.testing.assert_allclose(g, r.log_exposure[:, 1], atol=1e-8)  # same objective, two codes


def test_high_bit_depth_uses_knots(data_dir):
    radiance = _radiance(data_dir)
    truth = Response.gamma(2.2, bit_depth=12)
    stack = camera.simulate_bracket(radiance, _times(radiance), truth, code_noise=2.0)
    for kind in ("linear", "cubic"):
        r = fitting.recover_response(stack, knots=32, interpolation=kind)
        assert r.log_exposure.shape == (4096, 3)
        assert r.diagnostics["basis"] == {"kind": kind, "size": 32}
        mid = slice(400, 3600)
        d = (r.log_exposure - truth.log_exposure)[mid, 1]
        assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 0.02  # 32 knots resolve a smooth power law


def test_monotone(data_dir):
    radiance = _radiance(data_dir, step=16)
    truth = irradiance.load_dorf()[30]
    stack = camera.simulate_bracket(radiance, _times(radiance), truth, code_noise=1.5, seed=2)
    free = fitting.recover_response(stack, smoothness=1e-4)
    mono = fitting.recover_response(stack, smoothness=1e-4, monotone=True)
    assert np.any(np.diff(free.log_exposure, axis=0) < 0)  # noise makes the free curve wiggle
    assert np.all(np.diff(mono.log_exposure, axis=0) >= -1e-12)


def test_refine_exposures_recovers_true_ratios(data_dir):
    radiance = _radiance(data_dir)
    nominal = _times(radiance)
    rng = np.random.default_rng(5)
    true = nominal * np.exp(rng.normal(0.0, 0.05, nominal.size))  # shutters off by ~5 %
    stack = camera.simulate_bracket(radiance, true, irradiance.load_dorf()[30], code_noise=0.5)
    stack = stack.with_times(nominal)
    r = fitting.recover_response(stack, refine_exposures=True)
    est = np.log(r.parameters["exposure_times"])
    assert est[0] == pytest.approx(np.log(nominal[0]))  # shortest exposure held fixed
    # compare modulo the gauge (constant and slope over nominal ln t: the exponential ambiguity)
    X = np.stack([np.ones(nominal.size), np.log(nominal)], axis=1)
    free = lambda d: d - X @ np.linalg.lstsq(X, d, rcond=None)[0]
    before = np.abs(free(np.log(nominal) - np.log(true))).max()
    after = np.abs(free(est - np.log(true))).max()
    assert after < 0.1 * before


def test_bad_input():
    stack = Stack(np.full((2, 4, 4, 3), 7, np.uint8), [0.1, 0.2])
    with pytest.raises(InputError, match="well exposed"):
        fitting.recover_response(Stack(np.zeros((2, 4, 4, 3), np.uint8), [0.1, 0.2]))
    with pytest.raises(InputError, match="model="):
        fitting.recover_response(stack, model="robertson")
    with pytest.raises(InputError, match="smoothness"):
        fitting.recover_response(stack, smoothness=-1)
    with pytest.raises(InputError, match="samples"):
        fitting.recover_response(stack, samples=0)
    with pytest.raises(InputError, match="irradiance.Stack"):
        fitting.recover_response(np.zeros((2, 4, 4, 3)))
    with pytest.raises(InputError, match="at least 2"):
        fitting.recover_response(Stack(np.full((1, 4, 4, 3), 100, np.uint8), [0.1]))
    # one code value everywhere, λ = 0: the curve is not determined
    with pytest.raises(fitting.SolveError, match="singular"):
        fitting.recover_response(Stack(np.stack([np.full((4, 4, 3), 100), np.full((4, 4, 3), 101)])
                                       .astype(np.uint8), [0.1, 0.2]), smoothness=0.0)
