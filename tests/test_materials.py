"""Materials from mesh files (OBJ + MTL, PLY colours, glTF metallic-roughness) and how the renderer draws them.

Known answers: under a uniform sky of radiance 1 a flat, unoccluded Lambertian surface reads its
diffuse colour exactly (E = π), so a textured quad reads its texels, decoded from sRGB; and each texture
is checked against the constant factor it modulates: where a texture is constant, the frame equals the
frame of the same factor without the texture (metallic-roughness, occlusion, emissive), and a constant
tangent-space normal map equals the geometry with that normal.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from render import (Environment, Material, MaterialTexture, Mesh, MeshPart, OrbitCamera, RenderError, Renderer,
                    RenderSettings, load_mesh, srgb_to_linear, vertex_tangents)
from render.mesh import perspective

pytestmark = pytest.mark.gl

F16_REL = 2.0 ** -10
SIZE = (96, 96)
CAMERA = OrbitCamera(azimuth=0.0, elevation=0.0, distance=2.0, fov=40.0, target=(0.0, 0.5, 0.0))
# IBL only, nothing occluding and no sun: what the comparisons between materials need
PLAIN = RenderSettings(ao=False, sun_shadows=False, local_ground=False, plane_bounce=False)
# 2x2 sRGB codes, row 0 the top of the image (as stored): red, green / blue, white-ish
CODES = np.array([[[230, 20, 20], [20, 200, 40]], [[30, 60, 220], [240, 240, 200]]], np.uint8)


def _quad(material: Material | None = None, normal=(0.0, 0.0, 1.0)) -> Mesh:
    """A unit quad in the plane z = 0 facing +Z, x in [-0.5, 0.5], y in [0, 1], uv = (x + 0.5, y)."""
    p = np.array([[-0.5, 0, 0], [0.5, 0, 0], [0.5, 1, 0], [-0.5, 1, 0]], np.float32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
    n = np.tile(np.asarray(normal, np.float32) / np.linalg.norm(normal), (4, 1))
    parts = (MeshPart(0, 2, material),) if material is not None else ()
    return Mesh(p, n, f, "quad", True, uvs=uv, tangents=vertex_tangents(p, n, uv, f), parts=parts)


def _pixel(point, size=SIZE, camera=CAMERA) -> tuple[int, int]:
    """(row, column) of a world point in a frame of ``size`` (row 0 at the top)."""
    w, h = size
    clip = perspective(camera.fov, w / h, camera.near, camera.far) @ camera.view() @ np.append(point, 1.0)
    ndc = clip[:3] / clip[3]
    return int((1 - ndc[1]) / 2 * h), int((ndc[0] + 1) / 2 * w)


def _at_uv(u, v):
    return _pixel((u - 0.5, v, 0.0))


def _render(ctx, mesh, material=None, settings=PLAIN, env=None):
    own = env is None
    env = env or Environment.uniform(ctx, (1.0, 1.0, 1.0))
    try:
        with Renderer(ctx, env, timer=None) as r:
            r.add_object(mesh, material)
            return r.render_hdr(CAMERA, SIZE, settings)
    finally:
        if own:
            env.release()


# --------------------------------------------------------------------------- colour science


def test_srgb_decoding_known_values():
    codes = np.array([0.0, 0.04045, 0.5, 1.0])
    np.testing.assert_allclose(srgb_to_linear(codes), [0.0, 0.04045 / 12.92, 0.21404114, 1.0], rtol=1e-6)


def test_texture_rows_are_flipped_to_opengl_and_grey_expands_to_rgb():
    t = MaterialTexture.from_image(CODES, srgb=True)
    assert t.pixels.shape == (2, 2, 3)
    np.testing.assert_allclose(t.pixels[1, 0], srgb_to_linear(CODES[0, 0] / 255.0), rtol=1e-6)  # top row last
    grey = MaterialTexture.from_image(np.array([[0, 255]], np.uint8), srgb=False)
    np.testing.assert_array_equal(grey.pixels[0], [[0, 0, 0], [1, 1, 1]])


def test_vertex_tangents_follow_the_uv_axes_and_their_handedness():
    q = _quad()
    np.testing.assert_allclose(q.tangents, np.tile([1.0, 0.0, 0.0, 1.0], (4, 1)), atol=1e-6)
    mirrored = vertex_tangents(q.positions, q.normals, q.uvs * [1.0, -1.0], q.faces)  # v runs down: B = -(N x T)
    np.testing.assert_allclose(mirrored, np.tile([1.0, 0.0, 0.0, -1.0], (4, 1)), atol=1e-6)


# --------------------------------------------------------------------------- what the renderer draws


def test_textured_quad_reads_its_texels_in_the_white_furnace(gl_context):
    # each texel a 4x4 block, so that bilinear filtering at a quarter's centre reads that texel alone
    blocks = CODES.repeat(4, axis=0).repeat(4, axis=1)
    m = Material(albedo=(1.0, 1.0, 1.0), specular=0.0, base_color_texture=MaterialTexture.from_image(blocks, srgb=True))
    hdr = _render(gl_context, _quad(m))
    expected = srgb_to_linear(CODES / 255.0)
    for (row, col), (u, v) in {(0, 0): (0.25, 0.75), (0, 1): (0.75, 0.75),
                               (1, 0): (0.25, 0.25), (1, 1): (0.75, 0.25)}.items():
        got = hdr[_at_uv(u, v)][:3]
        np.testing.assert_allclose(got, expected[row, col], rtol=2 * F16_REL, atol=1e-4,
                                   err_msg=f"texel ({row}, {col}) of the image at uv ({u}, {v})")


def test_vertex_colours_multiply_the_albedo(gl_context):
    q = _quad()
    colors = np.tile(np.float32([0.2, 0.4, 0.8]), (4, 1))
    mesh = Mesh(q.positions, q.normals, q.faces, "quad", True, colors=colors)
    hdr = _render(gl_context, mesh, Material.diffuse(0.5))
    np.testing.assert_allclose(hdr[_at_uv(0.5, 0.5)][:3], [0.1, 0.2, 0.4], rtol=2 * F16_REL)


@pytest.mark.parametrize("roughness,metallic", [(0.3, 0.0), (0.6, 1.0), (1.0, 0.5)])
def test_metallic_roughness_texture_equals_its_factors(gl_context, roughness, metallic):
    env = Environment.from_probe(gl_context, _sky_probe(), "equirect", cube_size=32)
    try:
        base = dict(albedo=(0.8, 0.5, 0.3), specular=0.04)
        texels = np.zeros((4, 4, 3), np.float32)
        texels[..., 1], texels[..., 2] = roughness, metallic
        textured = Material(roughness=1.0, metallic=1.0, metallic_roughness_texture=MaterialTexture(texels), **base)
        plain = Material(roughness=roughness, metallic=metallic, **base)
        a = _render(gl_context, _quad(textured), env=env)
        b = _render(gl_context, _quad(plain), env=env)
    finally:
        env.release()
    inside = a[..., 3] == 1.0
    assert inside.sum() > 1000
    np.testing.assert_allclose(a[inside], b[inside], rtol=2 * F16_REL, atol=1e-5)


def test_metallic_mirror_reflects_its_base_colour(gl_context):
    # roughness 0, metallic 1 facing the camera: the split sum gives F0 = the base colour, no diffuse
    m = Material(albedo=(0.9, 0.6, 0.2), specular=0.04, metallic=1.0, roughness=0.0)
    hdr = _render(gl_context, _quad(m))
    np.testing.assert_allclose(hdr[_at_uv(0.5, 0.5)][:3], [0.9, 0.6, 0.2], rtol=0.02)


def test_occlusion_texture_scales_the_image_based_light(gl_context):
    texels = np.full((2, 2, 3), 0.25, np.float32)
    m = Material.diffuse(0.8).replace(occlusion_texture=MaterialTexture(texels), occlusion_strength=1.0)
    half = Material.diffuse(0.8).replace(occlusion_texture=MaterialTexture(texels), occlusion_strength=0.5)
    assert _render(gl_context, _quad(m))[_at_uv(0.5, 0.5)][:3] == pytest.approx([0.2] * 3, rel=2 * F16_REL)
    # strength 0.5: 1 + 0.5 (0.25 - 1) = 0.625
    assert _render(gl_context, _quad(half))[_at_uv(0.5, 0.5)][:3] == pytest.approx([0.5] * 3, rel=2 * F16_REL)


def test_emissive_texture_adds_its_radiance(gl_context):
    texels = np.tile(srgb_to_linear(np.float32([1.0, 0.5, 0.0])), (2, 2, 1))
    m = Material.diffuse(0.0).replace(emissive=(2.0, 2.0, 2.0), emissive_texture=MaterialTexture(texels))
    hdr = _render(gl_context, _quad(m), settings=RenderSettings(ibl=False))
    np.testing.assert_allclose(hdr[_at_uv(0.5, 0.5)][:3], 2.0 * texels[0, 0], rtol=2 * F16_REL)


@pytest.mark.parametrize("tilt", [(0.5, 0.0), (0.0, 0.5), (-0.3, -0.4)])
def test_constant_normal_map_equals_the_tilted_geometry(gl_context, tilt):
    # tangent-space (x, y) = (T, B) = (+X, +Y) on this quad: the map's normal is the world normal
    n = np.array([tilt[0], tilt[1], np.sqrt(1 - tilt[0] ** 2 - tilt[1] ** 2)], np.float32)
    texels = np.tile((n * 0.5 + 0.5).astype(np.float32), (2, 2, 1))
    env = Environment.from_probe(gl_context, _quarry(), "equirect", cube_size=32)
    try:
        base = dict(albedo=(0.7, 0.7, 0.7), specular=0.04, roughness=0.5)
        mapped = _render(gl_context, _quad(Material(normal_texture=MaterialTexture(texels), **base)), env=env)
        tilted = _render(gl_context, _quad(Material(**base), normal=n), env=env)
        flat = _render(gl_context, _quad(Material(**base)), env=env)
    finally:
        env.release()
    inside = mapped[..., 3] == 1.0
    np.testing.assert_allclose(mapped[inside], tilted[inside], rtol=4 * F16_REL, atol=2e-4)
    assert np.abs(flat[inside] - tilted[inside]).max() > 0.02  # the sky makes the tilt visible


def test_textured_sphere_white_furnace_for_several_switches(gl_context):
    # the texture is part of every term: with AO, bent normals or PRT the unoccluded sphere still reads it
    from render import sphere_mesh
    from render.ao import AOSettings, bake_ao

    s = sphere_mesh(0.5, subdivisions=4, centre=(0.0, 0.5, 0.0))
    uv = np.c_[0.5 + np.arctan2(s.normals[:, 0], s.normals[:, 2]) / (2 * np.pi), 0.5 + s.normals[:, 1] / 2]
    green = MaterialTexture(np.tile(np.float32([0.1, 0.6, 0.3]), (4, 4, 1)))
    mesh = Mesh(s.positions, s.normals, s.faces, "sphere", True, uvs=uv.astype(np.float32),
                parts=(MeshPart(0, len(s.faces), Material(albedo=(1.0, 1.0, 1.0), base_color_texture=green)),))
    bake = bake_ao(gl_context, mesh, AOSettings(directions=64, resolution=128, ground=False), cache=False)
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        r.add_object(mesh, None, ao=bake)
        for settings in (RenderSettings(), RenderSettings(prt=True), RenderSettings(bent_normals=False),
                         RenderSettings(sh_order=4)):
            hdr = r.render_hdr(OrbitCamera(distance=3.0, elevation=20.0, target=(0.0, 0.5, 0.0)), (64, 64), settings)
            inside = hdr[..., 3] == 1.0
            assert inside.sum() > 500
            rel = 0.02 if settings.prt else 2 * F16_REL
            np.testing.assert_allclose(hdr[inside][:, :3], np.broadcast_to([0.1, 0.6, 0.3], (inside.sum(), 3)),
                                       rtol=rel, err_msg=str(settings))


def _quarry():
    """The bundled quarry probe at 128x64 (its sun and sky make every tilt visible)."""
    import cv2
    from irradiance import read_hdr

    image = read_hdr(Path(__file__).resolve().parents[1] / "data" / "equirect" / "quarry_01_1k.hdr")[..., :3]
    return cv2.resize(image, (128, 64), interpolation=cv2.INTER_AREA)


def _sky_probe():
    """A probe with a bright blue-white sky gradient and a dark ground: normals matter."""
    h, w = 32, 64
    theta = (np.arange(h) + 0.5) / h * np.pi
    up = np.cos(theta)[:, None, None] * np.ones((h, w, 1))
    az = ((np.arange(w) + 0.5) / w * 2 * np.pi)[None, :, None] * np.ones((h, w, 1))
    sky = np.where(up > 0, 0.3 + 2.0 * up + 0.8 * np.maximum(np.cos(az), 0) * up, 0.05)
    return (sky * np.array([0.8, 0.9, 1.0])).astype(np.float32)


# --------------------------------------------------------------------------- files


def _write_textured_obj(folder: Path, texture=True) -> Path:
    Image.fromarray(CODES.repeat(4, axis=0).repeat(4, axis=1)).save(folder / "tex.png")
    (folder / "quad.mtl").write_text("newmtl painted\nKd 1 1 1\nKs 0.5 0.5 0.5\nNs 250\n"
                                     + ("map_Kd tex.png\n" if texture else ""))
    (folder / "quad.obj").write_text(
        "mtllib quad.mtl\n"
        "v -0.5 0 0\nv 0.5 0 0\nv 0.5 1 0\nv -0.5 1 0\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
        "vn 0 0 1\n"
        "usemtl painted\n"
        "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n")
    return folder / "quad.obj"


def test_obj_with_mtl_loads_kd_map_kd_ks_and_ns(tmp_path):
    mesh = load_mesh(_write_textured_obj(tmp_path))
    assert len(mesh.parts) == 1 and mesh.uvs is not None
    m = mesh.parts[0].material
    assert m.name == "painted"
    assert m.albedo == pytest.approx((1.0, 1.0, 1.0), abs=1 / 255)
    assert m.specular == pytest.approx(0.08 * 0.5, abs=0.001)            # Blender: F0 = 0.08 * mean(Ks)
    assert m.roughness == pytest.approx(1 - np.sqrt(250 / 1000), abs=1e-6)  # Blender: 1 - sqrt(Ns / 1000)
    np.testing.assert_allclose(m.base_color_texture.pixels[::-1][::4, ::4], srgb_to_linear(CODES / 255.0), rtol=1e-6)
    # the texture's top-left texel (red) is at the quad's top-left corner, uv (0, 1)
    corner = mesh.vertex_base_color()[np.argmin(mesh.positions[:, 0] - mesh.positions[:, 1])]
    np.testing.assert_allclose(corner, srgb_to_linear(CODES[0, 0] / 255.0), rtol=1e-6)


def test_obj_missing_texture_is_a_clear_error(tmp_path):
    path = _write_textured_obj(tmp_path)
    (tmp_path / "tex.png").unlink()
    with pytest.raises(RenderError, match=r"names the texture 'tex.png', which is missing.*--albedo"):
        load_mesh(path)
    assert load_mesh(path, materials=False).parts == ()  # the geometry alone still loads


def test_obj_missing_material_library_is_a_clear_error(tmp_path):
    path = _write_textured_obj(tmp_path)
    (tmp_path / "quad.mtl").unlink()
    with pytest.raises(RenderError, match=r"material library 'quad.mtl' is missing"):
        load_mesh(path)


def test_oversized_texture_is_refused_from_its_header(tmp_path):
    path = _write_textured_obj(tmp_path)
    Image.new("L", (8192, 4096)).save(tmp_path / "tex.png")  # 33.5 Mpx: past 4096² in all
    with pytest.raises(RenderError, match=r"8192x4096 texels.*downscale"):
        load_mesh(path)


def test_ply_vertex_colours_are_decoded_from_srgb(tmp_path):
    import trimesh

    box = trimesh.creation.box()
    codes = np.tile(np.uint8([200, 100, 50, 255]), (len(box.vertices), 1))
    box.visual.vertex_colors = codes
    box.export(tmp_path / "box.ply")
    mesh = load_mesh(tmp_path / "box.ply")
    np.testing.assert_allclose(mesh.colors, np.tile(srgb_to_linear(codes[0, :3] / 255.0), (len(mesh.colors), 1)),
                               rtol=1e-6)
    assert mesh.without_materials().colors is None


def _gltf_sphere(path: Path, **pbr) -> Path:
    import trimesh
    from trimesh.visual.material import PBRMaterial
    from trimesh.visual.texture import TextureVisuals

    s = trimesh.creation.uv_sphere(radius=0.5, count=[16, 16])
    uv = np.c_[0.5 + np.arctan2(s.vertices[:, 0], s.vertices[:, 2]) / (2 * np.pi), 0.5 + s.vertices[:, 1]]
    s.visual = TextureVisuals(uv=uv, material=PBRMaterial(name="metal", **pbr))
    s.export(path)
    return path


def test_gltf_metallic_roughness_factors_and_textures(tmp_path):
    mr = Image.fromarray(np.dstack([np.zeros((4, 4)), np.full((4, 4), 128), np.full((4, 4), 255)]).astype(np.uint8))
    path = _gltf_sphere(tmp_path / "s.glb", baseColorFactor=[0.9, 0.6, 0.2, 1.0], metallicFactor=1.0,
                        roughnessFactor=0.25, emissiveFactor=[0.1, 0.0, 0.0], metallicRoughnessTexture=mr)
    mesh = load_mesh(path)
    m = mesh.parts[0].material
    assert m.name == "metal" and m.specular == 0.04 and m.metallic == 1.0
    assert m.albedo == pytest.approx((0.9, 0.6, 0.2), abs=1 / 255)  # trimesh keeps the factor as 8-bit RGBA
    assert m.roughness == pytest.approx(0.25)
    assert m.emissive == pytest.approx((0.1, 0.0, 0.0))
    np.testing.assert_allclose(m.metallic_roughness_texture.pixels[0, 0], [0.0, 128 / 255, 1.0], rtol=1e-6)  # linear
    assert mesh.uvs is not None and mesh.tangents is None  # no normal map: no tangents needed


def test_gltf_defaults_are_the_specifications(tmp_path):
    # no metallicFactor / roughnessFactor in the file: glTF says 1 and 1
    mesh = load_mesh(_gltf_sphere(tmp_path / "d.glb", baseColorFactor=[0.5, 0.5, 0.5, 1.0]))
    m = mesh.parts[0].material
    assert (m.metallic, m.roughness) == (1.0, 1.0)


def test_khronos_box_textured_draws_its_texture(gl_context):
    # data/meshes/gltf/BoxTextured.gltf (Khronos glTF sample, CC-BY 4.0): the Cesium logo on every face
    path = Path(__file__).resolve().parents[1] / "data" / "meshes" / "gltf" / "BoxTextured.gltf"
    mesh = load_mesh(path)
    assert mesh.faces.shape == (12, 3) and mesh.uvs.shape == (24, 2)
    m = mesh.parts[0].material
    assert m.metallic == 0.0 and m.base_color_texture.pixels.shape == (256, 256, 3)
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        r.add_object(mesh)
        hdr = r.render_hdr(OrbitCamera(azimuth=30.0, elevation=20.0, distance=2.5, target=(0.0, 0.5, 0.0)),
                           (96, 96), PLAIN)
    rgb = hdr[hdr[..., 3] == 1.0][:, :3]
    # the logo's blue sky and green hills are on the faces, not a grey box
    assert np.sum((rgb[:, 2] > 1.3 * rgb[:, 0]) & (rgb[:, 2] > 0.2)) > 200
    assert np.sum((rgb[:, 1] > 1.3 * rgb[:, 2]) & (rgb[:, 1] > 0.1)) > 200


BOX_TEXTURED = Path(__file__).resolve().parents[1] / "data" / "meshes" / "gltf" / "BoxTextured.gltf"


def _box_with(tmp_path, name="box.gltf", **material):
    """BoxTextured with its material's fields replaced (the Cesium logo as every texture it names)."""
    doc = json.loads(BOX_TEXTURED.read_text())
    doc["materials"][0].update(material)
    if "KHR_texture_transform" in json.dumps(material):
        doc["extensionsUsed"] = ["KHR_texture_transform"]
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


