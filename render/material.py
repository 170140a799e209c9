"""Surface materials: the renderer's metallic-roughness model, its textures, and what mesh files say.

The model is glTF 2.0's metallic-roughness BRDF (Khronos, glTF 2.0 specification, appendix B), with the
dielectric reflectance left as a parameter so that the renderer's older materials are one case of it:

* base colour ``c`` = ``albedo`` × base-colour texture (sRGB, decoded to linear) × vertex colour;
* metalness ``m`` = ``metallic`` × the metallic-roughness texture's blue channel; roughness
  ``r`` = ``roughness`` × its green channel (GGX α = r²);
* specular reflectance at normal incidence ``F0 = mix(specular, c, m)`` (Schlick's F0: glTF's dielectric
  value is ``specular = 0.04``); the diffuse colour is ``c (1 − m)(1 − specular)``, so ``metallic = 0``
  gives the Lambertian-plus-Schlick material the renderer has always drawn (albedo weighted by 1 − F0);
* ``occlusion`` = 1 + strength (occlusion texture's red − 1) multiplies the image-based terms (as the
  Khronos Sample Viewer does), on top of the baked AO;
* a tangent-space normal map (``normal_texture``, glTF's convention: +Y up in the texture, the
  bitangent ``B = w (N × T)``) tilts the shading normal by ``normal_scale``;
* ``emissive`` × the emissive texture (sRGB) is added as radiance.

Public: :class:`Material`, :class:`MaterialTexture`, :func:`srgb_to_linear`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np

from .context import RenderError

#: glTF 2.0's reflectance of dielectrics at normal incidence (IOR 1.5)
DIELECTRIC_F0 = 0.04
#: a material's texture fields and the shader's sampler for each
TEXTURE_FIELDS = {"base_color_texture": "u_base_color_map", "metallic_roughness_texture": "u_metallic_roughness_map",
                  "normal_texture": "u_normal_map", "occlusion_texture": "u_occlusion_map",
                  "emissive_texture": "u_emissive_map"}
#: textures larger than this on a side are refused (GL_MAX_TEXTURE_SIZE of common drivers)
MAX_TEXTURE_SIDE = 8192
#: and larger than this in all (4096²: 256 MiB as float32 RGBA), checked from the header before decoding
MAX_TEXTURE_TEXELS = 4096 * 4096


def srgb_to_linear(values) -> np.ndarray:
    """The sRGB transfer function inverted (IEC 61966-2-1): codes in [0, 1] to linear reflectance,
    ``c/12.92`` below 0.04045, ``((c + 0.055)/1.055)^2.4`` above. float32."""
    c = np.clip(np.asarray(values, np.float32), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


@dataclasses.dataclass(frozen=True, eq=False)
class MaterialTexture:
    """A texture of a material: ``pixels`` (H, W, C) float32, linear, C in 1..4, row 0 the *bottom* of
    the image (OpenGL's convention: texture coordinate v = 0 at row 0, as :class:`render.Mesh` keeps
    ``uvs``); ``repeat`` wraps coordinates outside [0, 1] (else they clamp). Grey (C = 1) and grey-alpha
    (C = 2) textures are kept as RGB / RGBA, their grey repeated, so that every channel the shader
    reads (metallic in b, say) holds the value. Compared by identity."""

    pixels: np.ndarray = dataclasses.field(repr=False)
    repeat: bool = True
    name: str = "texture"

    def __post_init__(self):
        p = self.pixels
        if not (isinstance(p, np.ndarray) and p.ndim == 3 and 1 <= p.shape[2] <= 4 and p.dtype == np.float32):
            raise RenderError(f"texture {self.name}: pixels must be an (H, W, 1..4) float32 array")
        _check_texture_size(p.shape[1], p.shape[0], self.name)
        if not np.all(np.isfinite(p)):
            raise RenderError(f"texture {self.name} holds NaN/Inf")
        if p.shape[2] < 3:  # grey: repeated into RGB, alpha kept
            grey = np.repeat(p[..., :1], 3, axis=2)
            object.__setattr__(self, "pixels", np.ascontiguousarray(np.concatenate([grey, p[..., 1:]], axis=2)))

    @classmethod
    def from_image(cls, image, *, srgb: bool, name: str = "texture", repeat: bool = True) -> "MaterialTexture":
        """From a PIL image or an (H, W[, C]) array of 8/16-bit codes or floats in [0, 1], row 0 the top
        (as images are stored): flipped to OpenGL's rows, decoded from sRGB where ``srgb``."""
        a = _image_array(image, name)
        if srgb:
            a = np.concatenate([srgb_to_linear(a[..., :3]), a[..., 3:]], axis=-1) if a.shape[2] >= 3 \
                else srgb_to_linear(a)
        return cls(np.ascontiguousarray(a[::-1], np.float32), repeat, name)

    def mean(self) -> np.ndarray:
        """Mean over texels of the first three channels (one channel repeated), float64 (3,)."""
        m = self.pixels.reshape(-1, self.pixels.shape[2]).mean(0).astype(np.float64)
        return np.resize(m[:3], 3) if m.size < 3 else m[:3]

    def sample(self, uv: np.ndarray) -> np.ndarray:
        """Nearest texel at each texture coordinate ``uv`` (N, 2) (wrapped or clamped as the GPU does):
        (N, C) float64, for the CPU terms that need a per-vertex colour (the object's bounce light)."""
        uv = np.asarray(uv, np.float64)
        h, w = self.pixels.shape[:2]
        if self.repeat:  # wrapped outside [0, 1] only: a vertex on the edge u = 1 keeps the last texel
            uv = np.where((uv >= 0.0) & (uv <= 1.0), uv, uv - np.floor(uv))
        u = np.clip((uv[:, 0] * w).astype(np.int64), 0, w - 1)
        v = np.clip((uv[:, 1] * h).astype(np.int64), 0, h - 1)
        return self.pixels[v, u].astype(np.float64)


