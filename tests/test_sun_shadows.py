"""The probe's sun as a shadowed disk light (render.sun, render.shadow): energy, a known shadow, the flag."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from irradiance import InputError, probe, read_hdr
from render import Environment, Material, Mesh, OrbitCamera, Renderer, RenderSettings, sphere_mesh
from render.composite import CompositeScene, Compositor
from render.ground import plane_radiance_function
from render.sun import extract_sun, remove_lights

SKY = 0.1          # uniform sky radiance of the synthetic probe
SUN_RADIANCE = 2e3  # radiance of its sun disk
SUN_RADIUS_DEG = 1.0
SUN_ELEVATION_DEG = 50.0
SUN_AZIMUTH_DEG = 30.0
F16_REL = 2.0 ** -10  # the RGBA16F target's relative spacing just below 1 (as in test_render_shading)


def _direction(elevation_deg, azimuth_deg):
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    return np.array([math.cos(el) * math.sin(az), math.sin(el), -math.cos(el) * math.cos(az)])


def _sun_probe(h=256, w=512):
    """Uniform sky SKY plus a disk of radius SUN_RADIUS_DEG and radiance SUN_RADIANCE (equirect)."""
    d = probe.directions(h, w, "equirect")
    img = np.full((h, w, 3), SKY, np.float32)
    disk = d @ _direction(SUN_ELEVATION_DEG, SUN_AZIMUTH_DEG) > math.cos(math.radians(SUN_RADIUS_DEG))
    img[disk] = SUN_RADIANCE
    return img, disk


def _irradiance_up(img, mapping="equirect"):
    h, w = img.shape[:2]
    d = probe.directions(h, w, mapping)
    omega = probe.solid_angle(h, w, mapping)
    return (np.asarray(img, np.float64) * (np.maximum(d[..., 1], 0.0) * omega)[..., None]).reshape(-1, 3).sum(0)


# --------------------------------------------------------------------------- extraction (no GL)


def test_extraction_conserves_power_on_a_synthetic_sun():
    img, disk = _sun_probe()
    sun, rem = extract_sun(img)
    assert sun is not None
    # pixel by pixel the remainder is the probe less the light, and the hole is refilled with the sky
    np.testing.assert_array_equal(rem[~disk], img[~disk])
    np.testing.assert_allclose(rem[disk], SKY, rtol=1e-6)
    h, w = img.shape[:2]
    omega = probe.solid_angle(h, w, "equirect")
    expected_power = (SUN_RADIANCE - SKY) * omega[disk].sum()
    np.testing.assert_allclose(sun.irradiance, expected_power, rtol=1e-6)  # float64 sums of float32 pixels
    # direction within a pixel (0.7° at 512 columns) of the disk's centre
    angle = math.degrees(math.acos(min(1.0, float(sun.direction @ _direction(SUN_ELEVATION_DEG, SUN_AZIMUTH_DEG)))))
    assert angle < 0.7
    # a uniform disk of radius a has rms angle a/√2: the estimate within a pixel of the drawn 1°
    assert abs(math.degrees(sun.angular_radius) - SUN_RADIUS_DEG) < 0.35
    # remainder + sun = probe in irradiance of +Y; the only loss is the cosine's variation over the disk,
    # 1 − cos a < 1.6e-4 at a = 1°
    total = _irradiance_up(img)
    recon = _irradiance_up(rem) + sun.irradiance * sun.direction[1]
    np.testing.assert_allclose(recon, total, rtol=2e-4)


def test_extraction_conserves_power_on_a_real_probe(data_dir):
    img = read_hdr(data_dir / "equirect" / "quarry_01_1k.hdr")[..., :3]
    sun, rem = extract_sun(img)
    assert sun is not None and sun.direction[1] > 0
    assert sun.share > 0.3  # quarry's sun is most of the light facing it
    total = _irradiance_up(img)
    recon = _irradiance_up(rem) + sun.irradiance * sun.direction[1]
    # cosine variation over a disk of < 2° (the extraction radius): 1 − cos 2° = 6e-4, with float32 pixels
    np.testing.assert_allclose(recon, total, rtol=1e-3)


def test_no_dominant_light_keeps_the_probe():
    rng = np.random.default_rng(3)
    img = (0.5 + 0.1 * rng.random((128, 256, 3))).astype(np.float32)  # overcast: no compact source
    sun, rem = extract_sun(img)
    assert sun is None
    np.testing.assert_array_equal(rem, img)


def test_sun_below_the_horizon_is_not_a_sun():
    h, w = 256, 512
    d = probe.directions(h, w, "equirect")
    img = np.full((h, w, 3), SKY, np.float32)
    img[d @ _direction(-30.0, 0.0) > math.cos(math.radians(1.0))] = SUN_RADIANCE
    assert extract_sun(img)[0] is None


def test_extraction_rejects_bad_parameters():
    img, _ = _sun_probe(64, 128)
    with pytest.raises(InputError, match="radius_deg"):
        extract_sun(img, radius_deg=0.0)
    with pytest.raises(InputError, match="min_share"):
        extract_sun(img, min_share=2.0)


#: a second compact light beside the sun: a lamp low in the west, wider and dimmer
LAMP = dict(elevation=20.0, azimuth=-40.0, radius_deg=2.0, radiance=300.0)


def _two_light_probe(h=256, w=512):
    """The sun probe plus the lamp; and each disk's mask."""
    img, sun_disk = _sun_probe(h, w)
    d = probe.directions(h, w, "equirect")
    lamp_disk = d @ _direction(LAMP["elevation"], LAMP["azimuth"]) > math.cos(math.radians(LAMP["radius_deg"]))
    img[lamp_disk] = LAMP["radiance"]
    return img, sun_disk, lamp_disk


