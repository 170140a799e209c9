"""Lighting fits: brute-force reference, model selection, light extraction, inverse lighting."""

from __future__ import annotations

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fitting
import irradiance
from fitting import sh
from irradiance import InputError, probe


def read_hdr_cv2(path):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float32)


def sun_probe(h=64, sun_dir=(0.5, 0.6, -0.62), sun_radiance=2000.0, radius_deg=1.5):
    """A sky of radiance 0.5 + 0.3 y (clamped ≥ 0.1) and a small disc sun."""
    d = probe.directions(h, 2 * h)
    s = np.asarray(sun_dir) / np.linalg.norm(sun_dir)
    sky = np.maximum(0.5 + 0.3 * d[..., 1], 0.1)
    image = np.repeat(sky[..., None], 3, -1) * np.array([0.8, 0.9, 1.2])
    disc = d @ s > math.cos(math.radians(radius_deg))
    image[disc] += sun_radiance * np.array([1.0, 0.9, 0.7])
    return image.astype(np.float32), s


def test_brute_force_of_a_uniform_sky_is_pi():
    image = np.ones((64, 128, 3), np.float32)
    e = fitting.brute_force_irradiance(image)
    # Σ max(0, n·ω) Ω over 8192 pixels: midpoint error of the cosine's kink ~1e-3.
    np.testing.assert_allclose(e, math.pi, rtol=2e-3)
    assert e.shape == (512, 3)


@pytest.mark.parametrize("grid_height", [1, 8, 16, 32])
def test_fft_irradiance_on_lat_long_grids_equals_the_brute_force(data_dir, grid_height):
    from fitting.lighting import _brute_force_samples, _latlong_grid_irradiance, _latlong_grid_ok, normal_grid

    image = irradiance.read_hdr(data_dir / "equirect" / "quarry_01_1k.hdr")[::4, ::4].copy()  # 128 x 256
    assert _latlong_grid_ok(image.shape, grid_height)
    dirs, omega, radiance = sh._probe_samples(image, "equirect")
    reference = _brute_force_samples(dirs, radiance * omega[:, None], normal_grid(2 * grid_height, grid_height))
    fast = _latlong_grid_irradiance(image, grid_height)
    assert fast.shape == reference.shape
    assert np.max(np.abs(fast - reference)) < 2e-5 * np.mean(reference)
    assert not _latlong_grid_ok((128, 250), 16) and not _latlong_grid_ok((128, 257), 1)


def test_fit_lighting_is_the_same_with_the_fft_reference_and_the_brute_force(data_dir):
    image = irradiance.read_hdr(data_dir / "equirect" / "venice_sunset_1k.hdr")[::2, ::2].copy()
    fast = fitting.fit_lighting(image, order="auto", lights="auto")  # default grid: FFT reference
    slow = fitting.fit_lighting(image, order="auto", lights="auto", normals=fitting.normal_grid())
    assert [(c.order, c.lights) for c in fast.candidates] == [(c.order, c.lights) for c in slow.candidates]
    for a, b in zip(fast.candidates, slow.candidates):
        assert a.error["mean"] == pytest.approx(b.error["mean"], abs=2e-5)
    assert (fast.order, len(fast.lights)) == (slow.order, len(slow.lights))


def test_brute_force_matches_the_sh_irradiance_of_a_smooth_sky():
    coeffs = np.zeros((9, 3))
    coeffs[0], coeffs[1], coeffs[7] = 3.0, 1.0, 0.4
    d = probe.directions(128, 256).reshape(-1, 3)
    image = fitting.eval_sh(coeffs, d).reshape(128, 256, 3)
    normals = fitting.normal_grid()
    expected = fitting.eval_sh(fitting.irradiance_sh(coeffs), normals)
    got = fitting.brute_force_irradiance(image, normals)
    # Two independent integrations of the same band-limited sky: quadrature error ~1e-3.
    np.testing.assert_allclose(got, expected, rtol=2e-3, atol=2e-3)


def test_order_2_and_8_errors_on_quarry(data_dir):
    """The issue's measurement (its numbers: 5–6.5 % mean at order 2, ≈1 % at order 8)."""
    image = read_hdr_cv2(data_dir / "equirect" / "quarry_01_1k.hdr")
    ref = fitting.brute_force_irradiance(image)
    coeffs = fitting.project_sh(image, 8)
    normals = fitting.normal_grid()
    err = {o: fitting.irradiance_error(fitting.eval_sh(fitting.irradiance_sh(coeffs[: (o + 1) ** 2]), normals), ref)
           for o in (2, 8)}
    # Measured here (luminance |ΔE|/mean E on 32×16 normals): 8.3 % mean, 24 % max at order 2,
    # 1.6 % / 7.6 % at order 8. The bounds bracket those values, not the issue's rounded ones.
    assert 0.05 < err[2]["mean"] < 0.10 and 0.15 < err[2]["max"] < 0.30
    assert 0.01 < err[8]["mean"] < 0.02
    assert err[8]["mean"] < err[2]["mean"] / 4


