"""The learned response prior (fitting._prior): learning, files, the MAP solve, its posterior and the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import irradiance
import fitting
from fitting import _prior, _sampling
from irradiance import InputError, camera


@pytest.fixture(scope="module")
def dorf_arrays():
    return irradiance.dorf_curves()


@pytest.fixture(scope="module")
def bundled():
    return fitting.ResponsePrior.dorf()


def test_bundled_prior_is_learned_from_the_even_curves_only(dorf_arrays, bundled):
    """The held-out (odd) DoRF curves cannot change the bundled prior: replace them and relearn."""
    irr, bright = dorf_arrays
    scrambled = np.array(bright, copy=True)
    rng = np.random.default_rng(0)
    scrambled[1::2] = np.sort(rng.uniform(0, 1, scrambled[1::2].shape), axis=1)   # other monotone curves
    for b in (bright, scrambled):
        curves = _prior.curves_from_dorf(irr, b)
        relearned = fitting.learn_response_prior(curves, components=bundled.components,
                                                 exclude=range(1, 201, 2))
        # same arithmetic on the same even rows: identical up to BLAS summation order
        np.testing.assert_allclose(relearned.mean, bundled.mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(relearned.loadings, bundled.loadings, rtol=0, atol=1e-9)
        np.testing.assert_allclose(relearned.noise, bundled.noise, rtol=1e-9, atol=1e-15)
    names = bundled.info["names"]
    assert len(names) == 101 and all(int(n.split("[")[1].rstrip("]")) % 2 == 0 for n in names)
    # the hyperparameters were cross-fitted on the even curves only (each fold's prior without that fold)
    training = bundled.info["hyperparameter_training"]
    assert len(training["curves"]) == 101 and all(c % 2 == 0 for c in training["curves"])
    assert training["folds"] == 5


def test_prior_describes_held_out_curves(dorf_arrays, bundled):
    """Held-out DoRF curves are more likely under the prior than curves of another family (gammas)."""
    irr, bright = dorf_arrays
    held_out = _prior.curves_from_dorf(irr[1::2], bright[1::2])
    ll_test = bundled.log_likelihood(held_out)
    gammas = [irradiance.Response.gamma(g, channels=1) for g in (0.5, 1.0, 4.0)]
    ll_gamma = bundled.log_likelihood(gammas)
    assert np.median(ll_test) > ll_gamma.max()
    # the mean curve is an increasing camera curve, anchored at b = 1/2
    assert abs(np.interp(0.5, bundled.brightness, bundled.mean)) < 1e-12
    assert np.all(np.diff(bundled.mean) >= -1e-9)


def test_save_load_round_trip_and_bad_files(tmp_path, bundled):
    path = bundled.save(tmp_path / "p.npz")
    loaded = fitting.ResponsePrior.load(path)
    np.testing.assert_array_equal(loaded.loadings, bundled.loadings)
    assert loaded.hyperparameters == bundled.hyperparameters
    with pytest.raises(InputError, match="already exists"):
        bundled.save(path)
    with pytest.raises(InputError, match=r"\.npz"):
        bundled.save(tmp_path / "p.json")
    # no pickle: an object array is refused with a message naming the file
    bad = tmp_path / "pickled.npz"
    np.savez(bad, mean=np.array([object()], dtype=object), loadings=np.zeros(3), noise=np.zeros(3),
             header=np.zeros(3))
    with pytest.raises(InputError, match="pickled.npz"):
        fitting.ResponsePrior.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(InputError, match="not a sonda response prior"):
        fitting.ResponsePrior.load(other)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[:500])
    with pytest.raises(InputError, match="truncated.npz"):
        fitting.ResponsePrior.load(truncated)
    with pytest.raises(InputError, match="prior="):
        fitting.recover_response(camera.simulate_bracket(np.ones((4, 4, 3)), [1, 2],
                                                         irradiance.Response.gamma()), prior=3)


def test_learn_from_response_files_folder(tmp_path):
    """A lab's own cameras: a folder of response.json files is a curve source."""
    for i, gamma in enumerate((1.8, 2.0, 2.2, 2.4, 2.6, 2.8)):
        irradiance.Response.gamma(gamma, channels=1).save(tmp_path / f"cam{i}.json")
    prior = fitting.learn_response_prior(tmp_path, components=1)
    assert prior.info["curves"] == 6 and prior.components == 1
    # the mean of power laws γ ln b is the power law of the mean γ (anchored at b = ½)
    b = prior.brightness[100:]
    expected = 2.3 * (np.log(b) - np.log(0.5))
    # linear interpolation of ln f⁻¹ between 8-bit codes onto the 1024 grid: ≤ h² g''/8 ≈ 5e-4 at b ≈ 0.1
    np.testing.assert_allclose(prior.mean[100:], expected, atol=1e-3)
    with pytest.raises(InputError, match="no such file or folder"):
        fitting.learn_response_prior(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no response .json"):
        fitting.learn_response_prior(tmp_path / "empty")


def _sparse(curve: int, seed: int):
    """A camera's default AEB (3 exposures at ±2 EV) of a DoRF curve over quarry, half a code of noise."""
    radiance = irradiance.read_hdr(irradiance.sample_data("equirect", "quarry_01_1k.hdr"))[::4, ::4]
    truth = irradiance.load_dorf()[curve]
    times = camera.bracket_times(center=1.0 / float(np.median(radiance)), stops=2.0, count=3)
    return camera.simulate_bracket(radiance, times, truth, code_noise=0.5, seed=seed), truth


@pytest.fixture(scope="module")
def sparse_bracket():
    return _sparse(51, 51)        # odd: a held-out test curve


def _error(g, truth, stack):
    from experiments._brackets import RESOLVABLE_STEP
    from experiments.response import curve_error

    return curve_error(g, truth.log_exposure, stack, max_step=RESOLVABLE_STEP)


def test_prior_map_solve_beats_the_plain_solve_on_sparse_brackets(bundled):
    """Over held-out curves (3 exposures ±2 EV) the MAP curve is closer to the truth than the plain solve.

    Measured (experiments/results/learned_response.md): median 0.014 → 0.006 ln at 3 × 2 stops; some
    curves get worse (curve 21 over quarry: 0.009 → 0.023), so the test is on five curves: here the
    mean goes 0.032 → 0.021 and the median 0.017 → 0.013.
    """
    plain, mapped = [], []
    for curve in (11, 51, 91, 131, 171):
        stack, truth = _sparse(curve, curve)
        plain.append(_error(fitting.recover_response(stack).log_exposure, truth, stack))
        r = fitting.recover_response(stack, prior="dorf")
        mapped.append(_error(r.log_exposure, truth, stack))
        assert np.all(r.log_exposure[128] == 0.0)
        assert r.parameters["prior"]["components"] == bundled.components
        sigma = np.asarray(r.diagnostics["posterior"]["sigma_g"]["G"])
        assert sigma[128] < 1e-6 and np.all(sigma[30:120] > 0) and np.all(np.isfinite(sigma))
    assert np.mean(mapped) < 0.75 * np.mean(plain) and np.median(mapped) < np.median(plain)


def test_posterior_band_covers_the_truth(sparse_bracket):
    """95 % bands cover the truth at most well-observed codes of a held-out bracket.

    One bracket is one draw of the noise: the bound is loose (the experiment
    reports the coverage over every held-out bracket).
    """
    from experiments._brackets import observed_codes

    stack, truth = sparse_bracket
    r = fitting.recover_response(stack, prior="dorf")
    covered = []
    for ch, name in enumerate(r.channels):
        m = observed_codes(stack, ch, truth)
        d = r.log_exposure[:, ch] - truth.log_exposure[:, ch]
        d = d - d[m].mean()
        covered.append(np.abs(d[m]) <= 1.96 * np.asarray(r.diagnostics["posterior"]["sigma_g"][name])[m])
    share = float(np.mean(np.concatenate(covered)))
    assert 0.6 <= share <= 1.0


def test_map_gradient_matches_finite_differences(sparse_bracket, bundled):
    """d(curve)/dβ through the lineax solve (implicit differentiation) against central differences."""
    import jax
    import jax.numpy as jnp

    from fitting import _knots
    from fitting.response import Prepared

    stack, _ = sparse_bracket
    prep = Prepared(stack, "all", 0, None, None)
    eq = prep.code_statistics()[1]
    n = eq.count
    mu, P = bundled.coefficient_prior(_knots.make_basis(256, None, None))
    Q = _prior.null_space(prep.anchor)
    with jax.enable_x64(True):
        args = [jnp.asarray(a) for a in (eq.H / n, eq.h / n, prep.R)]

        def f(log_beta):
            c = _prior.map_curve_jax(*args, 1e-3, jnp.exp(log_beta), jnp.asarray(mu), jnp.asarray(P),
                                     jnp.asarray(Q))
            return c[60]

        x = np.log(2e-6)
        grad = float(jax.grad(f)(x))
        h = 1e-4
        fd = (float(f(x + h)) - float(f(x - h))) / (2 * h)
    assert abs(grad - fd) <= 1e-6 + 1e-4 * abs(fd)
    # and the NumPy-facing solve agrees with the JAX one
    c, _ = _prior.map_solve(eq.H / n, eq.h / n, prep.R, 1e-3, 2e-6, mu, P, prep.anchor)
    with jax.enable_x64(True):
        cj = np.asarray(_prior.map_curve_jax(*args, 1e-3, 2e-6, jnp.asarray(mu), jnp.asarray(P),
                                             jnp.asarray(Q)))
    np.testing.assert_allclose(c, cj, atol=1e-10)


def test_prior_serves_higher_bit_depths():
    """One prior for every bit depth: a 12-bit bracket with 64 log-spaced knots solves with it."""
    radiance = irradiance.read_hdr(irradiance.sample_data("equirect", "quarry_01_1k.hdr"))[::8, ::8]
    truth = irradiance.load_dorf(bit_depth=12)[41]
    times = camera.bracket_times(center=1.0 / float(np.median(radiance)), stops=2.0, count=3)
    stack = camera.simulate_bracket(radiance, times, truth, code_noise=8.0, seed=1)
    r = fitting.recover_response(stack, prior="dorf")
    assert r.log_exposure.shape == (4096, 3) and np.all(np.isfinite(r.log_exposure))
    assert r.log_exposure[2048, 0] == 0.0
    seen = np.bincount(stack.images[..., 1].ravel(), minlength=4096) >= 5
    seen[:64] = seen[-64:] = False
    d = r.log_exposure[seen, 1] - truth.log_exposure[seen, 1]
    assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 0.05   # a 12-bit DoRF curve to a few percent
    assert len(r.diagnostics["posterior"]["sigma_g"]["G"]) == 4096


def test_options_that_do_not_combine_with_a_prior(sparse_bracket):
    stack, _ = sparse_bracket
    with pytest.raises(InputError, match="monotone"):
        fitting.recover_response(stack, monotone=True, prior="dorf")


def test_parametric_models_take_the_prior_on_their_coefficients(sparse_bracket, bundled):
    """EMoR, polynomial and gamma fits get the Gaussian the prior induces on their coefficients."""
    stack, truth = sparse_bracket
    twin = fitting.ResponsePrior(bundled.mean, bundled.loadings, bundled.noise, bundled.hyperparameters,
                                 bundled.info)
    for model, order in (("emor", 5), ("polynomial", 4), ("gamma", 1)):
        root, m = _prior.coefficient_gaussian(bundled, model, order)
        n = 1 if model == "gamma" else (order - 1 if model == "polynomial" else order)
        assert root.shape == (n, n) and m.shape == (n,) and np.all(np.isfinite(root))
        root2, m2 = _prior.coefficient_gaussian(twin, model, order)       # seeded: the same Gaussian
        np.testing.assert_array_equal(m, m2)
        np.testing.assert_array_equal(root, root2)
    # the EMoR mean is the projection of the prior's mean inverse response (linear domain, f⁻¹(1) = 1;
    # not exp of the mean log curve, which Jensen puts lower): five components hold it to 0.01
    _, m = _prior.coefficient_gaussian(bundled, "emor", 5)
    from fitting import _parametric

    grid, g0, h = _parametric.inverse_emor()
    g = bundled.sample(4000, seed=1)
    linear_mean = np.exp(g - g[:, -1:]).mean(axis=0)
    b = bundled.brightness
    emor_mean = np.interp(b, grid, g0 + m @ h[:5])
    assert np.abs(emor_mean - linear_mean)[b >= 1 / 255].max() < 0.01
    # an overwhelming strength pins the coefficients to the prior's mean; the learned one lies between
    strong = fitting.ResponsePrior(bundled.mean, bundled.loadings, bundled.noise,
                                   {**bundled.hyperparameters, "log_strength": [12.0, 0.0, 0.0, 0.0]},
                                   bundled.info)
    for model, kw, key in (("emor", {"components": 5}, "coefficients"), ("gamma", {}, "gamma")):
        root, m = _prior.coefficient_gaussian(strong, model, kw.get("components", 1))
        pinned = fitting.recover_response(stack, model=model, prior=strong, **kw)
        got = np.atleast_1d(pinned.parameters["channels"]["G"][key])
        np.testing.assert_allclose(got, m, atol=1e-3 * max(1.0, float(np.abs(m).max())))
        # the same data term (the prior's data weights) with a vanishing penalty
        weak = fitting.ResponsePrior(bundled.mean, bundled.loadings, bundled.noise,
                                     {**bundled.hyperparameters, "log_strength": [-60.0, 0.0, 0.0, 0.0]},
                                     bundled.info)
        plain = fitting.recover_response(stack, model=model, prior=weak, **kw)
        learned = fitting.recover_response(stack, model=model, prior="dorf", **kw)
        assert learned.parameters["prior"]["strength"]["G"] > 0
        a = np.atleast_1d(plain.parameters["channels"]["G"][key])
        c = np.atleast_1d(learned.parameters["channels"]["G"][key])
        # the penalised optimum cannot have a larger penalty than the unpenalised one (Mahalanobis distance)
        assert np.linalg.norm(root @ (c - m)) <= np.linalg.norm(root @ (a - m)) + 1e-9


def test_radiance_uncertainty_formula():
    """σ(ln E) from σ_g and the residual, by hand on a 1×2 two-exposure bracket."""
    g = np.linspace(-3, 1, 256)
    g = g - g[128]
    sigma = np.linspace(0.0, 0.255, 256)
    response = irradiance.Response(g[:, None], 8, ("Y",), "tabulated", diagnostics={
        "posterior": {"sigma_g": {"Y": sigma.tolist()}}, "residuals": {"Y": {"weighted_rms_ln": 0.02}},
        "merge_code_range": [1, 254]})
    images = np.array([[[[100], [255]]], [[[200], [255]]]], np.uint8)      # (2, 1, 2, 1)
    stack = irradiance.Stack(images, np.array([1.0, 2.0]), channels=("Y",))
    out = fitting.radiance_uncertainty(stack, response)
    w = 1.0 - np.abs(2.0 * np.array([100, 200]) / 255 - 1.0)
    curve = (w * sigma[[100, 200]]).sum() / w.sum()
    noise = 0.02 ** 2 * (w ** 2).sum() / w.sum() ** 2
    assert out[0, 0, 0] == pytest.approx(np.sqrt(curve ** 2 + noise), rel=1e-6)
    assert np.isinf(out[0, 1, 0])             # saturated in both: a bound, no estimate
    with pytest.raises(InputError, match="posterior"):
        fitting.radiance_uncertainty(stack, irradiance.Response(g[:, None], 8, ("Y",)))


def test_auto_with_the_prior_never_raises_on_sparse_memorial():
    """Memorial #6, 8, 10 (±2 EV): `auto` ends in a curve, with the prior among its candidates."""
    stack = irradiance.load_stack(irradiance.sample_data("memorial")).subset([6, 8, 10])
    r = fitting.recover_response(stack, model="auto", prior="dorf", samples=3000)
    sel = r.diagnostics["model_selection"]
    models = {c["model"] for c in sel["candidates"]}
    assert "prior" in models and np.all(np.isfinite(r.log_exposure))
    for c in sel["candidates"]:
        assert (c["cv_error"] is not None and np.isfinite(c["cv_error"])) or "failed" in c


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fitting", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def test_cli_learn_prior_and_calibrate_with_it(tmp_path):
    import OpenEXR

    mat = irradiance.sample_data("crf", "dorf", "201_CRF_data.mat")
    res = _cli("learn-prior", mat, "--out", tmp_path / "lab.npz", "--components", "4", "--hold-out-odd")
    assert res.returncode == 0, res.stderr
    assert "4 factors" in res.stdout and (tmp_path / "lab.png").stat().st_size > 0
    prior = fitting.ResponsePrior.load(tmp_path / "lab.npz")
    assert prior.info["curves"] == 101 and prior.components == 4

    res = _cli("calibrate", irradiance.sample_data("memorial"), "--out", tmp_path / "cal", "--prior",
               tmp_path / "lab.npz", "--samples", "3000", "--uncertainty-out", tmp_path / "sigma.exr")
    assert res.returncode == 0, res.stderr
    assert "posterior σ_g" in res.stdout
    doc = json.loads((tmp_path / "cal" / "response.json").read_text())
    assert doc["parameters"]["prior"]["components"] == 4
    assert len(doc["diagnostics"]["posterior"]["sigma_g"]["R"]) == 256
    with OpenEXR.File(str(tmp_path / "sigma.exr")) as f:       # read back by OpenEXR itself
        channels = f.channels()
        rgb = channels["RGB"].pixels if "RGB" in channels else np.stack(
            [channels[c].pixels for c in "RGB"], axis=-1)
    rgb = np.asarray(rgb, np.float64)
    assert rgb.shape[:2] == (768, 512) and np.all(rgb > 0) and np.median(rgb) < 0.2

    bad = _cli("calibrate", irradiance.sample_data("memorial"), "--out", tmp_path / "cal2", "--prior",
               tmp_path / "missing.npz")
    assert bad.returncode == 2 and bad.stderr.count("error:") == 1 and "missing.npz" in bad.stderr
    assert not (tmp_path / "cal2" / "response.json").exists()


def test_a_channel_without_overlapping_exposures_takes_the_prior_mean():
    """Two exposures 3 stops apart through a steep DoRF curve (#170, even: a training curve) leave no
    green pixel well exposed in both: without the prior that is a clear SolveError; with it the green curve
    is the prior's mean (the posterior is the prior), finite, and the other channels are fitted as usual."""
    from experiments import _brackets

    stack, _ = _brackets.bracket("pedestrian_overpass_1k.hdr", 170, 2, 3.0, 0.5, 170011)
    with pytest.raises(fitting.SolveError, match="do not tie"):
        fitting.recover_response(stack)
    fit = fitting.recover_response(stack, prior="dorf")
    assert np.all(np.isfinite(fit.log_exposure))
    mean = fitting.ResponsePrior.dorf().response(bit_depth=8).log_exposure[:, 1]
    d = fit.log_exposure[:, 1] - mean
    assert np.std(d[5:-5]) < 1e-3


def test_slope_weights_follow_the_expected_variance_of_each_code(bundled):
    """ω(z) ∝ taper / E[g′(z)²] (ResponsePrior.weight_table): a steep dark code weighs less than a bright one."""
    assert bundled.data_weights == "slope"
    table = bundled.weight_table([0, 3], [255, 250], 256)
    assert table.shape == (2, 256)
    hat = _sampling.weight_tables(np.array([0, 3]), np.array([255, 250]), 256)
    np.testing.assert_array_equal(table > 0, hat > 0)          # the hat's support: the runs stay valid
    for row, lo, hi in zip(table, (0, 3), (255, 250)):
        inside = row > 0
        assert np.median(row[inside]) == pytest.approx(1.0)
        z = np.arange(256)
        slope = bundled.expected_slope(z / 255.0)
        mid = (z >= lo + 8) & (z <= hi - 8)                     # past the taper: exactly 1/E[g′²], rescaled
        ratio = row[mid] * slope[mid]
        np.testing.assert_allclose(ratio, ratio[0], rtol=1e-9)
        assert row[lo + 1] == pytest.approx(row[lo + 8] * slope[lo + 8] / slope[lo + 1] / 8, rel=1e-9)
    # where the cameras' curves are steep (the dark toe) an equation is worth less
    assert table[0, 20] < table[0, 128] < table[0, 230]
    # the same table at 12 bits: the weights live on normalised brightness, not codes
    t12 = bundled.weight_table([0], [4095], 4096)
    assert t12[0, 16 * 128] == pytest.approx(table[0, 128], rel=0.05)


def test_priors_saved_with_the_hat_weights_keep_them(tmp_path, bundled):
    """A prior file without ``data_weights`` (saved before the slope weights) was tuned with the hat."""
    hp = {k: v for k, v in bundled.hyperparameters.items() if k != "data_weights"}
    old = fitting.ResponsePrior(bundled.mean, bundled.loadings, bundled.noise, hp, bundled.info)
    assert old.data_weights == "hat"
    loaded = fitting.ResponsePrior.load(old.save(tmp_path / "old.npz"))
    assert loaded.data_weights == "hat"
    stack = camera.simulate_bracket(np.exp(np.linspace(-3, 3, 64 * 64)).reshape(64, 64, 1).repeat(3, 2),
                                    [0.25, 1.0, 4.0], irradiance.load_dorf()[11], code_noise=0.5, seed=1)
    a = fitting.recover_response(stack, prior=old)
    b = fitting.recover_response(stack, prior=bundled)
    assert np.all(np.isfinite(a.log_exposure)) and np.all(np.isfinite(b.log_exposure))
    assert np.abs(a.log_exposure - b.log_exposure).max() > 1e-4   # the weights do change the solve
    with pytest.raises(InputError, match="data_weights"):
        fitting.ResponsePrior(bundled.mean, bundled.loadings, bundled.noise,
                              dict(hp, data_weights="triangle"), bundled.info)
