"""The light an object bounces onto the drawn ground plane (RenderSettings.plane_bounce, Renderer.plane_bounce):
ρ_p (1 − A_p(x)) L̄(x) added where the object hides the plane's sky, nothing where it hides none, and the
flag off leaves the plane as it was drawn before (ρ_p/π E_up A_p)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from irradiance import probe
from render import Environment, Material, OrbitCamera, Renderer, RenderSettings, sphere_mesh
from render.ao import AOSettings, bake_ao

pytestmark = pytest.mark.gl

RHO_P = 0.5
SIZE = (96, 96)
CAMERA = OrbitCamera(azimuth=20.0, elevation=55.0, distance=3.2, fov=55.0, target=(0.0, 0.0, 0.0))
# the RGBA16F target: each value is rounded to half its spacing, so a difference of two frames is off by
# up to one spacing of the larger; GL's bilinear weights are 8-bit fractions in llvmpipe (2⁻⁸ of the step
# between the four texels it blends)
BILINEAR_WEIGHT_STEP = 2.0 ** -8


@pytest.fixture(scope="module")
def white_sphere(gl_module_context):
    """A sphere of radius 0.5 resting on y = 0 and its bake without the ground. A convex object occludes
    none of itself: its exact AO is 1 at every vertex, so the bake's vertex AO (a depth-map estimate,
    a little under 1) is set to that."""
    mesh = sphere_mesh(0.5, subdivisions=4)
    bake = bake_ao(gl_module_context, mesh, AOSettings(directions=32, resolution=128, ground=False,
                                                       plane_resolution=48), cache=False)
    return mesh, dataclasses.replace(bake, vertex_ao=np.ones_like(bake.vertex_ao))


def _ground(camera, size):
    """World points (H, W, 3) where each pixel's ray meets y = 0, and which rays meet it in front."""
    d = camera.ray_directions(size)
    eye = camera.eye
    hit = d[..., 1] < 0
    t = np.where(hit, -eye[1] / np.where(hit, d[..., 1], -1.0), 0.0)
    return eye + t[..., None] * d, hit


def _plane_ao(bake, points):
    """The bake's plane AO at world points (bilinear, texel centres at −e + (i + ½) 2e/R, clamped to the
    edge, as GL samples it; 1 outside the baked square) and the spread of the four texels it blends."""
    ao = bake.plane_ao.astype(np.float64)
    r, e = ao.shape[0], float(bake.plane_extent)
    col = np.clip((points[:, 0] + e) / (2 * e) * r - 0.5, 0, r - 1)
    row = np.clip((points[:, 2] + e) / (2 * e) * r - 0.5, 0, r - 1)
    c0, r0 = np.minimum(np.floor(col).astype(int), r - 2), np.minimum(np.floor(row).astype(int), r - 2)
    fc, fr = col - c0, row - r0
    quad = np.stack([ao[r0, c0], ao[r0, c0 + 1], ao[r0 + 1, c0], ao[r0 + 1, c0 + 1]], -1)
    a = (1 - fr) * ((1 - fc) * quad[:, 0] + fc * quad[:, 1]) + fr * ((1 - fc) * quad[:, 2] + fc * quad[:, 3])
    inside = (np.abs(points[:, 0]) <= e) & (np.abs(points[:, 2]) <= e)
    return np.where(inside, a, 1.0), np.where(inside, quad.max(-1) - quad.min(-1), 0.0)


def test_a_white_object_under_a_white_sky_refills_its_shadow(gl_context, white_sphere):
    """White furnace for the plane: a white convex object under a uniform sky of radiance 1 sends
    radiance 1 (ρ_obj/π · π · AO 1), the sky's own, so the plane sees radiance 1 over its whole
    hemisphere, object or not: with the bounce it is ρ_p everywhere; without it ρ_p A_p(x) (the contact
    shadow); the difference is ρ_p (1 − A_p) L̄ with L̄ = 1."""
    mesh, bake = white_sphere
    # local_ground=False: the sphere sees the uniform sky all round (the closed form above)
    base = RenderSettings(local_ground=False, sun_shadows=False)
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        r.add_object(mesh, Material.diffuse(1.0), ao=bake)
        r.set_plane(3.0, RHO_P, ao=bake)
        on = r.render_hdr(CAMERA, SIZE, base)
        off = r.render_hdr(CAMERA, SIZE, dataclasses.replace(base, plane_bounce=False))
        grid = r.plane_bounce(base)
    points, hit = _ground(CAMERA, SIZE)
    plane = hit & (on[..., 3] == 0) & (np.abs(points[..., 0]) <= 3) & (np.abs(points[..., 2]) <= 3)
    a, spread = _plane_ao(bake, points[plane])
    # the CPU side: every vertex sends 1, so L̄(x) = 1 at every texel (float32 storage)
    np.testing.assert_allclose(grid, 1.0, rtol=1e-6)
    near = a < 0.9
    assert near.sum() > 100  # the contact shadow is in view
    extra = (on - off)[plane][:, :3]
    spacing = np.spacing(on[plane][:, :3].astype(np.float16)).astype(np.float64)
    tol = spacing + BILINEAR_WEIGHT_STEP * RHO_P * spread[:, None]
    # with it off the plane is drawn as before: ρ_p/π E_up A_p with E_up = π (SH of a constant sky)
    off_expected = RHO_P * a
    assert np.all(np.abs(off[plane][:, :3] - off_expected[:, None]) <= tol + 1e-6)
    # with it on, brighter by ρ_p (1 − A_p) L̄ = ρ_p (1 − A_p): the shadow filled to ρ_p
    assert np.all(np.abs(extra - (RHO_P * (1.0 - a))[:, None]) <= tol + 1e-6)
    assert np.all(np.abs(on[plane][:, :3] - RHO_P) <= tol + 1e-6)
    assert extra[near].min() > 0.05 * RHO_P  # (a real brightening, far above the tolerance)
    # far from the object (outside the baked square, A_p = 1) the plane is unchanged, bit for bit
    far = plane & ((np.abs(points[..., 0]) > bake.plane_extent) | (np.abs(points[..., 2]) > bake.plane_extent))
    assert far.sum() > 100
    np.testing.assert_array_equal(on[far], off[far])
    # the sky and the object itself do not change
    np.testing.assert_array_equal(on[~plane & ~hit], off[~plane & ~hit])
    np.testing.assert_array_equal(on[on[..., 3] == 1], off[on[..., 3] == 1])