@pytest.mark.slow
@pytest.mark.parametrize("name,order2_mean,order8_mean", [
    ("pedestrian_overpass", (0.001, 0.004), (0.0, 0.001)),
    ("royal_esplanade", (0.04, 0.07), (0.003, 0.012)),
])
def test_issue_numbers_on_other_probes(data_dir, name, order2_mean, order8_mean):
    image = read_hdr_cv2(data_dir / "equirect" / f"{name}_1k.hdr")
    fit2 = fitting.fit_lighting(image, order=2)
    fit8 = fitting.fit_lighting(image, order=8)
    # Measured: pedestrian 0.28 % (max 0.89 %) / 0.02 %; royal 4.9 % (max 11.9 %) / 0.63 %.
    assert order2_mean[0] < fit2.error["mean"] < order2_mean[1]
    assert order8_mean[0] <= fit8.error["mean"] < order8_mean[1]


def test_auto_order_picks_the_smallest_order_that_meets_the_tolerance():
    coeffs = np.zeros((9, 3))
    coeffs[0], coeffs[4], coeffs[6] = 3.0, 0.6, 0.5  # a band-2 sky
    d = probe.directions(64, 128).reshape(-1, 3)
    image = fitting.eval_sh(coeffs, d).reshape(64, 128, 3)
    fit = fitting.fit_lighting(image, order="auto", tolerance=0.01)
    assert fit.order == 2 and fit.lights == ()
    assert [c.order for c in fit.candidates] == [0, 1, 2]  # every candidate reported, stopping at the first pass
    assert not fit.candidates[1].meets_tolerance and fit.candidates[2].meets_tolerance
    assert fit.error["mean"] < 1e-3 and fit.parameters == 27
    np.testing.assert_allclose(fit.coefficients, coeffs, atol=5e-3)


def test_directional_light_is_found_and_preferred_for_a_sunny_sky():
    image, s = sun_probe()
    fit = fitting.fit_lighting(image, order=2, tolerance=0.01, lights="auto", max_lights=1)
    assert len(fit.lights) == 1
    # the lat-long evaluation (the light CLI's preview) is the per-direction one, lights included
    d = probe.directions(32, 64).reshape(-1, 3)
    np.testing.assert_allclose(fit.irradiance_latlong(32).reshape(-1, 3), fit.irradiance_at(d),
                               rtol=1e-5, atol=1e-5 * np.abs(fit.irradiance_at(d)).max())
    np.testing.assert_allclose(fit.radiance_latlong(32).reshape(-1, 3), fit.radiance_at(d),
                               rtol=1e-5, atol=1e-5 * np.abs(fit.radiance_at(d)).max())
    light = fit.lights[0]
    # The sun's power: radiance × disc solid angle 2π(1 − cos 1.5°) = 2.15e-3 sr,
    # integrated on the 64×128 grid (±15 % pixelisation of a 3-pixel disc).
    d = probe.directions(64, 128)
    omega = probe.solid_angle(64, 128)
    disc = d @ s > math.cos(math.radians(1.5))
    expected_power = 2000 * omega[disc].sum() * np.array([1.0, 0.9, 0.7])
    np.testing.assert_allclose(light.irradiance, expected_power, rtol=0.05)
    centroid = (d[disc] * omega[disc, None]).sum(0)
    centroid /= np.linalg.norm(centroid)  # where the pixelised sun really is
    assert math.degrees(math.acos(min(1.0, light.direction @ centroid))) < 0.5  # a sixth of a pixel
    assert math.degrees(math.acos(min(1.0, light.direction @ s))) < 2.8  # within a pixel of the true sun
    assert fit.error["mean"] < 0.01
    # Order-2 SH alone misses 1 % (the sun rings); the sun + order-2 remainder meets it.
    sh_only = [c for c in fit.candidates if c.lights == 0]
    assert len(sh_only) == 1 and not sh_only[0].meets_tolerance and sh_only[0].error["mean"] > 0.02
    assert fit.parameters == 27 + 5


