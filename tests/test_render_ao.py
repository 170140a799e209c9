"""AO, bent normals, contact shadows and shadowed transfer against closed forms; the bake cache."""

from __future__ import annotations

import numpy as np
import pytest

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from render import ao as ao_module
from render import _adapters
from render.ao import AOSettings, bake_ao, plane_occlusion_sphere, sphere_directions
from render.mesh import sphere_mesh

pytestmark = pytest.mark.gl

RADIUS = 0.5


@pytest.fixture(scope="module")
def sphere_bake(gl_module_context):
    mesh = sphere_mesh(RADIUS, subdivisions=4)  # resting on y = 0, touching at the origin
    settings = AOSettings(directions=1024, resolution=256, plane_extent=1.5, plane_resolution=48)
    return mesh, bake_ao(gl_module_context, mesh, settings, cache=False)


def test_plane_ao_matches_closed_form(gl_context, sphere_bake):
    _, bake = sphere_bake
    c = bake.plane_coordinates()
    x, z = np.meshgrid(c, c)
    rho = np.hypot(x, z)
    exact = plane_occlusion_sphere(rho, RADIUS)  # 1 - (r / sqrt(rho² + r²))³
    sel = rho > 0.15
    err = np.abs(bake.plane_ao - exact)[sel]
    # Tolerance: the 1024-direction Fibonacci quadrature alone is within 0.013 of the closed form
    # (measured with exact ray-sphere visibility on the same directions), and the 256² shadow maps
    # misclassify rays passing within about a texel of the silhouette, each worth cos/Σcos ≤ 0.004.
    assert err.max() < 0.03, err.max()
    assert err.mean() < 0.005, err.mean()
    # the occlusion deepens towards the contact point
    assert bake.plane_ao[rho < 0.1].max() < 0.25


def test_vertex_ao_of_sphere_on_plane(gl_context, sphere_bake):
    mesh, bake = sphere_bake
    # A convex sphere above an infinite plane: the plane hides all directions below the horizon,
    # so the visible cosine-weighted fraction of a normal tilted γ from +Y is (1 + cos γ) / 2.
    exact = (1 + mesh.normals[:, 1]) / 2
    err = np.abs(bake.vertex_ao - exact)
    assert err.max() < 0.02, err.max()  # quadrature of 1024 directions (~256 in each hemisphere)
    assert err.mean() < 0.004
    # bent normals lean up, away from the plane, by the mean of the visible directions
    lean = bake.bent_normals[:, 1] - mesh.normals[:, 1]
    side = np.abs(mesh.normals[:, 1]) < 0.5
    assert np.all(lean[side] > 0.1)


def test_unshadowed_transfer_is_the_clamped_cosine(gl_context):
    # Without occluders T_k = (1/π) ∫ max(n·ω, 0) Y_k dω = (Â_l / π) Y_k(n) (Ramamoorthi & Hanrahan 2001).
    mesh = sphere_mesh(RADIUS, subdivisions=2, centre=(0.0, 3.0, 0.0))
    bake = bake_ao(gl_context, mesh, AOSettings(directions=1024, resolution=64, ground=False), cache=False)
    a = _adapters.clamped_cosine_sh(2)
    per_k = np.concatenate([np.full(2 * l + 1, a[l]) for l in range(3)])
    expected = _adapters.sh_basis(mesh.normals, 2) * per_k / np.pi
    # 1024-point Fibonacci quadrature of a function with a kink at the horizon: measured 1.3e-4
    # absolute on O(0.3) values; 1e-3 leaves room for other lattice rotations (seeds)
    np.testing.assert_allclose(bake.vertex_transfer, expected, atol=1e-3)
    np.testing.assert_allclose(bake.vertex_ao, 1.0, atol=1e-6)  # nothing occludes a lone convex sphere


def test_shadowed_transfer_follows_the_light(gl_context, sphere_bake):
    _, bake = sphere_bake
    # Radiance SH of a broad light from +X, up: L(ω) = max(ω·l, 0)^4 with l = (1, 1, 0)/√2.
    dirs = sphere_directions(20000, seed=3)
    l = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    radiance = np.maximum(dirs @ l, 0) ** 4
    coeffs = (4 * np.pi / len(dirs)) * _adapters.sh_basis(dirs, 2).T @ radiance
    shade = bake.plane_transfer @ coeffs  # exit radiance / albedo on the plane
    c = bake.plane_coordinates()
    row = np.argmin(np.abs(c))  # z ≈ 0
    lit = int(np.argmin(np.abs(c - 0.75)))
    shadow = len(c) - 1 - lit  # the mirror texel, x -> -x
    # the shadow falls on the side away from the light; plain AO is symmetric
    assert shade[row, shadow] < 0.85 * shade[row, lit]
    assert bake.plane_ao[row, shadow] == pytest.approx(bake.plane_ao[row, lit], abs=0.02)
    # with a uniform sky, transfer reproduces AO: T_0 L_00 = (4/N) Σ V c vs Σ V c / Σ c
    uniform = np.zeros(9)
    uniform[0] = np.sqrt(4 * np.pi)
    np.testing.assert_allclose(bake.plane_transfer @ uniform, bake.plane_ao, atol=0.01)


