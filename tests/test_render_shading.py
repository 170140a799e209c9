"""Correctness of the scene pass: white furnace, SH diffuse against brute force, mirror reflections."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import sph_harm_y

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from irradiance import probe, read_hdr
from render import Environment, Material, OrbitCamera, Renderer, RenderSettings, sphere_mesh
from render import _adapters

pytestmark = pytest.mark.gl

SIZE = (96, 96)
# float16 target: relative spacing 2^-10 ≈ 1e-3 just below 1, so a read-back value is within ~5e-4 relative.
F16_REL = 2.0 ** -10


def _camera():
    return OrbitCamera(azimuth=30.0, elevation=20.0, distance=3.0, fov=30.0, target=(0.0, 0.0, 0.0))


def _sphere_scene(ctx, env, material, **settings):
    r = Renderer(ctx, env)
    r.add_object(sphere_mesh(0.5, subdivisions=5, centre=(0.0, 0.0, 0.0)), material)
    return r


def _normals(r, cam, size=SIZE):
    aov = r.render_hdr(cam, size, aov="normal")
    mask = aov[..., 3] > 0.5
    n = aov[..., :3]
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    return n, mask


@pytest.mark.parametrize("order,supersample", [(2, 1), (8, 1), (2, 2)])
def test_white_furnace(gl_context, order, supersample):
    # A constant probe (radiance 1) through the whole path: equirect → cube faces and SH projection.
    image = np.ones((32, 64, 3), np.float32)
    with Environment.from_probe(gl_context, image, "equirect", cube_size=16) as env:
        with _sphere_scene(gl_context, env, Material.diffuse(0.5)) as r:
            hdr = r.render_hdr(_camera(), SIZE, RenderSettings(sh_order=order, supersample=supersample))
    obj = hdr[..., 3] == 1.0
    bg = hdr[..., 3] == 0.0
    assert obj.sum() > 0.2 * obj.size and bg.sum() > 0.2 * obj.size
    # albedo/π · E with E = π: 0.5 exactly up to float32 shading and the float16 target.
    np.testing.assert_allclose(hdr[obj][:, :3], 0.5, rtol=F16_REL)
    np.testing.assert_allclose(hdr[bg][:, :3], 1.0, rtol=F16_REL)


def _scipy_sh(dirs, order):
    """Real orthonormal SH without the Condon–Shortley phase, from scipy's complex Y_l^m."""
    theta = np.arccos(np.clip(dirs[..., 2], -1, 1))
    phi = np.arctan2(dirs[..., 1], dirs[..., 0])
    out = []
    for l in range(order + 1):
        for m in range(-l, l + 1):
            y = sph_harm_y(l, abs(m), theta, phi) * (-1.0) ** abs(m)  # undo the CS phase
            out.append(y.real if m == 0 else np.sqrt(2) * (y.real if m > 0 else y.imag))
    return np.stack(out, -1)


@pytest.mark.parametrize("order", [0, 1, 2, 3, 8])
def test_glsl_sh_evaluation_matches_scipy(gl_context, rng, order):
    # Random irradiance coefficients, albedo 1: each pixel must read E(n)/π (orders 0-2 are written out
    # in _common.glsl, higher orders run the Legendre recurrence).
    faces = np.ones((6, 8, 8, 3), np.float32)
    coeffs = np.zeros(((order + 1) ** 2, 3))
    coeffs[0] = 6.0
    coeffs[1:] = rng.normal(scale=0.4, size=(coeffs.shape[0] - 1, 3))
    with Environment(gl_context, faces, coeffs) as env:
        env.sh_irradiance = coeffs  # evaluate these E_k directly
        with _sphere_scene(gl_context, env, Material.diffuse(1.0)) as r:
            cam = _camera()
            hdr = r.render_hdr(cam, SIZE, RenderSettings(sh_order=order))
            n, mask = _normals(r, cam)
    expected = np.maximum(_scipy_sh(n[mask], order) @ coeffs, 0) / np.pi
    got = hdr[mask][:, :3]
    # float16 output and normals read back as float16 (direction error ~1e-3 rad × |∇E| ≲ 1e-2).
    np.testing.assert_allclose(got, expected, rtol=2e-2, atol=2e-3)
    assert np.median(np.abs(got - expected) / np.maximum(expected, 0.05)) < 3e-3


@pytest.fixture(scope="module")
def overpass(data_dir):
    image = read_hdr(data_dir / "equirect" / "pedestrian_overpass_1k.hdr")[..., :3]
    return probe.resample(image, "equirect", "equirect", (64, 128)).astype(np.float32)


