"""The renderer draws every lighting model fitting.fit_lighting returns, each by its own shader code.

Two checks per family: the white furnace (a uniform sky of radiance 1, a diffuse sphere with no ground:
it reads its albedo, AO and bent normals on or off), and the model itself: on a real probe, with AO off,
each pixel of a diffuse sphere is ρ/π · E(n) of the fitted model at the pixel's normal (the normal AOV),
E from the model's own CPU evaluation (``LightingFit.irradiance_at``).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import fitting
import irradiance
from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from render import Environment, Material, OrbitCamera, Renderer, RenderSettings, sphere_mesh
from render.ao import AOSettings, bake_ao
from render.renderer import RenderError

pytestmark = pytest.mark.gl

ALBEDO = 0.5
SIZE = (64, 64)
CAMERA = OrbitCamera(azimuth=25.0, elevation=20.0, distance=3.0, fov=40.0, target=(0.0, 0.5, 0.0))
FAMILIES = ("sh", "sh2", "zh3", "ambient_cube", "sg", "sg_nonnegative")


@pytest.fixture(scope="module")
def sphere(gl_module_context):
    mesh = sphere_mesh(0.5, subdivisions=4, centre=(0.0, 0.5, 0.0))
    bake = bake_ao(gl_module_context, mesh, AOSettings(ground=False, directions=128, resolution=128,
                                                       plane_resolution=32), cache=False)
    return mesh, bake


@pytest.fixture(scope="module")
def quarry_fits(data_dir_module):
    image = irradiance.read_hdr(data_dir_module / "equirect" / "quarry_01_1k.hdr")[::8, ::8].copy()
    fits = {f: fitting.fit_lighting(image, family=f) for f in FAMILIES}
    fits["sh+lights"] = fitting.fit_lighting(image, lights=2, order=2)
    return image, fits


@pytest.fixture(scope="module")
def data_dir_module():
    from pathlib import Path

    return Path(irradiance.sample_data("equirect")).parent


@pytest.mark.parametrize("family", FAMILIES)
def test_white_furnace_under_every_model(gl_context, sphere, family):
    mesh, bake = sphere
    fit = fitting.fit_lighting(np.ones((32, 64, 3), np.float32), family=family)
    assert fit.family == family
    # the model's own error on the uniform sky: the linear families are exact, SG within its tolerance
    rel = max(2.0 ** -10, 1.5 * fit.error["max"])
    failures = []
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        obj = r.add_object(mesh, Material.diffuse(ALBEDO))
        obj.set_ao(bake)
        r.set_diffuse_lighting(fit)
        for ao, bent, prt, sun in itertools.product((False, True), repeat=4):
            settings = RenderSettings(ao=ao, bent_normals=bent, prt=prt, sun_shadows=sun)
            hdr = r.render_hdr(CAMERA, SIZE, settings)
            inside = hdr[..., 3] == 1.0
            assert inside.sum() > 0.1 * inside.size
            err = float(np.abs(hdr[..., :3][inside] / ALBEDO - 1.0).max())
            if err > rel:
                failures.append(f"ao={ao} bent={bent} prt={prt} sun={sun}: off by {err:.4f} (allowed {rel:.4f})")
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize("family", FAMILIES + ("sh+lights",))
def test_each_pixel_is_the_models_irradiance(gl_context, sphere, quarry_fits, family):
    """Quarry (a low sun): the rendered sphere, AO off, against ρ/π E(n) of the model at each pixel's normal."""
    mesh, _ = sphere
    image, fits = quarry_fits
    fit = fits[family]
    with Environment.from_probe(gl_context, image, "equirect", cube_size=16) as env, \
            Renderer(gl_context, env, timer=None) as r:
        r.add_object(mesh, Material.diffuse(ALBEDO))
        r.set_diffuse_lighting(fit)
        settings = RenderSettings(ao=False)
        hdr = r.render_hdr(CAMERA, SIZE, settings)
        normals = r.render_hdr(CAMERA, SIZE, settings, aov="normal")
    inside = hdr[..., 3] == 1.0
    # interior pixels only: an outline pixel blends the sky and its normal is not one direction
    from scipy.ndimage import binary_erosion

    inside = binary_erosion(inside, iterations=2)
    n = normals[..., :3][inside].astype(np.float64)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    expected = ALBEDO / np.pi * np.maximum(fit.irradiance_at(n), 0.0)
    scale = float(expected.mean())
    # the f16 target and its f16 normals (2^-10 relative), float32 in the shader, the GPU's bilinear SG table
    np.testing.assert_allclose(hdr[..., :3][inside], expected, rtol=0.0, atol=6e-3 * scale + 2e-3 * expected.max())
    if family not in ("sh", "sh2", "sh+lights"):
        # the model is drawn, not the probe's SH: an order-2 SH of the same probe differs by more than that
        sh_only = ALBEDO / np.pi * np.maximum(fits["sh2"].irradiance_at(n), 0.0)
        assert np.abs(sh_only - expected).max() > 5 * (6e-3 * scale + 2e-3 * expected.max())


