"""Triangle meshes (trimesh: OBJ, PLY, glTF, …), normalisation, a ground plane, an orbit camera.

World frame: right-handed, +Y up, the camera looks down -Z (OpenGL). A loaded
mesh is scaled so its largest bounding-box side is 1 and centred at the origin;
with ``on_ground=True`` it is then lifted so that it rests on the plane y = 0.

Public: :class:`Mesh`, :class:`MeshPart`, :func:`load_mesh`, :func:`combine_meshes`, :func:`vertex_tangents`, :func:`sphere_mesh`, :class:`OrbitCamera`,
:func:`look_at`, :func:`perspective`, :func:`orthographic`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import warnings
from pathlib import Path

import numpy as np

from irradiance import InputError
from irradiance._limits import check_triangles

from .context import RenderError
from .material import DIELECTRIC_F0, Material, MaterialTexture, srgb_to_linear

#: |coordinate| beyond which a mesh is refused as damaged: far past any real scene's units, far below
#: where float64 cross products of edges overflow (~1e154)
MAX_COORDINATE = 1e30


@dataclasses.dataclass(frozen=True)
class MeshPart:
    """Faces ``first_face … first_face + face_count − 1`` of a :class:`Mesh` drawn with ``material``
    (None: the object's material)."""

    first_face: int
    face_count: int
    material: Material | None = None
    name: str = "part"


@dataclasses.dataclass(frozen=True, eq=False)
class Mesh:
    """An indexed triangle mesh: ``positions`` (V,3), ``normals`` (V,3) unit, ``faces`` (F,3) uint32.

    Optional per-vertex ``uvs`` (V,2) (OpenGL's convention: v = 0 at the bottom row of a texture),
    ``colors`` (V,3) linear RGB, ``tangents`` (V,4) (xyz unit, w = ±1 the bitangent's sign: glTF's
    convention, B = w (N × T)); ``parts``: the face ranges drawn with the file's materials (empty: one
    part, the object's material); ``uvs1`` (V,2): a second set of texture coordinates (glTF's
    TEXCOORD_1), read by the textures a material names in ``Material.second_uv_set``."""

    positions: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    name: str = "mesh"
    normals_from_file: bool = False
    uvs: np.ndarray | None = None
    colors: np.ndarray | None = None
    tangents: np.ndarray | None = None
    parts: tuple[MeshPart, ...] = ()
    uvs1: np.ndarray | None = None

    @property
    def vertex_count(self) -> int:
        return int(self.positions.shape[0])

    @property
    def bounds(self) -> np.ndarray:
        return np.stack([self.positions.min(0), self.positions.max(0)])

    @property
    def centre(self) -> np.ndarray:
        return self.bounds.mean(0)

    @property
    def bounding_radius(self) -> float:
        return float(np.linalg.norm(self.positions - self.centre, axis=1).max())

    @property
    def has_materials(self) -> bool:
        """Whether the file gave any part a material of its own."""
        return any(p.material is not None for p in self.parts)

    def digest(self) -> str:
        """SHA-256 of the geometry (positions, normals, faces): the key of cached bakes."""
        h = hashlib.sha256()
        for a in (self.positions, self.normals, self.faces):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()

    def translated(self, offset) -> "Mesh":
        return dataclasses.replace(self, positions=(self.positions + np.asarray(offset, "f4")).astype("f4"))

    def without_materials(self) -> "Mesh":
        """The same geometry with one part and neither materials nor vertex colours of its own (what
        ``--albedo`` and friends draw: the file's look overridden)."""
        return dataclasses.replace(self, parts=(), colors=None, tangents=None)

    def vertex_base_color(self, parts=None) -> np.ndarray:
        """(V, 3) the base colour at each vertex: each part's factor × its base-colour texture (nearest
        texel at the vertex's uv) × the vertex colour. ``parts``: ``(first_face, face_count, Material)``
        as an object draws them (:attr:`render.SceneObject.parts`); default the mesh's own, ``Material()``
        where a part has none. For CPU terms that need the object's colour, e.g. its bounce."""
        if parts is None:
            parts = [(p.first_face, p.face_count, p.material if p.material is not None else Material())
                     for p in self.parts] or [(0, int(self.faces.shape[0]), Material())]
        out = np.empty((self.vertex_count, 3))
        out[:] = np.asarray(parts[0][2].albedo, np.float64)  # a vertex no face uses
        for first, count, m in parts:
            used = np.unique(self.faces[first: first + count])
            c = np.broadcast_to(np.asarray(m.albedo, np.float64), (used.size, 3)).copy()
            uvs = self.uvs1 if m.uses_second_uv_set("base_color_texture") else self.uvs
            if m.base_color_texture is not None and uvs is not None:
                c *= m.base_color_texture.sample(uvs[used])[:, :3]  # textures hold >= 3 channels
            out[used] = c
        if self.colors is not None:
            out *= self.colors
        return out


def _finish(positions, normals, faces, name, from_file, *, normalise, on_ground, **extra) -> Mesh:
    positions = np.asarray(positions, dtype=np.float64)
    if normalise:
        lo, hi = positions.min(0), positions.max(0)
        extent = float((hi - lo).max())
        if not extent > 0:
            raise RenderError(f"mesh {name} is degenerate (zero extent); give a mesh with area")
        positions = (positions - (lo + hi) / 2) / extent
    if on_ground:
        positions = positions - np.array([0.0, positions[:, 1].min(), 0.0])
    n = np.asarray(normals, dtype=np.float64)
    with np.errstate(all="ignore"):  # a damaged file's normal may be huge, zero or NaN: +Y instead
        length = np.linalg.norm(n, axis=1, keepdims=True)
        unit = n / np.maximum(length, 1e-30)
    usable = (length > 0) & np.isfinite(unit).all(axis=1, keepdims=True)
    n = np.where(usable, unit, np.array([0.0, 1.0, 0.0]))
    return Mesh(positions.astype("f4"), n.astype("f4"), np.asarray(faces, dtype=np.uint32),
                name, from_file, **extra)


def vertex_tangents(positions, normals, uvs, faces) -> np.ndarray:
    """Per-vertex tangent frames (V, 4) from texture coordinates (Lengyel 2001, "Computing Tangent Space
    Basis Vectors for an Arbitrary Mesh"): each triangle's ∂p/∂u and ∂p/∂v, accumulated at its vertices
    (weighted by the triangle's uv-area-scaled edges, as the formula gives), T Gram–Schmidt
    orthogonalised against N, and w = sign((N × T) · ∂p/∂v) so that B = w (N × T) (glTF's convention).

    glTF asks for MikkTSpace where a file has no tangents; this is the classic per-vertex average that
    MikkTSpace refines (they agree on smooth, unmirrored UV charts; at seams and mirrored islands
    MikkTSpace splits differently). Vertices no textured triangle reaches get any unit T ⟂ N.
    """
    p = np.asarray(positions, np.float64)
    n = np.asarray(normals, np.float64)
    uv = np.asarray(uvs, np.float64)
    f = np.asarray(faces, np.int64)
    e1, e2 = p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]
    d1, d2 = uv[f[:, 1]] - uv[f[:, 0]], uv[f[:, 2]] - uv[f[:, 0]]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(det) > 1e-20
    r = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    sdir = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * r  # ∂p/∂u
    tdir = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * r  # ∂p/∂v
    t_acc = np.zeros_like(p)
    b_acc = np.zeros_like(p)
    for k in range(3):
        np.add.at(t_acc, f[:, k], sdir)
        np.add.at(b_acc, f[:, k], tdir)
    t = t_acc - n * np.sum(n * t_acc, axis=1, keepdims=True)
    length = np.linalg.norm(t, axis=1, keepdims=True)
    # no uv gradient here (untextured or degenerate): any unit vector perpendicular to n
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    fallback = np.cross(n, helper)
    fallback /= np.maximum(np.linalg.norm(fallback, axis=1, keepdims=True), 1e-30)
    t = np.where(length > 1e-12, t / np.maximum(length, 1e-30), fallback)
    w = np.where(np.sum(np.cross(n, t) * b_acc, axis=1) < 0.0, -1.0, 1.0)
    return np.concatenate([t, w[:, None]], axis=1).astype(np.float32)


