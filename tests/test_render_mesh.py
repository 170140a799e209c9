"""Meshes, the orbit camera and context errors."""

from __future__ import annotations

import numpy as np
import pytest

from render import OrbitCamera, RenderError, load_mesh, sphere_mesh
from render.mesh import look_at, perspective


def test_load_obj_normalised_on_ground_with_computed_normals(data_dir):
    mesh = load_mesh(data_dir / "meshes" / "bunny.obj")
    lo, hi = mesh.bounds
    assert np.max(hi - lo) == pytest.approx(1.0, abs=1e-6)  # largest side is 1
    assert lo[1] == pytest.approx(0.0, abs=1e-7)  # resting on y = 0
    assert (lo[0] + hi[0]) / 2 == pytest.approx(0.0, abs=1e-6)
    assert not mesh.normals_from_file  # bunny.obj has no vn lines: normals were computed
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-5)


def test_normals_computed_or_taken_from_file(tmp_path):
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=3)
    bare = tmp_path / "bare.obj"
    bare.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in ico.vertices)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in ico.faces))
    mesh = load_mesh(bare, normalise=False, on_ground=False)
    assert not mesh.normals_from_file
    exact = mesh.positions / np.linalg.norm(mesh.positions, axis=1, keepdims=True)
    # area-weighted face normals of a 642-vertex icosphere are within ~1° of the true normals
    assert np.min(np.sum(mesh.normals * exact, axis=1)) > np.cos(np.radians(1.0))
    # normals given in the file are kept as they are (here deliberately all +Y)
    with_vn = tmp_path / "vn.obj"
    with_vn.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in ico.vertices)
                       + "vn 0 1 0\n" * len(ico.vertices)
                       + "".join(f"f {a + 1}//{a + 1} {b + 1}//{b + 1} {c + 1}//{c + 1}\n" for a, b, c in ico.faces))
    mesh = load_mesh(with_vn, normalise=False, on_ground=False)
    assert mesh.normals_from_file
    np.testing.assert_allclose(mesh.normals, np.broadcast_to([0, 1, 0], mesh.normals.shape), atol=1e-6)


def test_load_ply_and_unnormalised(data_dir):
    raw = load_mesh(data_dir / "meshes" / "bun_zipper_res2.ply", normalise=False, on_ground=False)
    norm = load_mesh(data_dir / "meshes" / "bun_zipper_res2.ply")
    assert raw.vertex_count == norm.vertex_count
    assert np.ptp(raw.positions, axis=0).max() < 0.5  # the Stanford scan is in metres (~0.15 m)


def test_load_gltf_round_trip(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(2.0, 1.0, 4.0))
    path = tmp_path / "box.glb"
    box.export(path)
    mesh = load_mesh(path)
    lo, hi = mesh.bounds
    np.testing.assert_allclose(hi - lo, [0.5, 0.25, 1.0], atol=1e-6)


def test_bad_mesh_files(tmp_path):
    with pytest.raises(RenderError, match="no such file"):
        load_mesh(tmp_path / "missing.obj")
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(RenderError, match="bad.obj"):
        load_mesh(bad)


def test_orbit_camera_looks_down_minus_z_at_azimuth_zero():
    cam = OrbitCamera(azimuth=0.0, elevation=0.0, distance=3.0, target=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(cam.eye, [0.0, 0.0, 3.0], atol=1e-12)
    view = cam.view()
    np.testing.assert_allclose(view @ [0, 0, 0, 1], [0, 0, -3, 1], atol=1e-12)  # target ahead on -Z
    np.testing.assert_allclose(view[:3, :3], np.eye(3), atol=1e-12)
    cam.azimuth = 90.0
    np.testing.assert_allclose(cam.eye, [3.0, 0.0, 0.0], atol=1e-12)


def test_ray_directions_agree_with_projection():
    cam = OrbitCamera(azimuth=35.0, elevation=20.0, distance=2.5, fov=50.0)
    w, h = 40, 30
    rays = cam.ray_directions((w, h))
    clip = perspective(cam.fov, w / h, cam.near, cam.far) @ cam.view()
    pts = cam.eye + rays * 1.7  # points along the rays
    ndc = (clip @ np.c_[pts.reshape(-1, 3), np.ones(w * h)].T).T
    ndc = ndc[:, :2] / ndc[:, 3:]
    cols = (ndc[:, 0] + 1) / 2 * w - 0.5
    rows = (1 - ndc[:, 1]) / 2 * h - 0.5  # row 0 at the top
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    np.testing.assert_allclose(cols, jj.ravel(), atol=1e-9)
    np.testing.assert_allclose(rows, ii.ravel(), atol=1e-9)


def test_look_at_is_orthonormal_right_handed():
    m = look_at((1.0, 2.0, 3.0), (0.0, 0.5, 0.0))
    r = m[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_sphere_mesh_normals_exact():
    s = sphere_mesh(0.5, subdivisions=2)
    np.testing.assert_allclose(s.positions, 0.5 * s.normals + [0, 0.5, 0], atol=1e-6)


def test_missing_egl_gives_clear_error(monkeypatch):
    import moderngl

    from render import headless_context

    def broken(**kwargs):
        raise Exception("libEGL.so.1: cannot open shared object file")

    monkeypatch.setattr(moderngl, "create_standalone_context", broken)
    with pytest.raises(RenderError, match="libegl1 libegl-mesa0 libgl1-mesa-dri"):
        headless_context()


@pytest.mark.gl
def test_too_old_opengl_gives_clear_error():
    from render import headless_context

    # Asking for more than llvmpipe offers (4.5) exercises the version check and its message.
    with pytest.raises(RenderError, match="OpenGL 9.9"):
        headless_context(require=990)