def _check_texture_size(width: int, height: int, name: str) -> None:
    if not (1 <= width <= MAX_TEXTURE_SIDE and 1 <= height <= MAX_TEXTURE_SIDE
            and width * height <= MAX_TEXTURE_TEXELS):
        raise RenderError(f"texture {name} is {width}x{height} texels: give at most {MAX_TEXTURE_SIDE} a side "
                          f"and {MAX_TEXTURE_TEXELS} in all (4096x4096); downscale it")


def _image_array(image, name: str) -> np.ndarray:
    """(H, W, C) float32 in [0, 1] from a PIL image (any mode) or an array of codes."""
    if hasattr(image, "mode") and hasattr(image, "size"):  # a PIL image: its header's size, before decoding
        _check_texture_size(int(image.size[0]), int(image.size[1]), name)
        try:
            if image.mode in ("I;16", "I;16B", "I;16L", "I"):
                a = np.asarray(image, np.float32) / 65535.0
            else:
                if image.mode not in ("L", "LA", "RGB", "RGBA"):
                    image = image.convert("RGBA" if "A" in image.mode or "transparency" in image.info else "RGB")
                a = np.asarray(image, np.float32) / 255.0
        except Exception as exc:  # Pillow decodes lazily: a damaged image fails here, with many exception types
            raise RenderError(f"texture {name}: cannot decode the image ({type(exc).__name__}: {exc})") from None
    else:
        a = np.asarray(image)
        if a.dtype == np.uint8:
            a = a.astype(np.float32) / 255.0
        elif a.dtype == np.uint16:
            a = a.astype(np.float32) / 65535.0
        else:
            a = a.astype(np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or not 1 <= a.shape[2] <= 4 or a.shape[0] == 0 or a.shape[1] == 0:
        raise RenderError(f"texture {name}: expected an image, got an array of shape {a.shape}")
    return np.ascontiguousarray(a, np.float32)


@dataclasses.dataclass(frozen=True)
class Material:
    """``albedo``: the base colour factor (linear RGB in [0, 1]); ``specular``: the dielectric Schlick F0
    (0: no specular lobe, 0.04: glTF's dielectrics); ``roughness`` in [0, 1] (GGX α = roughness²);
    ``metallic`` in [0, 1]; ``emissive``: linear radiance added (≥ 0); the textures (module docstring)
    modulate these factors. ``specular=1, roughness=0`` is a perfect mirror, ``specular=0`` is
    Lambertian. ``shininess`` is the Blinn–Phong exponent of the analytic lights."""

    albedo: tuple[float, float, float] = (0.5, 0.5, 0.5)
    specular: float = 0.0
    roughness: float = 0.5
    shininess: float = 64.0  # Blinn–Phong exponent for the analytic lights
    metallic: float = 0.0
    emissive: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_color_texture: MaterialTexture | None = None
    metallic_roughness_texture: MaterialTexture | None = None
    normal_texture: MaterialTexture | None = None
    normal_scale: float = 1.0
    occlusion_texture: MaterialTexture | None = None
    occlusion_strength: float = 1.0
    emissive_texture: MaterialTexture | None = None
    name: str = "material"
    #: the texture fields (``"occlusion_texture"``, …) read at the mesh's second set of texture coordinates
    #: (glTF's ``texCoord: 1``, :attr:`render.Mesh.uvs1`); the others read the first set
    second_uv_set: tuple[str, ...] = ()

    def __post_init__(self):
        a = np.asarray(self.albedo, dtype=np.float64)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a < 0) or np.any(a > 1):
            raise RenderError(f"albedo {self.albedo!r} must be three values in [0, 1]")
        e = np.asarray(self.emissive, dtype=np.float64)
        if e.shape != (3,) or not np.all(np.isfinite(e)) or np.any(e < 0):
            raise RenderError(f"emissive {self.emissive!r} must be three finite values >= 0")
        for field in ("specular", "roughness", "metallic", "occlusion_strength"):
            value = getattr(self, field)
            if not (isinstance(value, numbers.Real) and 0.0 <= value <= 1.0):
                raise RenderError(f"{field} {value!r} must be in [0, 1]" +
                                  (" (Schlick's F0)" if field == "specular" else ""))
        if not (isinstance(self.normal_scale, numbers.Real) and math.isfinite(self.normal_scale)
                and self.normal_scale >= 0):
            raise RenderError(f"normal_scale {self.normal_scale!r} must be finite and >= 0")
        if not (isinstance(self.shininess, numbers.Real) and math.isfinite(self.shininess) and self.shininess > 0):
            raise RenderError(f"shininess {self.shininess!r} must be finite and > 0")
        for field in ("base_color_texture", "metallic_roughness_texture", "normal_texture",
                      "occlusion_texture", "emissive_texture"):
            t = getattr(self, field)
            if t is not None and not isinstance(t, MaterialTexture):
                raise RenderError(f"{field} must be a MaterialTexture or None, got {type(t).__name__}")
        if not isinstance(self.second_uv_set, tuple) or any(f not in TEXTURE_FIELDS for f in self.second_uv_set):
            raise RenderError(f"second_uv_set must be a tuple of texture fields ({', '.join(TEXTURE_FIELDS)}), "
                              f"got {self.second_uv_set!r}")

    @classmethod
    def diffuse(cls, albedo=(0.5, 0.5, 0.5)) -> "Material":
        return cls(tuple(np.broadcast_to(np.asarray(albedo, float), (3,))), 0.0, 1.0)

    @classmethod
    def mirror(cls) -> "Material":
        return cls((0.0, 0.0, 0.0), 1.0, 0.0)

    @property
    def textures(self) -> dict[str, MaterialTexture]:
        """The textures present, by the shader's name for them."""
        return {u: getattr(self, f) for f, u in TEXTURE_FIELDS.items() if getattr(self, f) is not None}

    def uses_second_uv_set(self, field: str) -> bool:
        """Whether texture ``field`` is present and read at the second set of texture coordinates."""
        return getattr(self, field) is not None and field in self.second_uv_set

    @property
    def needs_second_uv_set(self) -> bool:
        return any(self.uses_second_uv_set(f) for f in TEXTURE_FIELDS)

    @property
    def has_specular(self) -> bool:
        """Whether any texel can reflect specularly (F0 > 0 somewhere): the prefiltered lookup is needed."""
        return self.specular > 0 or self.metallic > 0

    def diffuse_color(self, base=None, metallic=None) -> np.ndarray:
        """The diffuse reflectance ``c (1 − m)(1 − specular)`` (..., 3): of the factors alone, or of a
        given base colour ``base`` (..., 3) and metalness ``metallic`` (...) (per vertex, say)."""
        c = np.asarray(self.albedo, np.float64) if base is None else np.asarray(base, np.float64)
        m = self.metallic if metallic is None else np.asarray(metallic, np.float64)[..., None]
        return c * (1.0 - m) * (1.0 - self.specular)

    def replace(self, **changes) -> "Material":
        return dataclasses.replace(self, **changes)
