"""Differential rendering (render.composite), the plane-albedo fit (fitting._plane_albedo) and the
``python -m render composite`` command, on small frames (software GL)."""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np
import pytest

from _gl import gl_context, gl_module_context, sonda_cache  # noqa: F401  (fixtures)
from _exr import read_exr_rgb
from fitting import PlaneFitError, fit_plane_albedo
from irradiance import InputError, probe, read_hdr
from render.ao import AOSettings, bake_ao
from render.composite import (CompositeScene, Compositor, ProbeView, composite, differential_composite,
                              plate_from_probe, sample_probe, view_camera)
from render.environment import Environment
from render.mesh import load_mesh
from render.renderer import Material, RenderSettings, Renderer

pytestmark = pytest.mark.gl

SIZE = (96, 72)
VIEW = ProbeView(30.0, -25.0, 50.0)


@pytest.fixture(scope="module")
def probe_image(data_dir):
    return read_hdr(data_dir / "probes" / "pisa.hdr")[..., :3]


@pytest.fixture(scope="module")
def env(gl_module_context, probe_image):
    e = Environment.from_probe(gl_module_context, probe_image, "equirect", cube_size=16, levels=2, samples=16)
    yield e
    e.release()


@pytest.fixture(scope="module")
def bunny(gl_module_context, data_dir):
    mesh = load_mesh(data_dir / "meshes" / "bunny.obj")
    return mesh, bake_ao(gl_module_context, mesh, AOSettings(directions=32, resolution=128), cache=False)


@pytest.fixture(scope="module")
def scene():
    return CompositeScene.from_view(VIEW, SIZE, camera_height=1.5, plane_albedo=(0.4, 0.4, 0.4))


@pytest.fixture(scope="module")
def plate(probe_image, scene):
    return plate_from_probe(probe_image, "equirect", scene.camera, SIZE)


def _ground_points(camera, size):
    """World (x, z) where each pixel's ray meets y = 0 (NaN above the horizon), computed from the rays."""
    d = camera.ray_directions(size)
    eye = camera.eye
    t = np.where(d[..., 1] < 0, -eye[1] / np.where(d[..., 1] < 0, d[..., 1], -1.0), np.nan)
    return eye[0] + t * d[..., 0], eye[2] + t * d[..., 2]


# --------------------------------------------------------------------------- the formula


def test_differential_composite_formula_and_clamp():
    plate = np.full((2, 3, 3), 0.5, np.float32)
    with_obj = np.zeros((2, 3, 4), np.float32)
    without = np.full((2, 3, 3), 0.4, np.float32)
    with_obj[0, 0] = (2.0, 2.0, 2.0, 1.0)        # object pixel
    with_obj[0, 1] = (0.9, 0.9, 0.9, 0.5)        # edge: half object (premultiplied sum of its samples)
    with_obj[0, 2, :3] = 0.3                      # shadowed plane: 0.5 + (0.3 − 0.4) = 0.4
    with_obj[1, 0, :3] = 0.4                      # unshadowed plane: the plate
    without[1, 1] = 1.0                           # the proxy far brighter than its shadowed self
    final, alpha = differential_composite(plate, with_obj, without)
    np.testing.assert_array_equal(final[0, 0], 2.0)
    np.testing.assert_allclose(final[0, 1], 0.5 * 0.5 + 0.9 - 0.5 * 0.4, rtol=1e-6)  # float32 rounding
    np.testing.assert_allclose(final[0, 2], 0.4, rtol=1e-6)
    np.testing.assert_array_equal(final[1, 0], 0.5)
    np.testing.assert_array_equal(final[1, 1], 0.0)  # 0.5 + 0 − 1.0 < 0: clamped
    np.testing.assert_array_equal(alpha, with_obj[..., 3])
    with pytest.raises(InputError, match="object pass has shape"):
        differential_composite(plate, with_obj[..., :3], without)


# --------------------------------------------------------------------------- plates from the probe


def test_view_camera_geometry():
    cam = view_camera(VIEW, camera_height=1.5, aim_height=0.3)
    np.testing.assert_allclose(cam.eye[1], 1.5, atol=1e-12)
    forward = (np.asarray(cam.target) - cam.eye) / cam.distance
    np.testing.assert_allclose(forward, VIEW.forward(), atol=1e-12)
    with pytest.raises(InputError, match="look down"):
        view_camera(ProbeView(0, 10, 40))
    with pytest.raises(InputError, match="elevation"):
        ProbeView(0, -95, 40)
    with pytest.raises(InputError, match="AZ,EL,FOV"):
        ProbeView.parse("1,2")