def test_gltf_normal_scale_occlusion_strength_and_texture_transform_are_read(tmp_path):
    """What trimesh drops, read from the file's JSON: normalTexture.scale, occlusionTexture.strength and a
    KHR_texture_transform shared by the material's textures, applied to the texture coordinates in
    glTF's (u, v) (offset, rotation counter-clockwise, scale: the extension's T · R · S)."""
    plain = load_mesh(BOX_TEXTURED)
    transform = {"offset": [0.25, 0.5], "rotation": 0.3, "scale": [2.0, 0.5]}
    texture = {"index": 0, "extensions": {"KHR_texture_transform": transform}}
    path = _box_with(tmp_path, pbrMetallicRoughness={"baseColorTexture": texture, "metallicFactor": 0.0},
                     normalTexture={"index": 0, "scale": 0.3, **{"extensions": texture["extensions"]}},
                     occlusionTexture={"index": 0, "strength": 0.6, "extensions": texture["extensions"]})
    mesh = load_mesh(path)
    m = mesh.parts[0].material
    assert m.normal_scale == pytest.approx(0.3) and m.occlusion_strength == pytest.approx(0.6)
    assert m.normal_texture is not None and mesh.tangents is not None
    u, v = plain.uvs[:, 0].astype(np.float64), 1.0 - plain.uvs[:, 1].astype(np.float64)   # glTF's v
    c, s = np.cos(0.3), np.sin(0.3)
    su, sv = 2.0 * u, 0.5 * v
    expected_u, expected_v = c * su + s * sv + 0.25, -s * su + c * sv + 0.5
    np.testing.assert_allclose(mesh.uvs[:, 0], expected_u, atol=1e-6)
    np.testing.assert_allclose(1.0 - mesh.uvs[:, 1], expected_v, atol=1e-6)


