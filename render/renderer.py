"""The scene renderer: objects, a ground plane and the probe into a linear RGBA16F target.

One frame is: skybox (the probe's cube map, alpha 0) → ground plane (the
local-scene proxy: SH irradiance of +Y times the baked contact-shadow AO, or
shadowed transfer) → objects (diffuse = albedo/π · SH irradiance · AO, specular
= split-sum prefiltered reflection with Schlick Fresnel, optional Blinn–Phong
analytic lights; alpha 1 marks the object). Each part can be left out of a pass
(``objects=``, ``plane=``, ``background=``), which is what differential
rendering needs: the local scene with and without the object, in linear HDR,
before the post chain. Objects above a drawn plane are lit, by default, by the
SH of the environment with the plane in place of the probe's photographed
ground (``RenderSettings.local_ground``, :mod:`render.ground`; their AO is then
baked with ``AOSettings(ground=False)``); sky and plane use the probe as is.
Where the probe has a dominant compact light (:mod:`render.sun`), it is drawn as a
disk light with a soft shadow map (:mod:`render.shadow`, ``RenderSettings.sun_shadows``)
on the objects and the plane, and the diffuse SH (and the local ground) are those of
the probe without it. The reflections are then those of the probe without it too, and the sun's
highlight is a GGX light of its own, shadowed (a metal in the shadow no longer mirrors the sun); the
sky keeps the whole probe.
Supersampling (render at k× and box-filter down) replaces multisampling, which
headless drivers do unreliably.

Public: :class:`Material`, :class:`Light`, :class:`SceneObject`, :class:`GroundPlane`,
:class:`RenderSettings`, :class:`Renderer`, :class:`Frame`.
"""

from __future__ import annotations

import dataclasses
import math

import moderngl
import numpy as np

from . import _adapters
from .context import (Releasable, RenderError, ResourceList, StageTimer, attach_cube_face, load_program,
                      mat_bytes, park_framebuffer, release_cube_face_target)
from .environment import MAX_SH_ORDER, Environment
from .material import TEXTURE_FIELDS, Material, MaterialTexture
from .mesh import Mesh, OrbitCamera, look_at, perspective
from .post import PostChain, PostSettings
from .shadow import shadow_defines

# floats per vertex: position 3, normal 3, ao 1, bent normal 3, transfer 9, uv 2, colour 3, tangent 4,
# second uv set 2
_LAYOUT = (("in_position", 3), ("in_normal", 3), ("in_ao", 1), ("in_bent", 3),
           ("in_t0", 3), ("in_t1", 3), ("in_t2", 3), ("in_uv", 2), ("in_color", 3), ("in_tangent", 4),
           ("in_uv1", 2))
_STRIDE = sum(n for _, n in _LAYOUT)
MAX_LIGHTS = 8
_MATERIAL_TEXTURE_UNIT = 8  # units 8..12: a material's textures (1, 2: reflections, 5: sun shadow)


def _check_uvs(material: Material, mesh: Mesh) -> None:
    """A textured material needs the texture coordinates its textures read."""
    if material.textures and mesh.uvs is None:
        raise RenderError(f"material {material.name!r} has textures but mesh {mesh.name} has no texture "
                          "coordinates; give a mesh with uvs or a material without textures")
    if material.needs_second_uv_set and mesh.uvs1 is None:
        raise RenderError(f"material {material.name!r} reads a second set of texture coordinates but mesh "
                          f"{mesh.name} has one set; give a mesh with uvs1 or set second_uv_set=()")


@dataclasses.dataclass(frozen=True)
class Light:
    """An analytic light: ``kind="directional"`` (``vector`` points towards the light, ``radiance`` is
    the irradiance at normal incidence) or ``"point"`` (``vector`` is the position, ``radiance`` the
    intensity; falls off as 1/d²)."""

    kind: str = "directional"
    vector: tuple[float, float, float] = (0.3, 1.0, 0.5)
    radiance: tuple[float, float, float] = (3.0, 3.0, 3.0)

    def __post_init__(self):
        if self.kind not in ("directional", "point"):
            raise RenderError(f"light kind {self.kind!r} must be 'directional' or 'point'")

    def packed(self) -> tuple[np.ndarray, np.ndarray]:
        v = np.asarray(self.vector, np.float32)
        if self.kind == "directional":
            v = v / max(float(np.linalg.norm(v)), 1e-12)
        return np.append(v, 0.0 if self.kind == "directional" else 1.0).astype("f4"), np.asarray(self.radiance, "f4")


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """What a frame computes. ``sh_order`` 0..8 (the diffuse SH irradiance order), ``ao`` uses the
    object's bake (per-vertex AO, contact shadows), ``bent_normals`` (default on) looks the irradiance up
    along the bake's bent normal, the mean unoccluded direction (Landis 2002), ``prt`` uses the shadowed order-2 transfer instead, ``ibl`` the probe lighting
    at all (off: analytic lights only), ``lights`` analytic lights, ``supersample`` k (render at
    k×, box filter down), ``dynamic_env`` re-renders each object's reflection cube every frame.

    ``local_ground`` (default on): where a ground plane is drawn, each object above it is lit by the SH
    of the environment whose directions that meet the plane (seen from the object's centre) carry the
    plane's radiance ρ_p E_up/π instead of the probe's photographed ground (:mod:`render.ground`);
    ``local_ground_shadows`` darkens that radiance by the plane's contact shadows, as the plane is drawn;
    ``local_ground_bleeding`` refills them with the light the object itself bounces into its shadow
    (ρ_p (1 − A) L̄, L̄ the object's mean exit radiance towards the ground: the compositor's bounce term).
    The object's AO/transfer must then be baked with ``AOSettings(ground=False)``; an object whose bake
    has the ground occluding (``ground=True``) keeps the probe's own SH when AO or PRT is on (its AO
    already removes the lower hemisphere). Sky and plane always use the original environment.

    ``sun_shadows`` (default on): where the environment has a dominant light (``Environment.sun``,
    :func:`render.sun.extract_sun`), the objects and the plane get it as a disk light, ``ρ/π E_sun
    max(n·l, 0) V(p)`` with V the soft shadow of every visible object (:class:`render.shadow.ShadowMap`,
    ``shadow_resolution``² texels), and their SH (ground-aware or not) is that of the probe without the
    sun (the remainder); a specular object reflects the remainder's prefiltered chain and gets the sun
    as a shadowed GGX highlight, ``E_sun D V F (n·l) V(p)``, its lobe widened by the sun's disk and by the
    normal's spread across the pixel (specular antialiasing); the plane radiance the local ground feeds the object includes the sun with
    its shadow. Off, or without a dominant light, the frame is the SH of the whole probe as before.

    ``plane_bounce`` (default on): the drawn plane gets the light the object casting its contact shadow
    bounces onto it, ``ρ_p (1 − A_p(x)) L̄(x)`` (A_p the plane's baked AO, L̄(x) the object's exit
    radiance as seen from x, sun included: :meth:`Renderer.plane_bounce`), wherever the contact shadows
    are drawn (AO on, a plane bake, the object in the pass). Off: the plane as before, bit for bit.

    ``plane_sun_mask`` (default on): the plane reads the sun's soft shadow from a texture baked in the
    shadow map's texels (:meth:`render.shadow.ShadowMap.plane_mask`, redrawn only when a caster or the sun
    moves) instead of searching and filtering the shadow map at every pixel; off: per pixel, as before."""

    sh_order: int = 2
    ao: bool = True
    bent_normals: bool = True
    prt: bool = False
    ibl: bool = True
    lights: tuple[Light, ...] = ()
    supersample: int = 1
    dynamic_env: bool = False
    dynamic_env_size: int = 64
    env_scale: float = 1.0
    local_ground: bool = True
    local_ground_shadows: bool = True
    local_ground_bleeding: bool = True
    sun_shadows: bool = True
    shadow_resolution: int = 1024
    plane_bounce: bool = True
    plane_sun_mask: bool = True

    def __post_init__(self):
        if not (isinstance(self.sh_order, int) and 0 <= self.sh_order <= MAX_SH_ORDER):
            raise RenderError(f"SH order {self.sh_order!r} must be an integer in 0..{MAX_SH_ORDER}")
        if not (isinstance(self.supersample, int) and 1 <= self.supersample <= 8):
            raise RenderError(f"supersample {self.supersample!r} must be an integer in 1..8")
        if len(self.lights) > MAX_LIGHTS:
            raise RenderError(f"at most {MAX_LIGHTS} analytic lights, got {len(self.lights)}")
        if not (math.isfinite(self.env_scale) and self.env_scale >= 0):
            raise RenderError(f"env_scale {self.env_scale!r} must be finite and non-negative")
        if not (isinstance(self.shadow_resolution, int) and 16 <= self.shadow_resolution <= 8192):
            raise RenderError(f"shadow_resolution {self.shadow_resolution!r} must be an integer in 16..8192")