@pytest.mark.parametrize("mapping", ["equirect", "cube"])
def test_removing_two_lights_conserves_power_and_refills_the_sky(mapping):
    """remove_lights round given directions: each light's excess over the sky, Σ (L − SKY) Ω over its disk,
    is what it takes out; the remainder is the sky in both holes and the probe elsewhere; remainder +
    lights = probe in power. On a 64² cube map (the sun spread over the texels round it) to 0.1 %."""
    img, sun_disk, lamp_disk = _two_light_probe()
    omega = probe.solid_angle(*img.shape[:2], "equirect")
    expected = [(SUN_RADIANCE - SKY) * omega[sun_disk].sum(), (LAMP["radiance"] - SKY) * omega[lamp_disk].sum()]
    source = img if mapping == "equirect" else probe.cube_faces(img, "equirect", 64)
    lights = [(_direction(SUN_ELEVATION_DEG, SUN_AZIMUTH_DEG), math.radians(SUN_RADIUS_DEG)),
              (_direction(LAMP["elevation"], LAMP["azimuth"]), math.radians(LAMP["radius_deg"]))]
    removed, rem = remove_lights(source, mapping, lights)
    assert rem.shape == source.shape and rem.dtype == np.float32
    for got, want in zip(removed, expected):
        np.testing.assert_allclose(got, want, rtol=1e-6 if mapping == "equirect" else 1e-3)
    h, w = source.shape[-3:-1]
    power = lambda x: (np.asarray(x, np.float64) * probe.solid_angle(h, w, mapping)[..., None]).reshape(-1, 3).sum(0)
    np.testing.assert_allclose(power(rem) + sum(removed), power(source), rtol=1e-6)
    if mapping == "equirect":
        np.testing.assert_allclose(rem[sun_disk | lamp_disk], SKY, rtol=1e-6)
        np.testing.assert_array_equal(rem[~(sun_disk | lamp_disk)], img[~(sun_disk | lamp_disk)])
    else:
        np.testing.assert_allclose(rem, SKY, rtol=1e-3)  # the whole cube is sky again
    # the same light twice: the second finds nothing left (no pixel counted twice)
    again, rem2 = remove_lights(source, mapping, [lights[0], lights[0]])
    np.testing.assert_allclose(again[0], removed[0], rtol=1e-9)
    np.testing.assert_allclose(again[1], 0.0, atol=1e-9 * float(removed[0][0]))