def test_gltf_texture_settings_it_cannot_draw_are_warned(tmp_path):
    differing = _box_with(tmp_path, "differing.gltf", pbrMetallicRoughness={
        "baseColorTexture": {"index": 0, "extensions": {"KHR_texture_transform": {"scale": [2.0, 2.0]}}}},
        emissiveTexture={"index": 0})
    plain = load_mesh(BOX_TEXTURED)
    with pytest.warns(UserWarning, match="different KHR_texture_transforms: drawn untransformed"):
        mesh = load_mesh(differing)
    np.testing.assert_allclose(mesh.uvs, plain.uvs)
    second_set = _box_with(tmp_path, "set1.gltf", occlusionTexture={"index": 0, "texCoord": 1})
    with pytest.warns(UserWarning, match="occlusion_texture read TEXCOORD_1, which the mesh lacks: drawn with "
                                         "TEXCOORD_0"):
        assert load_mesh(second_set).parts[0].material.second_uv_set == ()
    third_set = _box_with(tmp_path, "set2.gltf", occlusionTexture={"index": 0, "texCoord": 2})
    with pytest.warns(UserWarning, match="occlusionTexture uses TEXCOORD_2: drawn with TEXCOORD_0"):
        load_mesh(third_set)
    damaged = _box_with(tmp_path, "bad.gltf", normalTexture={"index": 0, "scale": "big"})
    with pytest.raises(RenderError, match="material 'Texture' has a texture field that is not a number"):
        load_mesh(damaged)