@pytest.mark.parametrize("mapping,shape", [("equirect", (16, 32)), ("angular", (24, 24)),
                                           ("cross_vertical", (32, 24))])
def test_sample_probe_at_pixel_centres_is_the_pixel(mapping, shape, rng):
    image = rng.uniform(0.1, 5.0, shape + (3,)).astype(np.float32)
    dirs = probe.directions(*shape, mapping)
    valid = probe.valid_mask(*shape, mapping)
    if mapping == "angular":  # bilinear taps of a rim pixel reach outside the disc; keep the interior
        valid &= np.hypot(*(np.indices(shape) + 0.5 - np.array(shape)[:, None, None] / 2)) < shape[0] / 2 - 1.5
    got = sample_probe(image, mapping, dirs[valid])
    # float32 image, float64 coordinates: a bilinear weight off by ~1e-12 from (1, 0, 0, 0)
    np.testing.assert_allclose(got, image[valid], rtol=1e-5)


def test_plate_from_probe_follows_the_lat_long_convention():
    # A probe linear in the pixel coordinates, I = 1 + 0.01 row + 0.002 col: bilinear interpolation
    # reproduces a linear function exactly, so each plate pixel must read the function at the
    # continuous pixel coordinates of its direction, computed here from DESIGN.md's formulas.
    h, w = 64, 128
    rows, cols = np.indices((h, w)) + 0.5
    image = np.repeat((1.0 + 0.01 * rows + 0.002 * cols)[..., None], 3, -1).astype(np.float32)
    view = ProbeView(180.0, -10.0, 40.0)  # looks at +Z, the centre column: far from the seam
    size = (40, 30)
    plate = plate_from_probe(image, "equirect", view_camera(view), size)
    # the pinhole's rays, built from the view alone
    f = view.forward()
    right = np.cross(f, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    t = math.tan(math.radians(view.fov) / 2)
    x = ((np.arange(size[0]) + 0.5) / size[0] * 2 - 1) * t * size[0] / size[1]
    y = (1 - (np.arange(size[1]) + 0.5) / size[1] * 2) * t
    xx, yy = np.meshgrid(x, y)
    d = f + xx[..., None] * right + yy[..., None] * up
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    theta = np.arccos(d[..., 1])
    phi = np.mod(np.arctan2(d[..., 0], -d[..., 2]), 2 * np.pi)
    expected = 1.0 + 0.01 * (theta / np.pi * h) + 0.002 * (phi / (2 * np.pi) * w)
    np.testing.assert_allclose(plate[..., 0], expected, rtol=2e-6)  # float32 output
    assert plate.shape == (30, 40, 3)


# --------------------------------------------------------------------------- differential rendering


def test_no_object_is_the_background_bitwise(gl_context, env, probe_image, scene, plate):
    # the full pipeline with no object
    res = composite(gl_context, env, scene, probe_image=probe_image, mesh=None,
                    settings=RenderSettings(supersample=2))
    assert res.linear.dtype == np.float32
    np.testing.assert_array_equal(res.linear, plate)
    assert not res.alpha.any()
    # and the two passes themselves: the same draw twice, so their difference is exactly 0
    with Compositor(gl_context, env, scene, mesh=None) as comp:
        with_pass, without_pass = comp.passes(SIZE, RenderSettings(supersample=2))
        final, alpha = differential_composite(plate, with_pass, without_pass)
    np.testing.assert_array_equal(final, plate)
    assert (with_pass[..., :3] > 0).any()  # the plane was drawn (not two empty frames)


@pytest.mark.parametrize("prt", [False, True])
def test_object_pixels_and_shadow(gl_context, env, bunny, scene, plate, prt):
    mesh, bake = bunny
    settings = RenderSettings(supersample=2, prt=prt)
    with Compositor(gl_context, env, scene, mesh=mesh, bake=bake) as comp:
        with_pass, without_pass = comp.passes(SIZE, settings)
        final, alpha = differential_composite(plate, with_pass, without_pass)
    with Renderer(gl_context, env, timer=None) as alone:
        alone.add_object(mesh, scene.material, ao=bake)
        object_only = alone.render_hdr(scene.render_camera(), SIZE, settings, plane=False, background=False)
    inside = alpha == 1.0
    assert inside.sum() > 200
    np.testing.assert_array_equal(final[inside], with_pass[inside][:, :3])
    # The same object drawn alone: identical fragments wherever it covers the whole pixel.
    np.testing.assert_array_equal(final[inside], object_only[inside][:, :3])
    edge = (alpha > 0) & (alpha < 1)
    assert edge.sum() > 10  # antialiased silhouette from the supersampled coverage

    gx, gz = _ground_points(scene.render_camera(), SIZE)
    lum = np.array([0.2126, 0.7152, 0.0722])
    ratio = (final @ lum) / np.maximum(plate @ lum, 1e-30)
    # below the object: ground within 0.45 of the bunny's foot, not covered by it
    below = (np.hypot(gx, gz) < 0.45) & (alpha == 0)
    assert below.sum() > 20
    assert ratio[below].mean() < (0.97 if prt else 0.9), ratio[below].mean()
    # far away (beyond the baked contact-shadow square |x|, |z| ≤ 1.5): the plate itself
    reach = np.maximum(np.abs(gx), np.abs(gz))
    far = (reach > 1.6) & (reach < 2.9) & (alpha == 0)  # (ground seen past the object is not far)
    assert far.sum() > 100
    assert ratio[far].mean() > 0.98
    # … exactly so: the same unshadowed plane in both passes (PRT: the unoccluded texel's transfer)
    np.testing.assert_array_equal(final[far], plate[far])
    assert np.all(final >= 0)


@pytest.mark.parametrize("plane_bounce", [False, True])
def test_bounced_light_tints_the_shadow(gl_context, env, bunny, scene, plate, plane_bounce):
    mesh, bake = bunny
    # plane_bounce=False: the compositor's own CPU term (uniform L̄); True (the default): the renderer's
    settings = RenderSettings(supersample=1, plane_bounce=plane_bounce)
    gx, gz = _ground_points(scene.render_camera(), SIZE)
    finals, maps, radiance, passes = {}, {}, {}, {}
    for name, albedo, bounce in (("red", (0.9, 0.1, 0.1), True), ("off", (0.9, 0.1, 0.1), False),
                                 ("black", (0.0, 0.0, 0.0), True)):
        s = dataclasses.replace(scene, material=Material.diffuse(albedo))
        with Compositor(gl_context, env, s, mesh=mesh, bake=bake, bounce=bounce) as comp:
            finals[name] = comp.composite_linear(plate, settings)
            passes[name] = comp.passes(SIZE, settings)[0]
            maps[name] = comp.bounce_map(SIZE, settings)
            radiance[name] = comp.bounce_radiance(settings)
    final_red, alpha = finals["red"]
    near = (np.hypot(gx, gz) < 0.6) & (alpha == 0)
    assert near.sum() > 20
    extra = (final_red - finals["off"][0])[near]
    # the same passes with and without the bounce term: the difference is ρ_plane (1 − A) L̄ itself,
    # except where the dark shadow was clamped at 0. The compositor's term is added in float32 to the
    # float16 pass (a few ulps); the renderer's is inside the float16 pass, so the difference of two
    # RGBA16F values, each rounded to half its spacing: one spacing of the plane's value (2⁻¹⁰ relative
    # below its power of two), plus GL's bilinear weights (8-bit fractions in llvmpipe: 2⁻⁹ of the term)
    unclamped = np.all(finals["off"][0][near] > 0, axis=-1)
    assert unclamped.sum() > 20
    if plane_bounce:
        spacing = np.spacing(passes["red"][..., :3][near][unclamped].astype(np.float16)).astype(np.float64)
        atol = spacing + 2.0 ** -9 * maps["red"][near][unclamped]
        assert np.all(np.abs(extra[unclamped] - maps["red"][near][unclamped]) <= atol)
    else:
        np.testing.assert_allclose(extra[unclamped], maps["red"][near][unclamped], rtol=1e-5, atol=1e-7)
    assert np.all(extra >= -np.spacing(passes["red"][..., :3][near].astype(np.float16)))
    # the red bunny lights the sand next to it, red far more than blue
    assert extra[:, 0].mean() > 3 * extra[:, 2].mean() > 0
    assert radiance["red"][0] > 5 * radiance["red"][2]
    assert not maps["off"].any()
    # a black object bounces nothing
    assert not radiance["black"].any() and not maps["black"].any()
    # and nothing outside the baked square, where the object hides no sky
    assert not maps["red"][np.maximum(np.abs(gx), np.abs(gz)) > bake.plane_extent].any()


def test_moving_the_object_moves_its_shadow(gl_context, env, bunny, scene, plate):
    mesh, bake = bunny
    settings = RenderSettings(supersample=1)
    with Compositor(gl_context, env, scene, mesh=mesh, bake=bake) as comp:
        _, a0 = comp.composite_linear(plate, settings)
        comp.scene = comp.scene.moved(0.5, 0.0)
        _, a1 = comp.composite_linear(plate, settings)
    cols = np.arange(SIZE[0])
    c0 = (a0.sum(0) * cols).sum() / a0.sum()
    c1 = (a1.sum(0) * cols).sum() / a1.sum()
    right = np.cross(scene.camera.target - scene.camera.eye, [0, 1, 0])
    assert np.sign(c1 - c0) == np.sign(right[0])  # +x on the plane is to the camera's right here
    assert abs(c1 - c0) > 3


# --------------------------------------------------------------------------- the albedo fit


def test_plane_albedo_fit_recovers_rendered_albedo(gl_context, env, probe_image):
    truth = (0.3, 0.5, 0.7)
    scene = CompositeScene.from_view(VIEW, SIZE, camera_height=1.5)
    settings = RenderSettings(supersample=2)
    with Renderer(gl_context, env, timer=None) as r:  # the synthetic photograph: plane + sky
        r.set_plane(scene.plane_half_size, truth)
        synthetic = r.render_hdr(scene.render_camera(), SIZE, settings)[..., :3]
    with Compositor(gl_context, env, scene) as comp:
        for robust in ("none", "huber", "trimmed"):
            fit = comp.fit_plane_albedo(synthetic, settings, robust=robust)
            # The plate is a float16 target (relative step 2^-11) and the fit averages thousands of
            # pixels: 2 % is the bound, far above what float16 leaves.
            np.testing.assert_allclose(fit.albedo, truth, rtol=0.02)
            assert fit.pixels > 1000 and fit.physical
        np.testing.assert_allclose(comp.scene.plane_albedo, fit.albedo)
    assert not jax.config.jax_enable_x64  # the fit's float64 stayed inside its own scope


def test_composite_under_a_fitted_lighting_model(gl_context, env, bunny, scene, plate, probe_image):
    """``composite(..., lighting=fit)``: the probe's own order-2 SH as a fitted model gives the plain
    composite (the same lighting, up to the two projections), and the model at twice the light fits half
    the plane albedo to the same plate and draws the object twice as bright."""
    import fitting

    mesh, bake = bunny
    s = RenderSettings(supersample=1, local_ground=False, plane_bounce=False, sun_shadows=False)
    free = dataclasses.replace(scene, plane_albedo=None)
    plain = composite(gl_context, env, free, plate=plate, mesh=mesh, bake=bake, settings=s)
    fit = fitting.fit_lighting(probe_image, order=2)
    model = composite(gl_context, env, free, plate=plate, mesh=mesh, bake=bake, settings=s, lighting=fit)
    on = plain.alpha > 0.99
    assert on.sum() > 200
    np.testing.assert_allclose(model.plane_albedo, plain.plane_albedo, rtol=0.02)
    ratio = np.median(model.linear[on].sum(-1) / np.maximum(plain.linear[on].sum(-1), 1e-6))
    assert abs(ratio - 1.0) < 0.02
    double = composite(gl_context, env, free, plate=plate, mesh=mesh, bake=bake, settings=s,
                       lighting=fitting.fit_lighting(2.0 * probe_image, order=2))
    np.testing.assert_allclose(double.plane_albedo, model.plane_albedo / 2.0, rtol=1e-2)
    ratio = np.median(double.linear[on].sum(-1) / np.maximum(model.linear[on].sum(-1), 1e-6))
    assert abs(ratio - 2.0) < 0.02
    with pytest.raises(InputError, match="PRT needs the probe's SH radiance"):
        composite(gl_context, env, free, plate=plate, mesh=mesh, bake=bake,
                  settings=dataclasses.replace(s, prt=True), lighting=fit)


def test_plane_albedo_fit_robust_to_outliers(rng):
    e = np.array([6.0, 5.0, 4.0])
    truth = np.array([0.25, 0.4, 0.6])
    plate = np.broadcast_to(truth / np.pi * e, (40, 60, 3)) * (1 + 0.01 * rng.normal(size=(40, 60, 3)))
    plate[5:15, 10:40] *= 4.0  # a bright stone: 12.5 % of the plane
    mask = np.ones((40, 60), bool)
    plain = fit_plane_albedo(plate, e, mask, robust="none").albedo
    assert np.all(plain > truth * 1.2)  # ordinary least squares is pulled up by the stone
    for robust in ("huber", "trimmed"):
        fit = fit_plane_albedo(plate, e, mask, robust=robust)
        # 1 % multiplicative noise over 2100 inliers: the mean is good to ~0.05 %; Huber keeps a
        # bounded pull from the outliers (≈ δ per outlier), hence 1 %.
        np.testing.assert_allclose(fit.albedo, truth, rtol=0.01)
    vis = np.full((40, 60), 0.5)
    np.testing.assert_allclose(fit_plane_albedo(plate * 0.5, e, mask, visibility=vis, robust="trimmed").albedo,
                               truth, rtol=0.01)


def _huber_minimiser(a, p, delta):
    """The exact 1-D Huber M-estimate: the root of Σ a·clip(p − ρa, −δ, δ), monotone in ρ (bisection)."""
    lo, hi = 0.0, 2.0 * float(np.max(p / a))
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if np.sum(a * np.clip(p - mid * a, -delta, delta)) > 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def test_huber_plane_albedo_fit_ends_the_same_way_under_rounding_changes(rng):
    # #15: a composite failed once in six runs with "the Huber plane-albedo fit did not converge", and a
    # later CI machine ended Levenberg–Marquardt's solve at another step (7e-9 relative apart) for a 1e-15
    # relative change of the plate. The fit is now the exact root of the piecewise-linear optimality
    # condition: no tolerance decides where it ends, so 1e-15 changes of the plate move the answer by
    # rounding only, the albedo the renderer gets (float32) keeps its bytes, and it is the Huber estimate.
    e = np.array([5.0, 4.0, 3.0])
    truth = np.array([0.8, 0.65, 0.5])
    plate = np.broadcast_to(truth / np.pi * e, (96, 128, 3)) * (1 + 0.05 * rng.normal(size=(96, 128, 3)))
    plate[10:40, 20:70] *= 1.8  # a bright patch (the photographer's sunlit jacket, say)
    mask = np.ones((96, 128), bool)
    base = fit_plane_albedo(plate, e, mask, robust="huber").albedo
    jitter = np.random.default_rng(5)
    for _ in range(8):
        albedo = fit_plane_albedo(plate * (1 + jitter.normal(0, 1e-15, plate.shape)), e, mask, robust="huber").albedo
        assert albedo.astype(np.float32).tobytes() == base.astype(np.float32).tobytes()
        np.testing.assert_allclose(albedo, base, rtol=1e-13)
    a = np.broadcast_to(e / np.pi, plate.shape).reshape(-1, 3)
    for c in range(3):
        p = plate.reshape(-1, 3)[:, c]
        r = p - np.sum(a[:, c] * p) / np.sum(a[:, c] ** 2) * a[:, c]
        delta = 1.345 * 1.4826 * np.median(np.abs(r - np.median(r)))
        np.testing.assert_allclose(base[c], _huber_minimiser(a[:, c], p, delta), rtol=1e-12)
    # the bright patch pulls the mean up 10 %; the Huber estimate stays within 1.5 % of the truth
    assert np.all(np.abs(base / truth - 1) < 0.015), base / truth


def test_huber_estimate_with_unlit_pixels_and_a_tie():
    from fitting._plane_albedo import _huber_estimate

    a = np.array([0.0, 1.0, 1.0, 1.0, 2.0, 0.0])
    p = np.array([9.0, 1.0, 2.0, 30.0, 4.0, -5.0])
    for delta in (0.1, 0.5, 3.0, 100.0):
        np.testing.assert_allclose(_huber_estimate(a, p, delta), _huber_minimiser(a[1:5], p[1:5], delta), rtol=1e-12)
    # δ large: every pixel an inlier, the ordinary least-squares answer Σap/Σa²
    np.testing.assert_allclose(_huber_estimate(a, p, 1e6), (1 + 2 + 30 + 8) / 7, rtol=1e-14)


def test_plane_albedo_fit_errors():
    plate = np.ones((4, 5, 3))
    with pytest.raises(PlaneFitError, match="no plane pixel is visible"):
        fit_plane_albedo(plate, np.ones(3), np.zeros((4, 5), bool))
    with pytest.raises(PlaneFitError, match="no light on the plane"):
        fit_plane_albedo(plate, np.array([1.0, 0.0, 1.0]), np.ones((4, 5), bool))
    with pytest.raises(InputError, match="mask has shape"):
        fit_plane_albedo(plate, np.ones(3), np.ones((5, 4), bool))
    bad = plate.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        fit_plane_albedo(bad, np.ones(3), np.ones((4, 5), bool))
    with pytest.raises(InputError, match="robust"):
        fit_plane_albedo(plate, np.ones(3), np.ones((4, 5), bool), robust="l1")


# --------------------------------------------------------------------------- CLI


@pytest.fixture
def _keep_context(gl_module_context):
    """The CLI makes (and releases) its own EGL context in this process, which leaves no context
    current; make the module's context current again afterwards (EGL's make-current is per thread)."""
    yield
    gl_module_context.__enter__()  # glcontext's enter = eglMakeCurrent on this context


def _cli(argv, capsys):
    from render.cli import main

    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_composite_writes_files(tmp_path, capsys, data_dir, sonda_cache, _keep_context):
    import cv2

    out, hdr, plate = tmp_path / "c.png", tmp_path / "c.exr", tmp_path / "plate.exr"
    common = ["--probe", data_dir / "probes" / "pisa.hdr", "--view", "30,-25,50", "--size", "64x48",
              "--cube-size", "16", "--ao", "16"]
    rc, stdout, err = _cli(["composite", *common, "--out", out, "--hdr-out", hdr, "--background-out", plate],
                           capsys)
    assert rc == 0, err
    assert "wrote" in stdout and "plane albedo" in stdout
    png = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert png.shape == (48, 64, 3) and png.dtype == np.uint8 and png.std() > 1
    linear, background = read_exr_rgb(hdr), read_exr_rgb(plate)
    assert linear.shape == background.shape == (48, 64, 3)
    assert np.all(linear >= 0) and np.any(linear != background)  # the sphere is in it
    rc, _, err = _cli(["composite", *common, "--no-object", "--out", tmp_path / "n.png",
                       "--hdr-out", tmp_path / "n.exr"], capsys)
    assert rc == 0, err
    np.testing.assert_array_equal(read_exr_rgb(tmp_path / "n.exr"), background)  # same half floats


def test_cli_composite_with_a_lighting_file(tmp_path, capsys, data_dir, sonda_cache, _keep_context):
    from fitting.cli import main as fitting_main

    probe_path = data_dir / "probes" / "pisa.hdr"
    light = tmp_path / "light.json"
    assert fitting_main(["light", str(probe_path), "--mapping", "equirect", "--family", "ambient_cube",
                         "--out", str(light)]) == 0
    capsys.readouterr()
    common = ["--probe", probe_path, "--view", "30,-25,50", "--size", "64x48", "--cube-size", "16", "--ao", "16"]
    rc, stdout, err = _cli(["composite", *common, "--lighting", light, "--out", tmp_path / "m.png",
                            "--hdr-out", tmp_path / "m.exr"], capsys)
    assert rc == 0, err
    assert "diffuse lighting: ambient_cube from" in err and "plane albedo" in stdout
    rc, _, err = _cli(["composite", *common, "--out", tmp_path / "p.png", "--hdr-out", tmp_path / "p.exr"], capsys)
    assert rc == 0, err
    model, plain = read_exr_rgb(tmp_path / "m.exr"), read_exr_rgb(tmp_path / "p.exr")
    assert model.shape == plain.shape == (48, 64, 3) and np.all(np.isfinite(model))
    assert np.abs(model - plain).max() > 1e-3  # the object is lit by the ambient cube, not the SH
    rc, _, err = _cli(["composite", *common, "--lighting", light, "--prt", "--out", tmp_path / "x.png"], capsys)
    assert rc == 2 and "--prt needs the probe's SH radiance" in err and not (tmp_path / "x.png").exists()


def test_cli_composite_ldr_background(tmp_path, capsys, data_dir, sonda_cache, _keep_context):
    import cv2

    photo = (np.indices((40, 56)).sum(0) % 200 + 30).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "photo.png"), np.dstack([photo] * 3))
    base = ["composite", "--probe", data_dir / "probes" / "pisa.hdr", "--background", tmp_path / "photo.png",
            "--camera-fov", "40", "--camera", "20,20,2.6", "--cube-size", "16", "--ao", "16"]
    rc, stdout, err = _cli([*base, "--out", tmp_path / "c.png", "--background-out", tmp_path / "p.exr"], capsys)
    assert rc == 0, err
    plate = read_exr_rgb(tmp_path / "p.exr")
    assert plate.shape == (40, 56, 3)
    code = photo[10, 10] / 255.0
    srgb = code / 12.92 if code <= 0.04045 else ((code + 0.055) / 1.055) ** 2.4
    np.testing.assert_allclose(plate[10, 10], srgb, rtol=2e-3)  # sRGB decoding, stored as half
    rc, _, err = _cli([*base, "--size", "64x48", "--out", tmp_path / "d.png"], capsys)
    assert rc == 2 and "is 56x40" in err
    assert not (tmp_path / "d.png").exists()