def test_removing_lights_leaves_the_callers_image_as_it_was():
    img, _, _ = _two_light_probe(64, 128)
    source = img.astype(np.float64)  # the dtype the removal works in: no conversion copies it first
    before = source.copy()
    removed, _ = remove_lights(source, "equirect", [(_direction(SUN_ELEVATION_DEG, SUN_AZIMUTH_DEG), 0.02)])
    assert removed[0][0] > 0.0
    np.testing.assert_array_equal(source, before)


def test_removing_lights_rejects_bad_lights():
    img, _ = _sun_probe(64, 128)
    with pytest.raises(InputError, match="direction"):
        remove_lights(img, "equirect", [((0.0, 0.0, 0.0), 0.01)])
    with pytest.raises(InputError, match="direction"):
        remove_lights(img, "equirect", [((np.nan, 1.0, 0.0), 0.01)])
    with pytest.raises(InputError, match="angular radius"):
        remove_lights(img, "equirect", [((0.0, 1.0, 0.0), -1.0)])
    with pytest.raises(InputError, match="3 channels"):
        remove_lights(img[..., :2], "equirect", [((0.0, 1.0, 0.0), 0.01)])
    bad = img.copy()
    bad[3, 4, 1] = np.inf
    with pytest.raises(InputError, match="probe"):
        remove_lights(bad, "equirect", [((0.0, 1.0, 0.0), 0.01)])


def test_plane_radiance_adds_the_shadowed_sun():
    rho = np.array([0.5, 0.4, 0.3])
    sky = np.array([1.0, 2.0, 3.0])
    sun_e = np.array([4.0, 5.0, 6.0])
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    f = plane_radiance_function(rho, sky, sun_irradiance=sun_e, sun_visibility=lambda p: np.array([0.0, 1.0]))
    out = f(points)
    np.testing.assert_allclose(out[0], rho / np.pi * sky)            # in the umbra: the remainder alone
    np.testing.assert_allclose(out[1], rho / np.pi * (sky + sun_e))  # lit: remainder + sun


# --------------------------------------------------------------------------- the shadow map (GL)

SPHERE_R = 0.4
SPHERE_C = np.array([0.0, 1.2, 0.0])  # floating: the shadow is the sun's alone, no contact
RHO = 0.5


def _ground_points(camera, size):
    d = camera.ray_directions(size)
    eye = camera.eye
    t = -eye[1] / d[..., 1]
    return eye + t[..., None] * d


def _sphere_shadow(camera, size, sun):
    """``(ground points, miss, margin)``: each ground pixel's ray towards the sun passes the sphere's centre
    at distance ``miss``. ``margin`` is the penumbra's half width there: (z_r − z_b) tan a ≤ 2R·tan a of
    the sphere's depth, plus the filter's texel and one pixel of ground (5 units · tan 25° · 2 / 160 ≈
    0.03). Umbra and lit classes stay clear of it."""
    l = sun.direction
    g = _ground_points(camera, size)
    rel = SPHERE_C[None, None, :] - g
    along = rel @ l
    miss = np.linalg.norm(rel - along[..., None] * l, axis=-1)
    return g, miss, along * math.tan(sun.angular_radius) + 0.05


@contextlib.contextmanager
def _floating_sphere_scene(ctx):
    """The synthetic sun probe with the floating sphere over a plane of albedo RHO: (environment, renderer)."""
    img, _ = _sun_probe()
    with Environment.from_probe(ctx, img, "equirect", cube_size=32) as env, Renderer(ctx, env, timer=None) as r:
        r.add_object(sphere_mesh(SPHERE_R, centre=tuple(SPHERE_C)), Material.diffuse(0.5))
        r.set_plane(4.0, RHO)
        yield env, r