def _box_with_second_set(tmp_path, name="box1.gltf", glb=False, **material):
    """BoxTextured with a second set of texture coordinates (TEXCOORD_1: glTF's v = 1 − v₀, u = 0.5 u₀ +
    0.25, a different reading of the logo) and its material's fields replaced; ``glb``: as a GLB whose
    binary chunk holds the new set (buffer 0), the rest as data URIs. Returns (path, TEXCOORD_1 as stored)."""
    import base64

    doc = json.loads(BOX_TEXTURED.read_text())
    doc["materials"][0].update(material)
    primitive = doc["meshes"][0]["primitives"][0]
    plain = load_mesh(BOX_TEXTURED)
    first = np.column_stack([plain.uvs[:, 0], 1.0 - plain.uvs[:, 1]])  # glTF's (u, v)
    second = np.column_stack([0.5 * first[:, 0] + 0.25, 1.0 - first[:, 1]]).astype(np.float32)
    data = second.tobytes()
    if glb:
        doc["buffers"].insert(0, {"byteLength": len(data)})
        for view in doc["bufferViews"]:
            view["buffer"] += 1
        doc["bufferViews"].append({"buffer": 0, "byteLength": len(data), "byteOffset": 0})
    else:
        doc["buffers"].append({"byteLength": len(data),
                               "uri": "data:application/octet-stream;base64," + base64.b64encode(data).decode()})
        doc["bufferViews"].append({"buffer": len(doc["buffers"]) - 1, "byteLength": len(data), "byteOffset": 0})
    doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126,
                             "count": len(second), "type": "VEC2"})
    primitive["attributes"]["TEXCOORD_1"] = len(doc["accessors"]) - 1
    path = tmp_path / name
    if glb:
        text = json.dumps(doc).encode()
        text += b" " * (-len(text) % 4)
        chunks = struct.pack("<I4s", len(text), b"JSON") + text + struct.pack("<I4s", len(data), b"BIN\0") + data
        path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks)
    else:
        path.write_text(json.dumps(doc))
    return path, second