@pytest.mark.parametrize("radius_deg", [2.0, 4.0])
def test_an_extracted_light_measures_its_angular_radius(radius_deg):
    """A uniform disk sun of known radius on a 512 × 256 sky (0.7° pixels): the light's angular radius is
    the disk's, a = sqrt(2 ⟨θ²⟩), within a pixel's pixelisation."""
    d = probe.directions(256, 512)
    s = np.array([0.3, 0.6, -0.74])
    s /= np.linalg.norm(s)
    image = np.tile(np.array([0.4, 0.5, 0.7], np.float32), (256, 512, 1))
    image[d @ s > math.cos(math.radians(radius_deg))] = 300.0
    lights, _ = fitting.extract_lights(image, 1, remainder_order=2, radius_deg=2 * radius_deg, refine=False)
    assert math.degrees(lights[0].angular_radius) == pytest.approx(radius_deg, abs=0.2)


def test_light_json_keeps_each_lights_angular_radius(tmp_path):
    import json

    from fitting._cli_light import fit_probe

    image, _ = sun_probe()
    options = {"mask_rect": None, "order": 2, "tolerance": 0.01, "window": "none", "lights": 1,
               "max_order": 16, "distance": None}
    document, _, fit = fit_probe(tmp_path / "sun.hdr", image, "equirect", options)
    (tmp_path / "light.json").write_text(json.dumps(document))
    back = fitting.load_lighting(tmp_path / "light.json")
    assert len(back.lights) == 1
    assert back.lights[0].angular_radius == pytest.approx(fit.lights[0].angular_radius, abs=1e-9)
    assert math.degrees(fit.lights[0].angular_radius) == pytest.approx(1.5, abs=1.0)  # a 1.5° disc, 2.8° pixels


def test_extract_lights_api():
    image, s = sun_probe()
    lights, remainder = fitting.extract_lights(image, 1, remainder_order=2, refine=False)
    assert remainder.shape == (9, 3)
    assert lights[0].direction @ s > math.cos(math.radians(2.8))  # within a pixel of the true sun
    # The remainder is the sky without the sun: its mean radiance L_00/√(4π) ≈ 0.5·colour.
    np.testing.assert_allclose(remainder[0] / math.sqrt(4 * math.pi), 0.5 * np.array([0.8, 0.9, 1.2]), rtol=0.05)


@pytest.mark.slow  # ~12 s; the fast twin is test_sh.py::test_windows_and_deringing (a point light)
def test_dering_removes_negative_lobes_on_quarry(data_dir):
    image = read_hdr_cv2(data_dir / "equirect" / "quarry_01_1k.hdr")
    coeffs = fitting.project_sh(image, 6)
    n = sh.fibonacci_directions(20000)
    raw = fitting.eval_sh(coeffs, n)
    assert raw.min() < -0.05 * raw.mean()  # the sun rings through order 6: deep negative radiance lobes
    windowed = fitting.eval_sh(fitting.window_sh(coeffs, "dering", target="radiance"), n)
    assert windowed.min() > -1e-4 * windowed.mean()  # none left (float32 rounding between samples)
    # The irradiance of the windowed radiance stays positive too (a cosine-smoothed positive function).
    fit = fitting.fit_lighting(image, order=6, window="dering")
    assert fitting.eval_sh(fit.irradiance, n).min() > 0


# --------------------------------------------------------------------------- inverse lighting
def _scene(rng, n=600, order=2):
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    truth = np.zeros(((order + 1) ** 2, 3))
    truth[0] = [2.0, 1.8, 1.5]
    truth[1:4] = rng.normal(scale=0.4, size=(3, 3))
    truth[4:9] = rng.normal(scale=0.2, size=(5, 3))
    return normals, truth


def test_inverse_lighting_known_albedo_recovers_the_lighting(rng):
    normals, truth = _scene(rng)
    albedo = np.array([0.7, 0.5, 0.3])
    visibility = rng.uniform(0.5, 1.0, size=len(normals))
    e = fitting.eval_sh(fitting.irradiance_sh(truth), normals).astype(np.float64)
    pixels = albedo / math.pi * visibility[:, None] * e
    result = fitting.inverse_lighting(normals, pixels, 2, visibility=visibility, albedo=albedo)
    # float32 synthesis of the pixels (1e-7 relative) amplified by the conditioning (~10).
    np.testing.assert_allclose(result.coefficients, truth, atol=1e-4)
    assert result.residual_rms < 1e-5