def load_mesh(path: str | os.PathLike, *, normalise: bool = True, on_ground: bool = True,
              materials: bool = True) -> Mesh:
    """Load a mesh file through trimesh (OBJ, PLY, STL, OFF, glTF/GLB; a scene's nodes are placed by
    their transforms and joined), with its materials (:mod:`render.material`) unless ``materials=False``.

    Vertex normals come from the file when it has them, else they are computed
    (area-weighted face normals, trimesh's ``vertex_normals``). ``normalise`` scales
    the largest bounding-box side to 1 around the origin; ``on_ground`` then puts
    the lowest point on y = 0.

    Materials, one :class:`MeshPart` per material: an OBJ's MTL (``Kd`` and ``map_Kd`` the base colour,
    ``Ks`` → specular ``0.08·mean(Ks)`` and ``Ns`` → roughness ``1 − √(Ns/1000)`` as Blender's importer
    maps them, ``Pr``/``Pm``/``Ke`` of the PBR extension where present), a glTF's metallic-roughness
    material (factors and the five textures; what trimesh does not keep is read from the file's JSON,
    :func:`gltf_texture_info`: ``normalTexture.scale``, ``occlusionTexture.strength`` and a
    KHR_texture_transform that the textures on each set of texture coordinates share, applied to that
    set; textures with ``texCoord: 1`` read the second set, :attr:`Mesh.uvs1`, as the Khronos Sample Viewer
    does; a ``texCoord`` > 1, or transforms that differ between the textures of a set, are drawn with set 0
    or untransformed and said so in a warning), and vertex
    colours (PLY/OFF/OBJ 8-bit colours decoded from sRGB, glTF's COLOR_0 taken as linear, as its
    specification says). Tangents for normal maps are computed (:func:`vertex_tangents`).
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise RenderError(f"--mesh {path}: no such file; give an OBJ, PLY or glTF mesh")
    declared = declared_faces(path)
    if declared is not None:
        try:
            check_triangles(f"--mesh {path}", declared)
        except InputError as err:
            raise RenderError(str(err)) from None
    gltf = path.suffix.lower() in (".gltf", ".glb")
    gltf_info = gltf_texture_info(path) if materials and gltf else {}
    # trimesh keeps one set of texture coordinates: a second one that a material reads is handed over
    # under a custom name
    second_set = _with_second_set(path) if any(e["second_set"] for e in gltf_info.values()) else None
    try:
        if second_set is not None:
            from trimesh.resolvers import FilePathResolver

            loaded = trimesh.load(second_set[0], file_type=second_set[1], resolver=FilePathResolver(path),
                                  process=False)
        else:
            loaded = trimesh.load(path, process=False)
        if isinstance(loaded, trimesh.Scene):  # glTF and friends: node transforms applied to each geometry
            geometries = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        else:
            geometries = [loaded] if isinstance(loaded, trimesh.Trimesh) and len(loaded.faces) else []
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise RenderError(f"--mesh {path}: trimesh cannot read it ({exc}); give an OBJ, PLY or glTF mesh") from None
    if not geometries:
        raise RenderError(f"--mesh {path}: holds no triangles; give a triangle mesh")
    if materials and path.suffix.lower() == ".obj":
        _check_obj_textures(path)
    srgb_colors = not gltf
    pieces = [_piece(g, path, materials, srgb_colors, gltf_info) for g in geometries]
    offsets = np.cumsum([0] + [len(pc["positions"]) for pc in pieces])
    face_offsets = np.cumsum([0] + [len(pc["faces"]) for pc in pieces])
    faces = np.concatenate([pc["faces"] + offsets[i] for i, pc in enumerate(pieces)])
    positions = np.concatenate([pc["positions"] for pc in pieces])
    normals = np.concatenate([pc["normals"] for pc in pieces])
    from_file = all(pc["from_file"] for pc in pieces)
    extra = {}
    if materials:
        for key in ("uvs", "uvs1"):
            if any(pc[key] is not None for pc in pieces):
                extra[key] = np.concatenate([pc[key] if pc[key] is not None else np.zeros((len(pc["positions"]), 2))
                                             for pc in pieces]).astype("f4")
        if any(pc["colors"] is not None for pc in pieces):
            extra["colors"] = np.concatenate([pc["colors"] if pc["colors"] is not None
                                              else np.ones((len(pc["positions"]), 3)) for pc in pieces]).astype("f4")
        parts = tuple(MeshPart(int(face_offsets[i]), len(pc["faces"]), pc["material"], pc["name"])
                      for i, pc in enumerate(pieces))
        if any(p.material is not None for p in parts):
            extra["parts"] = _merge_parts(parts)
    mesh = _finish(positions, normals, faces, path.name, bool(from_file),
                   normalise=normalise, on_ground=on_ground, **extra)
    mapped = [p for p in mesh.parts if p.material is not None and p.material.normal_texture is not None]
    if mesh.uvs is not None and mapped:
        tangents = vertex_tangents(mesh.positions, mesh.normals, mesh.uvs, mesh.faces)
        on_second = [p for p in mapped if p.material.uses_second_uv_set("normal_texture")]
        if on_second:  # a normal map's tangent frame follows the texture coordinates it is read at
            second = vertex_tangents(mesh.positions, mesh.normals, mesh.uvs1, mesh.faces)
            for p in on_second:
                used = np.unique(mesh.faces[p.first_face: p.first_face + p.face_count])
                tangents[used] = second[used]
        mesh = dataclasses.replace(mesh, tangents=tangents)
    return mesh


#: the space left between meshes laid out in a row by :func:`combine_meshes` (world units)
ROW_GAP = 0.25


def combine_meshes(meshes, offsets=None, *, gap: float = ROW_GAP, name: str | None = None) -> Mesh:
    """Several meshes as one, each keeping its parts and materials (a part without a material stays
    without: the object's material), its uvs, colours and tangents.

    ``offsets`` (N, 3): each mesh's translation; None lays them out in a row along x, ``gap`` apart,
    centred on x = 0 (each keeps its y and z). One mesh: returned as is. Drawn as one object, the meshes
    share one AO bake (:func:`render.ao.bake_ao` of the union), so each shadows the others and all
    cast contact shadows on the plane; the sun's shadow map sees them all either way.
    """
    meshes = list(meshes)
    if not meshes:
        raise RenderError("combine_meshes: give at least one mesh")
    if offsets is None:
        if len(meshes) == 1:
            return meshes[0]
        widths = [float(m.bounds[1, 0] - m.bounds[0, 0]) for m in meshes]
        total = sum(widths) + gap * (len(meshes) - 1)
        x, offsets = -total / 2, []
        for m, w in zip(meshes, widths):
            offsets.append((x - float(m.bounds[0, 0]), 0.0, 0.0))
            x += w + gap
    offsets = np.asarray(offsets, np.float64).reshape(len(meshes), 3)
    if not np.all(np.isfinite(offsets)):
        raise RenderError("combine_meshes: offsets must be finite")
    vertex_start = np.cumsum([0] + [m.vertex_count for m in meshes])
    face_start = np.cumsum([0] + [len(m.faces) for m in meshes])
    parts = []
    for m, f0 in zip(meshes, face_start):
        for p in (m.parts or (MeshPart(0, len(m.faces), None, m.name),)):
            parts.append(MeshPart(int(f0) + p.first_face, p.face_count, p.material, p.name))

    def stacked(field, width, fill):
        if all(getattr(m, field) is None for m in meshes):
            return None
        return np.concatenate([getattr(m, field) if getattr(m, field) is not None
                               else np.full((m.vertex_count, width), fill, np.float32) for m in meshes]).astype("f4")

    tangents = None
    if any(m.tangents is not None for m in meshes):
        tangents = np.concatenate([m.tangents if m.tangents is not None else
                                   vertex_tangents(m.positions, m.normals, np.zeros((m.vertex_count, 2)), m.faces)
                                   for m in meshes]).astype("f4")
    return Mesh(np.concatenate([m.positions + o.astype("f4") for m, o in zip(meshes, offsets)]).astype("f4"),
                np.concatenate([m.normals for m in meshes]).astype("f4"),
                np.concatenate([m.faces + np.uint32(v0) for m, v0 in zip(meshes, vertex_start)]).astype(np.uint32),
                name or " + ".join(m.name for m in meshes), all(m.normals_from_file for m in meshes),
                uvs=stacked("uvs", 2, 0.0), colors=stacked("colors", 3, 1.0), tangents=tangents,
                uvs1=stacked("uvs1", 2, 0.0),
                parts=_merge_parts(tuple(parts)) if any(p.material is not None for p in parts) else ())


def _merge_parts(parts: tuple[MeshPart, ...]) -> tuple[MeshPart, ...]:
    """Adjacent parts with the same material become one (one draw call each)."""
    merged: list[MeshPart] = []
    for p in parts:
        if merged and merged[-1].material == p.material:
            last = merged[-1]
            merged[-1] = MeshPart(last.first_face, last.face_count + p.face_count, last.material, last.name)
        else:
            merged.append(p)
    return tuple(merged)


def _gltf_json(path: Path) -> dict | None:
    """The JSON document of a ``.gltf`` file or a ``.glb``'s first chunk; None where it cannot be read
    (trimesh has read the file already: what it could not is then left at the defaults)."""
    import json
    import struct

    try:
        data = path.read_bytes()
        if path.suffix.lower() == ".glb":
            if len(data) < 20 or data[:4] != b"glTF":
                return None
            length, kind = struct.unpack_from("<I4s", data, 12)
            if kind != b"JSON" or 20 + length > len(data):
                return None
            data = data[20:20 + length]
        doc = json.loads(data.decode("utf-8"))
    except (OSError, ValueError, UnicodeDecodeError, struct.error):
        return None
    return doc if isinstance(doc, dict) else None


_TEXTURE_SLOTS = (("pbrMetallicRoughness", "baseColorTexture"), ("pbrMetallicRoughness", "metallicRoughnessTexture"),
                  (None, "normalTexture"), (None, "occlusionTexture"), (None, "emissiveTexture"))
#: each glTF texture slot's :class:`Material` field
_SLOT_FIELDS = {"baseColorTexture": "base_color_texture", "metallicRoughnessTexture": "metallic_roughness_texture",
                "normalTexture": "normal_texture", "occlusionTexture": "occlusion_texture",
                "emissiveTexture": "emissive_texture"}
#: the name under which the loader hands a primitive's TEXCOORD_1 to trimesh, which keeps custom
#: attributes (names starting with "_") but drops every texture coordinate set after the first
_SECOND_SET_ATTRIBUTE = "_SONDA_TEXCOORD_1"


def _texcoord(info: dict) -> int:
    """The texture coordinate set a textureInfo reads: KHR_texture_transform's ``texCoord`` overrides
    the textureInfo's own (the extension's specification)."""
    extensions = info.get("extensions")
    ext = extensions.get("KHR_texture_transform") if isinstance(extensions, dict) else None
    if isinstance(ext, dict) and "texCoord" in ext:
        return int(ext["texCoord"])
    return int(info.get("texCoord", 0))


def _uv_transform(info: dict) -> np.ndarray | None:
    """KHR_texture_transform of a textureInfo as a 3 × 3 matrix on glTF's (u, v, 1) (the extension's
    ``T · R · S``, rotation counter-clockwise in radians), or None."""
    extensions = info.get("extensions") if isinstance(info, dict) else None
    ext = extensions.get("KHR_texture_transform") if isinstance(extensions, dict) else None
    if not isinstance(ext, dict):
        return None
    offset = np.asarray(ext.get("offset", (0.0, 0.0)), np.float64).reshape(2)
    rotation = float(ext.get("rotation", 0.0))
    scale = np.asarray(ext.get("scale", (1.0, 1.0)), np.float64).reshape(2)
    c, s = math.cos(rotation), math.sin(rotation)
    t = np.array([[1.0, 0.0, offset[0]], [0.0, 1.0, offset[1]], [0.0, 0.0, 1.0]])
    r = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return t @ r @ np.diag([scale[0], scale[1], 1.0])


def gltf_texture_info(path: Path) -> dict:
    """What trimesh drops from a glTF's materials, by material name: ``{name: {"normal_scale",
    "occlusion_strength", "uv_transforms" ({set: 3 × 3} for the sets 0 and 1 whose textures share a
    KHR_texture_transform), "second_set" (the Material fields read at TEXCOORD_1), "warnings" (list)}}``.
    Names that appear twice with different values are left out (trimesh's materials are matched by
    name), with a warning."""
    doc = _gltf_json(path)
    if doc is None or not isinstance(doc.get("materials"), list):
        return {}
    out: dict = {}
    clashes = set()
    for i, m in enumerate(doc["materials"]):
        if not isinstance(m, dict):
            continue
        name = str(m.get("name") or "material")
        notes, transforms, second = [], {0: [], 1: []}, []
        try:
            for group, slot in _TEXTURE_SLOTS:
                holder = m.get(group) if group else m
                info = holder.get(slot) if isinstance(holder, dict) else None
                if not isinstance(info, dict):
                    continue
                texcoord = _texcoord(info)
                if texcoord not in (0, 1):  # the Khronos Sample Viewer reads two sets too
                    notes.append(f"{slot} uses TEXCOORD_{texcoord}: drawn with TEXCOORD_0 (the renderer reads "
                                 "the sets 0 and 1)")
                    texcoord = 0
                if texcoord == 1:
                    second.append(_SLOT_FIELDS[slot])
                transforms[texcoord].append(_uv_transform(info))
            normal = m.get("normalTexture") if isinstance(m.get("normalTexture"), dict) else {}
            occlusion = m.get("occlusionTexture") if isinstance(m.get("occlusionTexture"), dict) else {}
            normal_scale = float(normal.get("scale", 1.0))
            strength = float(occlusion.get("strength", 1.0))
        except (TypeError, ValueError, OverflowError, AttributeError):
            raise RenderError(f"--mesh {path}: material {name!r} has a texture field that is not a number; "
                              "the file is damaged") from None
        if not (math.isfinite(normal_scale) and math.isfinite(strength)) or any(
                t is not None and not np.all(np.isfinite(t)) for ts in transforms.values() for t in ts):
            raise RenderError(f"--mesh {path}: material {name!r} has a non-finite texture scale, strength or "
                              "transform; the file is damaged")
        uv_transforms = {}
        for texcoord, ts in transforms.items():
            if any(t is not None for t in ts):
                first = ts[0] if ts[0] is not None else np.eye(3)
                if all(np.allclose(first, np.eye(3) if t is None else t) for t in ts):
                    uv_transforms[texcoord] = first
                else:
                    notes.append(f"its textures on TEXCOORD_{texcoord} have different KHR_texture_transforms: "
                                 "drawn untransformed")
        entry = {"normal_scale": max(normal_scale, 0.0), "occlusion_strength": min(max(strength, 0.0), 1.0),
                 "uv_transforms": uv_transforms, "second_set": tuple(second), "warnings": notes}
        if name in out and not _same_info(out[name], entry):
            clashes.add(name)
        out[name] = entry
    for name in clashes:
        del out[name]
        warnings.warn(f"{path}: two materials are named {name!r} with different texture settings; both are "
                      "drawn with normal scale 1, occlusion strength 1 and no texture transform", stacklevel=3)
    return out


def _same_info(a: dict, b: dict) -> bool:
    ta, tb = a["uv_transforms"], b["uv_transforms"]
    return (a["normal_scale"] == b["normal_scale"] and a["occlusion_strength"] == b["occlusion_strength"]
            and a["second_set"] == b["second_set"] and ta.keys() == tb.keys()
            and all(np.allclose(ta[k], tb[k]) for k in ta))


def _with_second_set(path: Path):
    """The glTF at ``path`` with each primitive's TEXCOORD_1 also named :data:`_SECOND_SET_ATTRIBUTE`, as
    ``(file object, file type)`` for trimesh, or None where no primitive has a TEXCOORD_1 (or the file
    cannot be read: trimesh then reads it and reports). A GLB is rebuilt around the new JSON chunk (padded
    with spaces to 4 bytes, as the format asks), its binary chunk unchanged."""
    import io
    import json
    import struct

    doc = _gltf_json(path)
    found = False
    for m in (doc or {}).get("meshes") or []:
        for p in (m.get("primitives") or []) if isinstance(m, dict) else []:
            attributes = p.get("attributes") if isinstance(p, dict) else None
            if isinstance(attributes, dict) and "TEXCOORD_1" in attributes:
                attributes[_SECOND_SET_ATTRIBUTE] = attributes["TEXCOORD_1"]
                found = True
    if not found:
        return None
    text = json.dumps(doc).encode("utf-8")
    if path.suffix.lower() != ".glb":
        return io.BytesIO(text), "gltf"
    data = path.read_bytes()
    (old_length,) = struct.unpack_from("<I", data, 12)
    rest = data[20 + old_length:]
    text += b" " * (-len(text) % 4)
    version = struct.unpack_from("<I", data, 4)[0]
    header = struct.pack("<4sII", b"glTF", version, 12 + 8 + len(text) + len(rest))
    return io.BytesIO(header + struct.pack("<I4s", len(text), b"JSON") + text + rest), "glb"


def _piece(loaded, path: Path, materials: bool, srgb_colors: bool, gltf_info: dict | None = None) -> dict:
    """One trimesh geometry checked and reduced to the vertices its faces use: positions, normals, faces,
    uvs, colours, material."""
    vertices = np.asarray(loaded.vertices)
    faces = np.asarray(loaded.faces)
    # found by the reliability run: a junk-damaged OBJ whose "v" lines trimesh reads as 2D points
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.issubdtype(vertices.dtype, np.number):
        raise RenderError(f"--mesh {path}: its vertices are not 3D points (shape {vertices.shape}); "
                          "the file is damaged")
    # found by the reliability run: a damaged face line reaches trimesh's normals as an IndexError
    # (an index past the vertices) or a ValueError (a face that is not a triangle)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise RenderError(f"--mesh {path}: its faces are not triangles of vertex indices (shape {faces.shape}); "
                          "the file is damaged")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise RenderError(f"--mesh {path}: a face refers to vertex {int(faces.max())} (or {int(faces.min())}) "
                          f"but the file has {len(vertices)} vertices; the file is damaged")
    # checked before the normals are computed: NaN or huge coordinates (a flipped exponent) made trimesh's
    # normal arithmetic print NumPy overflow warnings on the terminal (found by the reliability run)
    used = np.zeros(len(vertices), bool)
    used[faces.ravel()] = True  # unreferenced vertices are dropped below, whatever they hold
    kept = vertices[used]
    if not np.all(np.isfinite(kept)):
        raise RenderError(f"--mesh {path}: vertex positions hold NaN/Inf; repair the mesh")
    largest = float(np.abs(kept).max())
    if largest > MAX_COORDINATE:
        raise RenderError(f"--mesh {path}: a vertex coordinate is {largest:.3g}, beyond ±{MAX_COORDINATE:.0e}; "
                          "the file is damaged (or rescale the mesh)")
    # Normals from the file live in trimesh's cache until the geometry changes: read them first.
    from_file = "vertex_normals" in loaded._cache
    try:
        with np.errstate(all="ignore"):  # a zero-area face's normal is 0/0: replaced in _finish
            normals = np.asarray(loaded.vertex_normals)  # the file's, else area-weighted face normals
    except (ValueError, IndexError) as exc:
        raise RenderError(f"--mesh {path}: trimesh cannot compute its normals ({exc}); the file is damaged") from None
    remap = np.cumsum(used) - 1
    piece = dict(positions=kept, normals=normals[used], faces=remap[faces], from_file=from_file,
                 uvs=None, uvs1=None, colors=None, material=None,
                 name=str(getattr(loaded, "metadata", {}).get("name") or path.stem))
    if not materials:
        return piece
    visual = getattr(loaded, "visual", None)
    kind = getattr(visual, "kind", None)
    if kind == "vertex":
        rgba = np.asarray(visual.vertex_colors)
        if rgba.shape[:1] == (len(vertices),) and rgba.ndim == 2 and rgba.shape[1] >= 3:
            codes = rgba[used, :3].astype(np.float32) / 255.0
            piece["colors"] = srgb_to_linear(codes) if srgb_colors else codes
    elif kind == "texture":
        uv = getattr(visual, "uv", None)
        if uv is not None and np.asarray(uv).shape == (len(vertices), 2):
            uv = np.asarray(uv, np.float64)[used]
            if not np.all(np.isfinite(uv)):
                raise RenderError(f"--mesh {path}: texture coordinates hold NaN/Inf; repair the mesh")
            piece["uvs"] = uv
        second = np.asarray((getattr(loaded, "vertex_attributes", None) or {}).get(_SECOND_SET_ATTRIBUTE, ()))
        if piece["uvs"] is not None and second.shape == (len(vertices), 2):
            second = np.asarray(second, np.float64)[used]
            if not np.all(np.isfinite(second)):
                raise RenderError(f"--mesh {path}: texture coordinates hold NaN/Inf; repair the mesh")
            piece["uvs1"] = np.column_stack([second[:, 0], 1.0 - second[:, 1]])  # glTF's v flipped, as trimesh's
        trimesh_material = getattr(visual, "material", None)
        piece["material"] = material_from_trimesh(trimesh_material, path, has_uvs=piece["uvs"] is not None)
        extra = (gltf_info or {}).get(str(getattr(trimesh_material, "name", None) or "material"))
        if extra is not None and piece["material"] is not None:
            name = piece["material"].name
            notes = list(extra["warnings"])
            second_set = extra["second_set"]
            if second_set and piece["uvs1"] is None:
                notes.append(f"{', '.join(second_set)} read TEXCOORD_1, which the mesh lacks: drawn with "
                             "TEXCOORD_0")
                second_set = ()
            piece["material"] = dataclasses.replace(piece["material"], normal_scale=extra["normal_scale"],
                                                    occlusion_strength=extra["occlusion_strength"],
                                                    second_uv_set=second_set)
            for note in notes:
                warnings.warn(f"{path}: material {name!r}: {note}", stacklevel=3)
            for texcoord, key in ((0, "uvs"), (1, "uvs1")):
                transform = extra["uv_transforms"].get(texcoord)
                if transform is not None and piece[key] is not None:
                    # kept with OpenGL's v (flipped on import): transform in glTF's (u, 1 − v) and flip back
                    uv = piece[key]
                    gl = np.column_stack([uv[:, 0], 1.0 - uv[:, 1], np.ones(len(uv))]) @ transform.T
                    piece[key] = np.column_stack([gl[:, 0], 1.0 - gl[:, 1]])
        if piece["uvs1"] is not None and not (piece["material"] is not None and piece["material"].second_uv_set):
            piece["uvs1"] = None  # no texture reads it
    return piece


def material_from_trimesh(m, path: Path, *, has_uvs: bool) -> Material | None:
    """A :class:`Material` from trimesh's ``PBRMaterial`` (glTF) or ``SimpleMaterial`` (OBJ's MTL); None
    for none. Textures need texture coordinates: without them only the factors are kept."""
    if m is None:
        return None
    name = str(getattr(m, "name", None) or "material")
    where = f"--mesh {path}: material {name!r}"

    def texture(image, srgb, what):
        if image is None or not has_uvs:
            return None
        return MaterialTexture.from_image(image, srgb=srgb, name=f"{where} {what}")

    def unit(value, default, what):
        return min(max(_finite_number(value, default, where, what), 0.0), 1.0)

    def rgb(value, default):
        if value is None:
            return default
        a = np.asarray(value, np.float64).ravel()
        if a.size < 3 or not np.all(np.isfinite(a)):
            raise RenderError(f"{where}: the colour {value!r} is not RGB; the file is damaged")
        if np.issubdtype(np.asarray(value).dtype, np.integer):
            a = a / 255.0
        return tuple(float(min(max(x, 0.0), 1.0)) for x in a[:3])

    if hasattr(m, "baseColorFactor"):  # glTF metallic-roughness (trimesh.visual.material.PBRMaterial)
        emissive = m.emissiveFactor
        return Material(
            albedo=rgb(m.baseColorFactor, (1.0, 1.0, 1.0)),
            specular=DIELECTRIC_F0,
            metallic=unit(m.metallicFactor, 1.0, "metallicFactor"),  # glTF's defaults: 1 and 1
            roughness=unit(m.roughnessFactor, 1.0, "roughnessFactor"),
            emissive=tuple(float(max(x, 0.0)) for x in np.asarray(emissive, np.float64).ravel()[:3])
            if emissive is not None and np.all(np.isfinite(np.asarray(emissive, np.float64))) else (0.0, 0.0, 0.0),
            base_color_texture=texture(m.baseColorTexture, True, "baseColorTexture"),
            metallic_roughness_texture=texture(m.metallicRoughnessTexture, False, "metallicRoughnessTexture"),
            normal_texture=texture(m.normalTexture, False, "normalTexture"),
            occlusion_texture=texture(m.occlusionTexture, False, "occlusionTexture"),
            emissive_texture=texture(m.emissiveTexture, True, "emissiveTexture"),
            name=name)
    # OBJ's MTL (trimesh.visual.material.SimpleMaterial); trimesh keeps Kd etc. as RGBA uint8
    kwargs = getattr(m, "kwargs", {}) or {}
    diffuse = rgb(getattr(m, "diffuse", None), (0.8, 0.8, 0.8))
    ks = getattr(m, "specular", None)
    specular = 0.08 * float(np.mean(rgb(ks, (0.5, 0.5, 0.5))))  # Blender: Ks -> specular, F0 = 0.08 specular
    ns = kwargs.get("ns", getattr(m, "glossiness", None))
    roughness = 1.0 - math.sqrt(min(max(_finite_number(ns, 250.0, where, "Ns"), 0.0), 1000.0) / 1000.0)
    if "pr" in kwargs:
        roughness = unit(kwargs["pr"], roughness, "Pr")
    metallic = unit(kwargs.get("pm"), 0.0, "Pm")
    emissive = (0.0, 0.0, 0.0)
    if "ke" in kwargs:
        emissive = rgb([_finite_number(v, 0.0, where, "Ke") for v in np.ravel(kwargs["ke"])[:3]], (0.0, 0.0, 0.0))
    return Material(albedo=diffuse, specular=specular, roughness=roughness, metallic=metallic, emissive=emissive,
                    base_color_texture=texture(getattr(m, "image", None), True, "map_Kd"), name=name)


def _finite_number(value, default: float, where: str, what: str) -> float:
    """A finite float from a material value (a number, a string or a list of them, as trimesh keeps
    glTF factors and MTL fields); ``default`` for None; a clear error naming the file otherwise."""
    if value is None:
        return default
    try:
        v = float(np.ravel(np.asarray(value, dtype=object))[0])
    except (TypeError, ValueError, IndexError):
        raise RenderError(f"{where}: {what} {value!r} is not a number; the file is damaged") from None
    if not math.isfinite(v):
        raise RenderError(f"{where}: {what} is {v}; the file is damaged")
    return v


def _check_obj_textures(path: Path) -> None:
    """An OBJ's ``map_Kd`` images must exist: trimesh drops a missing one silently (a grey object)."""
    mtllibs = []
    try:
        with open(path, "rb") as fh:
            for raw in fh:
                if raw[:6] == b"mtllib":
                    mtllibs.append(raw[6:].decode("utf-8", "replace").strip())
    except OSError as exc:
        raise RenderError(f"--mesh {path}: cannot read it ({exc})") from None
    for lib in mtllibs:
        mtl = path.parent / lib
        if not mtl.is_file():
            raise RenderError(f"--mesh {path}: its material library {lib!r} is missing (looked for {mtl}); "
                              "restore it, or render with --albedo/--material to ignore the file's materials")
        with open(mtl, "rb") as fh:
            for raw in fh:
                words = raw.decode("utf-8", "replace").strip()
                if words[:6].lower() == "map_kd":
                    image = words[6:].strip()  # the rest of the line, as trimesh reads it
                    if image and not (mtl.parent / image).is_file():
                        raise RenderError(f"--mesh {path}: material library {lib!r} names the texture {image!r}, "
                                          f"which is missing (looked for {mtl.parent / image}); restore it, or "
                                          "render with --albedo/--material to ignore the file's materials")


