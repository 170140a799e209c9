"""A shadow map for the sun (:mod:`render.sun`): orthographic depth from the light, soft-edged lookups.

The depth pass (Williams 1978, "Casting curved shadows on curved surfaces") renders the shadow
casters (the scene's objects; the ground plane casts nothing, the sun being above it) into a
``resolution``² float depth texture, orthographic along −l, fitted to the casters' bounding sphere
(centre c, radius R): the view looks from c + 2R·l at c, the box is |x|, |y| ≤ R and depths
0..4R, so window depth is linear, ``z = distance along −l from the box's near face / 4R``. A
receiver outside the map's square cannot be shadowed by a caster (all casters are inside it).

The lookup is percentage-closer filtering (Reeves, Salesin & Cook 1987) with the kernel of a disk
light, the estimate of Fernando's PCSS ("Percentage-Closer Soft Shadows", 2005): a receiver at
depth z_r sees the sun's disk of angular radius a through a cone; a blocker at depth z_b cuts it
over a disk of world radius ``w = (z_r − z_b)·tan a`` around the receiver's point of the map, so
the lit fraction is the fraction of the map's depths within w that are not in front of it:

1. blocker search: the mean depth z_b of the taps in front of the receiver within
   ``z_r·tan a`` (every blocker that can touch the receiver's cone);
2. PCF: the fraction of :data:`PCF_TAPS` taps of a Vogel disk of radius max(w, 1 texel) whose depth
   is behind the receiver (or empty: depth 1).

Self-shadowing is held off by a normal offset of 1.5 texels scaled by the surface's tilt from the
light and a constant depth bias of 2 texels. :meth:`ShadowMap.visibility` evaluates the same
formula on the CPU from the read-back depths (``shaders/_shadow.glsl`` is its GPU twin): the
renderer uses it for the plane's sun shadow that the local ground (:mod:`render.ground`) feeds the
object and for the light the object bounces onto the plane.

Public: :class:`ShadowMap`, :data:`SEARCH_TAPS`, :data:`PCF_TAPS`, :data:`MAX_KERNEL_TEXELS`.
"""

from __future__ import annotations

import math

import moderngl
import numpy as np

from .context import Releasable, RenderError, load_program, mat_bytes, park_framebuffer
from .mesh import look_at, orthographic

SEARCH_TAPS = 8
PCF_TAPS = 24
MAX_KERNEL_TEXELS = 32.0
NORMAL_OFFSET_TEXELS = 1.5
DEPTH_BIAS_TEXELS = 2.0
_GOLDEN_ANGLE = 2.39996322972865332  # π (3 − √5)

# window (x, y, z) in [-1, 1] → [0, 1]: texture coordinates and depth
_TO_UNIT = np.array([[0.5, 0, 0, 0.5], [0, 0.5, 0, 0.5], [0, 0, 0.5, 0.5], [0, 0, 0, 1.0]])


def vogel_disk(n: int) -> np.ndarray:
    """(n, 2) points of a Vogel (sunflower) disk of radius 1: r_i = √((i + ½)/n), θ_i = i·golden angle."""
    i = np.arange(n) + 0.5
    r = np.sqrt(i / n)
    t = np.arange(n) * _GOLDEN_ANGLE
    return np.stack([r * np.cos(t), r * np.sin(t)], -1)


def shadow_defines() -> dict:
    """The constants ``shaders/_shadow.glsl`` takes as defines (the same as the CPU side's)."""
    return {"SEARCH_TAPS": SEARCH_TAPS, "PCF_TAPS": PCF_TAPS, "MAX_KERNEL_TEXELS": f"{MAX_KERNEL_TEXELS:.1f}",
            "NORMAL_OFFSET_TEXELS": f"{NORMAL_OFFSET_TEXELS:.1f}", "DEPTH_BIAS_TEXELS": f"{DEPTH_BIAS_TEXELS:.1f}"}


