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

from test_white_furnace import ALBEDO, CAMERA, SIZE  # noqa: E402  (the furnace's scene, the same sphere view)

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
    fits["sg+lights"] = fitting.fit_lighting(image, family="sg", lights=1)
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


@pytest.mark.parametrize("family", FAMILIES + ("sh+lights", "sg+lights"))
def test_each_pixel_is_the_models_irradiance(gl_context, sphere, quarry_fits, family):
    """Quarry (a low sun): the rendered sphere, AO off, against ρ/π E(n) of the model at each pixel's normal."""
    mesh, _ = sphere
    image, fits = quarry_fits
    fit = fits[family]
    with Environment.from_probe(gl_context, image, "equirect", cube_size=16) as env, \
            Renderer(gl_context, env, timer=None) as r:
        r.add_object(mesh, Material.diffuse(ALBEDO))
        r.set_diffuse_lighting(fit)
        # the lights unshadowed (in the irradiance): their shadows are the next tests'
        settings = RenderSettings(ao=False, sun_shadows=False)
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


# --------------------------------------------------------------------------- the model's lights, shadowed
def _plane_points(camera, size):
    """World points where each pixel's ray meets the plane y = 0 (H, W, 3), NaN where it does not."""
    w, h = size
    inv = np.linalg.inv(camera.projection(w / h) @ camera.view())
    cols, rows = np.meshgrid((np.arange(w) + 0.5) / w * 2 - 1, 1 - (np.arange(h) + 0.5) / h * 2)
    def unproject(z):
        p = np.stack([cols, rows, np.full_like(cols, z), np.ones_like(cols)], -1) @ inv.T
        return p[..., :3] / p[..., 3:]
    near, far = unproject(-1.0), unproject(1.0)
    t = near[..., 1] / (near[..., 1] - far[..., 1])
    points = near + t[..., None] * (far - near)
    points[~((t > 0) & (t < 1))] = np.nan
    return points


@pytest.mark.parametrize("model", ["sh+lights", "sg+lights"])
def test_each_light_of_the_model_casts_its_own_shadow(gl_context, sphere, quarry_fits, model):
    """SH + 2 lights, or a sun beside SG lobes, fitted to quarry: on a white plane, every pixel is ρ/π (E_rest(+Y) + Σ E_i l_i,y V_i(x)),
    V_i from each light's own shadow map (the CPU twin of the shader's lookup); without shadows the
    plane is uniform, the model's E(+Y)."""
    mesh, _ = sphere
    image, fits = quarry_fits
    fit = fits[model]
    assert len(fit.lights) == (2 if model == "sh+lights" else 1)
    camera = OrbitCamera(azimuth=200.0, elevation=35.0, distance=4.0, fov=50.0, target=(0.0, 0.3, 0.0))
    size = (96, 72)
    with Environment.from_probe(gl_context, image, "equirect", cube_size=16) as env, \
            Renderer(gl_context, env, timer=None) as r:
        r.add_object(mesh, Material.diffuse(ALBEDO))
        r.set_plane(3.0, 1.0)
        r.set_diffuse_lighting(fit)
        shadowed = r.render_hdr(camera, size, RenderSettings(ao=False, shadow_resolution=512))
        plain = r.render_hdr(camera, size, RenderSettings(ao=False, sun_shadows=False))
        points = _plane_points(camera, size)
        on_plane = (shadowed[..., 3] == 0.0) & np.isfinite(points[..., 0]) \
            & (np.abs(points[..., 0]) < 2.9) & (np.abs(points[..., 2]) < 2.9)
        p = points[on_plane]
        up = np.tile([0.0, 1.0, 0.0], (len(p), 1))
        model = r._diffuse
        expected = np.tile(model.irradiance_up(True), (len(p), 1))
        seen_shadow = []
        for i, (direction, e, _) in enumerate(model.lights):
            v = model.visibility(i, p, up)
            expected += v[:, None] * e[None, :] * max(float(direction[1]), 0.0)
            seen_shadow.append(float(np.mean(v < 0.5)))
    expected /= np.pi
    got = shadowed[..., :3][on_plane]
    assert on_plane.sum() > 2000
    # each light above the horizon darkens part of the plane: the test sees both shadows
    assert all(s > 0.005 for s, (d, _, _) in zip(seen_shadow, model.lights) if d[1] > 0.05), seen_shadow
    err = np.abs(got - expected).max(axis=1) / expected.max()
    assert np.median(err) < 2e-3 and np.quantile(err, 0.98) < 0.03, (np.median(err), np.quantile(err, 0.98))
    # unshadowed, the plane is the model's E(+Y)/π, everywhere
    up_all = fit.irradiance_at(np.array([[0.0, 1.0, 0.0]]))[0] / np.pi
    np.testing.assert_allclose(plain[..., :3][on_plane], np.broadcast_to(up_all, got.shape), rtol=3e-3)


def test_shadowed_lights_change_a_convex_object_only_at_its_terminator(gl_context, sphere, quarry_fits):
    """With no plane, a sphere's only shadow from a light is its own unlit side (n·l ≤ 0), which the cosine
    already removes: shadowed and unshadowed lights render the same sphere, but where a light grazes it
    (the soft shadow's kernel, as wide as the light's disk, reaches over the curved surface: a PCSS
    artefact, the sun's as well), and shadows only ever remove light."""
    mesh, _ = sphere
    image, fits = quarry_fits
    with Environment.from_probe(gl_context, image, "equirect", cube_size=16) as env, \
            Renderer(gl_context, env, timer=None) as r:
        r.add_object(mesh, Material.diffuse(ALBEDO))
        r.set_diffuse_lighting(fits["sh+lights"])
        a = r.render_hdr(CAMERA, SIZE, RenderSettings(ao=False))
        b = r.render_hdr(CAMERA, SIZE, RenderSettings(ao=False, sun_shadows=False))
        normals = r.render_hdr(CAMERA, SIZE, RenderSettings(ao=False), aov="normal")[..., :3]
        lights = r._diffuse.lights
    inside = (a[..., 3] == 1.0) & (b[..., 3] == 1.0)
    n = normals[inside] / np.linalg.norm(normals[inside], axis=1, keepdims=True)
    cosines = np.stack([n @ d for d, _, _ in lights], 1)
    scale = float(b[..., :3][inside].max())
    diff = (a[..., :3] - b[..., :3])[inside] / scale
    assert diff.max() < 2e-3                                       # never brighter
    facing_or_away = np.all((cosines > 0.5) | (cosines < 0.0), axis=1)
    assert facing_or_away.sum() > 100
    assert np.abs(diff[facing_or_away]).max() < 2e-3              # the same sphere away from the terminator