@pytest.mark.parametrize("glb", [False, True], ids=["gltf", "glb"])
def test_gltf_textures_on_the_second_uv_set_read_it(gl_context, tmp_path, glb):
    """texCoord 1 (the Khronos Sample Viewer's UVSet): the base colour read at TEXCOORD_1 draws the frame of
    a mesh whose first set is that TEXCOORD_1, and differs from the file read at set 0."""
    path, second = _box_with_second_set(tmp_path, "box1.glb" if glb else "box1.gltf", glb=glb,
                                        pbrMetallicRoughness={"baseColorTexture": {"index": 0, "texCoord": 1},
                                                              "metallicFactor": 0.0})
    mesh = load_mesh(path)
    m = mesh.parts[0].material
    assert m.second_uv_set == ("base_color_texture",) and m.uses_second_uv_set("base_color_texture")
    np.testing.assert_allclose(mesh.uvs1, np.column_stack([second[:, 0], 1.0 - second[:, 1]]), atol=1e-7)
    swapped = Mesh(mesh.positions, mesh.normals, mesh.faces, "swapped", True, uvs=mesh.uvs1,
                   parts=(MeshPart(0, len(mesh.faces), m.replace(second_uv_set=())),))
    camera = OrbitCamera(azimuth=30.0, elevation=20.0, distance=2.5, target=(0.0, 0.5, 0.0))
    frames = []
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env:
        for each in (mesh, swapped, load_mesh(BOX_TEXTURED)):
            with Renderer(gl_context, env, timer=None) as r:
                r.add_object(each)
                frames.append(r.render_hdr(camera, (96, 96), PLAIN))
    on_box = frames[0][..., 3] == 1.0
    assert on_box.sum() > 2000
    np.testing.assert_array_equal(frames[0], frames[1])
    assert np.abs(frames[0] - frames[2])[on_box].max() > 0.2  # set 0 reads other texels
    # the CPU's colour of the object (its bounce) samples the same set
    np.testing.assert_allclose(mesh.vertex_base_color(), swapped.vertex_base_color())