def test_shadow_of_a_floating_sphere_matches_the_projection(gl_context):
    size = (160, 160)
    with _floating_sphere_scene(gl_context) as (env, r):
        sun = env.sun
        assert sun is not None
        cam = OrbitCamera(azimuth=0.0, elevation=89.0, distance=5.0, fov=50.0, target=(0.0, 0.0, 0.0))
        hdr = r.render_hdr(cam, size, RenderSettings(ao=False), objects=True)
        cpu_check = r.sun_visibility(np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]), RenderSettings())
    l = sun.direction
    g, miss, margin = _sphere_shadow(cam, size, sun)
    umbra = (miss < SPHERE_R - margin) & (hdr[..., 3] == 0)
    lit = (miss > SPHERE_R + margin) & (hdr[..., 3] == 0) & (np.abs(g[..., 0]) < 3.5) & (np.abs(g[..., 2]) < 3.5)
    assert umbra.sum() > 100 and lit.sum() > 1000
    value = hdr[..., :3].mean(-1)
    remainder = RHO * SKY                     # ρ/π · π SKY: the refilled sky is uniform
    full = remainder + RHO / np.pi * float(sun.irradiance.mean()) * l[1]
    # float16 target (2^-10 relative); the remainder's SH is exact for a uniform sky
    np.testing.assert_allclose(value[umbra], remainder, rtol=2 * F16_REL)
    np.testing.assert_allclose(value[lit], full, rtol=2 * F16_REL)
    # the shadow's centre is the sphere's centre projected along the light: c − (c_y / l_y) l
    dark = (value < (remainder + full) / 2) & (hdr[..., 3] == 0)
    centroid = g[dark].mean(0)
    expected = SPHERE_C - SPHERE_C[1] / l[1] * l
    pixel = 2 * cam.distance * math.tan(math.radians(cam.fov / 2)) / size[1]  # ground size of a pixel
    assert np.linalg.norm(centroid[[0, 2]] - expected[[0, 2]]) < 2 * pixel
    # the CPU twin agrees at the plane's origin (lit: the shadow falls away from it)
    assert cpu_check[0] == 1.0 and np.linalg.norm(expected[[0, 2]]) > SPHERE_R / l[1] + 0.1