def _sh_defines(order: int) -> dict:
    norms = _adapters.sh_norms(order)
    return {"SH_ORDER": order, "SH_NORMS": ", ".join(f"{v:.9e}" for v in norms)}


class SceneObject(Releasable):
    """A mesh on the GPU with its materials, model matrix and optional AO bake (:class:`render.ao.AOBake`).

    ``material``: one :class:`Material` for the whole mesh, overriding the file's; None (the default of
    :meth:`Renderer.add_object`) draws each of the mesh's parts with its own material (the file's; a part
    without one, or a mesh without parts, gets ``Material()``). ``self.material`` is the one material
    or, for a mesh drawn with its own, the first part's."""

    def __init__(self, ctx: moderngl.Context, mesh: Mesh, material: Material | None = None, model=None, ao=None):
        if material is not None and not isinstance(material, Material):
            raise RenderError(f"material must be a render.Material or None, got {type(material).__name__}")
        self.ctx = ctx
        self.mesh = mesh
        fallback = material if material is not None else Material()
        parts = mesh.parts if (material is None and mesh.parts) else ()
        #: (first_face, face_count, material) drawn in turn
        self.parts = tuple((p.first_face, p.face_count, p.material if p.material is not None else fallback)
                           for p in parts) or ((0, int(mesh.faces.shape[0]), fallback),)
        self.material = self.parts[0][2]
        self.model = np.eye(4) if model is None else np.asarray(model, np.float64)
        self.visible = True
        self._res = ResourceList()
        self._vaos: dict[int, moderngl.VertexArray] = {}
        self._textures: dict[int, moderngl.Texture] = {}
        self.ibo = self._res.add(ctx.buffer(np.ascontiguousarray(mesh.faces, np.uint32).tobytes()))
        self.vbo = self._res.add(ctx.buffer(reserve=mesh.vertex_count * _STRIDE * 4))
        self.dynamic_cube: moderngl.TextureCube | None = None
        for _, _, m in self.parts:
            _check_uvs(m, mesh)
            for t in m.textures.values():
                self._texture(t)
        self.set_ao(ao)

    def _texture(self, t: MaterialTexture) -> moderngl.Texture:
        """The GPU copy of a material texture (made once): float32 texels, trilinear, mipmapped."""
        tex = self._textures.get(id(t))
        if tex is None:
            h, w, c = t.pixels.shape
            tex = self._res.add(self.ctx.texture((w, h), c, np.ascontiguousarray(t.pixels).tobytes(), dtype="f4"))
            tex.build_mipmaps()
            tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = bool(t.repeat)
            self._textures[id(t)] = tex
        return tex

    def set_material(self, material: Material, part: int = 0) -> None:
        """Draw part ``part`` (the whole mesh when it has one) with ``material`` (the preview's panel edits it)."""
        if not isinstance(material, Material):
            raise RenderError(f"material must be a render.Material, got {type(material).__name__}")
        _check_uvs(material, self.mesh)
        for t in material.textures.values():
            self._texture(t)
        parts = list(self.parts)
        first, count, _ = parts[part]
        parts[part] = (first, count, material)
        self.parts = tuple(parts)
        self.material = self.parts[0][2]

    @property
    def has_specular(self) -> bool:
        """Whether any part reflects specularly (its reflections need the environment)."""
        return any(m.has_specular for _, _, m in self.parts)

    def vertex_diffuse_color(self) -> np.ndarray:
        """(V, 3) the diffuse reflectance ``c (1 − m)(1 − specular)`` at each vertex, base-colour textures
        sampled at the vertices (nearest texel): the object's colour in the CPU bounce terms."""
        mesh = self.mesh
        base = mesh.vertex_base_color(self.parts)
        out = np.empty((mesh.vertex_count, 3))
        for first, count, m in self.parts:
            used = np.unique(mesh.faces[first: first + count])
            out[used] = m.diffuse_color(base[used], np.full(used.size, m.metallic))
        return out

    def set_ao(self, ao) -> None:
        """Attach an AO bake (or None) and refresh the vertex buffer."""
        mesh = self.mesh
        v = np.zeros((mesh.vertex_count, _STRIDE), np.float32)
        v[:, 0:3] = mesh.positions
        v[:, 3:6] = mesh.normals
        v[:, 6] = 1.0
        v[:, 7:10] = mesh.normals
        if ao is not None:
            if ao.vertex_ao.shape[0] != mesh.vertex_count:
                raise RenderError(f"AO bake has {ao.vertex_ao.shape[0]} vertices, mesh {mesh.vertex_count}")
            v[:, 6] = ao.vertex_ao
            v[:, 7:10] = ao.bent_normals
            v[:, 10:19] = ao.vertex_transfer[:, :9]
        if mesh.uvs is not None:
            v[:, 19:21] = mesh.uvs
        v[:, 21:24] = mesh.colors if mesh.colors is not None else 1.0
        if mesh.tangents is not None:
            v[:, 24:28] = mesh.tangents
        if mesh.uvs1 is not None:
            v[:, 28:30] = mesh.uvs1
        self.ao = ao
        self.vbo.write(v.tobytes())

    @property
    def centre(self) -> np.ndarray:
        return (self.model @ np.append(self.mesh.centre, 1.0))[:3]

    def vertex_array(self, program: moderngl.Program) -> moderngl.VertexArray:
        key = program.glo
        vao = self._vaos.get(key)
        if vao is None:
            fmt, names = [], []
            for name, n in _LAYOUT:
                if name in program:
                    fmt.append(f"{n}f")
                    names.append(name)
                else:
                    fmt.append(f"{4 * n}x")
            vao = self._res.add(self.ctx.vertex_array(program, [(self.vbo, " ".join(fmt), *names)], self.ibo))
            self._vaos[key] = vao
        return vao

    def release(self) -> None:
        self._vaos.clear()
        self._textures.clear()
        if self.dynamic_cube is not None:
            self.dynamic_cube.release()
            self.dynamic_cube = None
        self._res.release()


class GroundPlane(Releasable):
    """The square ``|x|, |z| ≤ half_size`` of the plane y = 0 with a diffuse ``albedo``.

    Contact shadows come from an AO bake's plane texture (``set_ao``); when the baked object slides
    along the plane, set ``ao_offset = (dx, dz)`` (its translation since the bake) and the shadow
    follows it."""

    def __init__(self, ctx: moderngl.Context, half_size: float = 3.0, albedo=(0.5, 0.5, 0.5)):
        self.ctx = ctx
        self.half_size = float(half_size)
        self.albedo = tuple(float(a) for a in np.broadcast_to(np.asarray(albedo, float), (3,)))
        self.visible = True
        self._res = ResourceList()
        quad = np.array([[-1, -1], [1, -1], [-1, 1], [1, 1]], np.float32)
        self.vbo = self._res.add(ctx.buffer(quad.tobytes()))
        self._vaos: dict[int, moderngl.VertexArray] = {}
        one = np.ones((1, 1), np.float32)
        self.ao_texture = self._res.add(ctx.texture((1, 1), 1, one.tobytes(), dtype="f4"))
        self.ao_extent = 1.0
        self.ao_offset = (0.0, 0.0)  # (x, z) translation of the baked object since the bake
        self.transfer_textures: list[moderngl.Texture] = []
        self.ao = None

    def set_ao(self, ao) -> None:
        """Use the plane AO texture and transfer of an AO bake (None: no contact shadows)."""
        self.ao_texture.release()
        for t in self.transfer_textures:
            t.release()
        self.transfer_textures = []
        self.ao = ao
        if ao is None:
            self.ao_texture = self.ctx.texture((1, 1), 1, np.ones(1, np.float32).tobytes(), dtype="f4")
            self.ao_extent = 1.0
            return
        r = ao.plane_ao.shape[0]
        self.ao_texture = self.ctx.texture((r, r), 1, np.ascontiguousarray(ao.plane_ao, np.float32).tobytes(), dtype="f4")
        self.ao_extent = float(ao.plane_extent)
        for i in range(3):
            part = np.ascontiguousarray(ao.plane_transfer[..., 3 * i:3 * i + 3], np.float32)
            self.transfer_textures.append(self.ctx.texture((r, r), 3, part.tobytes(), dtype="f4"))
        for t in [self.ao_texture, *self.transfer_textures]:
            t.filter = (moderngl.LINEAR, moderngl.LINEAR)
            t.repeat_x = t.repeat_y = False

    def vertex_array(self, program: moderngl.Program) -> moderngl.VertexArray:
        vao = self._vaos.get(program.glo)
        if vao is None:
            vao = self._res.add(self.ctx.vertex_array(program, [(self.vbo, "2f", "in_xz")]))
            self._vaos[program.glo] = vao
        return vao

    def release(self) -> None:
        self._vaos.clear()
        self.ao_texture.release()
        for t in self.transfer_textures:
            t.release()
        self.transfer_textures = []
        self._res.release()


