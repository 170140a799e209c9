"""The light probe on the GPU: a float16 cube map, its GGX-prefiltered specular mips, SH lighting.

* The probe becomes an OpenGL cube map (RGBA16F, GL face order and orientation,
  faces from :func:`irradiance.probe.cube_faces`) with a box-filtered mip chain;
  the background (skybox pass) reads its level 0.
* Specular: the first factor of Karis's split sum ("Real Shading in Unreal
  Engine 4", 2013, eq. 7-8), prefiltered once at load on the GPU, one shader
  pass per face and mip: level ``i`` of ``levels`` holds roughness
  ``i/(levels-1)`` (GGX, α = roughness²), ``samples`` Hammersley samples each,
  with filtered importance sampling (Křivánek & Colbert 2008). The second
  factor is a BRDF LUT (A, B with ∫ f cos = F0·A + B) integrated on the GPU at
  load with the same sampler (the height-correlated Smith G of glTF 2.0, Heitz 2014; Karis's Schlick-Smith
  k = α/2 was 9 % too dark on rough metal at grazing angles against Mitsuba). The LUT was
  chosen over Karis's analytic mobile fit because it is exact at roughness 0:
  a mirror with F0 = 1 reflects the probe unchanged.
* Diffuse: SH radiance coefficients ``L_k`` of order :data:`MAX_SH_ORDER`
  projected from the probe (``fitting.project_sh``) and their irradiance
  ``E_k = Â_l L_k`` (``fitting.irradiance_sh``, Ramamoorthi & Hanrahan 2001);
  the shaders evaluate ``E(n) = Σ E_k Y_k(n)`` per pixel at the chosen order.
* Sun: :meth:`Environment.from_probe` also extracts the probe's dominant compact light
  (:func:`render.sun.extract_sun`) as ``sun`` and keeps the SH of the rest of the probe
  (``remainder_sh_radiance``/``remainder_sh_irradiance``, the hole refilled with the sky around
  the sun: remainder + sun = probe) and, on first use, its cube faces
  (``remainder_cube_faces``, for :mod:`render.ground`). The renderer's diffuse terms use the
  remainder when it draws the sun as a shadowed light (``RenderSettings.sun_shadows``); the
  skybox always uses the whole probe (``cube``); the reflections use the whole probe's chain
  (``specular``) or, beside the sun drawn as a light, the remainder's (``specular_remainder``, made on
  first use), the sun's highlight then being the renderer's analytic GGX light with its shadow.

* Storage format (``env_format``, the dissertation's trade of precision for memory and for GPUs
  without float textures): the sky cube (level 0) and the prefiltered specular chain live in one of
  :data:`ENV_FORMATS`. ``rgba16f`` (the default) is the path above. The others are made from the same
  float work: the probe is uploaded and prefiltered in RGBA32F, then stored as RGBA32F, as
  R11G11B10F (GL converts; filtered by the hardware), or encoded on the CPU
  (:mod:`irradiance.encodings`) as RGBE8 (Ward), RGBM8 (Karis; its range the environment's maximum,
  so nothing clips) or LogLuv32 (Ward Larson) in an RGBA8 2D array texture (6 layers, one per face).
  Encoded texels cannot be filtered as stored (a mean of RGBE codes is not the code of the mean), so
  the shaders fetch the 2×2 texels round a lookup with ``texelFetch``, decode each and blend them
  (bilinear), and blend the two nearest mips (trilinear): "filter after decoding". A footprint texel
  past a face's edge is read from the neighbouring face (where its centre's direction meets it), so
  the filtering is seamless like GL's; ``experiments/texture_formats.py`` measures what is left.

Public: :class:`Environment`, :data:`MAX_SH_ORDER`, :data:`ENV_FORMATS`.
"""

from __future__ import annotations

import numpy as np
import moderngl

from irradiance import InputError
from irradiance._errors import check_finite
from . import _adapters
from .context import (Releasable, ResourceList, attach_cube_face, load_program, park_framebuffer,
                      release_cube_face_target)

MAX_SH_ORDER = 8
#: storage formats of the environment's textures, and bytes per texel each
ENV_FORMATS = {"rgba32f": 16, "rgba16f": 8, "r11g11b10f": 4, "rgbe8": 4, "rgbm8": 4, "logluv": 4}
#: the encoded formats: the shaders' ENV_ENCODING (1 RGBE, 2 RGBM, 3 LogLuv)
ENV_ENCODINGS = {"rgbe8": 1, "rgbm8": 2, "logluv": 3}
_GL_R11F_G11F_B10F = 0x8C3A
#: how many sets of lights :meth:`Environment.specular_without` keeps a chain for
KEPT_LIGHT_SETS = 4