def _sun_probe(h=128, w=256, sky=0.1, radiance=4e3, radius_deg=2.0, elevation=35.0, azimuth=90.0):
    d = probe.directions(h, w, "equirect")
    el, az = math.radians(elevation), math.radians(azimuth)
    l = np.array([math.cos(el) * math.sin(az), math.sin(el), -math.cos(el) * math.cos(az)])
    img = np.full((h, w, 3), sky, np.float32)
    img[d @ l > math.cos(math.radians(radius_deg))] = radiance
    return img, l


def test_the_sunlit_side_bounces_the_sun_and_the_shader_follows_the_cpu_twin(gl_context, white_sphere):
    """Under a sun the object's faces towards it are far brighter: L̄(x) (the exit radiance as seen from x)
    is larger on the sun's side of the object than in its shadow, the drawn difference is
    ρ_p (1 − A_p) L̄(x) as the CPU twin (:meth:`Renderer.plane_bounce_at`) computes it."""
    mesh, bake = white_sphere
    img, l = _sun_probe()
    settings = RenderSettings()
    with Environment.from_probe(gl_context, img, "equirect", cube_size=32, levels=2, samples=16) as env, \
            Renderer(gl_context, env, timer=None) as r:
        assert r.active_sun(settings) is not None
        r.add_object(mesh, Material.diffuse(0.8), ao=bake)
        r.set_plane(3.0, RHO_P, ao=bake)
        on = r.render_hdr(CAMERA, SIZE, settings)
        off = r.render_hdr(CAMERA, SIZE, dataclasses.replace(settings, plane_bounce=False))
        points, hit = _ground(CAMERA, SIZE)
        plane = hit & (on[..., 3] == 0) & (np.abs(points[..., 0]) <= 3) & (np.abs(points[..., 2]) <= 3)
        twin = r.plane_bounce_at(points[plane], settings)
        toward = np.array([[0.7 * l[0], 0.0, 0.7 * l[2]]]) / math.hypot(l[0], l[2])
        lit_side = r.plane_bounce_at(toward, settings)[0]
        shade_side = r.plane_bounce_at(-toward, settings)[0]
        no_sun = RenderSettings(sun_shadows=False)
        grid_sun, grid_plain = r.plane_bounce(settings).copy(), r.plane_bounce(no_sun).copy()
    # the two points see the same share of the sphere (symmetry about its axis; the bake's AO differs
    # only by its sampling), but the sunlit faces send several times more
    assert lit_side.sum() > 3 * shade_side.sum() > 0
    _, spread = _plane_ao(bake, points[plane])
    extra = (on - off)[plane][:, :3]
    spacing = np.spacing(on[plane][:, :3].astype(np.float16)).astype(np.float64)
    grid_step = float(np.abs(np.diff(grid_sun, axis=0)).max() + np.abs(np.diff(grid_sun, axis=1)).max())
    # float16 of the two frames, and GL's 8-bit bilinear weights on both textures (AO and L̄)
    tol = spacing + BILINEAR_WEIGHT_STEP * RHO_P * (spread[:, None] * grid_sun.max() + grid_step)
    assert np.all(np.abs(extra - twin) <= tol)
    assert (twin.sum(-1) > 1e-3).sum() > 100
    # the sun drawn as a light puts its shadowed light into L̄ (the SH of the whole probe spreads it)
    assert grid_sun.max() > grid_plain.max()
    far = plane & ((np.abs(points[..., 0]) > bake.plane_extent) | (np.abs(points[..., 2]) > bake.plane_extent))
    np.testing.assert_array_equal(on[far], off[far])


def test_no_bounce_without_the_object_its_bake_or_ao(gl_context, white_sphere):
    mesh, bake = white_sphere
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        r.add_object(mesh, Material.diffuse(1.0), ao=bake)
        r.set_plane(3.0, RHO_P, ao=bake)
        s = RenderSettings()
        assert r.plane_bounce(s) is not None
        assert r.plane_bounce(RenderSettings(plane_bounce=False)) is None
        assert r.plane_bounce(RenderSettings(ao=False)) is None
        assert r.plane_bounce(RenderSettings(ibl=False)) is None
        # the plane alone (the proxy pass of differential rendering): drawn as with the bounce off
        np.testing.assert_array_equal(r.render_hdr(CAMERA, SIZE, s, objects=False),
                                      r.render_hdr(CAMERA, SIZE, RenderSettings(plane_bounce=False), objects=False))
        r.plane.set_ao(None)
        assert r.plane_bounce(s) is None
