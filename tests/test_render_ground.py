"""Ground-aware SH lighting (render.ground): closed forms, the white furnace, the renderer's and CLI's default."""

from __future__ import annotations

import numpy as np
import pytest

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from irradiance import write_hdr
from render import Environment, Material, OrbitCamera, Renderer, RenderSettings, sphere_mesh
from render import _adapters
from render.ao import AOSettings, bake_ao
from render.ground import GroundLighting, plane_radiance_function

# float16 target: relative spacing 2^-10 just below 1 (as in test_render_shading)
F16_REL = 2.0 ** -10
UNIFORM_L00 = np.sqrt(4 * np.pi)  # L_00 of radiance 1: ∫ Y_00 dω = 4π / sqrt(4π)


def _uniform_ground(size: int) -> GroundLighting:
    faces = np.ones((6, size, size, 3), np.float32)
    coeffs = np.zeros((81, 3))
    coeffs[0] = UNIFORM_L00
    return GroundLighting(faces, coeffs)


def _irradiance(coeffs, normals, order):
    e = _adapters.irradiance_sh(coeffs)[: (order + 1) ** 2]
    return _adapters.sh_basis(np.asarray(normals, float), order) @ e


# --------------------------------------------------------------------------- closed forms (no GL)


@pytest.mark.parametrize("order", [1, 2, 8])
def test_uniform_sky_over_an_infinite_plane(order):
    # Radiance 1 above; below, the unshadowed plane ρ/π · E_up with E_up = π: radiance ρ. The step
    # (1+ρ)/2 + (1-ρ)/2 sign(y) has only l = 0 and odd l, and Â_l = 0 for odd l ≥ 3, so at any order ≥ 1
    # E(+Y) = π, E(−Y) = π ρ, E(±X) = π (1+ρ)/2 (Ramamoorthi & Hanrahan 2001, eq. 8-9).
    rho = 0.3
    ground = _uniform_ground(32)
    coeffs = ground.coefficients((0.0, 0.5, 0.0), None, plane_radiance_function(rho, (np.pi,) * 3))
    got = _irradiance(coeffs, [[0, 1, 0], [0, -1, 0], [1, 0, 0], [0, 0, -1]], order) / np.pi
    expected = np.array([1.0, rho, (1 + rho) / 2, (1 + rho) / 2])
    # midpoint rule over 32² cube texels (exact solid angles, centre values of Y_k): measured 1.2e-4,
    # falling 4× per doubling of the face size (second-order quadrature)
    np.testing.assert_allclose(got, np.repeat(expected[:, None], 3, 1), atol=3e-4)


def test_white_plane_under_a_white_sky_changes_nothing():
    # ρ = 1, radiance 1: the plane looks exactly like the sky from below, so L' = L to the last bit.
    ground = _uniform_ground(16)
    coeffs = ground.coefficients((0.0, 0.5, 0.0), 3.0, plane_radiance_function(1.0, (np.pi,) * 3))
    np.testing.assert_array_equal(coeffs, ground.sh_radiance)


def test_finite_plane_footprint_solid_angle():
    # L'_00 = Y_00 (4π − (1 − ρ) Ω) with Ω the solid angle of the square |x|, |z| ≤ a seen from height h
    # above its centre: Ω = 4 atan(a² / (h sqrt(2a² + h²))) (four right-angled corners of a rectangle).
    rho, a, h = 0.2, 1.0, 0.5
    ground = _uniform_ground(64)
    coeffs = ground.coefficients((0.0, h, 0.0), a, plane_radiance_function(rho, (np.pi,) * 3))
    omega = 4 * np.arctan(a * a / (h * np.sqrt(2 * a * a + h * h)))
    expected = (4 * np.pi - (1 - rho) * omega) / UNIFORM_L00
    # texels are kept whole by their centre: the square's edge is resolved to ~1 texel (2/64 of a face)
    # along its 4 sides, a measured 1e-6 relative here; 1e-3 allows off-centre placements
    np.testing.assert_allclose(coeffs[0], expected, rtol=1e-3)
    # beyond the plane's edge the probe is seen again: a smaller plane changes L_00 by less
    small = ground.coefficients((0.0, h, 0.0), 0.25, plane_radiance_function(rho, (np.pi,) * 3))
    assert expected * UNIFORM_L00 < small[0, 0] * UNIFORM_L00 < 4 * np.pi
    # an object below the plane (centre y ≤ 0) does not see its top
    np.testing.assert_array_equal(ground.coefficients((0.0, -0.1, 0.0), a, lambda p: np.zeros_like(p)),
                                  ground.sh_radiance)