class Environment(Releasable):
    """A probe on the GPU. Build with :meth:`from_probe`; release with :meth:`release`.

    Attributes: ``cube`` (RGBA16F cube map, mipmapped), ``specular`` (prefiltered
    cube, ``levels`` mips), ``brdf_lut`` (RG16F), ``sh_radiance`` ((MAX+1)², 3)
    float64 L_k, ``sh_irradiance`` E_k, ``cube_faces`` the float32 faces uploaded;
    ``sun`` (:class:`render.sun.Sun` or None) and the remainder without it (module docstring).

    ``sun``/``remainder_sh_radiance``/``remainder_faces``: the dominant light and the SH radiance and
    cube faces (or a function returning them, computed on first use) of the probe without it; all
    None for an environment without a dominant light.
    """

    def __init__(self, ctx: moderngl.Context, faces: np.ndarray, sh_radiance: np.ndarray, *,
                 levels: int = 6, samples: int = 128, lut_size: int = 64, lut_samples: int = 256,
                 sun=None, remainder_sh_radiance=None, remainder_faces=None, env_format: str = "rgba16f"):
        if env_format not in ENV_FORMATS:
            raise InputError(f"--env-format {env_format!r}: choose one of {', '.join(ENV_FORMATS)}")
        self.format = env_format
        faces = np.asarray(faces, dtype=np.float32)
        if faces.ndim != 4 or faces.shape[0] != 6 or faces.shape[1] != faces.shape[2]:
            raise InputError(f"cube faces must be (6, S, S, 3), got {faces.shape}")
        check_finite("probe", faces)
        self.ctx = ctx
        self._res = ResourceList()
        self.cube_faces = faces[..., :3]
        size = faces.shape[1]
        self.size = size
        self.levels = int(max(1, min(levels, int(np.log2(size)) + 1)))
        self.samples = int(samples)
        rgba = np.concatenate([self.cube_faces, np.ones(faces.shape[:3] + (1,), np.float32)], -1)
        # the probe as the prefilter reads it: RGBA16F as always, or RGBA32F for the other formats
        work = "f2" if env_format == "rgba16f" else "f4"
        self.cube = self._res.add(ctx.texture_cube((size, size), 4, rgba.astype(work).tobytes(), dtype=work))
        self.cube.build_mipmaps()
        self.cube.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        self.sh_radiance = np.asarray(sh_radiance, dtype=np.float64)
        self.sh_irradiance = _adapters.irradiance_sh(self.sh_radiance)
        if (sun is None) != (remainder_sh_radiance is None):
            raise InputError("give the sun and the remainder's SH together (or neither)")
        self.sun = sun
        if sun is None:
            self.remainder_sh_radiance, self.remainder_sh_irradiance = self.sh_radiance, self.sh_irradiance
        else:
            self.remainder_sh_radiance = np.asarray(remainder_sh_radiance, np.float64)
            self.remainder_sh_irradiance = _adapters.irradiance_sh(self.remainder_sh_radiance)
        self._remainder_faces = remainder_faces
        self._specular_remainder = None
        self._specular_without = {}  # key of the lights -> (chain, removed irradiance): specular_without
        self.specular = self._res.add(self._prefilter(work))
        #: RGBM's range (the largest value stored): a uniform of the decoding shaders
        self.rgbm_range = 1.0
        if env_format not in ("rgba16f", "rgba32f"):
            self._store(env_format)
        self.brdf_lut = self._res.add(self._integrate_brdf(lut_size, lut_samples))
        self.timings_ms: dict[str, float] = {}

    # -- construction -----------------------------------------------------------------

    @classmethod
    def from_probe(cls, ctx: moderngl.Context, image: np.ndarray, mapping: str = "equirect", *,
                   cube_size: int = 128, levels: int = 6, samples: int = 128,
                   sh_order: int = MAX_SH_ORDER, distance=None, sun: bool = True,
                   env_format: str = "rgba16f") -> "Environment":
        """From a probe image in any :mod:`irradiance.probe` mapping (equirect, angular, mirrorball, cross).
        ``sun``: extract the dominant light (:func:`render.sun.extract_sun`; False: ``self.sun`` is None);
        ``env_format``: how the sky and reflections are stored (:data:`ENV_FORMATS`)."""
        if env_format not in ENV_FORMATS:
            raise InputError(f"--env-format {env_format!r}: choose one of {', '.join(ENV_FORMATS)}")
        from irradiance import probe

        image = np.asarray(image, dtype=np.float32)
        if image.ndim != 3 or image.shape[-1] < 3:
            raise InputError(f"probe image must be (H, W, 3), got shape {image.shape}")
        image = image[..., :3]
        check_finite("probe", image)
        faces = probe.cube_faces(image, mapping, cube_size, distance=distance)
        coeffs = _adapters.project_sh(image, sh_order, mapping, distance=distance)
        sun_kw = {}
        if sun:
            from .sun import extract_sun

            light, remainder = extract_sun(image, mapping, distance=distance)
            if light is not None:
                sun_kw = dict(sun=light, remainder_sh_radiance=_adapters.project_sh(remainder, sh_order, mapping,
                                                                                   distance=distance),
                              remainder_faces=lambda: probe.cube_faces(remainder, mapping, cube_size, distance=distance))
        return cls(ctx, faces, coeffs, levels=levels, samples=samples, env_format=env_format, **sun_kw)

    @classmethod
    def uniform(cls, ctx: moderngl.Context, radiance=(1.0, 1.0, 1.0), *, cube_size: int = 16,
                **kwargs) -> "Environment":
        """A constant environment (the white furnace): every direction has ``radiance``."""
        rgb = np.broadcast_to(np.asarray(radiance, np.float32), (3,))
        faces = np.broadcast_to(rgb, (6, cube_size, cube_size, 3)).copy()
        coeffs = np.zeros(((MAX_SH_ORDER + 1) ** 2, 3))
        coeffs[0] = rgb * np.sqrt(4 * np.pi)  # L_00 = ∫ L Y_00 = L · 4π / sqrt(4π)
        return cls(ctx, faces, coeffs, **kwargs)

    # -- GPU passes ----------------------------------------------------------------------

    @property
    def encoding(self) -> int:
        """The shaders' ENV_ENCODING of the stored format (0: a float cube map, sampled by the hardware)."""
        return ENV_ENCODINGS.get(self.format, 0)

    def memory_bytes(self) -> int:
        """Bytes of the environment's textures the frames read: the sky (level 0) and the specular levels in
        use, once per chain made: the whole probe's, :attr:`specular_remainder`'s (the reflections beside a
        sun drawn as a light) and :meth:`specular_without`'s (beside a fitted model's lights)."""
        texel = ENV_FORMATS[self.format]
        chains = 1 + (self._specular_remainder is not None) + len(self._specular_without)
        return int(6 * texel * (self.size ** 2 + chains * sum(max(1, self.size >> l) ** 2 for l in range(self.levels))))

    def _store(self, env_format: str) -> None:
        """Replace the float sky cube and specular chain by ``env_format`` (module docstring)."""
        ctx, size = self.ctx, self.size
        levels = self._read_chain(self.specular)
        sky = self.cube_faces
        old = (self.cube, self.specular)
        if env_format == "r11g11b10f":
            cube = ctx.texture_cube((size, size), 3, np.ascontiguousarray(sky, np.float32).tobytes(), dtype="f4",
                                    internal_format=_GL_R11F_G11F_B10F)
            cube.filter = (moderngl.LINEAR, moderngl.LINEAR)  # level 0 only: the sky
        else:
            if env_format == "rgbm8":  # the largest value of anything stored (the remainder's is lower)
                self.rgbm_range = float(max(sky.max(), max(float(f.max()) for f in levels), 1e-30))
            cube = ctx.texture_array((size, size, 6), 4, np.ascontiguousarray(self._encode(sky)).tobytes(), dtype="f1")
            cube.filter = (moderngl.NEAREST, moderngl.NEAREST)  # fetched texel by texel, filtered after decoding
        self.cube = self._res.add(cube)
        self.specular = self._res.add(self._stored_chain(levels))
        for t in old:
            self._res.remove(t)
            t.release()

    def _encode(self, rgb: np.ndarray) -> np.ndarray:
        """RGBA8 codes of float RGB in this environment's encoded format."""
        from irradiance import encodings

        rgb = np.maximum(rgb, 0.0)
        if self.format == "rgbe8":
            return encodings.encode_rgbe(rgb)
        if self.format == "logluv":
            return encodings.encode_logluv32(rgb)
        return encodings.encode_rgbm(np.minimum(rgb, self.rgbm_range), max_value=self.rgbm_range)

    def _read_chain(self, chain) -> list[np.ndarray]:
        """The float levels (6, S, S, 3) of a prefiltered float cube, level 0 first."""
        return [np.stack([self._read_face(chain, f, l) for f in range(6)]) for l in range(self.levels)]

    def _stored_chain(self, levels: list[np.ndarray]):
        """A specular chain of the stored format from its float levels."""
        from .context import upload_level

        ctx, size = self.ctx, self.size
        if self.format == "r11g11b10f":
            spec = ctx.texture_cube((size, size), 3, dtype="f4", internal_format=_GL_R11F_G11F_B10F)
            spec.build_mipmaps()
            for l, faces in enumerate(levels):
                for f in range(6):
                    upload_level(spec, l, faces[f], face=f)
            spec.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        else:
            spec = ctx.texture_array((size, size, 6), 4, dtype="f1")
            spec.build_mipmaps()
            for l, faces in enumerate(levels):
                upload_level(spec, l, self._encode(faces))
            spec.filter = (moderngl.NEAREST, moderngl.NEAREST)
        return spec

    @property
    def specular_remainder(self):
        """The prefiltered specular chain of the probe without its sun (``specular`` when it has none), in
        the stored format: the reflections when the renderer draws the sun as a light of its own. Made
        on first use (one more prefilter at load)."""
        if self.sun is None:
            return self.specular
        if self._specular_remainder is None:
            self._specular_remainder = self._res.add(self._chain_of(self.remainder_cube_faces))
        return self._specular_remainder

    def specular_without(self, lights) -> tuple[object, list[np.ndarray]]:
        """``(chain, removed)``: the prefiltered specular chain of the probe without ``lights`` and the RGB
        irradiance taken out round each (:func:`render.sun.remove_lights` on the cube faces).

        ``lights``: ``(direction, angular_radius)`` pairs, a fitted lighting model's lights drawn as shadowed
        GGX lights (:class:`render.renderer.DiffuseModel`): the highlights carry ``removed`` and the
        reflections the rest, so that remainder + highlights = probe and a metal in a light's shadow does
        not mirror it. One more prefilter the first time a set of lights is asked for; the last
        :data:`KEPT_LIGHT_SETS` sets are kept (renderers sharing this environment under different models do
        not prefilter again each frame), an older one's chain released."""
        from .sun import remove_lights

        key = tuple((tuple(np.round(np.asarray(d, np.float64), 12)), round(float(a), 12)) for d, a in lights)
        if key in self._specular_without:
            self._specular_without[key] = self._specular_without.pop(key)  # the most recent last
            return self._specular_without[key]
        removed, faces = remove_lights(self.cube_faces, "cube", lights)
        chain = self._res.add(self._chain_of(faces))
        self._specular_without[key] = (chain, removed)
        while len(self._specular_without) > KEPT_LIGHT_SETS:
            oldest = next(iter(self._specular_without))
            old_chain, _ = self._specular_without.pop(oldest)
            self._res.remove(old_chain)
            old_chain.release()
        return chain, removed

    def _chain_of(self, faces: np.ndarray):
        """The prefiltered specular chain of cube ``faces`` (6, S, S, 3) in the stored format."""
        ctx, size = self.ctx, self.size
        work = "f2" if self.format == "rgba16f" else "f4"
        rgba = np.concatenate([faces, np.ones(faces.shape[:3] + (1,), np.float32)], -1)
        source = ctx.texture_cube((size, size), 4, rgba.astype(work).tobytes(), dtype=work)
        source.build_mipmaps()
        source.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        try:
            chain = self._prefilter(work, source=source)
        finally:
            source.release()
        if self.format not in ("rgba16f", "rgba32f"):
            stored = self._stored_chain(self._read_chain(chain))
            chain.release()
            chain = stored
        return chain

    def _prefilter(self, dtype: str = "f2", source=None) -> moderngl.TextureCube:
        ctx = self.ctx
        size = self.size
        spec = ctx.texture_cube((size, size), 4, dtype=dtype)
        spec.build_mipmaps()  # allocates every level; levels >= self.levels stay unused
        spec.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        prog = load_program(ctx, "prefilter", {"SAMPLE_COUNT": self.samples})
        vao = ctx.vertex_array(prog, [])
        (self.cube if source is None else source).use(0)
        prog["u_source"].value = 0
        prog["u_source_size"].value = float(size)
        import time

        start = time.perf_counter()
        for level in range(self.levels):
            roughness = level / (self.levels - 1) if self.levels > 1 else 0.0
            prog["u_roughness"].value = roughness
            side = max(1, size >> level)
            prog["u_target_size"].value = (float(side), float(side))
            for face in range(6):
                fbo = attach_cube_face(ctx, spec, face, level)
                fbo.use()
                prog["u_face"].value = face
                ctx.disable(moderngl.DEPTH_TEST | moderngl.BLEND)
                vao.render(moderngl.TRIANGLES, vertices=3)
                release_cube_face_target(fbo)
        ctx.finish()
        self.prefilter_ms = (time.perf_counter() - start) * 1e3  # wall clock: a one-off load step
        vao.release()
        return spec

    def _integrate_brdf(self, size: int, samples: int) -> moderngl.Texture:
        ctx = self.ctx
        lut = ctx.texture((size, size), 4, dtype="f2")
        lut.filter = (moderngl.LINEAR, moderngl.LINEAR)
        lut.repeat_x = lut.repeat_y = False
        prog = load_program(ctx, "brdf_lut", {"SAMPLE_COUNT": samples})
        vao = ctx.vertex_array(prog, [])
        fbo = ctx.framebuffer([lut])
        fbo.use()
        prog["u_size"].value = (float(size), float(size))
        vao.render(moderngl.TRIANGLES, vertices=3)
        park_framebuffer(ctx)
        fbo.release()
        vao.release()
        return lut

    # -- shader inputs -----------------------------------------------------------------

    def irradiance_uniform(self, order: int) -> np.ndarray:
        """E_k for k < (order+1)², float32 bytes-ready array."""
        if not 0 <= order <= MAX_SH_ORDER:
            raise InputError(f"SH order {order} must be in 0..{MAX_SH_ORDER}")
        return self.sh_irradiance[: (order + 1) ** 2].astype("f4")

    @property
    def remainder_cube_faces(self) -> np.ndarray:
        """The cube faces (6, S, S, 3) of the probe without its sun (``cube_faces`` when there is none)."""
        if self.sun is None:
            return self.cube_faces
        if callable(self._remainder_faces):
            self._remainder_faces = np.asarray(self._remainder_faces(), np.float32)[..., :3]
        if self._remainder_faces is None:
            raise InputError("this environment has a sun but no remainder cube faces: give remainder_faces")
        return self._remainder_faces

    def diffuse_sh(self, without_sun: bool) -> tuple[np.ndarray, np.ndarray]:
        """``(L_k, E_k)`` of the whole probe, or of the remainder when ``without_sun`` and there is a sun."""
        if without_sun and self.sun is not None:
            return self.remainder_sh_radiance, self.remainder_sh_irradiance
        return self.sh_radiance, self.sh_irradiance

    def irradiance_at(self, direction, order: int, *, without_sun: bool = False) -> np.ndarray:
        """E(n) = Σ_k E_k Y_k(n) at one unit direction with the first (order+1)² coefficients, (3,)
        (of the remainder when ``without_sun``; the sun itself is not in it)."""
        rem = bool(without_sun and self.sun is not None)
        key = (tuple(float(v) for v in np.ravel(direction)), int(order), rem)
        cache = self.__dict__.setdefault("_irradiance_cache", {})
        if key not in cache:  # once per direction and order: the coefficients do not change
            if not 0 <= order <= MAX_SH_ORDER:
                raise InputError(f"SH order {order} must be in 0..{MAX_SH_ORDER}")
            n = np.asarray(key[0], np.float64).reshape(1, 3)
            e = self.diffuse_sh(rem)[1][: (order + 1) ** 2].astype("f4").astype(np.float64)
            cache[key] = (_adapters.sh_basis(n, order) @ e)[0]
        return cache[key]

    def radiance_uniform(self, order: int = 2, *, without_sun: bool = False) -> np.ndarray:
        return self.diffuse_sh(without_sun)[0][: (order + 1) ** 2].astype("f4")


    def read_specular_face(self, face: int, level: int) -> np.ndarray:
        """A prefiltered face at ``level`` as float32 (S, S, 3) (for tests and inspection)."""
        return self._read_face(self.specular, face, level)

    def _read_face(self, chain, face: int, level: int) -> np.ndarray:
        side = max(1, self.size >> level)
        fbo = attach_cube_face(self.ctx, chain, face, level)
        data = np.frombuffer(fbo.read(components=4, dtype="f4"), np.float32).reshape(side, side, 4)
        release_cube_face_target(fbo)
        return data[..., :3].copy()

    def release(self) -> None:
        park_framebuffer(self.ctx)
        self._res.release()