def test_inverse_lighting_unknown_albedo_gauge(rng):
    normals, truth = _scene(rng)
    albedo = np.array([0.7, 0.5, 0.3])
    e = fitting.eval_sh(fitting.irradiance_sh(truth), normals).astype(np.float64)
    pixels = albedo / math.pi * e
    result = fitting.inverse_lighting(normals, pixels, 2, albedo_scale="unknown")
    # Gauge: mean radiance 1 per channel, i.e. L_00 = √(4π); the rest scales with it.
    np.testing.assert_allclose(result.coefficients[0], math.sqrt(4 * math.pi), rtol=1e-12)
    np.testing.assert_allclose(result.coefficients, truth / truth[0] * math.sqrt(4 * math.pi), atol=1e-4)
    np.testing.assert_allclose(result.albedo, albedo * truth[0] / math.sqrt(4 * math.pi), rtol=1e-4)


def test_inverse_lighting_gradients_match_finite_differences(rng):
    normals, truth = _scene(rng, n=80)
    e = fitting.eval_sh(fitting.irradiance_sh(truth), normals).astype(np.float64)
    pixels = 0.6 / math.pi * e
    vis = rng.uniform(0.6, 1.0, size=len(normals))
    with jax.enable_x64(True):
        n64, p64, v64 = jnp.asarray(normals), jnp.asarray(pixels), jnp.asarray(vis)
        probe_vec = jnp.asarray(rng.normal(size=(9, 3)))

        def loss(p, v, nn, unknown):
            nn = nn / jnp.linalg.norm(nn, axis=1, keepdims=True)
            c, a, _ = fitting.inverse_lighting_jax(nn, p, v, order=2, albedo=0.6, unknown_albedo=unknown,
                                                   regularization=1e-3, laplacian_power=1.0)
            return jnp.sum(c * probe_vec) + jnp.sum(a)

        loss = jax.jit(loss, static_argnums=3)
        for unknown in (True,):  # the unknown-albedo path contains the known one, plus the gauge
            grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)), static_argnums=3)(p64, v64, n64, unknown)
            for arg, g in enumerate(grads):
                args = [p64, v64, n64]
                direction = jnp.asarray(rng.normal(size=args[arg].shape))
                h = 1e-6
                plus = list(args)
                minus = list(args)
                plus[arg] = args[arg] + h * direction
                minus[arg] = args[arg] - h * direction
                fd = (loss(*plus, unknown) - loss(*minus, unknown)) / (2 * h)
                # Central differences in float64: truncation ~h² and rounding ~1e-16/h ≈ 1e-10.
                np.testing.assert_allclose(float(jnp.sum(g * direction)), float(fd), rtol=1e-6, atol=1e-8)


def test_inverse_lighting_errors(rng):
    normals, _ = _scene(rng, n=20)
    with pytest.raises(InputError, match="unit vectors"):
        fitting.inverse_lighting(normals * 2, np.ones((20, 3)), 2)
    with pytest.raises(InputError, match="albedo_scale"):
        fitting.inverse_lighting(normals, np.ones((20, 3)), 2, albedo_scale="maybe")
    with pytest.raises(InputError, match="pixel_values"):
        fitting.inverse_lighting(normals, np.ones((19, 3)), 2)
    with pytest.raises(InputError, match="determine"):
        fitting.inverse_lighting(normals[:3], np.ones((3, 3)), 4)


def test_fit_lighting_errors():
    image = np.ones((16, 32, 3), np.float32)
    with pytest.raises(InputError, match="tolerance"):
        fitting.fit_lighting(image, tolerance=-1)
    with pytest.raises(InputError, match="window"):
        fitting.fit_lighting(image, order=2, window="box")
    with pytest.raises(InputError, match="lights"):
        fitting.fit_lighting(image, order=2, lights=-2)
    with pytest.raises(InputError, match="mapping"):
        fitting.fit_lighting(image, "fisheye", order=2)
    # a black probe is a clear error under every model search (with lights it was a failed solve's
    # RuntimeError after a division by zero)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for kwargs in ({}, {"lights": "auto"}, {"family": "auto", "lights": "auto"}, {"family": "sg", "lights": 1}):
            with pytest.raises(InputError, match="is the probe black"):
                fitting.fit_lighting(np.zeros_like(image), **kwargs)