def test_cut_map_differs_from_a_truncated_product():
    # Projecting the cut map (what GroundLighting does) vs multiplying the order-2 series of the
    # environment by the order-2 series of the "upper hemisphere" mask: the product rings; the cut does not.
    ground = _uniform_ground(32)
    cut = ground.coefficients((0.0, 0.5, 0.0), None, lambda p: np.zeros_like(p))  # black plane
    e = _irradiance(cut, [[0, -1, 0]], 2)
    # exact: E(−Y) of a sky over a black plane is 0 (only the lower hemisphere is seen); the cut is exact
    # at order 2 (the step argument above), to the quadrature's 3e-4
    np.testing.assert_allclose(e, 0.0, atol=3e-4 * np.pi)


# --------------------------------------------------------------------------- renderer (GL)

def _camera_low():
    return OrbitCamera(azimuth=20.0, elevation=5.0, distance=2.6, fov=35.0, target=(0.0, 0.45, 0.0))


@pytest.fixture(scope="module")
def sphere_bakes(gl_module_context):
    mesh = sphere_mesh(0.5, subdivisions=4)  # resting on y = 0
    s = dict(directions=128, resolution=128, plane_resolution=32)
    return (mesh, bake_ao(gl_module_context, mesh, AOSettings(ground=False, **s), cache=False),
            bake_ao(gl_module_context, mesh, AOSettings(ground=True, **s), cache=False))


@pytest.mark.gl
def test_white_furnace_object_reads_its_albedo(gl_context, sphere_bakes):
    mesh, bake, bake_ground = sphere_bakes
    cam = _camera_low()
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        obj = r.add_object(mesh, Material.diffuse(0.5), ao=bake)
        r.set_plane(3.0, 1.0, ao=bake)
        # unshadowed white plane under a white sky: the object sees radiance 1 everywhere → albedo exactly
        flat = r.render_hdr(cam, (96, 96), RenderSettings(ao=False))
        assert r.uses_local_ground(obj, RenderSettings(ao=False))
        shadowed = r.render_hdr(cam, (96, 96), RenderSettings())  # default: the plane's contact shadows
        obj.set_ao(bake_ground)
        r.plane.set_ao(bake_ground)
        old = r.render_hdr(cam, (96, 96), RenderSettings(local_ground=False))
    inside = flat[..., 3] == 1.0
    assert inside.sum() > 1500
    # float16 target; the cube faces' SH delta is exactly 0 (ρ = 1: see the no-GL test above)
    np.testing.assert_allclose(flat[inside][:, :3], 0.5, rtol=F16_REL)
    # the default darkens the object only where it sees the shadowed plane, never brightens it
    lum = shadowed[inside][:, 0]
    assert np.all(lum <= 0.5 * (1 + F16_REL))
    assert lum.min() < 0.45  # the lower half sees the plane's contact shadow
    # the old model (ground occluding in the AO) leaves the lower hemisphere dark: far from the albedo
    assert old[inside][:, 0].min() < 0.3