def test_cpu_visibility_matches_the_shader(gl_context):
    size = (96, 96)
    with _floating_sphere_scene(gl_context) as (env, r):
        cam = OrbitCamera(azimuth=0.0, elevation=89.0, distance=5.0, fov=50.0, target=(0.0, 0.0, 0.0))
        hdr = r.render_hdr(cam, size, RenderSettings(ao=False))
        g = _ground_points(cam, size)
        vis = r.sun_visibility(g.reshape(-1, 3), np.tile([0.0, 1.0, 0.0], (g.size // 3, 1)),
                               RenderSettings()).reshape(size[1], size[0])
        sun = env.sun
    remainder = RHO * SKY
    sun_part = RHO / np.pi * float(sun.irradiance.mean()) * sun.direction[1]
    gpu = (hdr[..., :3].mean(-1) - remainder) / sun_part
    plane = hdr[..., 3] == 0
    # same taps, float32 vs float64 positions: a tap may fall in the neighbouring texel at a shadow edge,
    # 1/PCF_TAPS each; the bulk agrees to float16
    diff = np.abs(gpu[plane] - vis[plane])
    assert np.mean(diff) < 0.01
    assert np.quantile(diff, 0.99) < 0.1


def test_flag_off_and_no_sun_render_as_before(gl_context):
    img, _ = _sun_probe(128, 256)
    size = (64, 64)
    cam = OrbitCamera(azimuth=30.0, elevation=20.0, distance=3.0, fov=45.0, target=(0.0, 0.6, 0.0))
    mesh = sphere_mesh(SPHERE_R, centre=tuple(SPHERE_C))
    images = {}
    for label, with_sun, settings in [("off", True, RenderSettings(sun_shadows=False)),
                                      ("no sun", False, RenderSettings()),
                                      ("on", True, RenderSettings())]:
        with Environment.from_probe(gl_context, img, "equirect", cube_size=32, sun=with_sun) as env, \
                Renderer(gl_context, env, timer=None) as r:
            r.add_object(mesh, Material.diffuse(0.5))
            r.set_plane(3.0, RHO)
            images[label] = r.render_hdr(cam, size, settings)
    # sun_shadows=False is the renderer without a sun (the model before render.shadow), bit for bit
    np.testing.assert_array_equal(images["off"], images["no sun"])
    assert not np.array_equal(images["on"], images["off"])


def test_settings_validate_shadow_resolution():
    from render.context import RenderError

    with pytest.raises(RenderError, match="shadow_resolution"):
        RenderSettings(shadow_resolution=8)


def test_composite_carries_the_sun_shadow(gl_context):
    img, _ = _sun_probe()
    size = (96, 96)
    cam = OrbitCamera(azimuth=0.0, elevation=89.0, distance=5.0, fov=50.0, target=(0.0, 0.0, 0.0))
    scene = CompositeScene(camera=cam, size=size, plane_half_size=4.0, plane_albedo=(RHO,) * 3,
                           material=Material.diffuse(0.5))
    with Environment.from_probe(gl_context, img, "equirect", cube_size=32) as env, \
            Compositor(gl_context, env, scene, mesh=sphere_mesh(SPHERE_R, centre=tuple(SPHERE_C))) as comp:
        settings = RenderSettings(ao=False)
        with_pass, without_pass = comp.passes(size, settings)
        e_up = comp.plane_irradiance(settings)
        sun = env.sun
    g, miss, margin = _sphere_shadow(cam, size, sun)
    plane = with_pass[..., 3] == 0
    umbra = (miss < SPHERE_R - margin) & plane
    lit = (miss > SPHERE_R + margin) & plane & (np.abs(g[..., 0]) < 3.5) & (np.abs(g[..., 2]) < 3.5)
    diff = (with_pass[..., :3] - without_pass[..., :3]).mean(-1)
    sun_part = RHO / np.pi * float(sun.irradiance.mean()) * sun.direction[1]
    # the difference the composite adds to the plate: minus the sun in the umbra, nothing where lit
    # (float16 of each pass: 2^-10 of the lit value)
    np.testing.assert_allclose(diff[umbra], -sun_part, atol=2 * F16_REL * (sun_part + RHO * SKY))
    np.testing.assert_allclose(diff[lit], 0.0, atol=2 * F16_REL * (sun_part + RHO * SKY))
    # the albedo fit's irradiance is the remainder's plus the unshadowed sun: what the proxy renders lit
    np.testing.assert_allclose(RHO / np.pi * e_up.mean(), without_pass[lit][:, :3].mean(), rtol=2 * F16_REL)


def test_plane_sun_mask_equals_the_per_pixel_shadow_but_in_the_penumbra(gl_context):
    # the baked mask (ShadowMap.plane_mask: the visibility at each shadow texel's plane point, read
    # bilinearly) against the blocker search and PCF at every pixel: the same in the lit and umbra
    # regions, within a few PCF steps in the penumbra, which is a small share of the plane
    size = (160, 160)
    with _floating_sphere_scene(gl_context) as (env, r):
        cam = OrbitCamera(azimuth=0.0, elevation=60.0, distance=5.0, fov=50.0, target=(0.0, 0.0, 0.0))
        per_pixel = r.render_hdr(cam, size, RenderSettings(ao=False, plane_sun_mask=False))
        masked = r.render_hdr(cam, size, RenderSettings(ao=False))
        sun = env.sun
    plane = per_pixel[..., 3] == 0
    sun_part = RHO / np.pi * float(sun.irradiance.mean()) * sun.direction[1]
    diff = np.abs(masked[..., :3].mean(-1) - per_pixel[..., :3].mean(-1))[plane] / sun_part  # in visibility
    assert np.quantile(diff, 0.97) < 2 * F16_REL * (1 + SKY * RHO / sun_part)
    assert diff.max() < 0.2
    np.testing.assert_array_equal(masked[~plane], per_pixel[~plane])  # the object is drawn as before


def _ggx_highlight(n, v, l, alpha, e_sun):
    """E_sun · D · V · F · (n·l) for a white metal (F = 1), GGX with glTF's height-correlated V."""
    h = (v + l) / np.linalg.norm(v + l)
    nh, nv, nl = float(n @ h), float(n @ v), float(n @ l)
    a2 = alpha * alpha
    d = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
    vis = 0.5 / (nl * np.sqrt(nv * nv * (1 - a2) + a2) + nv * np.sqrt(nl * nl * (1 - a2) + a2))
    return e_sun * d * vis * nl


@pytest.mark.parametrize("lighting", ["environment", "model"])
@pytest.mark.parametrize("roughness", [0.35, 0.6])
def test_the_suns_highlight_is_a_shadowed_ggx_light(gl_context, roughness, lighting):
    """A white metal quad facing the camera (n = v = -Z, the sun's side), the sun off to the side: the frame
    with the sun minus the frame of the sky alone is the highlight, E D V F (n.l), and there is none in the
    shadow of a sphere held between the quad and the sun. ``model``: under a fitted lighting model whose
    light is the probe's sun (``fit_lighting(..., lights=1)``), the same; with the lights unshadowed the
    probe's sun stays in the reflected, prefiltered probe."""
    import fitting

    img, _ = _sun_probe()
    quad = Mesh(np.array([[-0.5, 0, 0], [0.5, 0, 0], [0.5, 1, 0], [-0.5, 1, 0]], np.float32),
                np.tile(np.float32([0, 0, -1]), (4, 1)), np.array([[0, 2, 1], [0, 3, 2]], np.uint32), "quad", True)
    metal = Material((1.0, 1.0, 1.0), 0.04, roughness, metallic=1.0)
    cam = OrbitCamera(azimuth=180.0, elevation=0.0, distance=2.0, fov=40.0, target=(0.0, 0.5, 0.0))
    frames = {}
    for name, probe_image in (("sun", img), ("sky", np.full_like(img, SKY))):
        with Environment.from_probe(gl_context, probe_image, "equirect", cube_size=64) as env, \
                Renderer(gl_context, env, timer=None) as r:
            r.add_object(quad, metal)
            if lighting == "model":
                r.set_diffuse_lighting(fitting.fit_lighting(probe_image, order=2, lights=1 if name == "sun" else 0))
            frames[name] = r.render_hdr(cam, (96, 96), RenderSettings(ao=False))[..., :3]
            if name == "sun":
                sun = env.sun
                if lighting == "model":
                    # the model's light, taken out of the cube faces round its direction, carries the sun's
                    # power as extract_sun took it from the lat-long (the resampling keeps power to 0.5 %)
                    _, (removed,) = r._diffuse.specular_of(env)
                    np.testing.assert_allclose(removed, sun.irradiance, rtol=0.01)
                    frames["unshadowed"] = r.render_hdr(cam, (96, 96),
                                                        RenderSettings(ao=False, sun_shadows=False))[..., :3]
                # the same with a sphere between the quad's centre and the sun: its shadow falls there
                r.add_object(sphere_mesh(0.08, centre=tuple(np.array([0.0, 0.5, 0.0]) + 0.4 * sun.direction)),
                             Material.diffuse(0.5))
                frames["shadowed"] = r.render_hdr(cam, (96, 96), RenderSettings(ao=False))[..., :3]
    assert sun is not None
    centre = (48, 48)
    expected = _ggx_highlight(np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, -1.0]), sun.direction,
                              roughness ** 2, float(sun.irradiance.mean()))
    got = float((frames["sun"][centre] - frames["sky"][centre]).mean())
    assert got == pytest.approx(expected, rel=0.03)
    assert float((frames["shadowed"][centre] - frames["sky"][centre]).mean()) < 0.05 * expected
    if lighting == "model":  # unshadowed: the probe's own sun, spread by the mips, of the same order
        assert float((frames["unshadowed"][centre] - frames["sky"][centre]).mean()) > 0.3 * expected