def test_the_plane_gets_the_models_irradiance_and_bad_models_are_refused(gl_context, quarry_fits):
    image, fits = quarry_fits
    fit = fits["sg"]
    with Environment.from_probe(gl_context, image, "equirect", cube_size=16) as env, \
            Renderer(gl_context, env, timer=None) as r:
        r.set_plane(3.0, 1.0)
        r.set_diffuse_lighting(fit)
        hdr = r.render_hdr(CAMERA, SIZE, RenderSettings(), objects=False, background=False)
        up = fit.irradiance_at(np.array([[0.0, 1.0, 0.0]]))[0] / np.pi   # a white plane: E(+Y)/π
        plane = hdr[..., 3] == 0.0   # the plane writes alpha 0 (objects write 1)
        seen = hdr[..., :3][plane & (hdr[..., :3].sum(-1) > 0)]
        assert seen.shape[0] > 100
        np.testing.assert_allclose(np.median(seen, axis=0), up, rtol=3e-3)
        big = fitting.fit_lighting(image, order=10)
        with pytest.raises(RenderError, match="SH of order 10; the renderer draws orders up to 8"):
            r.set_diffuse_lighting(big)
        with pytest.raises(RenderError, match="must be a fitting.LightingFit"):
            r.set_diffuse_lighting(np.ones(9))


# --------------------------------------------------------------------------- through the CLIs
from test_render_cli import _exr, uniform_probe  # noqa: E402,F401  (a white probe of radiance 1, EXR reader)


@pytest.mark.parametrize("family", ["sg", "ambient_cube"])
def test_still_with_a_fitted_lighting_file_reads_the_albedo(tmp_path, uniform_probe, capsys, family):
    """``fitting light --family F`` then ``render still --lighting``: the white furnace through both CLIs."""
    from fitting.cli import main as fitting_main
    from render.cli import main

    light = tmp_path / "light.json"
    assert fitting_main(["light", str(uniform_probe), "--mapping", "equirect", "--family", family,
                         "--out", str(light)]) == 0
    hdr = tmp_path / "f.exr"
    code = main(["still", "--probe", str(uniform_probe), "--lighting", str(light), "--albedo", "0.5", "--specular",
                 "0", "--no-plane", "--ao", "64", "--size", "64x64", "--supersample", "1", "--cube-size", "16",
                 "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "f.png"), "--hdr-out", str(hdr)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"diffuse lighting: {family} from" in captured.out + captured.err
    linear = _exr(hdr)
    sky = np.isclose(linear, 1.0, rtol=1e-3).all(axis=-1)
    sphere = linear[~sky]
    assert sphere.shape[0] > 500
    np.testing.assert_allclose(np.median(sphere, axis=0), 0.5, rtol=1e-2)


def test_still_refuses_a_bad_lighting_file_before_any_work(tmp_path, uniform_probe, capsys):
    from render.cli import main

    bad = tmp_path / "light.json"
    bad.write_text('{"format": "something else"}')
    common = ["still", "--probe", str(uniform_probe), "--size", "32x32", "--out", str(tmp_path / "f.png")]
    assert main(common + ["--lighting", str(bad)]) == 2
    assert "not a sonda lighting file" in capsys.readouterr().err
    assert main(common + ["--lighting", str(tmp_path / "none.json")]) == 2
    assert "none.json" in capsys.readouterr().err
    assert not (tmp_path / "f.png").exists()