def test_bake_cache_round_trip(gl_context, tmp_path, monkeypatch):
    mesh = sphere_mesh(RADIUS, subdivisions=1)
    settings = AOSettings(directions=16, resolution=32, plane_resolution=8)
    monkeypatch.setenv("SONDA_CACHE", str(tmp_path / "cache"))
    assert ao_module.cache_dir() == tmp_path / "cache"
    first = bake_ao(gl_context, mesh, settings)
    files = list((tmp_path / "cache" / "ao").glob("*.npz"))
    assert len(files) == 1
    monkeypatch.setattr(ao_module, "_bake", lambda *a: pytest.fail("cache was not used"))
    second = bake_ao(gl_context, mesh, settings)
    for name in ("vertex_ao", "bent_normals", "vertex_transfer", "plane_ao", "plane_transfer"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    # another seed is another key
    monkeypatch.undo()
    other = bake_ao(gl_context, mesh, AOSettings(directions=16, resolution=32, plane_resolution=8, seed=1),
                    cache=tmp_path / "explicit")
    assert len(list((tmp_path / "explicit").glob("*.npz"))) == 1
    assert not np.array_equal(other.directions, first.directions)


def test_bake_is_deterministic(gl_context):
    mesh = sphere_mesh(RADIUS, subdivisions=1)
    s = AOSettings(directions=32, resolution=64, plane_resolution=8)
    a = bake_ao(gl_context, mesh, s, cache=False)
    b = bake_ao(gl_context, mesh, s, cache=False)
    np.testing.assert_array_equal(a.vertex_ao, b.vertex_ao)
    np.testing.assert_array_equal(a.plane_ao, b.plane_ao)


def test_sphere_directions_are_unit_and_balanced():
    d = sphere_directions(4096, seed=7)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.abs(d.mean(0)).max() < 1e-3  # a near-uniform lattice has ~zero mean


def test_bad_settings():
    from render import RenderError

    with pytest.raises(RenderError, match="--ao N"):
        AOSettings(directions=0)


def test_render_with_contact_shadows(gl_context, sphere_bake):
    from render import Environment, Material, OrbitCamera, Renderer, RenderSettings

    mesh, bake = sphere_bake
    with Environment.uniform(gl_context, 1.0) as env, Renderer(gl_context, env) as r:
        r.add_object(mesh, Material.diffuse(0.5), ao=bake)
        r.set_plane(3.0, 0.5, ao=bake)
        cam = OrbitCamera(azimuth=0, elevation=60, distance=3.0, fov=50, target=(0, 0, 0))
        on = r.render_hdr(cam, (64, 64), RenderSettings(ao=True))
        off = r.render_hdr(cam, (64, 64), RenderSettings(ao=False))
    plane = on[..., 3] == 0
    # without AO the plane under a uniform sky is albedo/π · π = 0.5 everywhere; with AO never brighter
    np.testing.assert_allclose(off[plane][:, 0], 0.5, rtol=1e-3)
    assert np.all(on[plane][:, 0] <= 0.5 + 1e-3)
    assert on[plane][:, 0].min() < 0.3  # the contact shadow


def test_contact_shadow_follows_a_moved_object(gl_context, sphere_bake):
    from render import Environment, Material, OrbitCamera, Renderer, RenderSettings

    mesh, bake = sphere_bake
    cam = OrbitCamera(azimuth=0, elevation=89, distance=4.0, fov=60, target=(0, 0, 0))  # from above
    with Environment.uniform(gl_context, 1.0) as env, Renderer(gl_context, env) as r:
        plane = r.set_plane(3.0, 0.5, ao=bake)
        r.add_object(mesh, Material.diffuse(0.5), ao=bake).visible = False  # the shadow alone
        before = r.render_hdr(cam, (64, 64), RenderSettings())[..., 0]
        plane.ao_offset = (1.0, 0.0)
        after = r.render_hdr(cam, (64, 64), RenderSettings())[..., 0]
    # the darkest texel moves towards +x (image right) by about 1 unit = 64 / (2 · 4 · tan 30°) ≈ 13.9 px
    col_before = np.unravel_index(np.argmin(before), before.shape)[1]
    col_after = np.unravel_index(np.argmin(after), after.shape)[1]
    assert 11 <= col_after - col_before <= 17, (col_before, col_after)