def test_diffuse_sphere_matches_brute_force_irradiance(gl_context, overpass):
    with Environment.from_probe(gl_context, overpass, "equirect", cube_size=32) as env:
        with _sphere_scene(gl_context, env, Material.diffuse((0.5, 0.6, 0.7))) as r:
            cam = _camera()
            hdr = r.render_hdr(cam, SIZE, RenderSettings(sh_order=8))
            n, mask = _normals(r, cam)
            sh_order_8 = env.sh_irradiance
    dirs = probe.directions(64, 128, "equirect").reshape(-1, 3)
    omega = probe.solid_angle(64, 128, "equirect").reshape(-1)
    normals = n[mask].astype(np.float64)
    # E(n) = Σ_pixels L(ω) max(n·ω, 0) Ω: the irradiance integral by brute force over the same probe.
    brute = np.maximum(normals @ dirs.T, 0.0) @ (overpass.reshape(-1, 3) * omega[:, None])
    expected = np.array([0.5, 0.6, 0.7]) / np.pi * brute
    got = hdr[mask][:, :3]
    rel = np.abs(got - expected) / expected
    assert rel.max() < 0.02, rel.max()  # the 2 %; order-8 truncation alone is 0.4 % on this probe
    # and against the SH irradiance at the same order: only float16/normal read-back error remains
    sh = np.maximum(_scipy_sh(normals, 8) @ sh_order_8, 0) * np.array([0.5, 0.6, 0.7]) / np.pi
    assert np.median(np.abs(got - sh) / sh) < 2e-3


def _gradient_env(h=64):
    w = 2 * h
    d = probe.directions(h, w, "equirect")
    return (1.0 + 0.5 * d).astype(np.float32), lambda v: 1.0 + 0.5 * v  # R,G,B = 1 + (x, y, z)/2


def _mirror_expected(r, cam, lookup):
    n, mask = _normals(r, cam)
    p = 0.5 * n[mask]  # the sphere is centred at the origin with radius 0.5
    v = cam.eye - p
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    refl = 2 * np.sum(n[mask] * v, axis=1, keepdims=True) * n[mask] - v
    return lookup(refl), mask, np.sum(n[mask] * v, axis=1)


def test_mirror_sphere_reflects_probe_orientation(gl_context):
    image, lookup = _gradient_env()
    with Environment.from_probe(gl_context, image, "equirect", cube_size=64) as env:
        with _sphere_scene(gl_context, env, Material.mirror()) as r:
            cam = _camera()
            hdr = r.render_hdr(cam, SIZE, RenderSettings(sh_order=2))
            expected, mask, n_dot_v = _mirror_expected(r, cam, lookup)
    got = hdr[mask][:, :3]
    front = n_dot_v > 0.2
    # Smooth environment: cube resampling is exact to ~1e-3; the split-sum LUT gives A + B = 1 - O(1e-3)
    # at roughness 0 away from grazing (Smith G of α→0), float16 adds 5e-4.
    np.testing.assert_allclose(got[front], expected[front], rtol=5e-3)
    # and the background is the probe at the view direction (pixel rays of the camera)
    rays = cam.ray_directions(SIZE)
    bg = hdr[..., 3] == 0
    np.testing.assert_allclose(hdr[bg][:, :3], lookup(rays[bg]), rtol=5e-3)


def test_mirror_sphere_matches_real_probe(gl_context, overpass):
    h, w = overpass.shape[:2]

    def lookup(d):  # bilinear sample of the lat-long probe at directions d
        rows, cols = probe.pixels(d, h, w, "equirect")[..., 0], probe.pixels(d, h, w, "equirect")[..., 1]
        r0 = np.clip(np.floor(rows - 0.5).astype(int), 0, h - 1)
        c0 = np.floor(cols - 0.5).astype(int)
        fr = np.clip(rows - 0.5 - r0, 0, 1)[:, None]
        fc = (cols - 0.5 - c0)[:, None]
        r1 = np.clip(r0 + 1, 0, h - 1)
        c0w, c1w = c0 % w, (c0 + 1) % w
        return ((1 - fr) * ((1 - fc) * overpass[r0, c0w] + fc * overpass[r0, c1w])
                + fr * ((1 - fc) * overpass[r1, c0w] + fc * overpass[r1, c1w]))

    with Environment.from_probe(gl_context, overpass, "equirect", cube_size=64) as env:
        with _sphere_scene(gl_context, env, Material.mirror()) as r:
            cam = _camera()
            hdr = r.render_hdr(cam, SIZE, RenderSettings(sh_order=2))
            expected, mask, n_dot_v = _mirror_expected(r, cam, lookup)
    got = hdr[mask][:, :3]
    front = n_dot_v > 0.3
    rel = np.abs(got[front] - expected[front]) / np.maximum(expected[front], 1e-3)
    # Two different resamplings of a detailed probe (lat-long → cube at 64², bilinear both ways)
    # agree to a few percent per pixel in smooth areas, more at sharp edges: bound the median and 90th pct.
    assert np.median(rel) < 0.03, np.median(rel)
    assert np.percentile(rel, 90) < 0.12, np.percentile(rel, 90)