def test_gltf_second_uv_set_transforms_and_tangents(tmp_path):
    """KHR_texture_transform applies to the set its textures read (its own texCoord overriding), and a
    normal map on TEXCOORD_1 gets the tangent frame of TEXCOORD_1."""
    transform = {"offset": [0.1, 0.2], "scale": [2.0, 3.0]}
    path, second = _box_with_second_set(tmp_path, normalTexture={"index": 0, "texCoord": 1},
                                        occlusionTexture={"index": 0, "extensions": {"KHR_texture_transform":
                                                          dict(transform, texCoord=1)}},
                                        pbrMetallicRoughness={"baseColorTexture": {"index": 0}})
    doc = json.loads(path.read_text())
    doc["materials"][0]["normalTexture"]["extensions"] = {"KHR_texture_transform": transform}
    path.write_text(json.dumps(doc))
    mesh = load_mesh(path)
    m = mesh.parts[0].material
    assert set(m.second_uv_set) == {"normal_texture", "occlusion_texture"}
    u, v = 2.0 * second[:, 0] + 0.1, 3.0 * second[:, 1] + 0.2  # T · S in glTF's (u, v)
    np.testing.assert_allclose(mesh.uvs1, np.column_stack([u, 1.0 - v]), atol=1e-6)
    np.testing.assert_allclose(mesh.uvs, load_mesh(BOX_TEXTURED).uvs)  # set 0 untransformed
    np.testing.assert_array_equal(mesh.tangents, vertex_tangents(mesh.positions, mesh.normals, mesh.uvs1,
                                                                 mesh.faces))
    assert not np.array_equal(mesh.tangents, vertex_tangents(mesh.positions, mesh.normals, mesh.uvs, mesh.faces))