@pytest.mark.gl
def test_plane_and_sky_are_untouched_and_objects_are_lit_by_the_plane(gl_context, sphere_bakes, data_dir):
    from irradiance import read_hdr

    mesh, bake, bake_ground = sphere_bakes
    image = read_hdr(data_dir / "probes" / "pisa.hdr")[..., :3]
    cam = _camera_low()
    with Environment.from_probe(gl_context, image, "equirect", cube_size=32, levels=2, samples=16) as env, \
            Renderer(gl_context, env, timer=None) as r:
        obj = r.add_object(mesh, Material.diffuse(0.5), ao=bake)
        r.set_plane(3.0, 0.5, ao=bake)
        # (the plane's bounce from the object follows the object's lighting: left out here, see
        # tests/test_plane_bounce.py)
        new = r.render_hdr(cam, (96, 96), RenderSettings(plane_bounce=False))
        off = r.render_hdr(cam, (96, 96), RenderSettings(local_ground=False, plane_bounce=False))
        radiance, irradiance = r.object_lighting(obj, RenderSettings())
        # rules: a bake with the ground occluding keeps the probe's SH under AO (no double counting)
        obj.set_ao(bake_ground)
        assert not r.uses_local_ground(obj, RenderSettings())
        assert r.uses_local_ground(obj, RenderSettings(ao=False))
        obj.set_ao(bake)
        assert not r.uses_local_ground(obj, RenderSettings(local_ground=False))
        assert not r.uses_local_ground(obj, RenderSettings(ibl=False))
        r.plane.visible = False
        assert not r.uses_local_ground(obj, RenderSettings())
        r.plane.visible = True
        e_up = env.irradiance_at((0.0, 1.0, 0.0), 2)
        env_radiance = env.sh_radiance
    inside = new[..., 3] == 1.0
    np.testing.assert_array_equal(new[~inside], off[~inside])  # sky and plane: the original environment
    assert np.abs(new[inside] - off[inside]).max() > 1e-3      # the object: lit by the plane below it
    # upper-hemisphere light is the probe's; what changed is the lower hemisphere, now the plane's:
    # E'(−Y) is the plane's radiance integrated over the footprint — below ρ E_up (the unshadowed,
    # infinite plane's πρ E_up/π) and above 0
    e_down = _irradiance(radiance, [[0, -1, 0]], 2)[0]
    assert np.all(e_down < 0.5 * e_up * 1.001) and np.all(e_down > 0.2 * e_up)
    assert not np.allclose(radiance, env_radiance)


@pytest.mark.gl
def test_plane_radiance_follows_the_plane_shader(gl_context, sphere_bakes):
    mesh, bake, _ = sphere_bakes
    x = bake.plane_coordinates()
    sky = np.array([2.0, 3.0, 4.0])
    f = plane_radiance_function(0.5, sky, ao=bake)
    i, j = 16, 11
    got = f(np.array([[x[j], 0.0, x[i]], [5.0, 0.0, 5.0]]))
    np.testing.assert_allclose(got[0], 0.5 / np.pi * sky * bake.plane_ao[i, j], rtol=1e-12)  # texel centre
    np.testing.assert_allclose(got[1], 0.5 / np.pi * sky, rtol=1e-12)  # outside the bake: unshadowed
    # AO with bleeding: the occluder's exit radiance L̄ fills the part 1 − A of the hemisphere it hides
    bar = np.array([0.1, 0.2, 0.3])
    h = plane_radiance_function(0.5, sky, ao=bake, occluder_radiance=bar)
    a = bake.plane_ao[i, j]
    np.testing.assert_allclose(h(np.array([[x[j], 0.0, x[i]]]))[0], 0.5 / np.pi * sky * a + 0.5 * (1 - a) * bar,
                               rtol=1e-12)
    assert a < 0.9  # (a texel in the shadow, so the term is tested)
    L = np.zeros((9, 3))
    L[0] = 1.0
    g = plane_radiance_function(0.5, sky, ao=bake, prt_radiance=L)
    np.testing.assert_allclose(g(np.array([[x[j], 0.0, x[i]]]))[0], 0.5 * bake.plane_transfer[i, j, 0], rtol=1e-6)