@pytest.mark.parametrize("extra,message", [
    (["--probe", "missing.hdr"], "no such file"),
    (["--view", "10,-20"], "AZ,EL,FOV"),
    (["--view", "0,30,40"], "look down"),
    (["--size", "0x0"], "width and height"),
    (["--background", "plate.exr", "--view", "0,-20,40"], "not both"),
    (["--preview"], "--preview writes no files"),
])
def test_cli_composite_bad_inputs(tmp_path, capsys, data_dir, extra, message, _keep_context):
    argv = ["composite", "--probe", data_dir / "probes" / "pisa.hdr", "--out", tmp_path / "c.png",
            "--hdr-out", tmp_path / "c.exr"]
    if extra[0] == "--probe":
        argv[2] = tmp_path / extra[1]
        extra = []
    rc, _, err = _cli(argv + extra, capsys)
    assert rc == 2
    assert err.startswith("error: ") and message in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_cli_composite_refuses_to_overwrite(tmp_path, capsys, data_dir, _keep_context):
    out = tmp_path / "c.png"
    out.write_bytes(b"keep me")
    rc, _, err = _cli(["composite", "--probe", data_dir / "probes" / "pisa.hdr", "--out", out,
                       "--hdr-out", tmp_path / "c.exr"], capsys)
    assert rc == 2 and "already exists" in err and "--force" in err
    assert out.read_bytes() == b"keep me"
    assert not (tmp_path / "c.exr").exists()