def test_readback_is_top_row_first(gl_context):
    # Bright sky (+Y), dark ground: the top rows of the image must be the bright ones.
    d = probe.directions(32, 64, "equirect")
    image = np.where(d[..., 1:2] > 0, 4.0, 0.25).astype(np.float32) * np.ones(3, np.float32)
    with Environment.from_probe(gl_context, image, "equirect", cube_size=16) as env:
        with Renderer(gl_context, env) as r:
            hdr = r.render_hdr(OrbitCamera(0, 0, 3, fov=60, target=(0, 0, 0)), (32, 32))
    assert np.allclose(hdr[:8, :, 0], 4.0) and np.allclose(hdr[-8:, :, 0], 0.25)


def test_prefiltered_levels_of_a_constant_probe_are_constant(gl_context):
    # The prefilter normalises by its weights Σ (n·l): a constant probe stays constant at every roughness.
    with Environment.uniform(gl_context, (0.25, 1.0, 2.0), cube_size=32, samples=64) as env:
        for level in range(env.levels):
            face = env.read_specular_face(level % 6, level)
            np.testing.assert_allclose(face, np.broadcast_to([0.25, 1.0, 2.0], face.shape), rtol=F16_REL)


def test_rough_specular_blurs_the_probe(gl_context):
    # Prefiltered levels of a two-tone probe: contrast falls as roughness grows (GGX lobe widens).
    image, _ = _gradient_env(32)
    image = np.where(image[..., 1:2] > 1.0, 8.0, 0.5).astype(np.float32) * np.ones(3, np.float32)
    with Environment.from_probe(gl_context, image, "equirect", cube_size=32, samples=64) as env:
        contrast = [np.ptp(env.read_specular_face(4, level)[..., 0]) for level in range(env.levels)]
    assert all(a >= b - 1e-3 for a, b in zip(contrast, contrast[1:])), contrast
    assert contrast[-1] < 0.7 * contrast[0]


def test_analytic_directional_light_lambert(gl_context):
    # IBL off, one directional light of irradiance E from +Z: the sphere reads albedo/π · E · max(n·l, 0).
    from render import Light

    faces = np.zeros((6, 4, 4, 3), np.float32)
    with Environment(gl_context, faces, np.zeros((81, 3))) as env:
        with _sphere_scene(gl_context, env, Material.diffuse(0.5)) as r:
            cam = _camera()
            light = Light("directional", (0.0, 0.0, 1.0), (2.0, 2.0, 2.0))
            hdr = r.render_hdr(cam, SIZE, RenderSettings(ibl=False, lights=(light,)))
            n, mask = _normals(r, cam)
    expected = 0.5 / np.pi * 2.0 * np.maximum(n[mask][:, 2], 0)
    np.testing.assert_allclose(hdr[mask][:, 0], expected, rtol=1e-2, atol=2e-3)


def test_sh_adapter_matches_scipy(rng):
    d = rng.normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # fitting.sh computes in float32 when x64 is off: 1e-5 absolute on values of order 1
    np.testing.assert_allclose(_adapters.sh_basis(d, 8), _scipy_sh(d, 8), atol=1e-5)