@dataclasses.dataclass
class Frame:
    """One rendered frame: ``image`` uint8 sRGB (H, W, 3), ``hdr`` float32 linear RGBA (H, W, 4) before the
    post chain (alpha: object coverage), ``timings_ms`` per stage."""

    image: np.ndarray
    hdr: np.ndarray | None
    timings_ms: dict[str, float]


class Renderer(Releasable):
    """Draws objects and a ground plane under an :class:`~render.environment.Environment`.

    ``renderer.add_object(mesh, material, ao=bake)``, ``renderer.set_plane(...)``, then
    ``render_hdr(camera, (W, H))`` for the linear scene, or ``render(...)`` for the whole chain.
    A camera is anything with ``view()`` (4×4 world → eye), ``projection(aspect)`` and ``eye``
    (:class:`~render.mesh.OrbitCamera` is one; a photograph's calibrated pose can be another).
    """

    def __init__(self, ctx: moderngl.Context, environment: Environment, *, timer: str | None = "gpu"):
        self.ctx = ctx
        self.environment = environment
        self.objects: list[SceneObject] = []
        self.plane: GroundPlane | None = None
        self.timer = StageTimer(ctx, timer)
        self._targets: dict[tuple, tuple] = {}
        self._posts: dict[tuple, PostChain] = {}
        self._res = ResourceList()
        self._ground: tuple | None = None  # (environment, without sun, GroundLighting)
        self._shadow = None  # render.shadow.ShadowMap, made on first use
        self._ground_sh: dict[int, tuple] = {}  # id(object) -> (key, L' radiance, E' irradiance)
        self._bounce: tuple | None = None  # (key, L̄(x) grid (R, R, 3) float32, AO + L̄ texture): plane_bounce
        self._diffuse: DiffuseModel | None = None  # a fitted lighting model in place of the probe's SH
        self._skybox = load_program(ctx, "skybox")
        self._skybox_vao = self._res.add(ctx.vertex_array(self._skybox, []))

    # -- scene -----------------------------------------------------------------------------

    def add_object(self, mesh: Mesh, material: Material | None = None, *, model=None, ao=None) -> SceneObject:
        """Add ``mesh`` drawn with ``material`` (None: the mesh's own materials, else ``Material()``)."""
        obj = SceneObject(self.ctx, mesh, material, model, ao)
        self.objects.append(obj)
        return obj

    def set_plane(self, half_size: float | None = 3.0, albedo=(0.5, 0.5, 0.5), ao=None) -> GroundPlane | None:
        """A ground plane y = 0 (``half_size=None`` removes it)."""
        if self.plane is not None:
            self.plane.release()
            self.plane = None
        if half_size is not None:
            self.plane = GroundPlane(self.ctx, half_size, albedo)
            self.plane.set_ao(ao)
        return self.plane

    def set_diffuse_lighting(self, fit) -> None:
        """Light the diffuse terms with a fitted model (:class:`fitting.LightingFit`, e.g.
        ``fitting.load_lighting("light.json")``) instead of the probe's own SH; None restores the probe.

        Every family :func:`fitting.fit_lighting` returns is drawn by its own shader code
        (``shaders/_model.glsl``): SH of order ≤ 8 with up to 4 directional lights, ZH3, the ambient cube
        and spherical Gaussians, ``E(n)`` at the (bent) normal times the AO, as the probe's SH is. The model
        is the whole diffuse lighting: it holds the probe's sun, so the environment's sun is not drawn
        again; the model's own lights (up to 4) are, with ``sun_shadows`` (default on), each a disk light
        of its measured angular radius with its own soft shadow map on the objects and the plane (the sun's PCSS, :mod:`render.shadow`), and without it part of
        the irradiance under the AO. The ground-aware SH, PRT and the plane bounce, which need the probe's
        radiance, are off; the plane gets the model's ``E(+Y)``. The sky stays the environment's. With the
        lights drawn shadowed, a specular object reflects the probe without them (each light's disk taken
        out: :meth:`render.environment.Environment.specular_without`) and gets each light's GGX highlight,
        carrying what was taken out round it, under that light's own shadow, as beside the environment's
        own sun: a metal in a light's shadow does not mirror it. Unshadowed, the reflections are the
        whole probe's.
        """
        if self._diffuse is not None:
            self._diffuse.release()
        self._diffuse = None if fit is None else DiffuseModel(self.ctx, fit)

    # -- targets ---------------------------------------------------------------------------

    def _target(self, size: tuple[int, int]):
        key = tuple(size)
        t = self._targets.get(key)
        if t is None:
            color = self.ctx.texture(key, 4, dtype="f2")
            depth = self.ctx.depth_renderbuffer(key)
            fbo = self.ctx.framebuffer([color], depth)
            t = self._targets[key] = (color, depth, fbo)
        return t

    # -- drawing ---------------------------------------------------------------------------

    def _draw_scene(self, fbo, view: np.ndarray, proj: np.ndarray, eye: np.ndarray, settings: RenderSettings, *,
                    objects=True, plane=True, background=True, exclude=None, aov: str | None = None,
                    env_override: dict | None = None) -> None:
        ctx = self.ctx
        env = self.environment
        sun = self.active_sun(settings) if aov is None else None
        bounce = None
        sun_mask = None
        if plane and objects and aov is None and self.plane is not None and self.plane.visible:
            # before the target is bound and before this pass's shadow map (it may read the sun's shadow back)
            caster = self.plane_bounce_caster()
            if caster is not None and caster is not exclude and self.plane_bounce(settings) is not None:
                bounce = self._bounce[2]
        if sun is not None:
            if objects and settings.ibl:
                # the objects' ground-aware SH first: it reads the sun's shadow of every object back on the CPU
                # (may draw the map), so it must not run once this pass's target is bound
                for obj in self._casters(True, exclude):
                    self.object_lighting(obj, settings)
            # the sun's depth pass (before the target is bound): the objects this pass draws cast
            self.shadow_map(settings).update(self._casters(objects, exclude), sun.direction)
            if objects and settings.ibl and any(o.visible and o.has_specular for o in self.objects):
                env.specular_remainder  # noqa: B018 -- made on first use, by its own passes: before the target is bound
            if plane and settings.plane_sun_mask and self._shadow.has_casters and self.plane is not None:
                sun_mask = self._shadow.plane_mask(sun)  # the plane's sun visibility, baked once per content
        model = self._diffuse if (settings.ibl and aov is None) else None
        shadowed = model is not None and bool(model.lights) and settings.sun_shadows
        if shadowed:  # each light's depth pass, before the target is bound
            model.update_shadows(self._casters(objects, exclude), settings.shadow_resolution)
            if objects and any(o.visible and o.has_specular for o in self.objects):
                model.specular_of(env)  # the reflections without the lights: made by its own passes, before the target is bound
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.disable(moderngl.BLEND | moderngl.CULL_FACE)
        ctx.enable(moderngl.DEPTH_TEST)
        view_proj = proj @ view
        sh_order = settings.sh_order
        lights = settings.lights if not aov else ()
        # the objects first, then the plane and the sky behind them: early depth tests skip what they hide
        if objects:
            for obj in self.objects:
                if not obj.visible or obj is exclude:
                    continue
                for first, count, m in obj.parts:
                    self._draw_part(obj, first, count, m, settings, view_proj, eye, sun, lights, aov)
        if plane and self.plane is not None and self.plane.visible:
            p = self.plane
            defines = {"LIGHT_COUNT": len(lights)}
            if settings.prt and p.ao is not None and settings.ibl and self._diffuse is None:
                defines["USE_PRT"] = 1
            if sun is not None:
                defines.update(USE_SUN=1, **shadow_defines())
                if sun_mask is not None:
                    defines["USE_SUN_MASK"] = 1
            if bounce is not None:
                defines["USE_BOUNCE"] = 1
            if shadowed:
                defines.update(SHADOWED_LIGHTS=len(model.lights), **shadow_defines())
            if aov:
                defines["OUTPUT_NORMAL"] = 1
            prog = load_program(ctx, "plane", defines)
            self._set(prog, "u_view_proj", mat_bytes(view_proj))
            self._set(prog, "u_half_size", p.half_size)
            self._set(prog, "u_albedo", p.albedo)
            # the plane's contact shadows are the objects' (baked from them): no objects, no shadows
            self._set(prog, "u_ao_amount", 1.0 if settings.ao and p.ao is not None and objects else 0.0)
            self._set(prog, "u_env_scale", settings.env_scale if settings.ibl else 0.0)
            self._set(prog, "u_ao_extent", p.ao_extent)
            self._set(prog, "u_ao_offset", tuple(float(v) for v in p.ao_offset))
            # with the bounce, its texture holds the AO in r (the same values) and L̄(x) in gba: one fetch
            (bounce if bounce is not None else p.ao_texture).use(1)
            self._set(prog, "u_ao", 1)
            if not settings.ibl:
                sky = np.zeros(3)
            elif self._diffuse is not None:
                sky = self._diffuse.irradiance_up(shadowed)
            else:
                sky = env.irradiance_at((0.0, 1.0, 0.0), sh_order, without_sun=sun is not None)
            self._set(prog, "u_sky_irradiance", tuple(float(v) for v in sky))
            if sun is not None:
                self._shadow.set_uniforms(prog, 5, sun)
                if sun_mask is not None:
                    sun_mask.use(6)
                    self._set(prog, "u_sun_mask", 6)
            if "u_sh_radiance" in prog:
                prog["u_sh_radiance"].write(env.radiance_uniform(2, without_sun=sun is not None).tobytes())
                for i, t in enumerate(p.transfer_textures):
                    t.use(2 + i)
                    self._set(prog, f"u_transfer{i}", 2 + i)
            if shadowed:
                model.set_uniforms(prog, self._set, _MATERIAL_TEXTURE_UNIT - 1, shadowed=True)
            if lights:
                self._write_lights(prog, lights)
            p.vertex_array(prog).render(moderngl.TRIANGLE_STRIP)
        if background and aov is None:
            # last, at the far plane behind a depth test: only the pixels nothing covers run the sky's lookup
            ctx.depth_func = "<="
            rot = view.copy()
            rot[:3, 3] = 0.0
            inv = np.linalg.inv(proj @ rot)
            skybox, vao = self._skybox, self._skybox_vao
            if env.encoding:  # an encoded sky: the decoding variant (its own vertex array, made once)
                skybox = load_program(ctx, "skybox", {"ENV_ENCODING": env.encoding})
                vao = self._targets.get(("skybox_vao", skybox.glo))
                if vao is None:
                    vao = self._targets[("skybox_vao", skybox.glo)] = ctx.vertex_array(skybox, [])
            env.cube.use(0)
            self._set(skybox, "u_env", 0)
            self._set(skybox, "u_env_rgbm_range", env.rgbm_range)
            skybox["u_inv_view_proj_rot"].write(mat_bytes(inv))
            skybox["u_env_scale"].value = settings.env_scale
            vao.render(moderngl.TRIANGLES, vertices=3)
            ctx.depth_func = "<"

    def _draw_part(self, obj: SceneObject, first: int, count: int, m: Material, settings: RenderSettings,
                   view_proj, eye, sun, lights, aov) -> None:
        """Faces first … first + count − 1 of ``obj`` with material ``m`` (one draw call)."""
        ctx, env, sh_order = self.ctx, self.environment, settings.sh_order
        defines = {"LIGHT_COUNT": len(lights)}
        model = self._diffuse if settings.ibl else None
        shadowed = model is not None and bool(model.lights) and settings.sun_shadows and not aov
        light_specular = None  # (chain, removed irradiance): the model's lights as highlights, for a specular part
        if settings.ibl:
            defines["USE_IBL"] = 1
            defines.update(_sh_defines(sh_order) if model is None else model.defines_for(shadowed))
            if m.has_specular:
                defines["USE_SPECULAR"] = 1
                dynamic = obj.dynamic_cube is not None and settings.dynamic_env
                if env.encoding and not dynamic:
                    defines["ENV_ENCODING"] = env.encoding  # the dynamic cube is always float
                if dynamic:
                    defines["NO_SUN_SPECULAR"] = 1  # the dynamic cube's sky has the sun in it
                if shadowed and not dynamic:
                    light_specular = model.specular_of(env)
                    defines["MODEL_LIGHT_SPECULAR"] = 1
            if obj.ao is not None:
                if settings.prt and model is None:
                    defines["USE_PRT"] = 1
                elif settings.bent_normals:
                    defines["USE_BENT_NORMALS"] = 1
            if sun is not None:
                defines.update(USE_SUN=1, **shadow_defines())
        textures = m.textures
        for field, uniform in TEXTURE_FIELDS.items():
            if uniform in textures:
                defines["USE_" + uniform[2:].upper()] = 1  # u_base_color_map -> USE_BASE_COLOR_MAP
                if m.uses_second_uv_set(field):
                    defines[uniform[2:].upper() + "_UV1"] = 1  # -> BASE_COLOR_MAP_UV1
        if aov:
            defines["OUTPUT_NORMAL"] = 1
        prog = load_program(ctx, "scene", defines)
        normal_matrix = np.linalg.inv(obj.model[:3, :3]).T
        self._set(prog, "u_model", mat_bytes(obj.model))
        self._set(prog, "u_normal_matrix", mat_bytes(normal_matrix))
        self._set(prog, "u_view_proj", mat_bytes(view_proj))
        self._set(prog, "u_eye", tuple(float(x) for x in eye))
        self._set(prog, "u_albedo", tuple(float(a) for a in m.albedo))
        self._set(prog, "u_specular", float(m.specular))
        self._set(prog, "u_metallic", float(m.metallic))
        self._set(prog, "u_roughness", float(m.roughness))
        self._set(prog, "u_emissive", tuple(float(a) for a in m.emissive))
        self._set(prog, "u_normal_scale", float(m.normal_scale))
        self._set(prog, "u_occlusion_strength", float(m.occlusion_strength))
        self._set(prog, "u_ao_amount", 1.0 if settings.ao and obj.ao is not None else 0.0)
        self._set(prog, "u_env_scale", settings.env_scale)
        self._set(prog, "u_shininess", float(m.shininess))
        if model is not None:
            model.set_uniforms(prog, self._set, _MATERIAL_TEXTURE_UNIT - 1, shadowed)
        elif "u_sh" in prog or "u_sh_radiance" in prog:
            radiance, irradiance = self.object_lighting(obj, settings)
            if "u_sh" in prog:
                prog["u_sh"].write(irradiance[: (sh_order + 1) ** 2].astype("f4").tobytes())
            if "u_sh_radiance" in prog:
                prog["u_sh_radiance"].write(radiance[:9].astype("f4").tobytes())
        if light_specular is not None and "u_light_specular" in prog:
            # each of the model's lights: its highlight under its shadow, beside the probe without them
            prog["u_light_specular"].write(np.asarray(light_specular[1], "f4").tobytes())
        if "u_env_specular" in prog:
            # beside the sun (or the model's lights) drawn as lights, the reflections are the probe's without them
            cube = env.specular_remainder if sun is not None else env.specular
            if light_specular is not None:
                cube = light_specular[0]
            max_lod = float(env.levels - 1)
            if obj.dynamic_cube is not None and settings.dynamic_env:
                cube = obj.dynamic_cube
                max_lod = float(int(math.log2(cube.size[0])))
            cube.use(1)
            self._set(prog, "u_env_specular", 1)
            self._set(prog, "u_specular_max_lod", max_lod)
            self._set(prog, "u_env_rgbm_range", env.rgbm_range)
            env.brdf_lut.use(2)
            self._set(prog, "u_brdf_lut", 2)
        if sun is not None:
            self._shadow.set_uniforms(prog, 5, sun)
        for unit, (uniform, texture) in enumerate(textures.items(), start=_MATERIAL_TEXTURE_UNIT):
            obj._texture(texture).use(unit)
            self._set(prog, uniform, unit)
        if lights:
            self._write_lights(prog, lights)
        obj.vertex_array(prog).render(moderngl.TRIANGLES, vertices=3 * count, first=3 * first)

    def uses_local_ground(self, obj: SceneObject, settings: RenderSettings) -> bool:
        """Whether ``obj`` is lit by the ground-aware SH under ``settings`` (see :class:`RenderSettings`)."""
        p = self.plane
        if not (settings.local_ground and settings.ibl and p is not None and p.visible) or self._diffuse is not None:
            return False
        if obj.ao is not None and obj.ao.settings.ground and (settings.ao or settings.prt):
            return False  # its bake already has the ground occluding: the old model, consistently
        return bool(obj.centre[1] > 0.0)

    def active_sun(self, settings: RenderSettings):
        """The environment's sun (:class:`render.sun.Sun`) when ``settings`` draw it as a shadowed light, else None
        (and None under a fitted diffuse model, which holds the sun: :meth:`set_diffuse_lighting`)."""
        if self._diffuse is not None:
            return None
        sun = getattr(self.environment, "sun", None)
        return sun if (settings.sun_shadows and settings.ibl and sun is not None) else None

    def shadow_map(self, settings: RenderSettings):
        """The sun's :class:`render.shadow.ShadowMap` at ``settings.shadow_resolution`` (made on first use)."""
        from .shadow import ShadowMap

        if self._shadow is None or self._shadow.resolution != settings.shadow_resolution:
            if self._shadow is not None:
                self._shadow.release()
            self._shadow = ShadowMap(self.ctx, settings.shadow_resolution)
        return self._shadow

    def _casters(self, objects: bool = True, exclude=None) -> list:
        return [o for o in self.objects if o.visible and o is not exclude] if objects else []

    def sun_visibility(self, points, normals, settings: RenderSettings) -> np.ndarray:
        """The sun's lit fraction (M,) at world ``points`` (M, 3) with ``normals`` (M, 3), every visible
        object casting (the CPU twin of the shaders' lookup); ones without an active sun."""
        sun = self.active_sun(settings)
        points = np.asarray(points, np.float64).reshape(-1, 3)
        if sun is None:
            return np.ones(points.shape[0])
        shadow = self.shadow_map(settings)
        shadow.update(self._casters(), sun.direction)
        return shadow.visibility(points, normals, sun.angular_radius, sun.direction)

    def vertex_sun_irradiance(self, obj: SceneObject, settings: RenderSettings) -> np.ndarray:
        """(V, 3): the sun's irradiance ``E_sun max(n·l, 0) V`` at each vertex of ``obj`` (world normals,
        shadowed by every visible object); zeros without an active sun."""
        sun = self.active_sun(settings)
        n = obj.mesh.normals.astype(np.float64) @ np.linalg.inv(obj.model[:3, :3])  # (M⁻ᵀ n)ᵀ = nᵀ M⁻¹
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        if sun is None:
            return np.zeros((n.shape[0], 3))
        p = (np.c_[obj.mesh.positions.astype(np.float64), np.ones(n.shape[0])] @ obj.model.T)[:, :3]
        e = sun.irradiance_at(n)
        lit = e[:, 0] + e[:, 1] + e[:, 2] > 0
        vis = np.zeros(n.shape[0])
        vis[lit] = self.sun_visibility(p[lit], n[lit], settings)
        return e * vis[:, None]

    def object_lighting(self, obj: SceneObject, settings: RenderSettings) -> tuple[np.ndarray, np.ndarray]:
        """The SH lighting ``obj`` is drawn with: radiance ``L_k`` and irradiance ``E_k`` coefficients,
        ((MAX_SH_ORDER+1)², 3) float64 each (the environment's own, or the ground-aware ones; of the
        probe without its sun when the sun is drawn as a light, :meth:`active_sun`)."""
        env = self.environment
        sun = self.active_sun(settings)
        if not self.uses_local_ground(obj, settings):
            return env.diffuse_sh(sun is not None)
        from .ground import GroundLighting, plane_radiance_function

        if self._ground is None or self._ground[0] is not env or self._ground[1] != (sun is not None):
            faces = env.remainder_cube_faces if sun is not None else env.cube_faces
            self._ground = (env, sun is not None, GroundLighting(faces, env.diffuse_sh(sun is not None)[0]))
            self._ground_sh.clear()
        p = self.plane
        sky = env.irradiance_at((0.0, 1.0, 0.0), settings.sh_order, without_sun=sun is not None)
        shadows = settings.local_ground_shadows and settings.ao and p.ao is not None
        prt = shadows and settings.prt
        casters = self._casters() if sun is not None else []
        key = (tuple(np.round(obj.centre, 9)), p.half_size, p.albedo, tuple(float(v) for v in sky),
               p.ao if shadows else None, tuple(float(v) for v in p.ao_offset) if shadows else None, prt,
               settings.local_ground_bleeding, obj.parts, obj.model.tobytes(), obj.ao,  # bakes compare by identity
               sun.key() if sun is not None else None, settings.shadow_resolution if sun is not None else None,
               tuple((id(o.mesh), o.model.tobytes(), o.ao) for o in casters))
        cached = self._ground_sh.get(id(obj))
        if cached is not None and cached[0] == key:
            return cached[1], cached[2]
        kw = dict(ao=p.ao if shadows else None, ao_offset=p.ao_offset,
                  prt_radiance=env.diffuse_sh(sun is not None)[0][:9] if prt else None)
        if sun is not None:
            # the plane's sun term with the objects' soft shadow at each hit point (the plane as drawn)
            kw.update(sun_irradiance=sun.irradiance * max(float(sun.direction[1]), 0.0),
                      sun_visibility=lambda pts: self.sun_visibility(pts, np.tile([0.0, 1.0, 0.0], (len(pts), 1)),
                                                                     settings))
        ground = self._ground[2]
        coeffs = ground.coefficients(obj.centre, p.half_size, plane_radiance_function(p.albedo, sky, **kw))
        irradiance = _adapters.irradiance_sh(coeffs)
        # the plane's contact shadow is this object's when it was baked with it, or when it is the only baked one
        casts = obj.ao is p.ao or (obj.ao is not None
                                   and [o for o in self.objects if o.visible and o.ao is not None] == [obj])
        if shadows and settings.local_ground_bleeding and casts:
            # one fixed-point step: the object, lit by its shadowed ground, bounces light into that shadow
            exit_radiance = _mean_downward_exit_radiance(obj, irradiance, settings.sh_order,
                                                         self.vertex_sun_irradiance(obj, settings))
            coeffs = ground.coefficients(obj.centre, p.half_size, plane_radiance_function(
                p.albedo, sky, occluder_radiance=exit_radiance, **kw))
            irradiance = _adapters.irradiance_sh(coeffs)
        self._ground_sh[id(obj)] = (key, coeffs, irradiance)
        return coeffs, irradiance

    def plane_bounce_caster(self) -> SceneObject | None:
        """The object whose contact shadow the plane draws: the one baked with the plane's bake, else the only
        visible object with a bake (None: no plane bake, or no single such object)."""
        p = self.plane
        if p is None or p.ao is None:
            return None
        visible = [o for o in self.objects if o.visible]
        same = [o for o in visible if o.ao is p.ao]
        if same:
            return same[0]
        baked = [o for o in visible if o.ao is not None]
        return baked[0] if len(baked) == 1 else None

    def plane_bounce(self, settings: RenderSettings) -> np.ndarray | None:
        """L̄(x) (R, R, 3) float32: the exit radiance of the object casting the plane's contact shadow
        (:meth:`plane_bounce_caster`) as seen from each texel centre x of the plane's AO bake (row i: z_i,
        column j: x_j, shifted by ``ao_offset``); None when ``settings`` draw no bounce
        (``plane_bounce``, ``ao``, ``ibl`` off, no plane bake or no caster).

        The plane shader adds ``ρ_p (1 − A_p(x)) L̄(x)`` (:meth:`plane_bounce_at` is its CPU twin): the
        object hides the fraction 1 − A_p(x) of x's cosine-weighted hemisphere (the baked plane AO), so it
        gives x the irradiance ``E_bounce = π (1 − A_p) L̄`` if it sends the radiance L̄ towards x, and the
        Lambertian plane reflects ρ_p/π of it ("AO with bleeding"; the object as a diffuse emitter, one
        bounce). L̄(x) is not one number for the object: it is the mean of the vertices' exit radiance L_v
        weighted by the cosine-weighted solid angle each vertex patch subtends at x, unoccluded,

            L̄(x) = Σ_v w_v L_v / Σ_v w_v,    w_v = a_v max(d_y, 0) max(−n_v·d, 0) / |d|⁴,   d = p_v − x

        (a_v a third of the areas of the faces round v, n_v its normal; the form factor of a small patch to
        a point, Cohen & Greenberg 1985), so the plane on the sunlit side gets the sunlit faces' light and
        the sun's shadow side the shadowed faces'. The magnitude stays the bake's 1 − A_p (exact
        occlusion); only the weights ignore the object's self-occlusion. L_v is the object's diffuse
        shading as the scene shader draws it at env_scale 1: ρ(1 − F0)/π · max(E(n_v), 0) · AO_v (the
        bent normal under ``bent_normals``), or ρ(1 − F0) · max(Σ_k T_k L_k, 0) under ``prt``, plus the
        shadowed sun ρ(1 − F0)/π · E_sun max(n·l, 0) V where the sun is a light. Analytic lights and the
        specular lobe are left out. Computed on the CPU when the object, its lighting or the light change
        (cached, as the ground-aware SH), never per frame."""
        if self._diffuse is not None:
            return None  # the bounce is the probe's SH lit object's: off under a fitted model
        p = self.plane
        if not (settings.plane_bounce and settings.ao and settings.ibl and p is not None and p.ao is not None):
            return None
        obj = self.plane_bounce_caster()
        if obj is None:
            return None
        radiance, irradiance = self.object_lighting(obj, settings)
        sun = self.active_sun(settings)
        prt = settings.prt and obj.ao is not None
        order = settings.sh_order
        key = (id(obj), id(obj.mesh), obj.model.tobytes(), obj.parts, obj.ao, p.ao,
               tuple(float(v) for v in p.ao_offset), order, prt, settings.bent_normals and obj.ao is not None,
               radiance[:9].tobytes() if prt else irradiance[: (order + 1) ** 2].tobytes(),
               sun.key() if sun is not None else None, settings.shadow_resolution if sun is not None else None,
               tuple((id(o.mesh), o.model.tobytes(), o.ao) for o in self._casters()) if sun is not None else None)
        if self._bounce is not None and self._bounce[0] == key:
            return self._bounce[1]
        k = obj.vertex_diffuse_color()  # (V, 3): ρ(1 − F0) at each vertex, textures sampled there
        inv = np.linalg.inv(obj.model[:3, :3])
        n = obj.mesh.normals.astype(np.float64) @ inv  # (M⁻ᵀ n)ᵀ = nᵀ M⁻¹
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        if prt:
            t = obj.ao.vertex_transfer[:, :9].astype(np.float64)
            shade = k * np.maximum(t @ radiance[:9], 0.0)
        else:
            nd = n
            if settings.bent_normals and obj.ao is not None:
                nd = obj.ao.bent_normals.astype(np.float64) @ inv
                nd /= np.maximum(np.linalg.norm(nd, axis=1, keepdims=True), 1e-12)
            e = np.maximum(_adapters.sh_basis(nd, order) @ irradiance[: (order + 1) ** 2], 0.0)
            ao = obj.ao.vertex_ao.astype(np.float64) if obj.ao is not None else np.ones(n.shape[0])
            shade = k / math.pi * e * ao[:, None]
        if sun is not None:
            shade = shade + k / math.pi * self.vertex_sun_irradiance(obj, settings)
        positions = (np.c_[obj.mesh.positions.astype(np.float64), np.ones(n.shape[0])] @ obj.model.T)[:, :3]
        r = p.ao.plane_ao.shape[0]
        e = float(p.ao.plane_extent)
        c = -e + (np.arange(r) + 0.5) * 2.0 * e / r
        gx, gz = np.meshgrid(c + float(p.ao_offset[0]), c + float(p.ao_offset[1]))  # row i: z_i
        grid = _seen_exit_radiance(positions, n, _vertex_areas(positions, obj.mesh.faces), shade,
                                   gx.ravel(), gz.ravel()).reshape(r, r, 3).astype(np.float32)
        if self._bounce is not None:
            self._bounce[2].release()
        # the plane's AO in r (bitwise the AO texture's values) and L̄(x) in gba: the shader's one fetch
        packed = np.concatenate([p.ao.plane_ao.astype(np.float32)[..., None], grid], -1)
        tex = self.ctx.texture((r, r), 4, np.ascontiguousarray(packed).tobytes(), dtype="f4")
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        tex.repeat_x = tex.repeat_y = False
        self._bounce = (key, grid, tex)
        return grid

    def plane_bounce_at(self, points, settings: RenderSettings) -> np.ndarray:
        """(M, 3): the exit radiance ``ρ_p (1 − A_p(x)) L̄(x)`` the plane shader adds at world ``points``
        (M, 3) on y = 0 (:meth:`plane_bounce`; both textures bilinear as GL samples them, zero outside
        the baked square or when no bounce is drawn), at env_scale 1 (the shader then scales it)."""
        from .ground import _bilinear

        points = np.asarray(points, np.float64).reshape(-1, 3)
        out = np.zeros((points.shape[0], 3))
        grid = self.plane_bounce(settings)
        if grid is None or points.shape[0] == 0:
            return out
        p = self.plane
        r = grid.shape[0]
        e = float(p.ao.plane_extent)
        u = ((points[:, 0] - p.ao_offset[0]) / e) * 0.5 + 0.5
        v = ((points[:, 2] - p.ao_offset[1]) / e) * 0.5 + 0.5
        inside = (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
        if np.any(inside):
            row, col = v[inside] * r - 0.5, u[inside] * r - 0.5
            a = _bilinear(p.ao.plane_ao[..., None], row, col)[:, 0]
            out[inside] = np.asarray(p.albedo)[None, :] * (1.0 - a)[:, None] * _bilinear(grid, row, col)
        return out

    @staticmethod
    def _write_lights(prog, lights) -> None:
        pos = np.stack([l.packed()[0] for l in lights])
        rad = np.stack([l.packed()[1] for l in lights])
        if "u_light_position" in prog:
            prog["u_light_position"].write(pos.astype("f4").tobytes())
        if "u_light_radiance" in prog:
            prog["u_light_radiance"].write(rad.astype("f4").tobytes())

    @staticmethod
    def _set(prog, name, value):
        if name not in prog:
            return
        if isinstance(value, bytes):
            prog[name].write(value)
        else:
            prog[name].value = value

    # -- dynamic environment maps -----------------------------------------------------------

    _CUBE_VIEWS = (((1, 0, 0), (0, -1, 0)), ((-1, 0, 0), (0, -1, 0)), ((0, 1, 0), (0, 0, 1)),
                   ((0, -1, 0), (0, 0, -1)), ((0, 0, 1), (0, -1, 0)), ((0, 0, -1), (0, -1, 0)))

    def update_dynamic_environment(self, obj: SceneObject, settings: RenderSettings) -> None:
        """Render the local scene (background, plane, the other objects) into ``obj``'s reflection cube from
        its centre, then box-filter its mips (roughness r reads mip r·log2(size): a cheap stand-in for the
        GGX prefilter, which is too slow per frame on a software rasteriser)."""
        ctx = self.ctx
        size = settings.dynamic_env_size
        if obj.dynamic_cube is None or obj.dynamic_cube.size[0] != size:
            if obj.dynamic_cube is not None:
                obj.dynamic_cube.release()
            obj.dynamic_cube = ctx.texture_cube((size, size), 4, dtype="f2")
            obj.dynamic_cube.build_mipmaps()
            obj.dynamic_cube.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        depth = ctx.depth_renderbuffer((size, size))
        centre = obj.centre
        proj = perspective(90.0, 1.0, 0.01, 100.0)
        flat = dataclasses.replace(settings, dynamic_env=False, lights=settings.lights)
        for face, (forward, up) in enumerate(self._CUBE_VIEWS):
            fbo = attach_cube_face(ctx, obj.dynamic_cube, face, 0, depth=depth)
            view = look_at(centre, centre + np.asarray(forward, float), up)
            self._draw_scene(fbo, view, proj, centre, flat, exclude=obj)
            release_cube_face_target(fbo)
        depth.release()
        obj.dynamic_cube.build_mipmaps()

    # -- frames ------------------------------------------------------------------------------

    def render_hdr_texture(self, camera: OrbitCamera, size: tuple[int, int], settings: RenderSettings = RenderSettings(),
                           *, objects=True, plane=True, background=True, aov: str | None = None) -> moderngl.Texture:
        """Render the linear scene into the RGBA16F target of ``size`` (supersampled, resolved); return it."""
        w, h = _check_size(size)
        k = settings.supersample
        timer = self.timer
        if settings.dynamic_env and objects and aov is None:
            with timer.stage("dynamic_env"):
                for obj in self.objects:
                    if obj.visible and obj.has_specular:
                        self.update_dynamic_environment(obj, settings)
        with timer.stage("scene"):
            color, _, fbo = self._target((w * k, h * k))
            self._draw_scene(fbo, camera.view(), camera.projection(w / h), camera.eye, settings,
                             objects=objects, plane=plane, background=background, aov=aov)
        if k == 1:
            return color
        with timer.stage("resolve"):
            out, _, out_fbo = self._target((w, h))
            prog = load_program(self.ctx, "resolve", {"FACTOR": k})
            vao = self._resolve_vao(prog)
            out_fbo.use()
            self.ctx.disable(moderngl.DEPTH_TEST)
            color.use(0)
            prog["u_source"].value = 0
            vao.render(moderngl.TRIANGLES, vertices=3)
        return out

    def _resolve_vao(self, prog):
        key = ("resolve_vao", prog.glo)
        vao = self._targets.get(key)
        if vao is None:
            vao = self._targets[key] = self.ctx.vertex_array(prog, [])
        return vao

    def render_hdr(self, camera: OrbitCamera, size: tuple[int, int], settings: RenderSettings = RenderSettings(),
                   **passes) -> np.ndarray:
        """The linear scene as float32 (H, W, 4), row 0 at the top; alpha is 1 on objects, 0 elsewhere.

        ``objects``, ``plane``, ``background`` (bools) choose what the pass draws; ``aov="normal"``
        writes world normals instead of radiance."""
        tex = self.render_hdr_texture(camera, size, settings, **passes)
        return read_texture(tex)

    def render_passes(self, camera: OrbitCamera, size: tuple[int, int],
                      settings: RenderSettings = RenderSettings()) -> dict[str, np.ndarray]:
        """The linear passes differential rendering (Debevec 1998) composes, float32 (H, W, 3) each:

        ``full``: background, plane and objects; ``local_with``: plane and objects without the
        background (0 where neither is seen); ``local_without``: the plane alone (the object's
        shadow and reflections absent); ``object_mask``: (H, W) coverage of the objects in [0, 1]
        (fractional at supersampled edges); ``plane_mask``: coverage of the plane.
        """
        full = self.render_hdr(camera, size, settings)
        with_obj = self.render_hdr(camera, size, settings, background=False)
        without = self.render_hdr(camera, size, settings, objects=False, background=False)
        plane_cov = self.render_hdr(camera, size, settings, objects=False, background=False, aov="normal")
        return {"full": full[..., :3], "local_with": with_obj[..., :3], "local_without": without[..., :3],
                "object_mask": full[..., 3], "plane_mask": np.clip(plane_cov[..., 1], 0.0, 1.0)}

    def render(self, camera: OrbitCamera, size: tuple[int, int], settings: RenderSettings = RenderSettings(),
               post: PostSettings = PostSettings(), *, read_hdr: bool = True, dt: float = 0.0, **passes) -> Frame:
        """The whole pipeline: scene → post chain → sRGB. Returns a :class:`Frame`."""
        self.timer.begin_frame()
        tex = self.render_hdr_texture(camera, size, settings, **passes)
        chain = self._post_chain(tuple(tex.size))
        chain.run(tex, post, dt=dt)
        image = chain.read_output()
        hdr = read_texture(tex) if read_hdr else None
        return Frame(image, hdr, self.timer.ms)

    def post_process(self, hdr: np.ndarray, post: PostSettings = PostSettings(), *, dt: float = 0.0) -> np.ndarray:
        """Run the post chain on a linear image (H, W, 3|4) made elsewhere (e.g. a composite); uint8 sRGB out."""
        hdr = np.asarray(hdr, np.float32)
        if hdr.ndim != 3 or hdr.shape[2] not in (3, 4):
            raise RenderError(f"post_process needs an (H, W, 3) linear image, got {hdr.shape}")
        if not np.all(np.isfinite(hdr)):
            raise RenderError("post_process: the image holds NaN/Inf; fix the composite first")
        h, w = hdr.shape[:2]
        rgba = np.ones((h, w, 4), np.float32)
        rgba[..., :3] = hdr[..., :3]
        tex = self.ctx.texture((w, h), 4, np.ascontiguousarray(rgba[::-1], np.float16).tobytes(), dtype="f2")
        try:
            self.timer.begin_frame()
            chain = self._post_chain((w, h))
            chain.run(tex, post, dt=dt)
            return chain.read_output()
        finally:
            tex.release()

    def _post_chain(self, size) -> PostChain:
        chain = self._posts.get(size)
        if chain is None:
            chain = self._posts[size] = PostChain(self.ctx, size, timer=self.timer)
        return chain

    def release(self) -> None:
        park_framebuffer(self.ctx)
        for obj in self.objects:
            obj.release()
        self.objects = []
        if self.plane is not None:
            self.plane.release()
            self.plane = None
        for chain in self._posts.values():
            chain.release()
        self._posts.clear()
        for value in self._targets.values():
            for obj in (value if isinstance(value, tuple) else (value,)):
                obj.release()
        self._targets.clear()
        if self._shadow is not None:
            self._shadow.release()
            self._shadow = None
        if self._bounce is not None:
            self._bounce[2].release()
            self._bounce = None
        if self._diffuse is not None:
            self._diffuse.release()
            self._diffuse = None
        self._res.release()


#: the most directional lights a fitted SH model may bring (``fitting.fit_lighting``'s ``max_lights`` is 3)
MAX_MODEL_LIGHTS = 4
#: the smallest angular radius a model's light is drawn with (a light extracted from one pixel is a point)
MIN_LIGHT_RADIUS = math.radians(0.25)
#: texture units of the model lights' shadow maps (0–2 environment, 5–6 the sun, 7 the SG table, 8–12 materials)
LIGHT_SHADOW_UNITS = (3, 4, 13, 14)


class DiffuseModel(Releasable):
    """A fitted lighting model (:class:`fitting.LightingFit`) as the scene shader's defines, uniforms and (SG)
    table texture: :meth:`Renderer.set_diffuse_lighting`."""

    def __init__(self, ctx: moderngl.Context, fit):
        from fitting import _sg

        self._table = None
        family = getattr(fit, "family", None)
        model = getattr(fit, "model", None)
        if family is None or not hasattr(fit, "irradiance_at"):
            raise RenderError(f"a diffuse lighting model must be a fitting.LightingFit, not {type(fit).__name__}")
        if np.shape(fit.irradiance)[-1] != 3:
            raise RenderError("the lighting model must be RGB (3 channels)")
        self.ctx = ctx
        up = np.array([[0.0, 1.0, 0.0]])
        self._irradiance_up = np.asarray(fit.irradiance_at(up), np.float64)[0]
        self.uniforms: dict[str, bytes] = {}
        lights = tuple(fit.lights)
        if len(lights) > MAX_MODEL_LIGHTS:
            raise RenderError(f"the lighting model has {len(lights)} lights; the renderer draws at most "
                              f"{MAX_MODEL_LIGHTS}")
        #: (direction, RGB irradiance, angular radius (rad)) of each light: its measured angular radius
        #: (``DirectionalLight.angular_radius``), or for a file without one the disk of the solid angle it
        #: was extracted from, Ω = 2π (1 − cos a); at least MIN_LIGHT_RADIUS
        self.lights = tuple((np.asarray(l.direction, np.float64), np.asarray(l.irradiance, np.float64),
                             max(MIN_LIGHT_RADIUS, float(getattr(l, "angular_radius", 0.0))
                                 or math.acos(max(-1.0, 1.0 - float(l.solid_angle) / (2 * math.pi)))))
                            for l in lights)
        self._lights_up = sum((e * max(float(d[1]), 0.0) for d, e, _ in self.lights), np.zeros(3))
        self.shadows: list = []  # render.shadow.ShadowMap per light, made on first use
        self.defines: dict = {"MODEL_LIGHTS": len(lights)}
        if model is None or model.family in ("sh1", "sh2"):
            coefficients = fit.irradiance if model is None else model.coefficients
            order = int(round(math.sqrt(len(coefficients)))) - 1
            if order > MAX_SH_ORDER:
                raise RenderError(f"the lighting model is SH of order {order}; the renderer draws orders up to "
                                  f"{MAX_SH_ORDER} (fit it with --max-order {MAX_SH_ORDER})")
            self.defines.update(_sh_defines(order), DIFFUSE_MODEL=0)
            self.uniforms["u_sh"] = np.asarray(coefficients, "f4").tobytes()
        elif model.family == "zh3":
            self.defines["DIFFUSE_MODEL"] = 1
            self.uniforms["u_lighting"] = np.asarray(model.coefficients, "f4").tobytes()
            self.uniforms["u_model_axis"] = np.asarray(model.axis, "f4").tobytes()
        elif model.family == "ambient_cube":
            self.defines["DIFFUSE_MODEL"] = 2
            self.uniforms["u_lighting"] = np.asarray(model.coefficients, "f4").tobytes()
        elif model.family in ("sg", "sg_nonnegative"):
            lobes = np.asarray(model.axis, np.float64).reshape(-1, 4)
            row = (_sg.sharpness_row(lobes[:, 3]) + 0.5) / _sg.TABLE_SHARPNESS  # the texel centre's coordinate
            self.defines.update(DIFFUSE_MODEL=3, MODEL_LOBES=len(lobes), SG_TABLE_ANGLES=_sg.TABLE_ANGLES)
            self.uniforms["u_lighting"] = np.asarray(model.coefficients, "f4").tobytes()
            self.uniforms["u_model_lobe"] = np.column_stack([lobes[:, :3], row]).astype("f4").tobytes()
            table = np.ascontiguousarray(_sg.table_values(), "f4")  # (ln λ rows, s columns)
            self._table = ctx.texture((table.shape[1], table.shape[0]), 1, table.tobytes(), dtype="f4")
            self._table.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self._table.repeat_x = self._table.repeat_y = False
        else:
            raise RenderError(f"the renderer has no shader for the lighting family {model.family!r}")
        if lights:
            self.uniforms["u_model_light_direction"] = np.array([l.direction for l in lights], "f4").tobytes()
            self.uniforms["u_model_light_irradiance"] = np.array([l.irradiance for l in lights], "f4").tobytes()

    def defines_for(self, shadowed: bool) -> dict:
        """The scene shader's defines: the lights in the irradiance (unshadowed, under AO like the rest of
        the model), or with ``shadowed`` each as a disk light with its own shadow map."""
        if not (shadowed and self.lights):
            return self.defines
        return dict(self.defines, MODEL_LIGHTS=0, SHADOWED_LIGHTS=len(self.lights), **shadow_defines())

    def specular_of(self, env):
        """``(chain, removed)``: the environment's reflections without this model's lights and the RGB
        irradiance taken out round each (:meth:`render.environment.Environment.specular_without`, each light
        a disk of its angular radius): with the lights drawn shadowed, each is a GGX highlight of that
        irradiance under its own shadow, so that a metal in a light's shadow does not mirror it."""
        return env.specular_without([(d, a) for d, _, a in self.lights])

    def irradiance_up(self, shadowed: bool) -> np.ndarray:
        """E(+Y) of the model, for the plane: without its lights when they are drawn shadowed."""
        return self._irradiance_up - (self._lights_up if shadowed and self.lights else 0.0)

    def update_shadows(self, casters, resolution: int) -> None:
        """Each light's depth map of ``casters`` (redrawn only when they or the light move)."""
        from .shadow import ShadowMap

        casters = list(casters)
        for i, (direction, _, _) in enumerate(self.lights):
            if i < len(self.shadows) and self.shadows[i].resolution != resolution:
                self.shadows[i].release()
                self.shadows[i] = ShadowMap(self.ctx, resolution)
            elif i >= len(self.shadows):
                self.shadows.append(ShadowMap(self.ctx, resolution))
            self.shadows[i].update(casters, direction)

    def set_uniforms(self, prog, set_value, table_unit: int, shadowed: bool = False) -> None:
        for name, data in self.uniforms.items():
            if name in prog:
                prog[name].write(data)
        if self._table is not None and "u_sg_table" in prog:
            self._table.use(table_unit)
            set_value(prog, "u_sg_table", table_unit)
        if shadowed and self.lights and "u_light_disk" in prog:
            maps = self.shadows
            prog["u_light_shadow_matrix"].write(b"".join(mat_bytes(m.matrix) for m in maps))
            prog["u_light_shadow"].write(np.array([[1.0 if m.has_casters else 0.0, m.texel, m.range, m.resolution]
                                                   for m in maps], "f4").tobytes())
            prog["u_light_disk"].write(np.array([np.append(d, math.tan(a)) for d, _, a in self.lights], "f4").tobytes())
            prog["u_light_irradiance"].write(np.array([e for _, e, _ in self.lights], "f4").tobytes())
            for i, (m, unit) in enumerate(zip(maps, LIGHT_SHADOW_UNITS)):
                m.depth.use(unit)
                set_value(prog, f"u_light_shadow_map{i}", unit)

    def visibility(self, i: int, points, normals) -> np.ndarray:
        """Light ``i``'s lit fraction at world ``points`` (the CPU twin of the shaders' lookup)."""
        direction, _, radius = self.lights[i]
        return self.shadows[i].visibility(points, normals, radius, direction)

    def release(self) -> None:
        if self._table is not None:
            self._table.release()
            self._table = None
        for m in self.shadows:
            m.release()
        self.shadows = []


def _mean_downward_exit_radiance(obj: SceneObject, irradiance: np.ndarray, order: int, sun=None) -> np.ndarray:
    """L̄ (3,): the object's diffuse exit radiance ρ(1 − F0)/π · (E(n_v) · AO_v + E_sun,v) averaged over its
    vertices with weight (1 − n_y)/2 (the faces the ground sees), as
    :meth:`render.composite.Compositor.bounce_radiance`; ``sun`` (V, 3) the shadowed sun irradiance or None."""
    n = obj.mesh.normals.astype(np.float64) @ np.linalg.inv(obj.model[:3, :3])  # (M⁻ᵀ n)ᵀ = nᵀ M⁻¹
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    e = np.maximum(_adapters.sh_basis(n, order) @ irradiance[: (order + 1) ** 2], 0.0)
    ao = obj.ao.vertex_ao.astype(np.float64) if obj.ao is not None else np.ones(n.shape[0])
    if sun is not None:
        e = e * ao[:, None] + sun
        ao = np.ones(n.shape[0])
    w = (1.0 - n[:, 1]) / 2.0
    k = obj.vertex_diffuse_color()  # (V, 3): ρ(1 − F0) at each vertex
    return (w @ (k * e * ao[:, None])) / math.pi / max(w.sum(), 1e-12)


def _vertex_areas(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,): a third of the area of the triangles round each vertex (world units²)."""
    f = np.asarray(faces, np.int64)
    a, b, c = positions[f[:, 0]], positions[f[:, 1]], positions[f[:, 2]]
    third = np.linalg.norm(np.cross(b - a, c - a), axis=1) / 6.0
    out = np.zeros(positions.shape[0])
    for i in range(3):
        np.add.at(out, f[:, i], third)
    return out


def _seen_exit_radiance(positions, normals, areas, shade, gx, gz, chunk: int = 512) -> np.ndarray:
    """(G, 3): at each plane point (gx, 0, gz) the vertices' exit radiance ``shade`` (V, 3) averaged with the
    weights w_v = a_v max(d_y, 0) max(−n_v·d, 0)/|d|⁴, d = p_v − x (:meth:`Renderer.plane_bounce`); where no
    vertex faces x (all w = 0) the mean over the faces the ground sees, weight (1 − n_y)/2."""
    p = np.asarray(positions, np.float64)
    n = np.asarray(normals, np.float64)
    down = (1.0 - n[:, 1]) / 2.0
    fallback = (down @ shade) / max(down.sum(), 1e-12)
    pn = np.einsum("ij,ij->i", p, n)
    pp = np.einsum("ij,ij->i", p, p)
    dy = np.maximum(p[:, 1], 0.0)
    out = np.empty((gx.shape[0], 3))
    for s in range(0, gx.shape[0], chunk):
        x, z = gx[s:s + chunk, None], gz[s:s + chunk, None]
        facing = np.maximum(x * n[None, :, 0] + z * n[None, :, 2] - pn[None, :], 0.0)  # −n·(p − x)
        r2 = np.maximum(pp[None, :] - 2.0 * (x * p[None, :, 0] + z * p[None, :, 2]) + x * x + z * z, 1e-12)
        w = (areas * dy)[None, :] * facing / (r2 * r2)
        total = w.sum(1)
        mean = (w @ shade) / np.where(total > 0, total, 1.0)[:, None]
        out[s:s + chunk] = np.where((total > 0)[:, None], mean, fallback[None, :])
    return out


def read_texture(tex: moderngl.Texture) -> np.ndarray:
    """A float texture as float32 (H, W, C), flipped so row 0 is the top of the image."""
    w, h = tex.size
    dtype = {"f2": np.float16, "f4": np.float32}.get(tex.dtype)
    if dtype is None:
        raise RenderError(f"read_texture reads float textures, got dtype {tex.dtype}")
    data = np.frombuffer(tex.read(), dtype).astype(np.float32)  # half → float is exact
    return data.reshape(h, w, tex.components)[::-1].copy()


def _check_size(size) -> tuple[int, int]:
    try:
        w, h = (int(s) for s in size)
    except (TypeError, ValueError):
        raise RenderError(f"size {size!r} must be (width, height)") from None
    if not (1 <= w <= 16384 and 1 <= h <= 16384):
        raise RenderError(f"size {w}x{h} must be between 1x1 and 16384x16384")
    return w, h
