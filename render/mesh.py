"""Triangle meshes (trimesh: OBJ, PLY, glTF, …), normalisation, a ground plane, an orbit camera.

World frame: right-handed, +Y up, the camera looks down -Z (OpenGL). A loaded
mesh is scaled so its largest bounding-box side is 1 and centred at the origin;
with ``on_ground=True`` it is then lifted so that it rests on the plane y = 0.

Public: :class:`Mesh`, :func:`load_mesh`, :func:`sphere_mesh`, :class:`OrbitCamera`,
:func:`look_at`, :func:`perspective`, :func:`orthographic`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from pathlib import Path

import numpy as np

from irradiance import InputError
from irradiance._limits import check_triangles

from .context import RenderError

#: |coordinate| beyond which a mesh is refused as damaged: far past any real scene's units, far below
#: where float64 cross products of edges overflow (~1e154)
MAX_COORDINATE = 1e30


@dataclasses.dataclass(frozen=True, eq=False)
class Mesh:
    """An indexed triangle mesh: ``positions`` (V,3), ``normals`` (V,3) unit, ``faces`` (F,3) uint32."""

    positions: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    name: str = "mesh"
    normals_from_file: bool = False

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

    def digest(self) -> str:
        """SHA-256 of the geometry (positions, normals, faces): the key of cached bakes."""
        h = hashlib.sha256()
        for a in (self.positions, self.normals, self.faces):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()

    def translated(self, offset) -> "Mesh":
        return dataclasses.replace(self, positions=(self.positions + np.asarray(offset, "f4")).astype("f4"))


def _finish(positions, normals, faces, name, from_file, *, normalise, on_ground) -> Mesh:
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
                name, from_file)


def load_mesh(path: str | os.PathLike, *, normalise: bool = True, on_ground: bool = True) -> Mesh:
    """Load a mesh file through trimesh (OBJ, PLY, STL, OFF, glTF/GLB; a scene is concatenated).

    Vertex normals come from the file when it has them, else they are computed
    (area-weighted face normals, trimesh's ``vertex_normals``). ``normalise`` scales
    the largest bounding-box side to 1 around the origin; ``on_ground`` then puts
    the lowest point on y = 0.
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
    try:
        loaded = trimesh.load(path, process=False)
        if isinstance(loaded, trimesh.Scene):  # glTF and friends: bake node transforms, concatenate
            parts = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
            loaded = trimesh.util.concatenate(parts) if parts else None
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise RenderError(f"--mesh {path}: trimesh cannot read it ({exc}); give an OBJ, PLY or glTF mesh") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise RenderError(f"--mesh {path}: holds no triangles; give a triangle mesh")
    vertices = np.asarray(loaded.vertices)
    faces = np.asarray(loaded.faces)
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
    # drop unreferenced vertices, keep the file's order otherwise
    remap = np.cumsum(used) - 1
    vertices, normals, faces = kept, normals[used], remap[faces]   # a non-finite normal becomes +Y in _finish
    return _finish(vertices, normals, faces, path.name, bool(from_file),
                   normalise=normalise, on_ground=on_ground)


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