def test_a_second_uv_set_the_mesh_lacks_is_refused(gl_context):
    m = Material(occlusion_texture=MaterialTexture(np.ones((2, 2, 3), np.float32)),
                 second_uv_set=("occlusion_texture",))
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        with pytest.raises(RenderError, match="reads a second set of texture coordinates but mesh quad has one"):
            r.add_object(_quad(), m)
    with pytest.raises(RenderError, match="second_uv_set must be a tuple of texture fields"):
        Material(second_uv_set=("albedo",))


def test_explicit_material_overrides_the_files(gl_context, tmp_path):
    mesh = load_mesh(_write_textured_obj(tmp_path))
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        obj = r.add_object(mesh, Material.diffuse(0.5))
        assert len(obj.parts) == 1 and obj.parts[0][2] == Material.diffuse(0.5)
        hdr = r.render_hdr(CAMERA, SIZE, PLAIN)
    np.testing.assert_allclose(hdr[_at_uv(0.25, 0.75)][:3], 0.5, rtol=2 * F16_REL)


def test_cli_still_uses_the_files_material_unless_told_otherwise(tmp_path, capsys):
    from test_render_cli import _exr
    from render.cli import main

    obj = _write_textured_obj(tmp_path)
    probe = tmp_path / "white.pfm"
    from irradiance import write_hdr
    write_hdr(probe, np.ones((16, 32, 3), np.float32))
    common = ["still", "--probe", str(probe), "--mesh", str(obj), "--no-plane", "--ao", "0", "--size", "96x96",
              "--camera", "0,0,2", "--fov", "40", "--cube-size", "16", "--out", str(tmp_path / "a.png")]
    assert main(common + ["--hdr-out", str(tmp_path / "file.exr")]) == 0, capsys.readouterr().err
    assert main(common + ["--albedo", "0.5", "--force", "--hdr-out", str(tmp_path / "grey.exr")]) == 0
    textured, grey = _exr(tmp_path / "file.exr"), _exr(tmp_path / "grey.exr")
    cam = OrbitCamera(azimuth=0.0, elevation=0.0, distance=2.0, fov=40.0, target=(0.0, 0.4, 0.0))
    row, col = _pixel((-0.25, 0.75, 0.0), camera=cam)  # the red texel's quarter (the CLI's target is y = 0.4)
    red = srgb_to_linear(CODES[0, 0] / 255.0)
    # Ks 0.5: specular 0.04 takes its share of the diffuse, and adds its own reflection of the white sky
    assert textured[row, col, 0] > 3 * textured[row, col, 1] and textured[row, col, 0] > 0.7 * red[0]
    np.testing.assert_allclose(grey[row, col], 0.5, rtol=2e-3)
    (tmp_path / "tex.png").unlink()
    assert main(common + ["--force"]) == 2
    assert "which is missing" in capsys.readouterr().err
    assert main(common + ["--albedo", "0.5", "--force"]) == 0  # overriding the material needs no texture