# --------------------------------------------------------------------------- the lighting file read back
def test_light_json_reads_back_as_the_same_model(tmp_path, data_dir):
    """``python -m fitting light`` writes light.json; fitting.load_lighting reads the same model back: the
    same irradiance at every normal, the same lights, error and candidates."""
    import json

    from fitting._cli_light import fit_probe

    image = irradiance.read_hdr(data_dir / "probes" / "grace.hdr")
    options = {"mask_rect": None, "order": "auto", "tolerance": 0.01, "window": "none", "lights": "auto",
               "max_order": 16, "distance": None}
    document, _, fit = fit_probe(data_dir / "probes" / "grace.hdr", image, "equirect", options)
    path = tmp_path / "light.json"
    path.write_text(json.dumps(document))
    back = fitting.load_lighting(path)
    normals = fitting.normal_grid()
    np.testing.assert_allclose(back.irradiance_at(normals), fit.irradiance_at(normals), rtol=1e-6, atol=1e-7)
    assert back.order == fit.order and len(back.lights) == len(fit.lights) >= 1
    for a, b in zip(back.lights, fit.lights):
        assert 0 < a.angular_radius == pytest.approx(b.angular_radius, abs=1e-9)
    assert back.parameters == fit.parameters and back.error["mean"] == pytest.approx(fit.error["mean"])
    assert [c.order for c in back.candidates] == [c.order for c in fit.candidates]


@pytest.mark.parametrize("damage,message", [
    (lambda d: d.update(format="something else"), "not a sonda lighting file"),
    (lambda d: d.update(order=-1), "order -1"),
    (lambda d: d["coefficients"].update(radiance=d["coefficients"]["radiance"][:-1]), "shape"),
    (lambda d: d["coefficients"]["irradiance"][0].__setitem__(0, float("nan")), "NaN or Inf"),
    (lambda d: d["lights"].append({"direction": [0, 0, 2], "irradiance": [1, 1, 1]}), "unit vector"),
    (lambda d: d["lights"].append({"direction": [0, 0, 1], "irradiance": [1, -1, 1]}), "negative"),
    (lambda d: d["lights"].append({"direction": [0, 0, 1], "irradiance": [1, 1, 1], "angular_radius": 2.0}),
     "more than a hemisphere"),
    (lambda d: d.pop("coefficients"), "lacks"),
])
def test_a_damaged_light_json_is_refused_with_what_is_wrong(tmp_path, damage, message):
    import json

    doc = {"format": "sonda SH lighting v1", "order": 1, "window": "none",
           "coefficients": {"radiance": [[1.0, 1.0, 1.0]] * 4, "irradiance": [[3.0, 3.0, 3.0]] * 4},
           "lights": [], "error": {"mean": 0.01, "max": 0.02}}
    damage(doc)
    path = tmp_path / "light.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(irradiance.InputError, match=message) as info:
        fitting.load_lighting(path)
    assert "light.json" in str(info.value)


def _light_problem(noise: float, seed: int = 0):
    """Two directional lights and an order-2 SH remainder seen at the 64 × 32 fit grid, and a start
    0.05 rad off the true directions: the light-direction refinement's inputs."""
    from fitting import lighting

    rng = np.random.default_rng(seed)
    normals = lighting.normal_grid(64, 32)
    even = lighting._even_basis(normals, 2)
    truth = np.array([[0.6, 0.4], [1.2, -2.0]])
    linear = np.concatenate([[[3.0, 2.5, 2.0], [1.0, 1.2, 1.5]], rng.normal(0.0, 0.3, (even.shape[1], 3))])
    linear[2] += 2.0  # a positive ambient band
    with jax.enable_x64(True):  # float64 arrays, as fit_lighting makes them
        target = np.asarray(lighting._light_design(jnp.asarray(truth), jnp.asarray(normals), jnp.asarray(even))) @ linear
        target = target + noise * rng.normal(size=target.shape) * target.mean()
        start = (jnp.asarray(truth + 0.05), jnp.asarray(np.zeros_like(linear)))
        return truth, start, (jnp.asarray(normals), jnp.asarray(even), jnp.asarray(target))


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_light_refinement_by_variable_projection_matches_the_joint_solve(noise):
    """Levenberg–Marquardt on the directions alone, the colours and SH bands eliminated (Golub & Pereyra),
    reaches the minimiser of Levenberg–Marquardt on every parameter: the same directions (the true ones
    without noise) and the same residual."""
    from fitting import lighting

    truth, start, data = _light_problem(noise)
    with jax.enable_x64(True):
        (angles, linear), converged, before, after = lighting._refine_projected(start[0], jnp.ones(2), *data)
        assert bool(converged) and float(after) < float(before)
        joint, usable = lighting._refine_directions((start[0], jnp.zeros_like(linear)), *data)
        assert bool(usable)
        joint_cost = float(jnp.sum(lighting._light_model_residual(joint, data) ** 2))
    np.testing.assert_allclose(np.asarray(angles), np.asarray(joint[0]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(linear), np.asarray(joint[1]), rtol=1e-5, atol=1e-6)
    # equal costs, to the normal equations' precision where the fit is exact (no noise: both ~0)
    assert float(after) == pytest.approx(joint_cost, rel=1e-9, abs=1e-12 * float(np.sum(np.asarray(data[2]) ** 2)))
    if noise == 0.0:
        np.testing.assert_allclose(np.asarray(angles), truth, atol=1e-7)



def test_light_refinement_jacobian_is_the_residuals_own():
    """The written-out Jacobian of the variable-projection residual (fitting._varpro), with a padded light,
    equals forward- and reverse-mode differentiation of the plain formula (the projected solve)."""
    from fitting import lighting

    _, start, (normals, even, target) = _light_problem(0.01)
    with jax.enable_x64(True):
        angles = jnp.concatenate([start[0], jnp.asarray([[0.5, 0.5]])])
        data = (jnp.asarray([1.0, 1.0, 0.0]), normals, even, target)

        def plain(angles, data):
            design, keep = lighting._projected_design(angles, *data[:3])
            return (design @ lighting._projected_solve(design, keep, data[3]) - data[3]).reshape(-1)

        np.testing.assert_allclose(lighting._projected_residual(angles, data), plain(angles, data), rtol=0, atol=1e-12)
        want = jax.jacfwd(plain)(angles, data)
        for mode in (jax.jacfwd, jax.jacrev):
            got = jax.jit(mode(lighting._projected_residual))(angles, data)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(want))))
        assert not np.any(np.asarray(want)[:, 2])  # the padded light moves nothing