def declared_faces(path: Path) -> int | None:
    """The faces a file declares, read before trimesh parses it (bounded memory): a PLY header's
    ``element face``, an OBJ's ``f`` lines (streamed in 16 MiB blocks), a binary STL's count or an ASCII
    STL's facets, a glTF/GLB's primitives per node; None for other formats."""
    suffix = path.suffix.lower()
    if suffix == ".ply":
        with open(path, "rb") as fh:
            head = fh.read(1 << 16)
        end = head.find(b"end_header")
        if end < 0:
            return None  # trimesh reports the damaged header
        for line in head[:end].splitlines():
            words = line.split()
            if len(words) == 3 and words[0] == b"element" and words[1] == b"face" and words[2].isdigit():
                return int(words[2])
        return None
    if suffix == ".stl":
        return _stl_faces(path)
    if suffix in (".glb", ".gltf"):
        return _gltf_faces(path)
    if suffix == ".obj":
        count, tail = 0, b"\n"
        with open(path, "rb") as fh:
            while block := fh.read(1 << 24):
                text = tail + block
                count += text.count(b"\nf ") + text.count(b"\nf\t")
                tail = text[-2:]  # a 3-byte marker split across blocks is found once, never twice
        return count
    return None


def _stl_faces(path: Path) -> int | None:
    """Binary STL: the uint32 after the 80-byte header, when the file's size agrees; ASCII: ``facet`` lines."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(84)
        if len(head) == 84:
            count = int.from_bytes(head[80:84], "little")
            if size == 84 + 50 * count:
                return count
        fh.seek(0)
        count, tail = 0, b""
        while block := fh.read(1 << 24):
            text = tail + block
            count += text.count(b"facet normal")
            tail = text[-11:]
        return count or None


def _gltf_faces(path: Path) -> int | None:
    """Triangles a glTF 2.0 file declares: each node's mesh primitives (mode 4), indices count / 3
    (or positions / 3 without indices), read from the JSON alone (the GLB's first chunk)."""
    import json
    import struct

    try:
        with open(path, "rb") as fh:
            if path.suffix.lower() == ".glb":
                magic, _, _ = struct.unpack("<4sII", fh.read(12))
                length, kind = struct.unpack("<I4s", fh.read(8))
                if magic != b"glTF" or kind != b"JSON" or length > 64 << 20:
                    return None
                doc = json.loads(fh.read(length))
            else:
                if path.stat().st_size > 64 << 20:
                    return None
                doc = json.loads(fh.read())
        accessors, meshes = doc.get("accessors", []), doc.get("meshes", [])
        per_mesh = []
        for mesh in meshes:
            n = 0
            for prim in mesh.get("primitives", []):
                if prim.get("mode", 4) != 4:
                    continue
                index = prim.get("indices", prim.get("attributes", {}).get("POSITION"))
                n += int(accessors[index]["count"]) // 3 if index is not None else 0
            per_mesh.append(n)
        uses = [node["mesh"] for node in doc.get("nodes", []) if "mesh" in node]
        return sum(per_mesh[m] for m in uses) if uses else sum(per_mesh)
    except (OSError, ValueError, KeyError, IndexError, TypeError, struct.error):
        return None  # trimesh reports the damaged file


def sphere_mesh(radius: float = 0.5, *, subdivisions: int = 4, centre=(0.0, 0.5, 0.0)) -> Mesh:
    """An icosphere with exact normals (position - centre) / radius; by default resting on y = 0."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    unit = np.asarray(ico.vertices, dtype=np.float64)
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    positions = unit * radius + np.asarray(centre, dtype=np.float64)
    return Mesh(positions.astype("f4"), unit.astype("f4"), np.asarray(ico.faces, np.uint32),
                f"sphere(r={radius})", True)


# --- camera ---------------------------------------------------------------------


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """World → eye matrix (row-major 4×4): the eye looks down its -Z towards ``target``."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    if np.linalg.norm(s) < 1e-9:  # looking along up: pick another up
        s = np.cross(f, np.array([0.0, 0.0, 1.0]))
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fov_y_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    """OpenGL perspective projection (row-major), vertical field of view in degrees."""
    f = 1.0 / math.tan(math.radians(fov_y_deg) / 2)
    m = np.zeros((4, 4))
    m[0, 0] = f / aspect
    m[1, 1] = f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def orthographic(half_width: float, half_height: float, near: float, far: float) -> np.ndarray:
    """OpenGL orthographic projection (row-major) of the box |x|≤hw, |y|≤hh, -far≤z≤-near."""
    m = np.eye(4)
    m[0, 0] = 1.0 / half_width
    m[1, 1] = 1.0 / half_height
    m[2, 2] = -2.0 / (far - near)
    m[2, 3] = -(far + near) / (far - near)
    return m


@dataclasses.dataclass
class OrbitCamera:
    """A camera orbiting ``target``: azimuth about +Y (0° looks from +Z towards -Z), elevation, distance.

    ``eye = target + distance·(cos el · sin az, sin el, cos el · cos az)``.
    """

    azimuth: float = 0.0
    elevation: float = 15.0
    distance: float = 2.2
    fov: float = 40.0
    target: tuple[float, float, float] = (0.0, 0.4, 0.0)
    near: float = 0.05
    far: float = 100.0

    @property
    def eye(self) -> np.ndarray:
        az, el = math.radians(self.azimuth), math.radians(self.elevation)
        offset = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        return np.asarray(self.target, dtype=np.float64) + self.distance * offset

    def view(self) -> np.ndarray:
        return look_at(self.eye, self.target)

    def projection(self, aspect: float) -> np.ndarray:
        return perspective(self.fov, aspect, self.near, self.far)

    def orbit(self, d_azimuth: float, d_elevation: float) -> None:
        self.azimuth = (self.azimuth + d_azimuth) % 360.0
        self.elevation = float(np.clip(self.elevation + d_elevation, -89.0, 89.0))

    def zoom(self, factor: float) -> None:
        self.distance = float(np.clip(self.distance * factor, 0.2, 50.0))

    def ray_directions(self, size: tuple[int, int]) -> np.ndarray:
        """World unit direction of each pixel centre, (H, W, 3), row 0 at the top of the image."""
        w, h = size
        aspect = w / h
        t = math.tan(math.radians(self.fov) / 2)
        x = ((np.arange(w) + 0.5) / w * 2 - 1) * t * aspect
        y = (1 - (np.arange(h) + 0.5) / h * 2) * t
        xx, yy = np.meshgrid(x, y)
        d_eye = np.stack([xx, yy, -np.ones_like(xx)], -1)
        rot = self.view()[:3, :3].T  # eye → world
        d = d_eye @ rot.T
        return d / np.linalg.norm(d, axis=-1, keepdims=True)
