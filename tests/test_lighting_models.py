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


def _reference_residual(free=None):
    """The SG refinement's variable-projection residual written plainly (JAX differentiates it): what the
    hand-written Jacobians of fitting._sg must equal. ``free (K, C)``: the amplitudes each channel may use
    (the non-negative fit's free set, held fixed); None: every active one."""
    import jax.numpy as jnp

    from fitting import _sg

    def residual(params, data):
        normals, target, active, values = data
        axes, sharpness = _sg._unpack(params)
        a = _sg.design(normals, axes, sharpness, values) * active
        columns = []
        for c in range(target.shape[1]):
            keep = active if free is None else jnp.asarray(free[:, c], a.dtype)
            ac = a * keep
            gram = ac.T @ ac
            ridge = 1e-9 * jnp.trace(gram) / jnp.sum(active)
            x = jnp.linalg.solve(gram + jnp.diag(1.0 - keep) + ridge * jnp.eye(a.shape[1]), ac.T @ target[:, c])
            columns.append(ac @ x - target[:, c])
        return jnp.concatenate([jnp.stack(columns, axis=1).reshape(-1), _sg._gauge(params, data)])

    return residual


def test_sg_refinement_jacobians_are_the_residuals_own():
    """The written-out Jacobians of the variable-projection residual and of its non-negative form (one
    padded lobe inactive; the non-negative one on the free set scipy's NNLS finds) equal forward- and
    reverse-mode differentiation of the plain formula; differentiating in the data is refused rather
    than answered wrong."""
    import jax
    import jax.numpy as jnp
    import scipy.optimize

    from fitting import _sg

    rng = np.random.default_rng(3)
    normals = rng.normal(size=(200, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    axes = rng.normal(size=(4, 3))
    with jax.enable_x64(True):
        lobes = (jnp.asarray(axes), jnp.asarray(rng.normal(size=4)))
        a = np.asarray(_sg.design_numpy(normals, axes, np.asarray(_sg._unpack(lobes)[1])))[:, :3]
        # a target the lobes fit with one amplitude negative: the non-negative fit's free set is smaller
        target = np.clip(a @ np.array([[1.0, 0.5, 0.2], [-0.4, 0.8, 0.1], [0.6, -0.3, 0.9]])
                         + 0.05 * rng.random((200, 3)), 0.01, None)
        free = np.stack([scipy.optimize.nnls(a, target[:, c])[0] > 0 for c in range(3)], axis=1)
        assert not free.all()
        free = np.vstack([free, np.zeros((1, 3), bool)])
        data = (jnp.asarray(normals), jnp.asarray(target), jnp.asarray([1.0, 1.0, 1.0, 0.0]),
                jnp.asarray(_sg.table_values()))
        for residual, reference in ((_sg._residual, _reference_residual()),
                                    (_sg._nonnegative_residual, _reference_residual(free))):
            np.testing.assert_allclose(residual(lobes, data), reference(lobes, data), rtol=1e-9, atol=1e-9)
            expected = jax.jacfwd(reference)(lobes, data)
            for mode in (jax.jacfwd, jax.jacrev):
                for got, want in zip(jax.jit(mode(residual))(lobes, data), expected):
                    np.testing.assert_allclose(got, want, rtol=0, atol=1e-8 * float(jnp.max(jnp.abs(want))))
        with pytest.raises(NotImplementedError, match="differentiable in its parameters only"):
            jax.jacfwd(lambda t: _sg._residual(lobes, (data[0], t) + data[2:]))(data[1])


def test_sg_nonnegative_least_squares_is_scipys():
    """fitting._sg._nnls (Lawson–Hanson inside the refinement, on the normal equations) gives scipy's
    non-negative least-squares solution on random problems, inactive (padding) lobes at 0."""
    import jax
    import jax.numpy as jnp
    import scipy.optimize

    from fitting import _sg

    rng = np.random.default_rng(5)
    solve = jax.jit(_sg._nnls)
    with jax.enable_x64(True):
        for _ in range(50):
            a = rng.random((40, 8)) ** 3
            b = a @ rng.normal(size=8) + 0.1 * rng.normal(size=40)
            active = (rng.random(8) > 0.25).astype(np.float64)
            active[0] = 1.0
            a = a * active
            x, free = solve(jnp.asarray(a.T @ a), jnp.asarray(a.T @ b), jnp.asarray(active))
            expected = np.zeros(8)
            expected[active > 0] = scipy.optimize.nnls(a[:, active > 0], b)[0]
            np.testing.assert_allclose(np.asarray(x), expected, rtol=0, atol=1e-7 * np.abs(expected).max())
            assert not np.any(np.asarray(free) & (active == 0))


def test_sg_refinement_keeps_its_last_iterate_when_steps_run_out():
    """With a budget of 3 Levenberg–Marquardt steps a two-lobe fit is not converged, yet it keeps what the
    steps found: its cost is below that of the greedy start it began from (the one-lobe fit plus a λ = 4
    lobe at the most under-predicted normal), which is what it used to return."""
    from fitting import _sg
    from fitting.lighting import _luminance

    normals = lm.normal_grid(32, 16)
    sun, sky = np.array([0.6, 0.5, -0.62]), np.array([-0.2, 0.95, 0.24])
    sun, sky = sun / np.linalg.norm(sun), sky / np.linalg.norm(sky)
    target = (_sg.exact_irradiance(normals @ sun, 30.0)[:, None] * np.array([5.0, 4.5, 4.0])
              + _sg.exact_irradiance(normals @ sky, 1.5)[:, None] * np.array([0.3, 0.4, 0.6]))

    def cost(axes, sharpness):  # with the least-squares amplitudes, as the refinement sees it
        a = _sg.design_numpy(normals, axes, sharpness)
        return float(np.sum((a @ np.linalg.lstsq(a, target, rcond=None)[0] - target) ** 2))

    short = _sg.fit_lobes(normals, target, 2, max_steps=3)
    one_axis, one_sharpness, one_amplitudes = short[0][:3]
    under = _luminance(target) - _luminance(_sg.evaluate(normals, one_axis, one_sharpness, one_amplitudes))
    start = (np.vstack([one_axis, normals[np.argmax(under)]]), np.append(one_sharpness, _sg.INITIAL_SHARPNESS))
    assert [f[4] for f in short] == [3, 3] and not short[1][3]
    assert cost(*short[1][:2]) < 0.9 * cost(*start)
    full = _sg.fit_lobes(normals, target, 2)
    assert full[1][3] and cost(*full[1][:2]) < cost(*short[1][:2])
    assert lm.irradiance_error(_sg.evaluate(normals, *full[1][:3]), target)["mean"] < 1e-3


def test_sg_lobe_heading_for_a_point_light_converges():
    """A lobe as sharp as the table allows (λ = 400, a sun) beside a sky: the refinement reaches the
    table's end and meets its stopping rule (under a sigmoid map of λ it crawled for 150 steps)."""
    from fitting import _sg

    normals = lm.normal_grid(32, 16)
    sun, sky = np.array([0.3, 0.8, -0.52]), np.array([0.0, 1.0, 0.0])
    sun /= np.linalg.norm(sun)
    target = (_sg.exact_irradiance(normals @ sun, _sg.MAX_SHARPNESS)[:, None] * np.array([300.0, 280.0, 250.0])
              + _sg.exact_irradiance(normals @ sky, 2.0)[:, None] * np.array([0.5, 0.6, 0.9]))
    fits = _sg.fit_lobes(normals, target, 2)
    axes, sharpness, amplitudes, converged, steps = fits[1]
    sharp = int(np.argmax(sharpness))
    assert converged and steps < _sg.REFINE_MAX_STEPS
    assert sharpness[sharp] == pytest.approx(_sg.MAX_SHARPNESS, rel=1e-3)
    assert math.degrees(math.acos(min(1.0, float(axes[sharp] @ sun)))) < 0.5
    np.testing.assert_allclose(amplitudes[sharp], (300.0, 280.0, 250.0), rtol=0.01)


def test_sg_table_derivatives_are_the_interpolants_own():
    """The custom JVP of the table lookup: forward and reverse mode agree with central differences of
    the bilinear interpolant inside a cell, and the NumPy evaluation is the JAX one."""
    import jax
    import jax.numpy as jnp

    from fitting import _sg

    rng = np.random.default_rng(3)
    c = rng.uniform(-0.95, 0.99, 50)
    lam = np.exp(rng.uniform(np.log(0.1), np.log(300.0), 50))
    with jax.enable_x64(True):
        f = lambda c_, l_: _sg.lobe_irradiance(c_, l_)  # noqa: E731
        value, tangent = jax.jvp(f, (jnp.asarray(c), jnp.asarray(lam)), (jnp.ones(50), jnp.zeros(50)))
        _, tangent_l = jax.jvp(f, (jnp.asarray(c), jnp.asarray(lam)), (jnp.zeros(50), jnp.ones(50)))
        grad_c = jax.grad(lambda c_: jnp.sum(f(c_, jnp.asarray(lam))))(jnp.asarray(c))
        h = 1e-7
        fd_c = (np.asarray(f(c + h, lam)) - np.asarray(f(c - h, lam))) / (2 * h)
        fd_l = (np.asarray(f(c, lam * (1 + h))) - np.asarray(f(c, lam * (1 - h)))) / (2 * h * lam)
    np.testing.assert_allclose(np.asarray(tangent), fd_c, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(grad_c), fd_c, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(tangent_l), fd_l, rtol=1e-4, atol=1e-7)
    normals = normal_grid()
    axes = rng.normal(size=(3, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    with jax.enable_x64(True):
        jax_design = np.asarray(_sg.design(jnp.asarray(normals), jnp.asarray(axes), jnp.asarray([0.3, 5.0, 90.0])))
    np.testing.assert_allclose(_sg.design_numpy(normals, axes, [0.3, 5.0, 90.0]), jax_design, rtol=1e-12, atol=1e-14)
    # normals at cos α = c from the +y axis, each with its own λ
    at_c = np.column_stack([np.sqrt(1 - c * c), c, np.zeros_like(c)])
    np.testing.assert_allclose(_sg.design_numpy(at_c, [[0.0, 1.0, 0.0]], lam[:, None])[:, 0], np.asarray(value),
                               rtol=1e-12)


# --------------------------------------------------------------------------- the choice across families
def test_auto_family_chooses_one_lobe_for_a_one_lobe_probe():
    """A probe of one spherical Gaussian: fit_lighting(family="auto") keeps the SG model (6 numbers, where
    SH needs 27 or more), every family has its row with its shader cost, and the choice is the stated
    rule: the fewest parameters among the candidates within the tolerance, then the shader cost."""
    import fitting

    axis = np.array([0.2, 0.9, -0.4])
    axis /= np.linalg.norm(axis)
    image = _lobe_probe(axis, 12.0, (4.0, 3.0, 2.0), height=64)
    fit = fitting.fit_lighting(image, family="auto", lights="auto", max_lights=1)
    assert fit.family == "sg" and fit.parameters == 6 and fit.model is not None
    assert fit.error["mean"] <= 0.01 and fit.error["meets_tolerance"]
    families = {c.family for c in fit.candidates}
    assert families == {"sh", "zh3", "ambient_cube", "sg"}
    sg = next(c for c in fit.candidates if c.family == "sg")
    assert (sg.shader_alu, sg.texture_reads, sg.order) == (3, 1, None)
    sh2 = next(c for c in fit.candidates if c.family == "sh" and c.order == 2 and c.lights == 0)
    assert sh2.shader_alu == 13 and sh2.texture_reads == 0
    meeting = [c for c in fit.candidates if c.meets_tolerance and c.converged]
    best = min(meeting, key=lambda c: (c.parameters, lm.shader_cost(c.shader_alu, c.texture_reads)))
    assert (best.family, best.parameters) == (fit.family, fit.parameters)
    # The model is the lighting: its irradiance is the brute force's, within the tolerance.
    reference = brute_force_irradiance(image)
    from fitting.lighting import irradiance_error

    assert irradiance_error(fit.irradiance_at(normal_grid()), reference)["mean"] == pytest.approx(fit.error["mean"],
                                                                                                  abs=1e-6)
    # The SH fields stay the probe's SH of order 2, for readers of SH alone.
    assert fit.order == 2 and fit.coefficients.shape == (9, 3)
    np.testing.assert_allclose(fit.coefficients, fitting.project_sh(image, 2), rtol=1e-5, atol=1e-6)
    # family="sh" (the default) is today's choice, whatever the other families would do.
    plain = fitting.fit_lighting(image, lights="auto", max_lights=1)
    assert plain.family == "sh" and plain.model is None and plain.parameters > 6
    assert {c.family for c in plain.candidates} == {"sh"}


def test_auto_gives_a_later_sg_candidate_only_the_lobes_that_could_store_fewer_numbers(data_dir):
    """Under prefer="parameters" an SG candidate is chosen only if it stores fewer numbers than every
    candidate before it that met the tolerance, so it is refined with no more lobes than that allows
    (pedestrian_overpass's sun + SG candidate was refined to 23 numbers after free SG had met 1 % with 18)."""
    import fitting

    image = irradiance.read_hdr(data_dir / "equirect" / "pedestrian_overpass_1k.hdr")[::8, ::8].copy()
    fit = fitting.fit_lighting(image, family="auto", lights="auto")
    fewest = None
    sg_rows = 0
    for c in fit.candidates:
        if c.family in ("sg", "sg_nonnegative") and fewest is not None:
            assert c.parameters < fewest, (c, fewest)
            sg_rows += 1
        if c.meets_tolerance and c.converged:
            fewest = c.parameters if fewest is None else min(fewest, c.parameters)
    assert sg_rows >= 2     # free SG, and what came after it
    meeting = [c for c in fit.candidates if c.meets_tolerance and c.converged]
    assert fit.parameters == min(c.parameters for c in meeting)
    # prefer="shader" ranks by the shader cost first: no cap by numbers stored
    shader = fitting.fit_lighting(image, family="auto", lights="auto", prefer="shader")
    assert shader.error["meets_tolerance"]


def test_a_candidate_that_did_not_converge_is_recorded_and_never_chosen(monkeypatch):
    """The rule's worst candidate: an SG fit that ran out of steps, however good its numbers look."""
    import dataclasses

    import fitting

    real = lm.fit_family

    def unconverged(family, refs, **kwargs):
        fit = real(family, refs, **kwargs)
        return dataclasses.replace(fit, converged=False, parameters=1) if family == "sg" else fit

    monkeypatch.setattr(lm, "fit_family", unconverged)
    image = _lobe_probe(np.array([0.0, 1.0, 0.0]), 12.0, (1.0, 1.0, 1.0), height=64)
    fit = fitting.fit_lighting(image, family="auto")
    sg = next(c for c in fit.candidates if c.family == "sg")
    assert not sg.converged and sg.parameters == 1
    assert fit.family != "sg" and fit.error["meets_tolerance"]


def test_one_family_alone_and_the_errors_of_the_choice():
    import fitting

    image = _lobe_probe(np.array([0.0, 0.6, 0.8]), 3.0, (1.0, 1.0, 1.0), height=32)
    cube = fitting.fit_lighting(image, family="ambient_cube")
    assert cube.family == "ambient_cube" and cube.parameters == 18 and len(cube.candidates) == 1
    np.testing.assert_allclose(cube.irradiance_at(normal_grid()), cube.model.irradiance_at(normal_grid()))
    from irradiance import probe   # the light CLI's preview: a family model at every pixel's normal
    np.testing.assert_allclose(cube.irradiance_latlong(16).reshape(-1, 3),
                               cube.model.irradiance_at(probe.directions(16, 32).reshape(-1, 3)))
    with pytest.raises(InputError, match="unknown lighting family 'sg2'"):
        fitting.fit_lighting(image, family="sg2")
    with pytest.raises(InputError, match="prefer='speed' must be 'parameters' or 'shader'"):
        fitting.fit_lighting(image, family="auto", prefer="speed")


def test_light_cli_writes_the_chosen_family_and_load_lighting_reads_it(tmp_path, data_dir):
    """``light --family auto``: the model block in light.json is read back as the same lighting; a damaged
    block is refused with what is wrong."""
    import json

    import fitting
    from fitting.cli import main

    image = irradiance.read_hdr(data_dir / "equirect" / "royal_esplanade_1k.hdr")[::8, ::8].copy()
    probe = tmp_path / "royal.hdr"
    irradiance.write_hdr(probe, image)
    out = tmp_path / "light.json"
    assert main(["light", str(probe), "--mapping", "equirect", "--family", "auto", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["family"] == doc["model"]["family"] != "sh"
    assert {c["family"] for c in doc["candidates"]} >= {"sh", "zh3", "ambient_cube"}
    back = fitting.load_lighting(out)
    fit = fitting.fit_lighting(irradiance.read_hdr(probe), family="auto")
    assert back.family == fit.family and back.parameters == fit.parameters
    np.testing.assert_allclose(back.irradiance_at(normal_grid()), fit.irradiance_at(normal_grid()), rtol=1e-6,
                               atol=1e-6 * float(np.abs(fit.irradiance_at(normal_grid())).max()))
    for damage, message in (
        (lambda d: d["model"].update(family="sg7"), "model.family 'sg7' is not one of"),
        (lambda d: d["model"].update(coefficients="x"), "must be arrays of numbers"),
        (lambda d: d["model"].update(coefficients=[[1.0, 2.0]]), "rows of 1 or 3 numbers"),
        (lambda d: d.pop("model"), "needs its 'model' block"),
    ):
        broken = json.loads(out.read_text())
        damage(broken)
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(broken))
        with pytest.raises(InputError, match=message):
            fitting.load_lighting(bad)


# --------------------------------------------------------------------------- lights with a family remainder
def _sun_and_sky(height=64):
    """A disk sun (1.5°, 1500 × the sky) on a sky that is one broad lobe: what a sun + SG model holds."""
    from irradiance import probe

    sky_axis = np.array([0.1, 0.95, 0.2]) / np.linalg.norm([0.1, 0.95, 0.2])
    sun = np.array([0.5, 0.45, -0.74]) / np.linalg.norm([0.5, 0.45, -0.74])
    image = _lobe_probe(sky_axis, 1.5, (0.5, 0.6, 0.9), height=height)
    d = probe.directions(height, 2 * height, "equirect")
    image[d @ sun > math.cos(math.radians(1.5))] += np.array([1500.0, 1400.0, 1200.0], np.float32)
    return image, sun


def test_a_family_fits_what_the_lights_leave():
    """fit_family(..., fixed=lights): one lobe recovers the sky beside a known light, and the error is that
    of light + lobe against the whole target."""
    axis = np.array([0.0, 0.8, 0.6])
    normals, error_normals = normal_grid(64, 32), normal_grid()
    from fitting import _sg

    def lobe(n):
        return _sg.exact_irradiance(n @ axis, 2.0)[:, None] * np.array([1.0, 1.5, 2.0])

    from fitting.lighting import DirectionalLight

    light = DirectionalLight(np.array([0.6, 0.64, -0.48]), np.array([8.0, 7.0, 6.0]))
    refs = (normals, lobe(normals) + light.evaluate(normals), error_normals,
            lobe(error_normals) + light.evaluate(error_normals))
    fit = lm.fit_family("sg", refs, fixed=(light.evaluate(normals), light.evaluate(error_normals)))
    assert fit.axis.shape == (1, 4) and fit.parameters == 6
    assert math.degrees(math.acos(min(1.0, float(fit.axis[0, :3] @ axis)))) < 1.0
    np.testing.assert_allclose(fit.coefficients[0], (1.0, 1.5, 2.0), rtol=0.03)
    assert fit.error["mean"] < 1e-3
    np.testing.assert_allclose(fit.irradiance_at(error_normals) + light.evaluate(error_normals), refs[3],
                               rtol=0, atol=0.01 * refs[3].mean())


def test_a_sun_with_an_sg_sky_fits_renders_and_reads_back(tmp_path):
    """family="sg", lights=1: the sun extracted, one lobe for the sky (11 numbers); the lighting is lobe +
    sun, light.json keeps both, and lights="auto" with one family is refused."""
    import json

    import fitting
    from fitting._cli_light import fit_probe
    from fitting.lighting import irradiance_error

    image, sun = _sun_and_sky()
    fit = fitting.fit_lighting(image, family="sg", lights=1)
    assert fit.family == "sg" and len(fit.lights) == 1 and fit.model.axis.shape[0] <= 2
    assert fit.parameters == fit.model.parameters + 5 and fit.error["meets_tolerance"]
    assert math.degrees(math.acos(min(1.0, float(fit.lights[0].direction @ sun)))) < 2.8   # within a pixel
    reference = brute_force_irradiance(image)
    assert irradiance_error(fit.irradiance_at(normal_grid()), reference)["mean"] == pytest.approx(
        fit.error["mean"], abs=1e-6)
    # without the sun the lobes alone miss it
    assert irradiance_error(fit.model.irradiance_at(normal_grid()), reference)["mean"] > 0.1
    options = {"mask_rect": None, "order": "auto", "tolerance": 0.01, "window": "none", "lights": 1,
               "max_order": 16, "distance": None, "family": "sg"}
    document, _, _ = fit_probe(tmp_path / "sun.hdr", image, "equirect", options)
    (tmp_path / "light.json").write_text(json.dumps(document))
    back = fitting.load_lighting(tmp_path / "light.json")
    assert back.family == "sg" and len(back.lights) == 1 and back.parameters == fit.parameters
    np.testing.assert_allclose(back.irradiance_at(normal_grid()), fit.irradiance_at(normal_grid()), rtol=1e-6,
                               atol=1e-6 * float(reference.max()))
    with pytest.raises(InputError, match="lights='auto' is a choice among models; with family='zh3'"):
        fitting.fit_lighting(image, family="zh3", lights="auto")
