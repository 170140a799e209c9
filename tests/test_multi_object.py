"""Several objects in one scene: combine_meshes, one AO bake of the union, repeated --mesh."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from render import Material, MeshPart, load_mesh, sphere_mesh
from render.ao import AOSettings, bake_ao
from render.mesh import ROW_GAP, combine_meshes

DATA = Path(__file__).resolve().parents[1] / "data"


def test_row_layout_keeps_each_mesh_and_its_materials():
    red = Material.diffuse((0.8, 0.1, 0.1))
    a = sphere_mesh(0.5)
    f = len(a.faces)
    b = dataclasses.replace(a, parts=(MeshPart(0, f, red, "red"),))
    both = combine_meshes([a, b])
    assert both.vertex_count == a.vertex_count + b.vertex_count
    lo, hi = both.bounds
    np.testing.assert_allclose([lo[0], hi[0]], [-(1 + ROW_GAP / 2), 1 + ROW_GAP / 2], atol=1e-5)
    np.testing.assert_allclose([lo[1], hi[1]], [0.0, 1.0], atol=1e-5)  # both still rest on y = 0
    # a's faces keep no material of their own (the object's), b's its red one
    assert [(p.first_face, p.face_count, p.material) for p in both.parts] == [(0, f, None), (f, f, red)]
    assert combine_meshes([a]) is a


def test_explicit_offsets_and_bad_input():
    a = sphere_mesh(0.5)
    both = combine_meshes([a, a], [(0, 0, 0), (0, 0, 2)])
    assert both.bounds[1, 2] == pytest.approx(2.5, abs=1e-5)
    from render import RenderError
    with pytest.raises(RenderError, match="at least one mesh"):
        combine_meshes([])
    with pytest.raises(RenderError, match="finite"):
        combine_meshes([a, a], [(0, 0, 0), (np.nan, 0, 0)])


@pytest.mark.gl
def test_union_bake_shadows_each_object_with_the_other(gl_module_context):
    a = sphere_mesh(0.5)
    both = combine_meshes([a, a], [(-0.55, 0, 0), (0.55, 0, 0)])  # 0.1 apart
    settings = AOSettings(directions=128, resolution=128, ground=False, plane_resolution=16)
    alone = bake_ao(gl_module_context, a, settings, cache=False)
    union = bake_ao(gl_module_context, both, settings, cache=False)
    n = a.vertex_count
    facing = a.normals[:, 0] > 0.9  # the left sphere's vertices that face the right one
    assert alone.vertex_ao[facing].min() > 0.97  # a convex sphere alone occludes nothing
    assert union.vertex_ao[:n][facing].mean() < 0.75  # the neighbour hides a large part of their sky
    away = a.normals[:, 0] < -0.9
    assert union.vertex_ao[:n][away].min() > 0.97
    # and the plane's contact shadow has two dark spots, one under each sphere
    c = union.plane_coordinates()
    row = union.plane_ao[np.argmin(np.abs(c)), :]
    assert row[np.argmin(np.abs(c + 0.55))] < 0.5 and row[np.argmin(np.abs(c - 0.55))] < 0.5
    assert row[np.argmin(np.abs(c))] > row[np.argmin(np.abs(c + 0.55))]


@pytest.mark.gl
def test_still_with_two_meshes(tmp_path, capsys):
    from render.cli import main
    from test_render_cli import _exr

    from irradiance import write_hdr

    probe = tmp_path / "white.pfm"
    write_hdr(probe, np.ones((16, 32, 3), np.float32))
    out = tmp_path / "two.png"
    hdr = tmp_path / "two.exr"
    code = main(["still", "--probe", str(probe), "--mesh", str(DATA / "meshes" / "bunny.obj"),
                 "--mesh", str(DATA / "meshes" / "gltf" / "BoxTextured.gltf"), "--ao", "16", "--size", "96x64",
                 "--camera", "0,20,4", "--cube-size", "32", "--cache-dir", str(tmp_path / "cache"),
                 "--out", str(out), "--hdr-out", str(hdr)])
    assert code == 0, capsys.readouterr().err
    image = _exr(hdr)
    assert np.all(np.isfinite(image))
    # under a white sky the textured box (right) shows its logo's blue, the bunny (left, no material) is grey
    blue = (image[..., 2] > 1.3 * image[..., 0]) & (image[..., 2] > 0.1)
    assert blue[:, 48:].sum() > 50 and blue[:, :48].sum() == 0
    mesh = load_mesh(DATA / "meshes" / "bunny.obj")
    assert mesh.parts == ()