# --------------------------------------------------------------------------- preview hook


def test_composite_preview_stand_in(gl_context, env, bunny, scene, plate, probe_image, monkeypatch):
    import sys

    from render.composite import CompositePreview
    from render.renderer import read_texture

    mesh, bake = bunny
    settings = RenderSettings(supersample=1)
    comp = Compositor(gl_context, env, scene, mesh=mesh, bake=bake)
    view = CompositePreview(comp, probe_image=probe_image, mapping="equirect")
    try:
        np.testing.assert_array_equal(view.plate(SIZE), plate)  # the same cut as the still
        tex = view.render_hdr_texture(None, SIZE, settings)  # the preview's camera is ignored
        linear, alpha = comp.composite_linear(plate, settings)
        frame = read_texture(tex)
        # The GPU evaluates the same float32 expression on the same float16 passes; a fused
        # multiply-add may round once instead of twice: a few float32 ulps of the plate's scale.
        np.testing.assert_allclose(frame[..., :3], linear, rtol=1e-6, atol=1e-6 * float(plate.max()))
        np.testing.assert_array_equal(frame[..., 3], alpha)
        assert np.all(frame[..., :3] >= 0)
        # arrow right: along the camera's right on the ground; up: away from the camera
        view.move(0.1, 0.0)
        right = np.cross(np.asarray(scene.camera.target) - scene.camera.eye, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        np.testing.assert_allclose(comp.scene.object_offset, 0.1 * right[[0, 2]], atol=1e-12)
        view.move(0.0, 0.2)
        ahead = np.asarray(scene.camera.target) - scene.camera.eye
        ahead = ahead[[0, 2]] / np.linalg.norm(ahead[[0, 2]])
        np.testing.assert_allclose(np.asarray(comp.scene.object_offset) - 0.1 * right[[0, 2]], 0.2 * ahead,
                                   atol=1e-12)
        # the window's input, polled each frame (a stand-in glfw: the right arrow held, no button)
        import types

        fake = types.SimpleNamespace(KEY_LEFT=1, KEY_RIGHT=2, KEY_UP=3, KEY_DOWN=4, PRESS=1,
                                     MOUSE_BUTTON_LEFT=0, get_key=lambda win, key: int(key == 2),
                                     get_mouse_button=lambda win, button: 0)
        monkeypatch.setitem(sys.modules, "glfw", fake)
        before = np.asarray(comp.scene.object_offset)
        view.window = object()
        view.render_hdr_texture(None, SIZE, settings)
        np.testing.assert_allclose(np.asarray(comp.scene.object_offset) - before, view.step * right[[0, 2]],
                                   atol=1e-12)
        chain = view._post_chain(SIZE)
        chain.run(tex, __import__("render").PostSettings())
        assert chain.read_output().shape == (SIZE[1], SIZE[0], 3)
    finally:
        view.release()


def test_preview_composite_option_hook(gl_context, data_dir, tmp_path, monkeypatch):
    """What ``python -m render preview --composite`` calls: the preview's own scene options plus
    :func:`add_preview_composite_arguments`, turned into a run_preview factory."""
    import argparse

    from render import _cli_common as common
    from render._cli_composite import add_preview_composite_arguments, composite_preview_factory
    from render.composite import CompositePreview

    monkeypatch.setenv("SONDA_CACHE", str(tmp_path / "cache"))
    p = argparse.ArgumentParser()
    common.add_scene_arguments(p)
    common.add_post_arguments(p)
    p.add_argument("--size", default="800x600")
    add_preview_composite_arguments(p)
    args = p.parse_args(["--probe", str(data_dir / "probes" / "pisa.hdr"), "--size", "48x36", "--ao", "8",
                         "--cube-size", "16", "--composite", "--view", "10,-30,50", "--albedo", "0.6"])
    assert args.composite
    factory, size, settings = composite_preview_factory(args)
    assert size == (48, 36) and settings.supersample == 1
    view, extras = factory(gl_context)
    try:
        assert isinstance(view, CompositePreview) and view.window is None  # headless: no window to poll
        assert view.scene.material.albedo == (0.6, 0.6, 0.6)
        assert view.scene.plane_albedo is not None  # fitted to the plate while loading
        tex = view.render_hdr_texture(None, size, settings)
        assert tex.size == size
    finally:
        view.release()
        for obj in extras:
            obj.release()


@pytest.mark.slow
def test_composite_preview_window_under_xvfb(tmp_path, data_dir):
    import os
    import shutil
    import subprocess
    import sys

    import cv2

    xvfb_run = shutil.which("xvfb-run")
    assert xvfb_run, "the preview test needs Xvfb: apt-get install xvfb (Debian package 'xvfb')"
    shot = tmp_path / "shot.png"
    cmd = [xvfb_run, "-a", "-s", "-screen 0 640x480x24", sys.executable, "-m", "render", "composite",
           "--probe", str(data_dir / "probes" / "pisa.hdr"), "--view", "30,-25,50", "--size", "96x72",
           "--ao", "16", "--cube-size", "16", "--preview",
           "--frames", "3", "--screenshot", str(shot)]
    env = dict(os.environ, SONDA_CACHE=str(tmp_path / "cache"))
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "3 frames" in result.stdout
    image = cv2.imread(str(shot))
    assert image.shape == (72, 96, 3) and image.std() > 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "shot.png"]  # no still written