class ShadowMap(Releasable):
    """The sun's depth map on the GPU. ``render(casters, direction)`` draws it (``casters``: objects
    with ``mesh``, ``model``, ``vertex_array(program)``); then :meth:`set_uniforms` for a program that
    includes ``_shadow.glsl``, or :meth:`visibility` on the CPU."""

    def __init__(self, ctx: moderngl.Context, resolution: int = 1024):
        if not (isinstance(resolution, int) and 16 <= resolution <= 8192):
            raise RenderError(f"shadow map resolution {resolution!r} must be an integer in 16..8192")
        self.ctx = ctx
        self.resolution = resolution
        self.depth = ctx.depth_texture((resolution, resolution))
        self.depth.compare_func = ""  # raw depths: the shader compares (blocker search needs the values)
        self.depth.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.depth.repeat_x = self.depth.repeat_y = False
        self.fbo = ctx.framebuffer(depth_attachment=self.depth)
        self._program = load_program(ctx, "depth")
        self.matrix = np.eye(4)      # world → (u, v, z) in [0, 1]
        self.range = 1.0             # world length of z ∈ [0, 1]
        self.texel = 1.0             # world size of one texel
        self.has_casters = False
        self.key: tuple | None = None
        self._mask: tuple | None = None  # (key, R32F texture): the plane's baked sun visibility
        self._cpu: tuple | None = None  # (key, depth (res, res) float32, row 0 = v 0)

    @staticmethod
    def _bounds(casters) -> tuple[np.ndarray, float]:
        centres, radii = [], []
        for obj in casters:
            m = np.asarray(obj.model, np.float64)
            centres.append((m @ np.append(obj.mesh.centre, 1.0))[:3])
            radii.append(obj.mesh.bounding_radius * float(np.linalg.svd(m[:3, :3], compute_uv=False).max()))
        centres, radii = np.asarray(centres), np.asarray(radii)
        lo, hi = (centres - radii[:, None]).min(0), (centres + radii[:, None]).max(0)
        c = (lo + hi) / 2
        r = float(np.max(np.linalg.norm(centres - c, axis=1) + radii))
        return c, max(r * 1.02, 1e-6)

    @staticmethod
    def key_for(casters, direction) -> tuple:
        """What the map's content depends on: the light's direction and each caster's mesh and model matrix."""
        l = np.asarray(direction, np.float64)
        l = l / max(np.linalg.norm(l), 1e-30)
        return (tuple(np.round(l, 12)), tuple((id(o.mesh), np.asarray(o.model, np.float64).tobytes()) for o in casters))

    def update(self, casters, direction) -> bool:
        """:meth:`render` unless the map already holds these casters under this light (a static scene draws
        it once, like a bake; a moving object or light redraws it). Returns whether there are casters."""
        casters = list(casters)
        if self.key != self.key_for(casters, direction):
            self.render(casters, direction)
        return self.has_casters

    def render(self, casters, direction) -> bool:
        """Draw ``casters`` (visible objects) into the map seen along −``direction``; False when there
        are none (every lookup is then lit)."""
        casters = list(casters)
        l = np.asarray(direction, np.float64)
        l = l / max(np.linalg.norm(l), 1e-30)
        self.key = self.key_for(casters, l)
        self.has_casters = bool(casters)
        if not casters:
            return False
        c, r = self._bounds(casters)
        up = (0.0, 1.0, 0.0) if abs(l[1]) < 0.99 else (1.0, 0.0, 0.0)
        view = look_at(c + l * 2 * r, c, up)
        proj = orthographic(r, r, 0.0, 4 * r)
        self.matrix = _TO_UNIT @ proj @ view
        self.range = 4 * r
        self.texel = 2 * r / self.resolution
        ctx = self.ctx
        self.fbo.use()
        self.fbo.clear(depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        light_vp = proj @ view
        for obj in casters:
            self._program["u_mvp"].write(mat_bytes(light_vp @ np.asarray(obj.model, np.float64)))
            obj.vertex_array(self._program).render(moderngl.TRIANGLES)
        return True

    def plane_mask(self, sun) -> moderngl.Texture:
        """The sun's visibility on the plane y = 0 in this map's texels (``shaders/sun_mask.glsl``), an R32F
        texture of ``resolution``² with bilinear filtering, baked once per map content and sun."""
        key = (self.key, sun.key())
        if self._mask is not None and self._mask[0] == key:
            return self._mask[1]
        ctx = self.ctx
        if self._mask is None:
            tex = ctx.texture((self.resolution, self.resolution), 1, dtype="f4")
            tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = False
            fbo = ctx.framebuffer([tex])
        else:
            _, tex, fbo = self._mask
        prog = load_program(ctx, "sun_mask", shadow_defines())
        self.set_uniforms(prog, 5, sun)
        prog["u_shadow_inverse"].write(mat_bytes(np.linalg.inv(self.matrix)))
        vao = ctx.vertex_array(prog, [])
        fbo.use()
        ctx.disable(moderngl.DEPTH_TEST | moderngl.BLEND)
        vao.render(moderngl.TRIANGLES, vertices=3)
        vao.release()
        self._mask = (key, tex, fbo)
        return tex

    def set_uniforms(self, prog, unit: int, sun, *, casters: bool | None = None) -> None:
        """The ``_shadow.glsl`` uniforms of ``prog``: the map on texture ``unit`` and the ``sun``."""
        self.depth.use(unit)
        values = {"u_shadow_map": unit, "u_shadow_matrix": mat_bytes(self.matrix),
                  "u_shadow_enabled": 1.0 if (self.has_casters if casters is None else casters) else 0.0,
                  "u_shadow_texel": float(self.texel), "u_shadow_range": float(self.range),
                  "u_shadow_resolution": float(self.resolution),
                  "u_sun_tan_radius": float(math.tan(sun.angular_radius)),
                  "u_sun_direction": tuple(float(v) for v in sun.direction),
                  "u_sun_irradiance": tuple(float(v) for v in sun.irradiance)}
        for name, value in values.items():
            if name in prog:
                if isinstance(value, bytes):
                    prog[name].write(value)
                else:
                    prog[name].value = value

    def read_depth(self) -> np.ndarray:
        """The map's depths (res, res) float32, row 0 at v = 0 (GL's bottom row), read once per content."""
        if self._cpu is None or self._cpu[0] != self.key:
            data = np.frombuffer(self.depth.read(alignment=4), np.float32).reshape(self.resolution, self.resolution)
            self._cpu = (self.key, data.copy())
        return self._cpu[1]

    def visibility(self, points, normals, angular_radius: float, direction) -> np.ndarray:
        """The lit fraction (M,) of the sun at ``points`` (M, 3) with ``normals`` (M, 3): the formula of
        the module docstring, as ``_shadow.glsl`` computes it (nearest-texel taps, clamped to the edge)."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        out = np.ones(p.shape[0])
        if not self.has_casters or p.shape[0] == 0:
            return out
        n = np.asarray(normals, np.float64).reshape(-1, 3)
        l = np.asarray(direction, np.float64)
        depth = self.read_depth()
        res = self.resolution
        tilt = 1.0 - np.abs(n @ l)
        q = p + n * (NORMAL_OFFSET_TEXELS * self.texel * tilt)[:, None]
        s = np.c_[q, np.ones(len(q))] @ self.matrix.T
        u, v, z = s[:, 0], s[:, 1], s[:, 2]
        inside = (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
        if not np.any(inside):
            return out
        u, v, z = u[inside], v[inside], z[inside] - DEPTH_BIAS_TEXELS * self.texel / self.range
        tan_a = math.tan(angular_radius)

        def taps(disk, radius_texels):
            tu = u[:, None] + disk[None, :, 0] * radius_texels[:, None] / res
            tv = v[:, None] + disk[None, :, 1] * radius_texels[:, None] / res
            col = np.clip(np.floor(tu * res).astype(np.int64), 0, res - 1)
            row = np.clip(np.floor(tv * res).astype(np.int64), 0, res - 1)
            return depth[row, col]

        search = np.clip((z + DEPTH_BIAS_TEXELS * self.texel / self.range) * self.range * tan_a / self.texel,
                         1.0, MAX_KERNEL_TEXELS)
        d = taps(vogel_disk(SEARCH_TAPS), search)
        blocking = (d < z[:, None]) & (d < 1.0)
        count = blocking.sum(1)
        mean = np.where(count > 0, (d * blocking).sum(1) / np.maximum(count, 1), 0.0)
        radius = np.clip((z - mean) * self.range * tan_a / self.texel, 1.0, MAX_KERNEL_TEXELS)
        d = taps(vogel_disk(PCF_TAPS), radius)
        lit = ((d >= z[:, None]) | (d >= 1.0)).mean(1)
        out[inside] = np.where(count > 0, lit, 1.0)
        return out

    def release(self) -> None:
        park_framebuffer(self.ctx)
        if self._mask is not None:
            self._mask[2].release()
            self._mask[1].release()
            self._mask = None
        self.fbo.release()
        self.depth.release()