@pytest.mark.gl
def test_still_default_uses_the_local_ground(tmp_path, capsys):
    from render.cli import main
    import OpenEXR

    probe = tmp_path / "uniform.hdr"
    write_hdr(probe, np.ones((32, 64, 3), np.float32))
    common = ["still", "--probe", str(probe), "--material", "diffuse", "--albedo", "0.5", "--ao", "32",
              "--size", "64x48", "--supersample", "1", "--camera", "30,5,2.6", "--cube-size", "16",
              "--plane-albedo", "1", "--cache-dir", str(tmp_path / "cache")]
    outs = {}
    for name, extra in (("new", []), ("old", ["--no-local-ground"])):
        hdr = tmp_path / f"{name}.exr"
        assert main([*common, *extra, "--out", str(tmp_path / f"{name}.png"), "--hdr-out", str(hdr)]) == 0
        with OpenEXR.File(str(hdr)) as f:
            ch = f.channels()
            outs[name] = np.asarray(ch["RGB"].pixels, np.float32) if "RGB" in ch else \
                np.stack([np.asarray(ch[c].pixels, np.float32) for c in "RGB"], -1)
    capsys.readouterr()
    new, old = outs["new"], outs["old"]
    changed = np.abs(new - old).max(-1) > 1e-3
    # under a white sky over a white plane the old model's ground occlusion darkens the sphere's lower
    # half; the default sees the white plane there instead (dark only in its contact shadow)
    assert changed.sum() > 50
    assert (new[changed] > old[changed]).mean() > 0.9


@pytest.mark.gl
def test_composite_with_the_local_ground_keeps_the_differential_identities(gl_context, sphere_bakes, data_dir):
    from irradiance import read_hdr
    from render.composite import CompositeScene, Compositor, ProbeView, composite, differential_composite, \
        plate_from_probe

    mesh, bake, _ = sphere_bakes
    image = read_hdr(data_dir / "probes" / "pisa.hdr")[..., :3]
    size = (96, 72)
    scene = CompositeScene.from_view(ProbeView(30.0, -25.0, 50.0), size, camera_height=1.5,
                                     plane_albedo=(0.4, 0.4, 0.4))
    plate = plate_from_probe(image, "equirect", scene.camera, size)
    settings = RenderSettings(supersample=2)
    assert settings.local_ground
    with Environment.from_probe(gl_context, image, "equirect", cube_size=16, levels=2, samples=16) as env:
        # no object: the plate, bitwise (both passes draw the same plane, whatever lights objects)
        res = composite(gl_context, env, scene, plate=plate, mesh=None, settings=settings)
        np.testing.assert_array_equal(res.linear, plate)
        passes = {}
        for local in (True, False):
            with Compositor(gl_context, env, scene, mesh=mesh, bake=bake) as comp:
                # the compositor's own CPU bounce (added in float32, so the identity below is exact to
                # float32 sums); the renderer's float16 one: tests/test_composite.py, tests/test_plane_bounce.py
                s = RenderSettings(supersample=2, local_ground=local, plane_bounce=False)
                assert comp.with_object.uses_local_ground(comp.with_object.objects[0], s) == local
                with_pass, without_pass = comp.passes(size, s)
                passes[local] = (differential_composite(plate, with_pass, without_pass), with_pass,
                                 comp.bounce_map(size, s))
    (final, alpha), with_pass, bounce = passes[True]
    inside = alpha == 1.0
    assert inside.sum() > 200
    np.testing.assert_array_equal(final[inside], with_pass[inside][:, :3])  # the object: its rendered radiance
    # off the object only the light the object bounces onto the plane depends on its lighting
    (final_off, alpha_off), _, bounce_off = passes[False]
    np.testing.assert_array_equal(alpha, alpha_off)
    # (where the composite is not clamped at 0: a shadow deeper than the plate is dark)
    off = (alpha == 0) & (final > 0).all(-1) & (final_off > 0).all(-1)
    assert off.sum() > 0.5 * off.size
    # float32 sums of the same terms in another order: 1e-6 relative
    np.testing.assert_allclose(final[off] - final_off[off], (bounce - bounce_off)[off], atol=1e-6 * final.max())
    assert np.abs(bounce - bounce_off).max() > 0  # (the bounce follows the object's new lighting)
    assert np.abs(final[inside] - final_off[inside]).max() > 1e-3
