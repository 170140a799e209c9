"""Diffuse lighting families (fitting.lighting_models): exact on their own functions, ranked on real probes."""

from __future__ import annotations

import math

import numpy as np
import pytest

import irradiance
from fitting import lighting_models as lm
from fitting.lighting import brute_force_irradiance, normal_grid
from irradiance import InputError


def test_a_uniform_sky_is_exact_for_every_family():
    image = np.ones((64, 128, 3), np.float32)
    for fit in lm.compare_families(image):
        e = fit.irradiance_at(normal_grid())
        # The brute-force sum's own midpoint error is ~1e-3 of π.
        np.testing.assert_allclose(e, math.pi, rtol=3e-3)
        assert fit.error["mean"] < 2e-3
    cube = next(f for f in lm.compare_families(image, families=("ambient_cube",)))
    np.testing.assert_allclose(cube.coefficients, math.pi, rtol=3e-3)   # all six colours are E = π


@pytest.mark.parametrize("family", lm.LINEAR_FAMILIES)
def test_each_family_recovers_its_own_function(family, rng):
    normals = normal_grid(64, 32)
    axis = np.array([0.3, 0.8, -0.52]) / np.linalg.norm([0.3, 0.8, -0.52]) if family == "zh3" else None
    truth = rng.uniform(0.5, 2.0, (lm.design(family, normals[:1], axis).shape[1], 3))
    target = lm.design(family, normals, axis) @ truth
    error_normals = normal_grid()
    refs = (normals, target, error_normals, lm.design(family, error_normals, axis) @ truth)
    if family == "zh3":   # its axis comes from the data: make the order-1 band point along it
        truth[1:4] = np.outer(np.array([axis[1], axis[2], axis[0]]), truth[0])
        target = lm.design(family, normals, axis) @ truth
        refs = (normals, target, error_normals, lm.design(family, error_normals, axis) @ truth)
    fit = lm.fit_family(family, refs)
    np.testing.assert_allclose(fit.coefficients, truth, rtol=1e-8, atol=1e-9)
    assert fit.error["max"] < 1e-9
    if family == "zh3":
        np.testing.assert_allclose(fit.axis, axis, atol=1e-9)


def test_families_on_real_probes_rank_as_their_bases_nest(data_dir):
    image = irradiance.read_hdr(data_dir / "equirect" / "royal_esplanade_1k.hdr")[::4, ::4].copy()
    fits = {f.family: f for f in lm.compare_families(image)}
    # SH 2 contains SH 1 and ZH3 (band 2 along one axis): a least-squares fit can only be better.
    assert fits["sh2"].error["mean"] <= fits["zh3"].error["mean"] <= fits["sh1"].error["mean"]
    assert fits["zh3"].error["mean"] < 0.9 * fits["sh1"].error["mean"]
    assert [fits[f].parameters for f in ("sh1", "zh3", "ambient_cube", "sh2")] == [12, 15, 18, 27]
    # The error is measured against the brute force on the 32 x 16 grid, with its own function.
    from fitting.lighting import irradiance_error

    reference = brute_force_irradiance(image)
    for fit in fits.values():
        again = irradiance_error(fit.irradiance_at(normal_grid()), reference)
        assert again["mean"] == pytest.approx(fit.error["mean"], abs=2e-5)


def test_an_angular_map_takes_the_brute_force_path(data_dir):
    image = irradiance.read_hdr(data_dir / "probes" / "beach_probe.hdr")[::4, ::4].copy()
    fits = lm.compare_families(image, "angular", families=("sh1", "zh3"))
    assert all(np.isfinite(f.error["mean"]) and f.error["mean"] < 0.5 for f in fits)


def test_family_errors():
    with pytest.raises(InputError, match="unknown lighting family 'sg9'"):
        lm.compare_families(np.ones((64, 128, 3), np.float32), families=("sg9",))
    with pytest.raises(InputError, match="zonal axis"):
        lm.design("zh3", normal_grid())