@pytest.mark.parametrize("roughness", [0.35, 0.6])
def test_every_model_light_is_a_shadowed_ggx_highlight(gl_context, roughness):
    """A fitted model with two lights, the sun and a lamp (``fit_lighting(..., lights=2)``), over a white
    metal quad facing the camera: the reflections are the probe without either light, and each light is a
    GGX highlight carrying what was taken out round it, E_i D V F (n.l_i), under its own shadow. A sphere
    held towards one light takes that light's highlight away and leaves the other's; with the lights drawn
    unshadowed both stay in the reflected probe."""
    import fitting

    img, _, _ = _two_light_probe()
    quad = Mesh(np.array([[-0.5, 0, 0], [0.5, 0, 0], [0.5, 1, 0], [-0.5, 1, 0]], np.float32),
                np.tile(np.float32([0, 0, -1]), (4, 1)), np.array([[0, 2, 1], [0, 3, 2]], np.uint32), "quad", True)
    metal = Material((1.0, 1.0, 1.0), 0.04, roughness, metallic=1.0)
    cam = OrbitCamera(azimuth=180.0, elevation=0.0, distance=2.0, fov=40.0, target=(0.0, 0.5, 0.0))
    centre, size, n = (48, 48), (96, 96), np.array([0.0, 0.0, -1.0])
    frames = {}
    with Environment.from_probe(gl_context, np.full_like(img, SKY), "equirect", cube_size=64) as env, \
            Renderer(gl_context, env, timer=None) as r:
        r.add_object(quad, metal)
        r.set_diffuse_lighting(fitting.fit_lighting(np.full_like(img, SKY), order=2, lights=0))
        sky = r.render_hdr(cam, size, RenderSettings(ao=False))[centre][:3]
    with Environment.from_probe(gl_context, img, "equirect", cube_size=64) as env, \
            Renderer(gl_context, env, timer=None) as r:
        r.add_object(quad, metal)
        r.set_diffuse_lighting(fitting.fit_lighting(img, order=2, lights=2))
        model = r._diffuse
        chain, removed = model.specular_of(env)
        assert model.specular_of(env)[0] is chain  # made once, not prefiltered again a frame
        level_bytes = [6 * 8 * (64 >> level) ** 2 for level in range(env.levels)]  # RGBA16F
        assert env.memory_bytes() == level_bytes[0] + 2 * sum(level_bytes)  # the sky, the probe's chain and this
        frames["lit"] = r.render_hdr(cam, size, RenderSettings(ao=False))[centre][:3]
        frames["unshadowed"] = r.render_hdr(cam, size, RenderSettings(ao=False, sun_shadows=False))[centre][:3]
        for i, (direction, _, _) in enumerate(model.lights):
            blocker = r.add_object(sphere_mesh(0.08, centre=tuple(np.array([0.0, 0.5, 0.0]) + 0.4 * direction)),
                                   Material.diffuse(0.5))
            frames[f"without {i}"] = r.render_hdr(cam, size, RenderSettings(ao=False))[centre][:3]
            blocker.visible = False
    highlight = [_ggx_highlight(n, n, d, roughness ** 2, float(e.mean())) for (d, _, _), e in zip(model.lights, removed)]
    assert len(highlight) == 2 and min(highlight) > 0.1 * max(highlight)  # both lights count
    assert float((frames["lit"] - sky).mean()) == pytest.approx(sum(highlight), rel=0.03)
    for i in range(2):  # in light i's shadow, the other light's highlight alone
        assert float((frames[f"without {i}"] - sky).mean()) == pytest.approx(highlight[1 - i], rel=0.03,
                                                                           abs=0.02 * sum(highlight))
    # unshadowed: both lights stay in the prefiltered probe, spread by the mips, of the same order
    assert float((frames["unshadowed"] - sky).mean()) > 0.3 * sum(highlight)


