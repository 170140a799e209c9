"""The lighting prior (#12): learning, the MAP completion of part of a sphere, its posterior, files, CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import irradiance
import fitting
from fitting import _lighting_prior as lp
from irradiance import InputError, probe

PROBES = Path(irradiance.sample_data("lighting_probes"))
HELD_OUT = "venice_sunset"
TRAIN = ["adams_place_bridge", "forest_slope", "grace", "kiara_1_dawn", "pedestrian_overpass", "quarry_01",
         "rooitou_park", "royal_esplanade", "uffizi"]


def _read(name):
    return irradiance.read_hdr(PROBES / f"{name}.hdr")


@pytest.fixture(scope="module")
def small_prior():
    """A prior of nine probes (not the held-out one), hyperparameters fixed: quick to learn."""
    return fitting.learn_lighting_prior([PROBES / f"{n}.hdr" for n in TRAIN], components=8, beta=100.0,
                                        rotations=8, inverse_beta=1e4)


def _upper(image):
    h, w = image.shape[:2]
    return fitting.observation_masks(probe.directions(h, w, "equirect"))["upper"]


def test_map_is_the_solution_of_the_normal_equations(small_prior, rng):
    k = (small_prior.order + 1) ** 2
    d = rng.normal(size=(300, 3))
    d[:, 1] = np.abs(d[:, 1])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    v = np.exp(rng.normal(size=(300, 3)))
    w = np.full(300, 2 * np.pi / 300)
    a, cov, floor = lp.posterior_field(d, v, w, small_prior)
    # independently: the dense normal equations in NumPy
    y = np.asarray(fitting.sh_basis(d.astype(np.float32), small_prior.order), np.float64)
    gram = np.kron(y.T @ (y * w[:, None]), np.eye(3))
    rhs = (y.T @ (np.log(v + floor) * w[:, None])).reshape(-1)
    p = small_prior.precision
    expected = np.linalg.solve(small_prior.beta * gram + p, small_prior.beta * rhs + p @ small_prior.mean.reshape(-1))
    np.testing.assert_allclose(a.reshape(-1), expected, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(cov, np.linalg.inv(small_prior.beta * gram + p) * small_prior.posterior_scale ** 2,
                               rtol=1e-8, atol=1e-14)
    assert floor == pytest.approx(1e-3 * np.sum((v @ lp.LUMINANCE) * w) / w.sum())
    # the prior is flat along exposure: P e = 0, and the mean has no exposure component
    e = lp._exposure_direction(k)
    assert np.abs(p @ e).max() < 1e-8 * np.abs(p).max()
    assert abs(small_prior.mean.reshape(-1) @ e) < 1e-12


def test_completion_is_exposure_invariant(small_prior):
    image = _read(HELD_OUT)
    mask = _upper(image)
    one = fitting.complete_probe(image, mask, small_prior)
    bright = fitting.complete_probe(2.5 * image, mask, small_prior)
    np.testing.assert_allclose(bright.image, 2.5 * one.image, rtol=2e-5, atol=1e-7)
    np.testing.assert_array_equal(one.image[mask], image[mask])  # what was seen is kept as it is
    assert one.observed_fraction == pytest.approx(0.5, abs=1e-9)
    np.testing.assert_allclose(bright.irradiance_sigma(fitting.normal_grid()),
                               2.5 * one.irradiance_sigma(fitting.normal_grid()), rtol=1e-5)
    assert np.all(one.log_sigma()[mask] == 0) and np.all(one.log_sigma()[~mask] > 0)
    # at the extremes of float32 exposure the completion still just scales (the solve is in float64 logs)
    for scale in (1e-30, 1e30):
        extreme = fitting.complete_probe((scale * image).astype(np.float32), mask, small_prior)
        np.testing.assert_allclose(extreme.image[~mask] / scale, one.image[~mask], rtol=1e-4, atol=1e-6)


def test_a_full_observation_leaves_the_fit_alone(small_prior):
    image = _read("quarry_01")
    completion = fitting.complete_probe(image, None, small_prior)
    np.testing.assert_array_equal(completion.image, image)
    plain = fitting.fit_lighting(image, order=2)
    with_prior = fitting.fit_lighting(image, order=2, prior=small_prior)
    np.testing.assert_allclose(with_prior.coefficients, plain.coefficients, rtol=1e-6, atol=1e-7)
    assert with_prior.observed_fraction == 1.0
    assert np.all(with_prior.irradiance_sigma(fitting.normal_grid()) == 0)
    assert plain.covariance is None and np.all(plain.irradiance_sigma(fitting.normal_grid()) == 0)


def _no_prior_error(image, mask, truth):
    h, w = image.shape[:2]
    dirs = probe.directions(h, w, "equirect")[mask]
    omega = probe.solid_angle(h, w, "equirect")[mask]
    errors = []
    for lam in (1e-3, 1e-2, 1e-1):
        c = fitting.fit_sh(dirs, image[mask], 2, weights=omega, regularization=lam, laplacian_power=1.0)
        model = fitting.eval_sh(fitting.irradiance_sh(c), fitting.normal_grid().astype(np.float32))
        errors.append(fitting.irradiance_error(model, truth)["mean"])
    return min(errors)


@pytest.mark.parametrize("name", [HELD_OUT, "wells"])
def test_the_prior_fills_in_the_ground_of_a_probe_it_never_saw(small_prior, name):
    image = _read(name)
    assert name not in small_prior.info["probes"]
    truth = fitting.brute_force_irradiance(image)
    mask = _upper(image)
    fit = fitting.fit_lighting(image, order=2, mask=mask, prior=small_prior)
    error = fitting.irradiance_error(fit.irradiance_at(fitting.normal_grid()), truth)["mean"]
    baseline = _no_prior_error(image, mask, truth)
    assert error < 0.2 and error < 0.6 * baseline, (error, baseline)
    # the posterior band is wide where nothing was seen: downward normals are less sure than upward ones
    normals = fitting.normal_grid()
    sigma = fit.irradiance_sigma(normals) @ lp.LUMINANCE
    assert sigma[normals[:, 1] < -0.5].mean() > 2 * sigma[normals[:, 1] > 0.5].mean()


def test_irradiance_sigma_is_the_spread_of_posterior_draws(small_prior, rng):
    # a narrow posterior (κ = 0.02), where linearising exp around the mean is exact to ~1 %
    prior = lp.LightingPrior(small_prior.order, small_prior.mean, small_prior.covariance, small_prior.beta, 0.02)
    image = _read(HELD_OUT)
    mask = _upper(image)
    completion = fitting.complete_probe(image, mask, prior)
    normals = fitting.normal_grid()[::16]
    h, w = image.shape[:2]
    dirs = probe.directions(h, w, "equirect").reshape(-1, 3)
    omega = probe.solid_angle(h, w, "equirect").reshape(-1)
    hidden = ~mask.reshape(-1)
    basis = np.asarray(fitting.sh_basis(dirs[hidden].astype(np.float32), prior.order), np.float64)
    draws = rng.multivariate_normal(completion.log_coefficients.reshape(-1), completion.log_covariance, size=400)
    cosine = np.maximum(normals @ dirs[hidden].T, 0) * omega[hidden]
    e = np.stack([cosine @ (np.exp(basis @ a.reshape(-1, 3)) - completion.floor) for a in draws])
    np.testing.assert_allclose(completion.irradiance_sigma(normals), e.std(axis=0), rtol=0.12, atol=1e-9)
    # the fit's coefficient covariance is the same posterior, through E_lm = A_l L_lm (order 6: its
    # truncation blurs the hidden half's edge, so the band is compared where it matters, to its largest)
    fit = fitting.fit_lighting(image, order=6, mask=mask, prior=prior)
    exact = completion.irradiance_sigma(normals)
    np.testing.assert_allclose(fit.irradiance_sigma(normals), exact, atol=0.03 * exact.max())


def test_fit_sh_with_the_prior(small_prior, rng):
    h, w = lp.LEARN_SHAPE
    image = _read(HELD_OUT)
    dirs = probe.directions(h, w, "equirect").reshape(-1, 3)
    omega = probe.solid_angle(h, w, "equirect").reshape(-1)
    values = image.reshape(-1, 3)
    # samples over the whole sphere with their solid angles leave nothing to the prior
    full = fitting.fit_sh(dirs, values, 4, weights=omega, prior=small_prior)
    np.testing.assert_allclose(full, fitting.project_sh(image, 4), rtol=1e-4, atol=1e-5)
    up = dirs[:, 1] > 0
    coeffs, cov = fitting.fit_sh(dirs[up], values[up], 2, weights=omega[up], prior=small_prior,
                                 return_covariance=True)
    truth = fitting.brute_force_irradiance(image)
    model = fitting.eval_sh(fitting.irradiance_sh(coeffs), fitting.normal_grid().astype(np.float32))
    assert fitting.irradiance_error(model, truth)["mean"] < 0.2
    assert cov.shape == (27, 27) and np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > -1e-9
    with pytest.raises(InputError, match="solid angles"):
        fitting.fit_sh(dirs[up], values[up], 2, prior=small_prior)
    with pytest.raises(InputError, match="not both"):
        fitting.fit_sh(dirs[up], values[up], 2, weights=omega[up], prior=small_prior, regularization=0.1)
    with pytest.raises(InputError, match="RGB"):
        fitting.fit_sh(dirs[up], values[up, 0], 2, weights=omega[up], prior=small_prior)
    with pytest.raises(InputError, match="needs a prior"):
        fitting.fit_sh(dirs[up], values[up], 2, weights=omega[up], return_covariance=True)


def test_inverse_lighting_from_a_box_corner_with_the_prior(small_prior):
    # a photo of a white box's three faces: three normals cannot determine order-2 lighting, the prior can
    image = _read(HELD_OUT)
    h, w = image.shape[:2]
    dirs = probe.directions(h, w, "equirect").reshape(-1, 3)
    omega = probe.solid_angle(h, w, "equirect").reshape(-1)
    faces = np.repeat(np.eye(3), 4, axis=0)
    photo = (np.maximum(faces @ dirs.T, 0) * omega) @ image.reshape(-1, 3).astype(np.float64) / np.pi
    truth = fitting.brute_force_irradiance(image)
    grid = fitting.normal_grid().astype(np.float32)

    def error(fit):
        return fitting.irradiance_error(fitting.eval_sh(fitting.irradiance_sh(fit.coefficients), grid), truth)["mean"]

    with_prior = fitting.inverse_lighting(faces, photo, 2, prior=small_prior)
    without = min(error(fitting.inverse_lighting(faces, photo, 2, regularization=lam)) for lam in (1e-4, 1e-2, 1.0))
    assert error(with_prior) < 0.15 and error(with_prior) < 0.6 * without, (error(with_prior), without)
    assert with_prior.residual_rms < 0.02 * photo.mean()       # the photo is reproduced
    cov = with_prior.covariance
    assert cov.shape == (27, 27) and np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > -1e-9 * cov.max()
    # unknown albedo: the gauge of the plain solve (mean radiance 1 per channel), the albedo returned
    grey = fitting.inverse_lighting(faces, 0.5 * photo, 2, prior=small_prior, albedo_scale="unknown")
    np.testing.assert_allclose(grey.coefficients[0], np.sqrt(4 * np.pi), rtol=1e-12)
    np.testing.assert_allclose(grey.albedo / with_prior.coefficients[0] * np.sqrt(4 * np.pi), 0.5, rtol=1e-3)
    with pytest.raises(InputError, match="not both"):
        fitting.inverse_lighting(faces, photo, 2, prior=small_prior, regularization=0.1)
    with pytest.raises(InputError, match="RGB"):
        fitting.inverse_lighting(faces, photo[:, :1], 2, prior=small_prior)
    with pytest.raises(InputError, match="no light"):
        fitting.inverse_lighting(faces, 0 * photo, 2, prior=small_prior)


def _ball_photo(image, noise=0.01):
    normals = lp._ball_normals()
    h, w = image.shape[:2]
    dirs = probe.directions(h, w, "equirect").reshape(-1, 3)
    omega = probe.solid_angle(h, w, "equirect").reshape(-1)
    photo = (np.maximum(normals @ dirs.T, 0) * omega) @ image.reshape(-1, 3).astype(np.float64) / np.pi
    return normals, photo * (1.0 + noise * np.random.default_rng(3).standard_normal(photo.shape))


def test_inverse_lighting_with_the_prior_weighs_each_pixel(small_prior):
    # β is per pixel: a photo with every pixel twice is the photo with β doubled (a weight per photo, as before,
    # made the two photos alike and the doubled β a different fit)
    normals, photo = _ball_photo(_read(HELD_OUT))
    normals, photo = normals[::4], photo[::4]
    twice = lp.inverse_lighting_with_prior(np.repeat(normals, 2, axis=0), np.repeat(photo, 2, axis=0), 2,
                                           small_prior, beta=300.0)[0]
    doubled = lp.inverse_lighting_with_prior(normals, photo, 2, small_prior, beta=600.0)[0]
    once = lp.inverse_lighting_with_prior(normals, photo, 2, small_prior, beta=300.0)[0]
    np.testing.assert_allclose(twice, doubled, rtol=1e-4, atol=1e-6 * np.abs(doubled).max())
    assert np.abs(once - doubled).max() > 100 * np.abs(twice - doubled).max()


def test_inverse_lighting_with_the_prior_fits_a_photo_of_many_normals(small_prior):
    # a white ball's front half (243 normals, 1 % noise) under a probe the prior never saw: at the prior's own order
    # the photo is fitted to its noise and the irradiance of the whole sphere follows
    image = _read(HELD_OUT)
    normals, photo = _ball_photo(image)
    fit = fitting.inverse_lighting(normals, photo, small_prior.order, prior=small_prior)
    noise = 0.01 * np.sqrt(np.mean(photo ** 2))
    assert fit.residual_rms < 1.15 * noise, (fit.residual_rms, noise)
    truth = fitting.brute_force_irradiance(image)
    model = fitting.eval_sh(fitting.irradiance_sh(fit.coefficients), fitting.normal_grid().astype(np.float32))
    assert fitting.irradiance_error(model, truth)["mean"] < 0.01


def test_inverse_lighting_with_the_prior_finishes_where_bfgs_stops_short(small_prior, monkeypatch):
    # a photo of tens of thousands of pixels leaves BFGS short of the optimum; the dogleg then finishes.
    # Forced here from the very start, it must land where BFGS lands on a photo BFGS can solve.
    normals, photo = _ball_photo(_read(HELD_OUT))
    by_bfgs = lp.inverse_lighting_with_prior(normals, photo, 2, small_prior)
    monkeypatch.setattr(lp, "_inverse_solve", lambda a0, data: (a0, np.asarray(False)))
    by_dogleg = lp.inverse_lighting_with_prior(normals, photo, 2, small_prior)
    np.testing.assert_allclose(by_dogleg[0], by_bfgs[0], rtol=1e-4, atol=1e-6 * np.abs(by_bfgs[0]).max())
    np.testing.assert_allclose(by_dogleg[1], by_bfgs[1], rtol=1e-3, atol=1e-6 * np.abs(by_bfgs[1]).max())


def test_bad_observations_are_refused(small_prior):
    image = _read(HELD_OUT)
    with pytest.raises(InputError, match="no observed pixel"):
        fitting.complete_probe(image, np.zeros(image.shape[:2], bool), small_prior)
    dark = image.copy()
    mask = _upper(image)
    dark[mask] = 0
    with pytest.raises(InputError, match="no light"):
        fitting.complete_probe(dark, mask, small_prior)
    with pytest.raises(InputError, match="RGB"):
        fitting.complete_probe(image[..., :1], mask, small_prior)
    with pytest.raises(InputError, match="mask has shape"):
        fitting.complete_probe(image, mask[:10], small_prior)
    with pytest.raises(InputError, match="prior="):
        fitting.fit_lighting(image, mask=mask, prior=3)
    with pytest.raises(InputError, match="no such lighting prior"):
        fitting.fit_lighting(image, mask=mask, prior="/nonexistent/prior.npz")


def test_save_load_round_trip_and_bad_files(tmp_path, small_prior):
    path = small_prior.save(tmp_path / "p.npz")
    loaded = fitting.LightingPrior.load(path)
    np.testing.assert_array_equal(loaded.covariance, small_prior.covariance)
    np.testing.assert_array_equal(loaded.mean, small_prior.mean)
    assert (loaded.order, loaded.beta, loaded.posterior_scale) == (small_prior.order, small_prior.beta,
                                                                   small_prior.posterior_scale)
    assert loaded.info["probes"] == TRAIN
    with pytest.raises(InputError, match="already exists"):
        small_prior.save(path)
    with pytest.raises(InputError, match=r"\.npz"):
        small_prior.save(tmp_path / "p.json")
    bad = tmp_path / "pickled.npz"
    np.savez(bad, mean=np.array([object()], dtype=object), covariance=np.zeros(3), header=np.zeros(3))
    with pytest.raises(InputError, match="pickled.npz"):
        fitting.LightingPrior.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(InputError, match="not a sonda lighting prior"):
        fitting.LightingPrior.load(other)
    response = tmp_path / "response.npz"
    fitting.ResponsePrior.dorf().save(response)
    with pytest.raises(InputError, match="not a sonda lighting prior"):
        fitting.LightingPrior.load(response)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[:500])
    with pytest.raises(InputError, match="truncated.npz"):
        fitting.LightingPrior.load(truncated)
    # a version-1 file weighed inverse lighting per photo: refused with the way out, not misread
    with np.load(path, allow_pickle=False) as npz:
        arrays = dict(npz)
    header = json.loads(arrays.pop("header").tobytes().decode())
    old_version = tmp_path / "v1.npz"
    np.savez(old_version, **arrays, header=np.frombuffer(json.dumps({**header, "version": 1}).encode(), np.uint8))
    with pytest.raises(InputError, match="version 1 .*relearn it"):
        fitting.LightingPrior.load(old_version)
    with pytest.raises(InputError, match="positive definite"):
        lp.LightingPrior(small_prior.order, small_prior.mean, -small_prior.covariance, 1.0)
    with pytest.raises(InputError, match="beta"):
        lp.LightingPrior(small_prior.order, small_prior.mean, small_prior.covariance, float("nan"))


def test_learning_excludes_what_it_is_told_and_checks_its_probes(small_prior):
    files = [PROBES / f"{n}.hdr" for n in TRAIN]
    excluded = fitting.learn_lighting_prior(files + [PROBES / f"{HELD_OUT}.hdr"], components=8, beta=100.0,
                                            rotations=8, exclude=[HELD_OUT], inverse_beta=1e4)
    np.testing.assert_array_equal(excluded.covariance, small_prior.covariance)
    assert excluded.posterior_scale == small_prior.posterior_scale
    image = _read(HELD_OUT)
    with pytest.raises(InputError, match="at least 3"):
        fitting.learn_lighting_prior([image, image])
    with pytest.raises(InputError, match="same name"):
        fitting.learn_lighting_prior([image, image], names=["a", "a"], components=2, beta=1.0)
    with pytest.raises(InputError, match="lat-long"):
        fitting.learn_lighting_prior([image[:, :100], image, image], components=2, beta=1.0)
    with pytest.raises(InputError, match="negative"):
        fitting.learn_lighting_prior([-image, image, image], components=2, beta=1.0)
    with pytest.raises(InputError, match="black"):
        fitting.learn_lighting_prior([0 * image, image], components=2, beta=1.0)
    with pytest.raises(InputError, match="order"):
        fitting.learn_lighting_prior([image, image], order=12, components=2, beta=1.0)


def test_the_bundled_prior_is_learned_from_the_bundled_probes():
    bundled = fitting.LightingPrior.default()
    stems = sorted(p.stem for p in PROBES.glob("*.hdr"))
    assert bundled.info["probes"] == stems and len(stems) == 21
    # the cross-validation chose its hyperparameters: the choice is the table's minimum
    rows = bundled.info["cross_validation"]
    best = min(rows, key=lambda r: r["mean_error"])
    assert (best["components"], best["beta"]) == (bundled.components, bundled.beta)
    # the same data and choice rebuild the same prior (the cross-validation itself is in the CLI test's path)
    rebuilt = fitting.learn_lighting_prior(PROBES, components=bundled.components, beta=bundled.beta,
                                           inverse_beta=bundled.info["inverse_beta"])
    np.testing.assert_allclose(rebuilt.covariance, bundled.covariance, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rebuilt.mean, bundled.mean, rtol=1e-9, atol=1e-12)
    assert rebuilt.posterior_scale == pytest.approx(bundled.posterior_scale, rel=1e-9)


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fitting", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def test_cli_learns_a_prior_and_light_uses_it(tmp_path):
    folder = tmp_path / "probes"
    folder.mkdir()
    for name in ("grace", "quarry_01", "kiara_1_dawn", "uffizi"):
        (folder / f"{name}.hdr").write_bytes((PROBES / f"{name}.hdr").read_bytes())
    res = _cli("learn-lighting-prior", folder, "--out", tmp_path / "lab.npz", "--order", "4")
    assert res.returncode == 0, res.stderr
    assert "learned a lighting prior" in res.stdout and "4 probes" in res.stdout and "per pixel" in res.stdout
    prior = fitting.LightingPrior.load(tmp_path / "lab.npz")
    assert prior.order == 4 and len(prior.info["cross_validation"]) > 1
    assert (tmp_path / "lab.png").stat().st_size > 10_000
    again = _cli("learn-lighting-prior", folder, "--out", tmp_path / "lab.npz")
    assert again.returncode == 2 and "already exists" in again.stderr
    res = _cli("light", PROBES / f"{HELD_OUT}.hdr", "--mapping", "equirect", "--observed", "upper",
               "--prior", tmp_path / "lab.npz", "--order", "2", "--out", tmp_path / "sky.json")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "sky.json").read_text())
    assert doc["observed"]["fraction"] == pytest.approx(0.5) and doc["observed"]["mask"] == "upper"
    std = np.array(doc["uncertainty"]["radiance_std"])
    assert std.shape == (9, 3) and np.all(std > 0)
    assert np.array(doc["uncertainty"]["irradiance_std"]).shape == (512, 3)
    assert fitting.load_lighting(tmp_path / "sky.json").observed_fraction == pytest.approx(0.5)
    missing = _cli("light", PROBES / f"{HELD_OUT}.hdr", "--mapping", "equirect", "--prior", tmp_path / "no.npz",
                   "--out", tmp_path / "x.json")
    assert missing.returncode == 2 and "no such lighting prior" in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1
    few = tmp_path / "few"
    few.mkdir()
    (few / "grace.hdr").write_bytes((PROBES / "grace.hdr").read_bytes())
    res = _cli("learn-lighting-prior", few, "--out", tmp_path / "few.npz")
    assert res.returncode == 2 and "at least 3" in res.stderr and not (tmp_path / "few.npz").exists()