def test_textures_without_uvs_are_refused(gl_context):
    q = _quad()
    bare = Mesh(q.positions, q.normals, q.faces, "bare", True)
    m = Material(base_color_texture=MaterialTexture(np.ones((2, 2, 3), np.float32)))
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        with pytest.raises(RenderError, match="has no texture coordinates"):
            r.add_object(bare, m)


def test_damaged_texture_values_are_refused():
    with pytest.raises(RenderError, match="NaN/Inf"):
        MaterialTexture(np.full((2, 2, 3), np.nan, np.float32))
    with pytest.raises(RenderError, match="metallic"):
        Material(metallic=1.5)


def _ggx_albedo_at_normal_incidence(alpha: float) -> float:
    """E(n.v = 1) = ∫ D V (n.l) dω of GGX with the height-correlated Smith V and F = 1 (glTF 2.0's BRDF),
    by quadrature over the polar angle of l (with v = n, the half vector's angle is half of l's)."""
    theta = (np.arange(200000) + 0.5) / 200000 * (np.pi / 2)
    nl = np.cos(theta)
    nh = np.cos(theta / 2)
    a2 = alpha * alpha
    d = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
    v = 0.5 / (nl * 1.0 + 1.0 * np.sqrt(nl * nl * (1 - a2) + a2))
    return float(np.sum(d * v * nl * np.sin(theta)) * (np.pi / 2 / theta.size) * 2 * np.pi)


@pytest.mark.parametrize("roughness", [0.3, 0.6, 0.9])
def test_rough_metal_in_the_white_furnace_reflects_the_ggx_albedo(gl_context, roughness):
    # facing the camera (n.v = 1) a white metal reflects E(1) of its BRDF: the BRDF table's integral
    m = Material((1.0, 1.0, 1.0), 0.04, roughness, metallic=1.0)
    hdr = _render(gl_context, _quad(m))
    expected = _ggx_albedo_at_normal_incidence(roughness ** 2)
    np.testing.assert_allclose(hdr[_at_uv(0.5, 0.5)][:3], expected, rtol=0.01)


def test_the_objects_cpu_colour_follows_an_edited_material(gl_context):
    # the bounce terms read SceneObject.vertex_diffuse_color: after set_material (the panel) it is the new one's
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        obj = r.add_object(_quad(), Material.diffuse(0.5))
        np.testing.assert_allclose(obj.vertex_diffuse_color(), 0.5)
        obj.set_material(Material((0.2, 0.4, 0.8), 0.04, 0.5))
        np.testing.assert_allclose(obj.vertex_diffuse_color(), np.tile([0.2, 0.4, 0.8], (4, 1)) * 0.96)
