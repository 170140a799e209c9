"""Ambient occlusion, bent normals, contact shadows and shadowed SH transfer, baked on the GPU.

Visibility is sampled along ``directions`` unit vectors ω_j spread over the
sphere (a Fibonacci lattice turned by a seeded random rotation). For each, the
mesh is rendered into an orthographic depth map (a shadow map) looking down −ω_j;
a point p sees the sky along ω_j when its own depth is not behind the map's
(with a normal offset and depth bias of ~1.5 texels against self-shadowing).
With ``ground=True`` the infinite plane y = 0 also blocks every ω with ω_y < 0
for the mesh's vertices (the object rests on the plane).

From the same visibility samples V_j (cosine c_j = max(n·ω_j, 0)):

* AO (the cosine-weighted unoccluded fraction, (1/π)∫ V (n·ω) dω):
  ``A = Σ V_j c_j / Σ c_j``;
* bent normal: ``normalize(Σ V_j c_j ω_j)`` (the mean unoccluded direction);
* shadowed diffuse transfer of order 2 (Sloan, Kautz & Snyder 2002, eq. 9 with
  the 1/π of a Lambertian BRDF folded in): ``T_k = (1/π)(4π/N) Σ V_j c_j Y_k(ω_j)``,
  so the exit radiance is ``albedo · Σ_k T_k L_k`` for radiance coefficients L_k;
* contact shadows: the same for texels of the ground plane (normal +Y) under the
  object, an (R, R) AO texture and (R, R, 9) transfer over |x|, |z| ≤ extent.

Bakes are cached on disk under :func:`cache_dir` keyed by a SHA-256 of the mesh
geometry and the settings.

Public: :class:`AOSettings`, :class:`AOBake`, :func:`bake_ao`, :func:`sphere_directions`,
:func:`cache_dir`, :func:`plane_occlusion_sphere`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import moderngl
import numpy as np

from irradiance import atomic_output
from . import _adapters
from .context import RenderError, load_program, mat_bytes, park_framebuffer
from .mesh import Mesh, look_at, orthographic

TRANSFER_ORDER = 2
_TRANSFER_COUNT = (TRANSFER_ORDER + 1) ** 2
_BAKE_VERSION = 1


@dataclasses.dataclass(frozen=True)
class AOSettings:
    """``directions`` N visibility samples over the sphere; ``resolution`` of each depth map (texels);
    ``seed`` of the lattice rotation; ``ground``: the plane y = 0 occludes the mesh; ``plane_extent``
    half-size of the plane region baked (world units), ``plane_resolution`` its texels per side."""

    directions: int = 128
    resolution: int = 256
    seed: int = 0
    ground: bool = True
    plane_extent: float = 1.5
    plane_resolution: int = 64

    def __post_init__(self):
        if not (isinstance(self.directions, int) and 1 <= self.directions <= 65536):
            raise RenderError(f"AO directions {self.directions!r} must be an integer in 1..65536 (--ao N)")
        if not (isinstance(self.resolution, int) and 16 <= self.resolution <= 8192):
            raise RenderError(f"AO depth-map resolution {self.resolution!r} must be in 16..8192")
        if not (isinstance(self.plane_resolution, int) and 1 <= self.plane_resolution <= 4096):
            raise RenderError(f"plane_resolution {self.plane_resolution!r} must be in 1..4096")
        if not self.plane_extent > 0:
            raise RenderError(f"plane_extent {self.plane_extent!r} must be positive")


def ground_occludes(plane: bool, local_ground: bool) -> bool:
    """``AOSettings.ground`` for a scene: whether the plane y = 0 belongs in an object's bake.

    Only the old model occludes with the ground (a plane drawn, the object lit by the probe's own
    photographed ground, ``local_ground`` off). With the local ground the plane's radiance is in the
    object's lighting (:mod:`render.ground`), and with no plane nothing but the object itself occludes:
    baking the ground in then darkens the lower hemisphere of an object that has no ground under it.
    """
    return bool(plane) and not bool(local_ground)


@dataclasses.dataclass(frozen=True, eq=False)
class AOBake:
    """Per-vertex ``vertex_ao`` (V,), ``bent_normals`` (V, 3), ``vertex_transfer`` (V, 9); plane
    ``plane_ao`` (R, R) and ``plane_transfer`` (R, R, 9) where row i is z_i and column j is x_j,
    ``x_j = -extent + (j + 0.5) 2 extent / R``; ``directions`` (N, 3) used."""

    vertex_ao: np.ndarray
    bent_normals: np.ndarray
    vertex_transfer: np.ndarray
    plane_ao: np.ndarray
    plane_transfer: np.ndarray
    plane_extent: float
    directions: np.ndarray
    settings: AOSettings

    def plane_coordinates(self) -> np.ndarray:
        """(R,) texel-centre coordinates along x (columns) and z (rows)."""
        r = self.plane_ao.shape[0]
        return -self.plane_extent + (np.arange(r) + 0.5) * 2 * self.plane_extent / r


def sphere_directions(n: int, seed: int = 0) -> np.ndarray:
    """N unit vectors of a spherical Fibonacci lattice (near-uniform), turned by a random rotation from
    ``seed`` so that no direction is systematically aligned with the mesh axes. (N, 3) float64."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    rng = np.random.default_rng(seed)
    q, rr = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(rr))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return d @ q.T