def test_the_reflections_without_the_model_lights_in_every_storage_format(gl_module_context):
    """The chain without the model's lights is stored like the probe's own (float, R11G11B10F or encoded
    RGBE, RGBM, LogLuv, filtered after decoding): a metal quad under the two-light model reads the same in
    each, within the format's precision (2 %) of RGBA32F, and memory_bytes counts its chain."""
    import fitting

    from render.environment import ENV_FORMATS

    img, _, _ = _two_light_probe(128, 256)
    fit = fitting.fit_lighting(img, order=2, lights=2)
    quad = Mesh(np.array([[-0.5, 0, 0], [0.5, 0, 0], [0.5, 1, 0], [-0.5, 1, 0]], np.float32),
                np.tile(np.float32([0, 0, -1]), (4, 1)), np.array([[0, 2, 1], [0, 3, 2]], np.uint32), "quad", True)
    cam = OrbitCamera(azimuth=180.0, elevation=0.0, distance=2.0, fov=40.0, target=(0.0, 0.5, 0.0))
    centre = {}
    for fmt in ENV_FORMATS:
        with Environment.from_probe(gl_module_context, img, "equirect", cube_size=32, env_format=fmt) as env, \
                Renderer(gl_module_context, env, timer=None) as r:
            r.add_object(quad, Material((1.0, 1.0, 1.0), 0.04, 0.35, metallic=1.0))
            r.set_diffuse_lighting(fit)
            centre[fmt] = r.render_hdr(cam, (64, 64), RenderSettings(ao=False))[32, 32, :3]
            level_bytes = [6 * ENV_FORMATS[fmt] * (32 >> level) ** 2 for level in range(env.levels)]
            assert env.memory_bytes() == level_bytes[0] + 2 * sum(level_bytes), fmt
    for fmt, value in centre.items():
        np.testing.assert_allclose(value, centre["rgba32f"], rtol=0.02, err_msg=fmt)


