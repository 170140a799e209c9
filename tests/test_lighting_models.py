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


@pytest.mark.parametrize("family", lm.FAMILIES)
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
    with pytest.raises(InputError, match="unknown lighting family 'sg'"):
        lm.compare_families(np.ones((64, 128, 3), np.float32), families=("sg",))
    with pytest.raises(InputError, match="zonal axis"):
        lm.design("zh3", normal_grid())