# --------------------------------------------------------------------------- spherical Gaussians
def _lobe_probe(axis, sharpness, amplitude, height=128):
    """A lat-long probe whose radiance is one spherical Gaussian (the frame of fitting.probe)."""
    from irradiance import probe

    d = probe.directions(height, 2 * height, "equirect")
    lobe = np.exp(sharpness * (d @ axis - 1.0))
    return (lobe[..., None] * np.asarray(amplitude)).astype(np.float32)


def test_sg_lobe_irradiance_is_the_brute_force_sum():
    """E(α; λ) of fitting._sg (quadrature, and the table the fit reads) against the brute-force
    irradiance of a probe that holds one lobe."""
    from fitting import _sg

    axis = np.array([0.36, 0.8, -0.48])
    axis /= np.linalg.norm(axis)
    normals = normal_grid()
    for sharpness in (0.5, 6.0, 40.0):
        image = _lobe_probe(axis, sharpness, (1.0, 1.0, 1.0), height=256)
        reference = brute_force_irradiance(image, normals)[:, 0]
        exact = _sg.exact_irradiance(normals @ axis, sharpness)
        np.testing.assert_allclose(exact, reference, rtol=0, atol=4e-3 * reference.max())
        import jax
        import jax.numpy as jnp

        with jax.enable_x64(True):
            table = np.asarray(_sg.lobe_irradiance(jnp.asarray(normals @ axis), jnp.asarray(sharpness)))
        np.testing.assert_allclose(table, exact, rtol=0, atol=2e-3 * exact.max())
    assert _sg.exact_irradiance(0.3, 1e-9) == pytest.approx(math.pi, rel=1e-6)     # uniform radiance
    assert _sg.exact_irradiance(1.0, 200.0) == pytest.approx(2 * math.pi / 200 * (1 - 1 / 200), rel=1e-9)


def test_sg_fit_finds_the_one_lobe_of_a_probe():
    """A probe of one lobe: the SG family stops at K = 1 with the lobe's axis, sharpness and colour."""
    axis = np.array([-0.5, 0.7, 0.5])
    axis /= np.linalg.norm(axis)
    image = _lobe_probe(axis, 8.0, (1.0, 2.0, 3.0))
    for family in ("sg", "sg_nonnegative"):
        fit = lm.fit_family(family, lm.references(image))
        assert fit.axis.shape == (1, 4) and fit.parameters == 6 and fit.shader == {"alu": 3, "texture_reads": 1}
        assert math.degrees(math.acos(min(1.0, float(fit.axis[0, :3] @ axis)))) < 1.0
        assert fit.axis[0, 3] == pytest.approx(8.0, rel=0.05)
        np.testing.assert_allclose(fit.coefficients[0], (1.0, 2.0, 3.0), rtol=0.05)
        assert fit.error["mean"] < 0.01 and fit.converged


def test_sg_fit_separates_a_sun_from_a_sky():
    """A probe of two lobes, a sharp bright one (a sun, λ = 30) and a broad dim one (a sky, λ = 1.5):
    both families stop at K = 2 and recover both axes; the non-negative one's amplitudes are ≥ 0."""
    sun, sky = np.array([0.6, 0.5, -0.62]), np.array([-0.2, 0.95, 0.24])
    sun, sky = sun / np.linalg.norm(sun), sky / np.linalg.norm(sky)
    image = _lobe_probe(sun, 30.0, (5.0, 4.5, 4.0)) + _lobe_probe(sky, 1.5, (0.3, 0.4, 0.6))
    for family in ("sg", "sg_nonnegative"):
        fit = lm.fit_family(family, lm.references(image))
        assert fit.axis.shape == (2, 4) and fit.converged
        assert fit.error["mean"] < 0.01
        order = np.argsort(-fit.axis[:, 3])                 # the sharper lobe first
        axes, sharpness = fit.axis[order, :3], fit.axis[order, 3]
        for found, true in zip(axes, (sun, sky)):
            assert math.degrees(math.acos(min(1.0, float(found @ true)))) < 3.0
        assert sharpness[0] == pytest.approx(30.0, rel=0.15) and sharpness[1] == pytest.approx(1.5, rel=0.15)
        np.testing.assert_allclose(fit.coefficients[order][0], (5.0, 4.5, 4.0), rtol=0.15)
        if family == "sg_nonnegative":
            assert np.all(fit.coefficients >= 0)