def test_the_chains_without_lights_are_kept_for_the_last_four_sets(gl_module_context):
    """Renderers sharing one environment under different models each find their chain made: the last
    KEPT_LIGHT_SETS sets of lights keep theirs (asked again: the same texture, no prefilter), an older
    set's is released, and memory_bytes counts what is held."""
    from render.environment import KEPT_LIGHT_SETS

    img, _, _ = _two_light_probe(64, 128)
    sets = [[(_direction(10.0 + 10.0 * k, 0.0), math.radians(1.0))] for k in range(KEPT_LIGHT_SETS + 1)]
    with Environment.from_probe(gl_module_context, img, "equirect", cube_size=16) as env:
        level_bytes = [6 * 8 * (16 >> level) ** 2 for level in range(env.levels)]
        chains = [env.specular_without(s)[0] for s in sets]
        assert env.memory_bytes() == level_bytes[0] + (1 + KEPT_LIGHT_SETS) * sum(level_bytes)
        assert env.specular_without(sets[-1])[0] is chains[-1]
        assert env.specular_without(sets[1])[0] is chains[1]      # still kept: now the most recent
        again = env.specular_without(sets[0])[0]                   # the oldest was released: made again
        assert again is not chains[0]
        assert env.memory_bytes() == level_bytes[0] + (1 + KEPT_LIGHT_SETS) * sum(level_bytes)
        assert env.specular_without(sets[1])[0] is chains[1]
        assert env.specular_without(sets[2])[0] is not chains[2]  # pushed out by sets[0] coming back