def cache_dir() -> Path:
    """``$SONDA_CACHE`` if set, else ``~/.cache/sonda`` (XDG_CACHE_HOME respected)."""
    if os.environ.get("SONDA_CACHE"):
        return Path(os.environ["SONDA_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "sonda"


def _cache_key(mesh: Mesh, settings: AOSettings) -> str:
    h = hashlib.sha256()
    h.update(mesh.digest().encode())
    h.update(json.dumps(dataclasses.asdict(settings), sort_keys=True).encode())
    h.update(f"v{_BAKE_VERSION}".encode())
    return h.hexdigest()[:32]


def bake_ao(ctx: moderngl.Context, mesh: Mesh, settings: AOSettings = AOSettings(), *,
            cache: str | os.PathLike | bool | None = True) -> AOBake:
    """Bake AO, bent normals, transfer and the plane's contact shadows for ``mesh`` (world space).

    ``cache``: True → :func:`cache_dir`; a path → that folder; False/None → no cache.
    """
    folder = None
    if cache is True:
        folder = cache_dir() / "ao"
    elif cache:
        folder = Path(cache)
    key = _cache_key(mesh, settings)
    if folder is not None:
        path = folder / f"{key}.npz"
        if path.is_file():
            try:
                with np.load(path) as z:
                    return AOBake(z["vertex_ao"], z["bent_normals"], z["vertex_transfer"], z["plane_ao"],
                                  z["plane_transfer"], float(z["plane_extent"]), z["directions"], settings)
            except (OSError, KeyError, ValueError):
                pass  # a damaged cache entry: bake again and overwrite it
    bake = _bake(ctx, mesh, settings)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        with atomic_output(folder / f"{key}.npz", overwrite=True, lock=False) as tmp:  # same key, same bytes
            with open(tmp, "wb") as f:
                np.savez_compressed(f, vertex_ao=bake.vertex_ao, bent_normals=bake.bent_normals,
                                    vertex_transfer=bake.vertex_transfer, plane_ao=bake.plane_ao,
                                    plane_transfer=bake.plane_transfer, plane_extent=bake.plane_extent,
                                    directions=bake.directions)
    return bake


def _bake(ctx: moderngl.Context, mesh: Mesh, s: AOSettings) -> AOBake:
    dirs = sphere_directions(s.directions, s.seed)
    positions = mesh.positions.astype(np.float64)
    normals = mesh.normals.astype(np.float64)
    centre = mesh.centre.astype(np.float64)
    radius = max(mesh.bounding_radius, 1e-6) * 1.02
    res = s.resolution
    texel = 2 * radius / res
    # plane texels
    r = s.plane_resolution
    coords = -s.plane_extent + (np.arange(r) + 0.5) * 2 * s.plane_extent / r
    px, pz = np.meshgrid(coords, coords)  # row i: z_i, column j: x_j
    plane_points = np.stack([px, np.zeros_like(px), pz], -1).reshape(-1, 3)

    depth_tex = ctx.depth_texture((res, res))
    fbo = ctx.framebuffer(depth_attachment=depth_tex)
    prog = load_program(ctx, "depth")
    vbo = ctx.buffer(np.ascontiguousarray(mesh.positions, np.float32).tobytes())
    ibo = ctx.buffer(np.ascontiguousarray(mesh.faces, np.uint32).tobytes())
    vao = ctx.vertex_array(prog, [(vbo, "3f", "in_position")], ibo)

    nv = positions.shape[0]
    vis_v = np.zeros((s.directions, nv), bool)
    vis_p = np.zeros((s.directions, plane_points.shape[0]), bool)
    offset_v = positions + normals * 1.5 * texel
    offset_p = plane_points + np.array([0.0, 1.5 * texel, 0.0])
    try:
        fbo.use()
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        proj = orthographic(radius, radius, 0.0, 4 * radius)
        for j, w in enumerate(dirs):
            eye = centre + w * 2 * radius
            up = (0.0, 1.0, 0.0) if abs(w[1]) < 0.99 else (1.0, 0.0, 0.0)
            view = look_at(eye, centre, up)
            prog["u_mvp"].write(mat_bytes(proj @ view))
            fbo.clear(depth=1.0)
            vao.render(moderngl.TRIANGLES)
            depth = np.frombuffer(depth_tex.read(alignment=4), np.float32).reshape(res, res)
            vis_v[j] = _visible(offset_v, view, radius, depth, texel)
            vis_p[j] = _visible(offset_p, view, radius, depth, texel)
    finally:
        park_framebuffer(ctx)
        for obj in (vao, ibo, vbo, fbo, depth_tex):
            obj.release()

    if s.ground:
        above = dirs[:, 1][:, None] >= 0.0
        vis_v &= above | (positions[None, :, 1] < -1e-6)

    basis = _adapters.sh_basis(dirs, TRANSFER_ORDER)  # (N, 9)
    # vertices
    cos_v = np.maximum(normals @ dirs.T, 0.0).T  # (N, V)
    wv = vis_v * cos_v
    total = np.maximum(cos_v.sum(0), 1e-12)
    vertex_ao = (wv.sum(0) / total).astype(np.float32)
    bent = (wv.T @ dirs)
    length = np.linalg.norm(bent, axis=1, keepdims=True)
    bent = np.where(length > 1e-9, bent / np.maximum(length, 1e-12), normals).astype(np.float32)
    transfer_v = ((4.0 / s.directions) * (wv.T @ basis)).astype(np.float32)
    # plane (normal +Y)
    cos_p = np.maximum(dirs[:, 1], 0.0)[:, None]
    wp = vis_p * cos_p
    plane_ao = (wp.sum(0) / max(cos_p.sum(), 1e-12)).reshape(r, r).astype(np.float32)
    transfer_p = ((4.0 / s.directions) * (wp.T @ basis)).reshape(r, r, _TRANSFER_COUNT).astype(np.float32)
    return AOBake(vertex_ao, bent, transfer_v, plane_ao, transfer_p, float(s.plane_extent),
                  dirs.astype(np.float32), s)


def _visible(points: np.ndarray, view: np.ndarray, radius: float, depth: np.ndarray, texel: float) -> np.ndarray:
    """Shadow-map test: depth of each point (towards the light) vs the map's, with a 1.5-texel bias."""
    res = depth.shape[0]
    p = points @ view[:3, :3].T + view[:3, 3]  # eye space: x right, y up, looking down -z
    u = ((p[:, 0] / radius + 1) * 0.5 * res).astype(np.int64)
    v = ((p[:, 1] / radius + 1) * 0.5 * res).astype(np.int64)
    d = -p[:, 2] / (4 * radius)  # window depth of the orthographic box [0, 4r]
    inside = (u >= 0) & (u < res) & (v >= 0) & (v < res)
    out = np.ones(points.shape[0], bool)
    uu, vv = np.clip(u, 0, res - 1), np.clip(v, 0, res - 1)
    map_depth = depth[vv, uu]  # row = window y (bottom row first): the depth texture as read
    bias = 1.5 * texel / (4 * radius)
    # A cleared texel (depth 1) has no geometry along that line: visible even from beyond the far plane.
    out[inside] = (d[inside] <= map_depth[inside] + bias) | (map_depth[inside] >= 1.0)
    return out


def plane_occlusion_sphere(rho, radius: float) -> np.ndarray:
    """Exact AO of a point of the plane at distance ``rho`` from where a sphere of ``radius`` touches it.

    The sphere subtends a cone of half-angle α, sin α = r/D, D = √(ρ² + r²), whose axis makes the
    angle β with the normal, cos β = r/D. A cap entirely above the horizon blocks the cosine-weighted
    fraction sin²α cos β of the hemisphere (Nusselt's analogue); here α + β = π/2 exactly (the cap
    touches the horizon), so ``AO = 1 − (r/D)³``.
    """
    rho = np.asarray(rho, dtype=np.float64)
    return 1.0 - (radius / np.sqrt(rho * rho + radius * radius)) ** 3