def test_light_refinement_padded_to_more_lights_is_the_same_fit():
    """Padded to 3 or 5 light slots (inert: their columns zeroed, their unknowns decoupled), the refinement
    of 2 lights returns the same directions and linear part as unpadded, from one compilation per slot
    count instead of one per light count."""
    from fitting import lighting

    truth, start, data = _light_problem(0.01)
    with jax.enable_x64(True):
        results = [lighting._refine_lights(start, *data, slots=slots) for slots in (None, 3, 5)]
    for (angles, linear), usable in results:
        assert usable and angles.shape == (2, 2) and linear.shape == results[0][0][1].shape
        np.testing.assert_allclose(angles, results[0][0][0], atol=1e-8)
        np.testing.assert_allclose(linear, results[0][0][1], rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(results[0][0][0], truth, atol=0.01)


def test_light_refinement_falls_back_to_the_joint_solve(monkeypatch):
    """Where the refinement by variable projection fails (here made to: no convergence), Levenberg–Marquardt
    on every parameter answers."""
    from fitting import lighting

    truth, start, data = _light_problem(0.0)
    real = lighting._refine_projected

    def failing(*args):
        (angles, linear), _, before, after = real(*args)
        return (angles + 1.0, linear), np.False_, before, after

    monkeypatch.setattr(lighting, "_refine_projected", failing)
    with jax.enable_x64(True):
        (angles, _), usable = lighting._refine_lights(start, *data)
    assert usable is True
    np.testing.assert_allclose(np.asarray(angles), truth, atol=1e-6)


def test_the_light_refinement_is_a_cacheable_program():
    """A compiled program that calls back into Python is never kept in JAX's persistent cache, so every
    process (each batch worker, each CLI run) compiled it again: 0.8 s a light count. Lineax's tangent
    solves carry such a callback (an error check), so the refinement, which Levenberg–Marquardt differentiates,
    solves its linear part without lineax; neither refinement may call back."""
    from fitting import lighting

    _, start, data = _light_problem(0.0)
    with jax.enable_x64(True):
        projected = lighting._refine_projected.lower(start[0], jnp.ones(2), *data).as_text()
        joint = lighting._refine_directions.lower(start, *data).as_text()
    assert "lapack_dpotrf" in projected  # the Cholesky factorisation is there
    assert "python_cpu_callback" not in projected and "python_cpu_callback" not in joint


def test_to_device_stages_an_array_without_compiling():
    """``jnp.asarray`` of a NumPy array compiles a ``jit(stage)`` program per new shape in JAX 0.10 (20 of a
    worker's first fit's 46 compilations); :func:`fitting.sh.to_device` copies, compiling nothing, with
    the same dtype rules, and passes a JAX array through."""
    import logging

    from fitting.sh import to_device

    compiled = []

    class Record(logging.Handler):
        def emit(self, record):
            if record.getMessage().startswith("Compiling"):
                compiled.append(record.getMessage())

    handler, logger = Record(), logging.getLogger("jax")
    previous_level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    try:
        with jax.log_compiles(True):
            a = to_device(np.ones((3, 5, 7)))
            with jax.enable_x64(True):
                b = to_device(np.ones((7, 5, 3)))
            c = to_device(np.ones((2, 9)), np.float32)
            assert compiled == []
            jnp.asarray(np.ones((3, 1, 4, 1, 5, 9)))  # a shape nothing else stages
    finally:
        logger.removeHandler(handler)
        logger.setLevel(previous_level)
    assert len(compiled) == 1 and "stage" in compiled[0]   # what to_device avoids
    assert (a.dtype, b.dtype, c.dtype) == (jnp.float32, jnp.float64, jnp.float32)
    assert to_device(a) is a
    np.testing.assert_array_equal(np.asarray(a), np.ones((3, 5, 7)))


@pytest.mark.parametrize("name, size, passes_order_4", [("beach_probe", None, False), ("grace", 192, True)])
def test_a_per_pixel_probe_projected_to_order_4_first_fits_as_one_projected_to_the_top(
        data_dir, monkeypatch, name, size, passes_order_4):
    """An angular map (no separable sum) is projected to FIRST_PROJECTION_ORDER first and to the top order
    only when the search goes past it: the candidates, their errors and the chosen model are those of one
    projection to the top order (the old way), whether the search stops at order ≤ 4 (Funston Beach) or not
    (Grace Cathedral, resampled to an angular map)."""
    from fitting import lighting as lighting_module

    if size is None:
        image = irradiance.read_hdr(data_dir / "probes" / f"{name}.hdr")
    else:
        image = probe.resample(irradiance.read_hdr(data_dir / "probes" / f"{name}.hdr"), "equirect",
                                          "angular", (size, size))
    calls = []
    project = lighting_module.project_weighted
    monkeypatch.setattr(lighting_module, "project_weighted", lambda d, w, o: calls.append(o) or project(d, w, o))
    staged = fitting.fit_lighting(image, mapping="angular", order="auto", lights="auto")
    assert calls == ([4, 16] if passes_order_4 else [4])
    assert any(c.order > 4 for c in staged.candidates) == passes_order_4
    monkeypatch.setattr(lighting_module, "FIRST_PROJECTION_ORDER", 99)
    calls.clear()
    whole = fitting.fit_lighting(image, mapping="angular", order="auto", lights="auto")
    assert calls == [16]
    assert [(c.order, c.lights) for c in staged.candidates] == [(c.order, c.lights) for c in whole.candidates]
    for a, b in zip(staged.candidates, whole.candidates):
        assert a.error["mean"] == pytest.approx(b.error["mean"], rel=1e-5, abs=1e-7)
    assert (staged.order, len(staged.lights)) == (whole.order, len(whole.lights))
    scale = np.max(np.abs(whole.coefficients))
    np.testing.assert_allclose(staged.coefficients, whole.coefficients, rtol=0, atol=1e-5 * scale)


def _per_pixel_reference(image, mapping, mask=None):
    from fitting.lighting import _brute_force_samples, normal_grid

    dirs, omega, radiance = sh._probe_samples(image, mapping, None, mask)
    both = _brute_force_samples(dirs, radiance * omega[:, None], np.concatenate([normal_grid(), normal_grid(64, 32)]))
    return both[:512], both[512:]


@pytest.mark.parametrize("case", ["beach angular", "uffizi cube 64", "quarry upper half"])
def test_a_binned_reference_is_within_1e_5_of_the_per_pixel_sum_on_average(data_dir, case):
    """Probes without a separable sum have their pixels' power binned into a 512 × 1024 lat-long and summed
    by FFT. Against the pixel-by-pixel brute force, on both grids: within 3e-5 of the mean irradiance on
    average over the normals and 4e-3 in any channel at the worst one (3.0e-3 measured: a normal at the
    terminator of quarry's sun, which the binning moves by up to a fifth of a degree); quarry's own brute force changes by 1.4e-3 on average
    and 5.2e-3 at worst between its 1k lat-long and its 2 × 2 box mean."""
    from fitting.lighting import LUMINANCE_WEIGHTS, _binned_power, _reference_irradiance

    mask = None
    if case == "beach angular":
        image, mapping = irradiance.read_hdr(data_dir / "probes" / "beach_probe.hdr"), "angular"
    elif case == "uffizi cube 64":
        image, mapping = probe.resample(irradiance.read_hdr(data_dir / "probes" / "uffizi.hdr"), "equirect", "cube", 64), "cube"
    else:
        image, mapping = irradiance.read_hdr(data_dir / "equirect" / "quarry_01_1k.hdr")[::2, ::2].copy(), "equirect"
        mask = np.zeros(image.shape[:2], bool)
        mask[: image.shape[0] // 2] = True
    samples = sh._probe_samples(image, mapping, None, mask)
    binned = _reference_irradiance(image, mapping, mask, samples)
    exact = _per_pixel_reference(image, mapping, mask)
    scale = float(np.mean(exact[0] @ LUMINANCE_WEIGHTS))
    for got, want in zip(binned, exact):
        error = np.abs(got - want) / scale
        assert np.mean(error) < 3e-5
        assert np.max(error) < 4e-3
    dirs, omega, radiance = samples
    power = radiance * omega[:, None]
    binned_power = _binned_power(dirs, power).astype(np.float64)
    np.testing.assert_allclose(binned_power.sum(axis=(0, 1)), power.sum(axis=0), rtol=1e-6)


def test_a_small_probe_is_binned_as_accurately(data_dir):
    """A 16² cube (1536 pixels of 5.6°): the binning moves each pixel by at most a fifth of a degree whatever
    the probe's own pixel size, so its reference is within 1e-5 of the per-pixel sum on average and 5e-4 at
    the worst normal and channel (measured on Grace: 4.1e-6, and 2.2e-4 on the fit grid)."""
    from fitting.lighting import LUMINANCE_WEIGHTS, _reference_irradiance

    image = probe.resample(irradiance.read_hdr(data_dir / "probes" / "grace.hdr"), "equirect", "cube", 16)
    samples = sh._probe_samples(image, "cube")
    assert len(samples[0]) == 6 * 16 * 16
    binned, exact = _reference_irradiance(image, "cube", None, samples), _per_pixel_reference(image, "cube")
    scale = float(np.mean(exact[0] @ LUMINANCE_WEIGHTS))
    for got, want in zip(binned, exact):
        error = np.abs(got - want) / scale
        assert np.mean(error) < 1e-5 and np.max(error) < 5e-4


def test_a_large_probe_is_binned_in_chunks_as_by_its_matrix(data_dir, monkeypatch):
    """Probes above MAX_CACHED_BIN_PIXELS are binned chunk by chunk (no matrix held): the same power map as
    the cached matrix gives, to float rounding, whatever the chunk size."""
    from fitting import lighting as lighting_module

    image = irradiance.read_hdr(data_dir / "probes" / "beach_probe.hdr")
    dirs, omega, radiance = sh._probe_samples(image, "angular")
    power = radiance * omega[:, None]
    by_matrix = lighting_module._binned_power(dirs, power, lighting_module._probe_bins(640, 640, "angular", None))
    monkeypatch.setattr(lighting_module, "_BIN_CHUNK", 100_000)  # four chunks, the last one short
    by_chunks = lighting_module._binned_power(dirs, power)
    np.testing.assert_allclose(by_chunks, by_matrix, rtol=1e-6, atol=1e-6 * float(by_matrix.max()))
    monkeypatch.setattr(lighting_module, "MAX_CACHED_BIN_PIXELS", 1000)
    samples = (dirs, omega, radiance)
    chunked = lighting_module._reference_irradiance(image, "angular", None, samples)
    monkeypatch.setattr(lighting_module, "MAX_CACHED_BIN_PIXELS", 1 << 20)
    cached = lighting_module._reference_irradiance(image, "angular", None, samples)
    for a, b in zip(chunked, cached):
        np.testing.assert_allclose(a, b, rtol=1e-5)


def test_fit_lighting_chooses_the_same_model_with_the_binned_reference(data_dir):
    image = irradiance.read_hdr(data_dir / "probes" / "beach_probe.hdr")
    binned = fitting.fit_lighting(image, mapping="angular", order="auto", lights="auto")
    exact = fitting.fit_lighting(image, mapping="angular", order="auto", lights="auto", normals=fitting.normal_grid())
    assert [(c.order, c.lights) for c in binned.candidates] == [(c.order, c.lights) for c in exact.candidates]
    for a, b in zip(binned.candidates, exact.candidates):
        assert a.error["mean"] == pytest.approx(b.error["mean"], abs=1e-4)
    assert (binned.order, len(binned.lights)) == (exact.order, len(exact.lights))


def test_the_error_grid_basis_is_cached_read_only_and_exact(data_dir):
    from fitting.lighting import _error_grid_basis, basis_array, normal_grid

    table = _error_grid_basis(8)
    assert table is _error_grid_basis(8) and not table.flags.writeable
    np.testing.assert_array_equal(table, basis_array(normal_grid(), 8))
    image = irradiance.read_hdr(data_dir / "equirect" / "venice_sunset_1k.hdr")[::4, ::4].copy()
    first, second = (fitting.fit_lighting(image, order="auto") for _ in range(2))
    np.testing.assert_array_equal(first.coefficients, second.coefficients)
    assert first.error == second.error