def test_dynamic_environment_reflects_the_ground_plane(gl_context):
    # A mirror sphere above a red plane under a white sky: with the dynamic cube map its lower half
    # reflects the red plane (albedo/π · π = albedo under radiance 1); with the static probe it reflects
    # the probe's white ground.
    with Environment.uniform(gl_context, 1.0) as env, Renderer(gl_context, env) as r:
        r.add_object(sphere_mesh(0.4, subdivisions=4, centre=(0.0, 0.6, 0.0)), Material.mirror())
        r.set_plane(5.0, (0.8, 0.1, 0.1))
        cam = OrbitCamera(azimuth=0, elevation=0, distance=3.0, fov=30, target=(0.0, 0.6, 0.0))
        static = r.render_hdr(cam, (64, 64), RenderSettings())
        dynamic = r.render_hdr(cam, (64, 64), RenderSettings(dynamic_env=True, dynamic_env_size=32))
    lower = (slice(38, 44), slice(30, 34))  # below the sphere's equator, on the sphere
    assert np.all(static[lower][..., 3] == 1) and np.all(dynamic[lower][..., 3] == 1)
    np.testing.assert_allclose(static[lower][..., :3], 1.0, rtol=2e-2)
    np.testing.assert_allclose(dynamic[lower][..., :3], np.broadcast_to([0.8, 0.1, 0.1], (6, 4, 3)), rtol=3e-2)
    upper = (slice(20, 26), slice(30, 34))  # the upper half still reflects the sky
    np.testing.assert_allclose(dynamic[upper][..., :3], 1.0, rtol=2e-2)


def test_render_passes_for_differential_rendering(gl_context):
    from render.ao import AOSettings, bake_ao

    mesh = sphere_mesh(0.5, subdivisions=3)
    bake = bake_ao(gl_context, mesh, AOSettings(directions=64, resolution=128, plane_resolution=32), cache=False)
    with Environment.uniform(gl_context, 1.0) as env, Renderer(gl_context, env) as r:
        r.add_object(mesh, Material.diffuse(0.5), ao=bake)
        r.set_plane(2.0, 0.5, ao=bake)
        cam = OrbitCamera(azimuth=0, elevation=35, distance=3.0, fov=45, target=(0.0, 0.3, 0.0))
        p = r.render_passes(cam, (64, 48), RenderSettings(supersample=2))
    obj = p["object_mask"]
    assert obj.max() == 1.0 and 0 < np.mean(obj) < 0.5
    assert np.any((obj > 0) & (obj < 1))  # supersampled edges are fractional
    plane_only = (p["plane_mask"] == 1) & (obj == 0)
    # without the object the plane is unshadowed (0.5); with it, its AO darkens the plane near contact
    np.testing.assert_allclose(p["local_without"][plane_only], 0.5, rtol=1e-3)
    diff = p["local_with"] - p["local_without"]
    assert diff[plane_only].min() < -0.1 and diff[plane_only].max() <= 1e-3
    # the full pass equals local_with wherever the plane or object is seen
    seen = (p["plane_mask"] == 1) | (obj == 1)
    np.testing.assert_allclose(p["full"][seen], p["local_with"][seen], atol=1e-6)


def test_analytic_point_light_falls_off_with_distance(gl_context):
    from render import Light

    faces = np.zeros((6, 4, 4, 3), np.float32)
    with Environment(gl_context, faces, np.zeros((81, 3))) as env:
        with _sphere_scene(gl_context, env, Material.diffuse(0.5)) as r:
            cam = OrbitCamera(azimuth=0, elevation=0, distance=3.0, fov=30, target=(0.0, 0.0, 0.0))
            light = Light("point", (0.0, 0.0, 2.5), (4.0, 4.0, 4.0))
            hdr = r.render_hdr(cam, (65, 65), RenderSettings(ibl=False, lights=(light,)))
    # the sphere's nearest point (0, 0, 0.5) faces the light at distance 2: albedo/π · I / d² · 1
    assert hdr[32, 32, 0] == pytest.approx(0.5 / np.pi * 4.0 / 4.0, rel=1e-2)


def test_analytic_light_on_the_plane(gl_context):
    from render import Light

    faces = np.zeros((6, 4, 4, 3), np.float32)
    with Environment(gl_context, faces, np.zeros((81, 3))) as env, Renderer(gl_context, env) as r:
        r.set_plane(3.0, 0.5)
        cam = OrbitCamera(azimuth=0, elevation=60, distance=3.0, fov=40, target=(0, 0, 0))
        light = Light("directional", (0.0, 2.0, 2.0), (3.0, 3.0, 3.0))  # 45° above the plane
        hdr = r.render_hdr(cam, (32, 32), RenderSettings(ibl=False, lights=(light,)))
    # Lambert: albedo/π · E · cos 45°
    np.testing.assert_allclose(hdr[16, 16, :3], 0.5 / np.pi * 3.0 * np.sqrt(0.5), rtol=2e-3)
