"""Synthetic objects in real photographs: differential rendering (Debevec 1998, §5).

The scene (:class:`CompositeScene`, shared with the path-tracer comparison in
``experiments/ground_truth.py``): the object rests on the ground plane y = 0 at
the world origin (meshes from :func:`render.load_mesh` are normalised to the unit
box with their lowest point on y = 0); the local-scene proxy is the square
``|x|, |z| ≤ plane_half_size`` of that plane with a diffuse albedo; the camera is
an :class:`~render.OrbitCamera` (eye, target, vertical field of view); the light
probe is the distant lighting, captured where the object stands.

The background plate is either a photograph taken with that camera
(:func:`load_plate`: HDR, or LDR linearised by an sRGB or a recovered
:class:`irradiance.Response`) or a perspective view cut from the probe itself
(:func:`plate_from_probe`, a pinhole at the probe's centre, :class:`ProbeView`
``(azimuth, elevation, fov)``, bilinear in the probe), so that the lighting and the
background agree by construction. For a view the camera stands ``camera_height``
above the plane and the object is placed where the optical axis passes
``aim_height`` above the ground (:func:`view_camera`): the probe is distant light,
so moving the camera parallel to the ground does not change the plate.

Differential rendering (Debevec 1998, §5, "LS_final = LS_b + (LS_obj − LS_noobj)")
in the linear HDR domain, before the post chain. Two passes of the renderer, both
without the skybox: ``with`` (the object and the plane it shadows, RGBA, alpha the
object's coverage) and ``without`` (the plane alone, unshadowed). With α the
supersampled coverage (the resolve box-filters the 0/1 alpha of k×k sub-samples):

    final = (1 − α) · plate + (with − (1 − α) · without),    then max(final, 0)

At α = 1 this is the rendered object (``with``); at α = 0 it is ``plate + (with −
without)``: the object's shadow and contact darkening carried onto the photograph
as a difference of two renders of the same proxy, so an error in the proxy's
albedo only scales the (small) difference instead of replacing the photo. Between,
it is the box filter of the per-sub-sample composite, exact where the plate and
the proxy are smooth at the sub-pixel scale (antialiased edges). Written in this
order, a composite without an object is the plate bit for bit (``with`` and
``without`` are then the same draw, so their difference is exactly 0).

Why the clamp: the difference is negative in shadow, and where the plate is darker
than the proxy predicts (a dark stone in the photo, an albedo fitted too high) the
plate minus the rendered shadow can go below zero. Negative radiance has no
meaning, the tone map's log-average would take its log, and EXR viewers show it as
garbage, so the final radiance is clamped at 0 (the plate is clamped at 0 on load
for the same reason, so the no-object identity holds for the plate used).

Shadows: the sun's soft shadow where the probe has a dominant light (``settings.sun_shadows``,
:mod:`render.sun`, :mod:`render.shadow`: the ``with`` pass's object casts it, the ``without`` pass has
no caster, so the difference carries it onto the plate); the plane's contact shadows from the object's
AO bake (``render.ao``), or its shadowed SH transfer when ``settings.prt`` is on (the ``without`` pass then
uses the transfer of an unoccluded texel, the same quadrature, so far from the
object the two passes agree exactly). The light the object bounces onto the plane is
added to the ``with`` pass in the one-bounce "AO with bleeding" approximation
(:meth:`Compositor.bounce_map`: the occluded fraction 1 − A of the plane's sky is
filled with the object's exit radiance), so a coloured object tints its
shadow; ``Compositor(bounce=False)`` leaves it out. Exactly one bounce: by default the
renderer draws it on the plane of the ``with`` pass (``RenderSettings.plane_bounce``,
:meth:`render.Renderer.plane_bounce`: L̄(x) as seen from each plane point, the sun included;
the ``without`` pass has no object, hence no bounce), and the compositor adds nothing; with
``plane_bounce=False`` the compositor adds its own CPU term to the ``with`` pass instead (a
uniform L̄ of the remainder, the composite as before the renderer had the bounce).

The plane's albedo is fitted (:func:`fitting.fit_plane_albedo`) from the plate
pixels that see the plane and the probe's irradiance at +Y, the same SH
irradiance the plane shader uses, unless given.

Public: :class:`ProbeView`, :func:`view_camera`, :func:`sample_probe`,
:func:`plate_from_probe`, :func:`load_plate`, :class:`CompositeScene`,
:func:`differential_composite`, :class:`Compositor`, :class:`CompositeResult`,
:func:`composite`, :class:`CompositePreview`, :func:`preview_factory`. The preview computes the
same formula on the GPU (``shaders/composite.glsl``, :meth:`Compositor.composite_texture`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path

import moderngl
import numpy as np

from irradiance import InputError, probe
from irradiance._errors import check_finite

from . import _adapters
from .ao import AOBake
from .context import Releasable, StageTimer, load_program, park_framebuffer
from .environment import Environment
from .mesh import Mesh, OrbitCamera
from .post import PostChain, PostSettings
from .renderer import Material, RenderSettings, Renderer

HDR_SUFFIXES = (".hdr", ".pic", ".exr", ".pfm")
LDR_SUFFIXES = (".png", ".jpg", ".jpeg")


# --------------------------------------------------------------------------- camera


@dataclasses.dataclass(frozen=True)
class ProbeView:
    """A perspective view cut from the probe: ``azimuth`` about +Y in degrees (0 looks towards −Z,
    90 towards +X), ``elevation`` in degrees (negative looks down at the ground), ``fov`` the vertical
    field of view in degrees. Forward = (sin az cos el, sin el, −cos az cos el)."""

    azimuth: float = 0.0
    elevation: float = -20.0
    fov: float = 50.0

    def __post_init__(self):
        for name in ("azimuth", "elevation", "fov"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"--view {name} {getattr(self, name)!r} must be finite")
        if not -89.0 <= self.elevation <= 89.0:
            raise InputError(f"--view elevation {self.elevation} must be in -89..89 degrees")
        if not 1.0 <= self.fov <= 170.0:
            raise InputError(f"--view field of view {self.fov} must be in 1..170 degrees")

    @classmethod
    def parse(cls, text: str) -> "ProbeView":
        """``"AZ,EL,FOV"`` (degrees)."""
        try:
            az, el, fov = (float(v) for v in str(text).split(","))
        except ValueError:
            raise InputError(f"--view {text!r}: give AZ,EL,FOV in degrees, e.g. 0,-20,50") from None
        return cls(az, el, fov)

    def forward(self) -> np.ndarray:
        az, el = math.radians(self.azimuth), math.radians(self.elevation)
        return np.array([math.sin(az) * math.cos(el), math.sin(el), -math.cos(az) * math.cos(el)])


def view_camera(view: ProbeView, *, camera_height: float = 1.0, aim_height: float = 0.3) -> OrbitCamera:
    """The orbit camera of a probe view, with the object at the origin.

    The eye stands ``camera_height`` above the plane; its optical axis (``view.forward()``) passes
    ``aim_height`` above the object's foot, so ``target = (0, aim_height, 0)`` and ``distance =
    (camera_height − aim_height) / sin(−el)``; the orbit angles are ``(−az, −el)`` (an orbit camera's
    offset from its target is −forward). Needs a downward view (el < 0) and camera_height > aim_height.
    """
    if not (math.isfinite(camera_height) and camera_height > 0):
        raise InputError(f"--camera-height {camera_height!r} must be positive (world units above the plane)")
    if not (math.isfinite(aim_height) and 0 <= aim_height < camera_height):
        raise InputError(f"aim height {aim_height!r} must be in [0, camera height {camera_height})")
    if view.elevation >= -0.5:
        raise InputError(f"--view elevation {view.elevation}: look down at the ground (a negative "
                         "elevation, e.g. -20) so the object can stand on the plane in view")
    drop = math.sin(math.radians(-view.elevation))
    distance = (camera_height - aim_height) / drop
    return OrbitCamera(azimuth=-view.azimuth, elevation=-view.elevation, distance=distance, fov=view.fov,
                       target=(0.0, aim_height, 0.0), near=0.02, far=200.0)


# --------------------------------------------------------------------------- plates


def sample_probe(image, mapping: str, dirs) -> np.ndarray:
    """Radiance of a probe in directions ``dirs`` (..., 3), bilinear in the probe's pixels, float32 (..., C).

    Coordinates from :func:`irradiance.probe.pixels` (pixel (i, j) covers [i, i+1) × [j, j+1), its
    value sits at the centre); lat-long wraps in longitude and clamps at the poles, the disc maps
    clamp to the image with taps outside the disc dropped (weights renormalised); cross layouts are
    first rearranged into GL cube faces at their cell size (pixel centres coincide, so that is exact)
    and sampled within the direction's face. At a probe pixel's centre direction the result is that
    pixel's value.
    """
    image = np.asarray(image, np.float32)
    dirs = np.asarray(dirs, np.float64)
    if dirs.shape[-1:] != (3,):
        raise InputError(f"directions have shape {dirs.shape}; expected (..., 3)")
    if mapping in ("cross_vertical", "cross_horizontal"):
        cell = image.shape[1] // (3 if mapping == "cross_vertical" else 4)
        image = probe.resample(image, mapping, "cube", (cell, cell), supersample=1)
        mapping = "cube"
    h, w = probe.check_image(image, mapping)
    flat = dirs.reshape(-1, 3)
    channels = image.shape[-1]
    if mapping == "cube":
        s = image.shape[1]
        coords = probe.pixels(flat, s, s, "cube")
        face = np.clip(np.rint(coords[:, 0]).astype(np.int64), 0, 5)
        rows, cols = coords[:, 1], coords[:, 2]
        plane = image.reshape(6 * s * s, channels)
        weight = np.ones(6 * s * s)
        rlo, rhi, clo, chi, width = face * s, face * s + s - 1, np.zeros_like(face), np.full_like(face, s - 1), s
        rows = rows + face * s
        wrap = False
    else:
        coords = probe.pixels(flat, h, w, mapping)
        rows, cols = coords[:, 0], coords[:, 1]
        plane = image.reshape(h * w, channels)
        weight = probe.valid_mask(h, w, mapping).ravel().astype(np.float64)
        rlo, rhi, clo, chi, width = 0, h - 1, 0, w - 1, w
        wrap = mapping == "equirect"
    y, x = rows - 0.5, cols - 0.5
    y0, x0 = np.floor(y).astype(np.int64), np.floor(x).astype(np.int64)
    fy, fx = y - y0, x - x0
    out = np.zeros((flat.shape[0], channels))
    total = np.zeros(flat.shape[0])
    for dy, wy in ((0, 1.0 - fy), (1, fy)):
        r = np.clip(y0 + dy, rlo, rhi)
        for dx, wx in ((0, 1.0 - fx), (1, fx)):
            c = np.mod(x0 + dx, width) if wrap else np.clip(x0 + dx, clo, chi)
            idx = r * width + c
            tap = wy * wx * weight[idx]
            out += tap[:, None] * plane[idx]
            total += tap
    out /= np.where(total > 0, total, 1.0)[:, None]
    return out.astype(np.float32).reshape(dirs.shape[:-1] + (channels,))


def plate_from_probe(image, mapping: str, camera: OrbitCamera, size: tuple[int, int], *,
                     supersample: int = 1) -> np.ndarray:
    """The background a pinhole ``camera`` at the probe's centre sees, (H, W, 3) float32 linear.

    Each pixel is the probe at the pixel-centre ray direction (:meth:`OrbitCamera.ray_directions`,
    the same rays the renderer rasterises) by :func:`sample_probe`; ``supersample`` k > 1 averages a
    k × k grid of sub-pixel rays (a box filter, against aliasing when the view's pixels are larger
    than the probe's).
    """
    w, h = (int(v) for v in size)
    if w < 1 or h < 1:
        raise InputError(f"plate size {w}x{h} must be at least 1x1")
    k = int(supersample)
    if k < 1:
        raise InputError(f"supersample {supersample!r} must be a positive integer")
    image = np.asarray(image, np.float32)[..., :3]
    check_finite("probe", image)
    dirs = camera.ray_directions((w * k, h * k))
    plate = sample_probe(image, mapping, dirs)
    if k > 1:
        plate = plate.reshape(h, k, w, k, 3).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)
    return np.ascontiguousarray(plate)


def load_plate(path: str | os.PathLike, *, response=None, exposure_ev: float = 0.0) -> np.ndarray:
    """A background photograph as linear radiance (H, W, 3) float32, clamped at 0.

    HDR files (``.hdr .exr .pfm``, float TIFF) are read as they are (:func:`irradiance.read_hdr`);
    LDR files (PNG, JPEG, integer TIFF) are linearised with ``response`` (an
    :class:`irradiance.Response`, e.g. recovered by :func:`fitting.recover_response` for that camera)
    or, by default, the sRGB decoding curve (IEC 61966-2-1) with white at 1. ``exposure_ev`` scales
    the result by 2^EV, to put the plate in the probe's units (differential rendering adds rendered
    radiance in the probe's units to it).
    """
    from irradiance import Response, load_stack, read_hdr

    path = Path(path)
    if not path.is_file():
        raise InputError(f"--background {path}: no such file; give an HDR (.exr, .hdr) or LDR (.png, .jpg) photo")
    if not math.isfinite(exposure_ev):
        raise InputError(f"--plate-exposure {exposure_ev!r} must be finite")
    suffix = path.suffix.lower()
    image = None
    if suffix in HDR_SUFFIXES:
        image = read_hdr(path)
    elif suffix in (".tif", ".tiff"):
        try:
            image = read_hdr(path)
        except InputError:
            image = None  # an integer TIFF: an LDR photo
    elif suffix not in LDR_SUFFIXES:
        raise InputError(f"--background {path}: unknown image type {suffix!r}; give .exr/.hdr/.pfm/.tif/.png/.jpg")
    if image is None:
        stack = load_stack([path], times=[1.0])
        codes = stack.images[0]
        curve = response if response is not None else Response.srgb(stack.bit_depth, codes.shape[-1], anchor=None)
        if curve.bit_depth != stack.bit_depth:
            raise InputError(f"--response has bit depth {curve.bit_depth}, the plate {stack.bit_depth}")
        image = curve.exposure(codes).astype(np.float32)
    image = np.asarray(image, np.float32)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, -1)
    if image.shape[-1] == 1:
        image = np.repeat(image, 3, -1)
    image = image[..., :3]
    check_finite(f"--background {path}", image)
    return np.ascontiguousarray(np.maximum(image * np.float32(2.0 ** exposure_ev), 0.0), np.float32)


def resize_plate(plate: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of a plate to ``size`` (W, H) (pixel centres aligned), float32."""
    w, h = (int(v) for v in size)
    ph, pw = plate.shape[:2]
    if (pw, ph) == (w, h):
        return plate
    y = np.clip((np.arange(h) + 0.5) * ph / h - 0.5, 0, ph - 1)
    x = np.clip((np.arange(w) + 0.5) * pw / w - 0.5, 0, pw - 1)
    y0, x0 = np.floor(y).astype(int), np.floor(x).astype(int)
    y1, x1 = np.minimum(y0 + 1, ph - 1), np.minimum(x0 + 1, pw - 1)
    fy, fx = (y - y0)[:, None, None], (x - x0)[None, :, None]
    top = plate[y0][:, x0] * (1 - fx) + plate[y0][:, x1] * fx
    bottom = plate[y1][:, x0] * (1 - fx) + plate[y1][:, x1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


# --------------------------------------------------------------------------- scene


@dataclasses.dataclass(frozen=True)
class CompositeScene:
    """Everything that places the composite's pieces (module docstring for the frame).

    ``camera``: the plate's camera (object at the origin); ``size`` (W, H) of the plate;
    ``plane_half_size``: the proxy is |x|, |z| ≤ this on y = 0; ``plane_albedo``: RGB, or None to fit
    it from the plate; ``material`` of the object (None: the mesh's own materials); ``view``: the :class:`ProbeView` when the plate is
    cut from the probe (None for a photograph); ``camera_height``, ``aim_height``: how the view was
    placed (:func:`view_camera`). ``object_offset`` (x, z): where the object stands on the plane
    relative to where the camera was aimed (the preview's arrow keys change it); the renderer keeps
    the object at the origin and shifts the camera by −offset, so its baked contact shadows stay put.
    """

    camera: OrbitCamera
    size: tuple[int, int]
    plane_half_size: float = 3.0
    plane_albedo: tuple[float, float, float] | None = None
    material: Material | None = Material.diffuse((0.7, 0.7, 0.7))
    view: ProbeView | None = None
    camera_height: float | None = None
    aim_height: float | None = None
    object_offset: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        w, h = (int(v) for v in self.size)
        if not (1 <= w <= 16384 and 1 <= h <= 16384):
            raise InputError(f"--size {w}x{h}: width and height must be in 1..16384")
        if not (math.isfinite(self.plane_half_size) and self.plane_half_size > 0):
            raise InputError(f"plane half size {self.plane_half_size!r} must be positive")
        if self.plane_albedo is not None:
            a = np.asarray(self.plane_albedo, float)
            if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a < 0) or np.any(a > 1):
                raise InputError(f"--plane-albedo {self.plane_albedo!r}: give reflectances in [0, 1]")

    @classmethod
    def from_view(cls, view: ProbeView, size: tuple[int, int], *, camera_height: float = 1.0,
                  aim_height: float = 0.3, **kwargs) -> "CompositeScene":
        return cls(view_camera(view, camera_height=camera_height, aim_height=aim_height), tuple(size),
                   view=view, camera_height=camera_height, aim_height=aim_height, **kwargs)

    def render_camera(self) -> OrbitCamera:
        """The camera in the renderer's frame (object at the origin): ``camera`` shifted by −offset."""
        dx, dz = self.object_offset
        t = self.camera.target
        return dataclasses.replace(self.camera, target=(t[0] - dx, t[1], t[2] - dz))

    def moved(self, dx: float, dz: float) -> "CompositeScene":
        """The object moved by (dx, dz) on the plane (world units), clamped inside the plane."""
        lim = 0.8 * self.plane_half_size
        ox, oz = self.object_offset
        return dataclasses.replace(self, object_offset=(float(np.clip(ox + dx, -lim, lim)),
                                                        float(np.clip(oz + dz, -lim, lim))))

    def describe(self) -> dict:
        """The scene as plain numbers (for reports and for another renderer, e.g. Mitsuba): camera eye,
        target, up, vertical fov in degrees, image size, plane, object placement."""
        cam = self.render_camera()
        return {"eye": [float(v) for v in cam.eye], "target": [float(v) for v in cam.target],
                "up": [0.0, 1.0, 0.0], "fov_y_deg": float(cam.fov), "size": [int(v) for v in self.size],
                "plane": {"y": 0.0, "half_size": float(self.plane_half_size),
                          "albedo": None if self.plane_albedo is None else [float(v) for v in self.plane_albedo]},
                "object": {"position": [0.0, 0.0, 0.0], "on_ground": True, "unit_box": True,
                           "albedo": None if self.material is None else [float(v) for v in self.material.albedo]},
                "view": None if self.view is None else dataclasses.asdict(self.view),
                "camera_height": self.camera_height}


# --------------------------------------------------------------------------- the formula


def _plane_hits(camera: OrbitCamera, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(x, z, hit)`` (H, W) where each pixel's camera ray meets the plane y = 0 (``hit``: it looks down)."""
    d = camera.ray_directions(size)
    eye = camera.eye
    down = d[..., 1] < -1e-9
    t = np.where(down, -eye[1] / np.where(down, d[..., 1], -1.0), 0.0)
    return eye[0] + t * d[..., 0], eye[2] + t * d[..., 2], down


def differential_composite(plate, with_object, without_object) -> tuple[np.ndarray, np.ndarray]:
    """Debevec 1998 differential rendering of one frame (module docstring for the formula).

    ``plate`` (H, W, 3) linear; ``with_object`` (H, W, 4) the object and the shadowed plane, alpha the
    object's coverage in [0, 1]; ``without_object`` (H, W, ≥3) the plane alone. Returns
    ``(final (H, W, 3) float32 ≥ 0, alpha (H, W) float32)``.
    """
    plate = np.asarray(plate, np.float32)
    with_object = np.asarray(with_object, np.float32)
    without_object = np.asarray(without_object, np.float32)
    if plate.ndim != 3 or plate.shape[-1] != 3:
        raise InputError(f"plate has shape {plate.shape}; expected (H, W, 3)")
    if with_object.shape != plate.shape[:2] + (4,):
        raise InputError(f"the object pass has shape {with_object.shape}; expected {plate.shape[:2] + (4,)}")
    if without_object.shape[:2] != plate.shape[:2] or without_object.shape[-1] < 3:
        raise InputError(f"the proxy pass has shape {without_object.shape}; expected {plate.shape[:2]} x 3")
    alpha = np.clip(with_object[..., 3], 0.0, 1.0)
    keep = (1.0 - alpha)[..., None]
    final = keep * plate + (with_object[..., :3] - keep * without_object[..., :3])
    return np.maximum(final, 0.0).astype(np.float32), alpha.astype(np.float32)


# --------------------------------------------------------------------------- GPU side


def _clear_sky_bake(bake: AOBake) -> AOBake:
    """A bake whose plane sees the whole sky: AO 1 and the transfer of an unoccluded texel.

    Taken from the bake itself where a texel saw every direction (bitwise what the shadowed pass
    computes far from the object), else recomputed from the bake's directions."""
    ao = bake.plane_ao
    r = ao.shape[0]
    full = np.argwhere(ao >= 1.0)
    if len(full):
        i, j = full[0]
        transfer = bake.plane_transfer[i, j]
    else:
        dirs = np.asarray(bake.directions, np.float64)
        basis = _adapters.sh_basis(dirs, 2)
        transfer = ((4.0 / len(dirs)) * (np.maximum(dirs[:, 1], 0.0) @ basis)).astype(np.float32)
    return dataclasses.replace(bake, plane_ao=np.ones_like(ao),
                               plane_transfer=np.broadcast_to(transfer, (r, r, transfer.shape[-1])).copy())


@dataclasses.dataclass
class CompositeResult:
    """``image`` uint8 sRGB (post chain), ``linear`` (H, W, 3) float32 before it, ``plate`` the linear
    background used, ``alpha`` (H, W) object coverage, ``plane_albedo`` (3,), ``albedo_fit``
    (:class:`fitting.PlaneAlbedoFit` or None when given), ``timings_ms`` per step."""

    image: np.ndarray
    linear: np.ndarray
    plate: np.ndarray
    alpha: np.ndarray
    plane_albedo: np.ndarray
    albedo_fit: object
    timings_ms: dict


class Compositor(Releasable):
    """The two renderers of differential rendering on one context and environment.

    ``with_object`` draws the object and the plane with its contact shadows; ``without_object`` the
    plane alone (unshadowed, or with unoccluded transfer under PRT). ``mesh=None``: no object (the
    composite is then the plate).
    """

    def __init__(self, ctx: moderngl.Context, environment: Environment, scene: CompositeScene, *,
                 mesh: Mesh | None = None, bake: AOBake | None = None, bounce: bool = True, lighting=None):
        self.bounce = bool(bounce)
        #: a fitted diffuse lighting model (:class:`fitting.LightingFit`) drawn instead of the probe's SH, or None
        self.lighting = lighting
        self.ctx = ctx
        self.environment = environment
        self.scene = scene
        self.mesh = mesh
        self.bake = bake
        albedo = scene.plane_albedo if scene.plane_albedo is not None else (0.5, 0.5, 0.5)
        self.with_object = Renderer(ctx, environment, timer=None)
        self.without_object = Renderer(ctx, environment, timer=None)
        if mesh is not None:
            self.with_object.add_object(mesh, scene.material, ao=bake)
        self.with_object.set_plane(scene.plane_half_size, albedo, ao=bake if mesh is not None else None)
        self.without_object.set_plane(scene.plane_half_size, albedo, ao=None)
        if lighting is not None:
            for r in (self.with_object, self.without_object):
                r.set_diffuse_lighting(lighting)
        self._clear = _clear_sky_bake(bake) if (bake is not None and mesh is not None) else None
        self._clear_attached = False
        self._posts: dict[tuple, PostChain] = {}
        self._upload: dict[tuple, moderngl.Texture] = {}
        self._gpu: dict[tuple, tuple] = {}
        self._vao = None
        self._bounce_key = None

    # -- plane albedo ------------------------------------------------------------------

    def set_plane_albedo(self, albedo) -> None:
        rgb = tuple(float(a) for a in np.broadcast_to(np.asarray(albedo, float), (3,)))
        for r in (self.with_object, self.without_object):
            r.plane.albedo = rgb
        self.scene = dataclasses.replace(self.scene, plane_albedo=rgb)

    def _prepare(self, settings: RenderSettings) -> None:
        want = settings.prt and self._clear is not None
        if want != self._clear_attached:
            self.without_object.plane.set_ao(self._clear if want else None)
            self._clear_attached = want

    def plane_irradiance(self, settings: RenderSettings) -> np.ndarray:
        """E(+Y) (3,) as the unshadowed plane shader uses it: the SH irradiance at the renderer's order,
        or π Σ_k T_k L_k of the unoccluded transfer under PRT (so ρ/π·E is what the proxy renders); with
        the sun drawn as a light (``settings.sun_shadows``, :mod:`render.sun`) the SH part is the probe's
        remainder and the sun adds ``E_sun max(l_y, 0)``; under a fitted lighting model, the model's E(+Y)
        with its lights (the plane without the object has no shadows)."""
        if self.lighting is not None:
            e = np.asarray(self.lighting.irradiance_at(np.array([[0.0, 1.0, 0.0]])), np.float64)[0]
            return np.maximum(e, 0.0) * settings.env_scale
        env = self.environment
        sun = self.without_object.active_sun(settings)
        rem = sun is not None
        sun_e = sun.irradiance * max(float(sun.direction[1]), 0.0) if rem else np.zeros(3)
        if settings.prt and self._clear is not None:
            t = self._clear.plane_transfer[0, 0].astype(np.float64)
            sky = math.pi * (t @ env.radiance_uniform(2, without_sun=rem).astype(np.float64))
            return (sky + sun_e) * settings.env_scale
        e = np.asarray(env.irradiance_at((0.0, 1.0, 0.0), settings.sh_order, without_sun=rem), np.float64)
        return (np.maximum(e, 0.0) + sun_e) * settings.env_scale

    def plane_mask(self, size, settings: RenderSettings, camera: OrbitCamera | None = None) -> np.ndarray:
        """(H, W) bool: pixels wholly covered by the proxy plane (its normal AOV, supersampled)."""
        cam = camera or self.scene.render_camera()
        s = dataclasses.replace(settings, dynamic_env=False)
        normal = self.without_object.render_hdr(cam, size, s, objects=False, plane=True, background=False,
                                                aov="normal")
        return normal[..., 1] >= 0.999

    def fit_plane_albedo(self, plate: np.ndarray, settings: RenderSettings, *, robust: str = "huber"):
        """Fit the plane's albedo to ``plate`` (:func:`fitting.fit_plane_albedo`) and use it."""
        from fitting import fit_plane_albedo

        self._prepare(settings)
        h, w = plate.shape[:2]
        mask = self.plane_mask((w, h), settings)
        fit = fit_plane_albedo(plate, self.plane_irradiance(settings), mask, robust=robust)
        self.set_plane_albedo(np.clip(fit.albedo, 0.0, 1.0))
        return fit

    # -- light the object bounces onto the plane ------------------------------------------

    def bounce_radiance(self, settings: RenderSettings) -> np.ndarray:
        """L̄ (3,): the object's mean exit radiance towards the ground, ρ_obj/π · E(n_v) · AO_v (the diffuse
        shading at each vertex, SH irradiance at the frame's order: the remainder's when the sun is drawn as a
        light) averaged with weight (1 − n_y)/2 (the
        faces the ground can see: sides and underside, not the top): the compositor's own bounce term, used
        with ``RenderSettings(plane_bounce=False)`` (the renderer's per-point L̄(x) otherwise)."""
        if self.mesh is None or self.bake is None:
            return np.zeros(3)
        # the SH the object is drawn with: with the local ground (render.ground) it depends on the plane
        obj = self.with_object.objects[0]
        n = self.mesh.normals.astype(np.float64)
        if self.lighting is not None:  # the model at each vertex, its lights under the AO too (not their shadows)
            key = ("bounce", "model", id(self.lighting), settings.env_scale, obj.parts)
            irradiance = None
        else:
            irradiance = self.with_object.object_lighting(obj, settings)[1][: (settings.sh_order + 1) ** 2]
            key = ("bounce", settings.sh_order, settings.env_scale, obj.parts, irradiance.tobytes())
        cached = getattr(self, "_bounce_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        if irradiance is None:
            e = np.asarray(self.lighting.irradiance_at(n), np.float64)
        else:
            e = _adapters.sh_basis(n, settings.sh_order) @ irradiance.astype(np.float32).astype(np.float64)
        shade = np.maximum(e, 0.0) * self.bake.vertex_ao[:, None]
        # With the sun drawn as a light (render.sun) this is the remainder's bounce only: a uniform L̄ would
        # spread the sunlit side's light round the object, into its sun shadow (a directional bounce is
        # not modelled here; the renderer's local-ground bleeding does include the sun).
        weight = (1.0 - n[:, 1]) / 2.0
        k = obj.vertex_diffuse_color()  # (V, 3): ρ(1 − F0) at each vertex, the mesh's textures sampled there
        value = (weight @ (k * shade)) / math.pi / max(weight.sum(), 1e-12) * settings.env_scale
        self._bounce_cache = (key, value)
        return value

    def with_settings(self, settings: RenderSettings) -> RenderSettings:
        """The settings the ``with`` pass is drawn with: the renderer's plane bounce only if this compositor
        has the bounce on (``Compositor(bounce=False)`` leaves out both the renderer's and its own)."""
        if settings.plane_bounce and not self.bounce:
            return dataclasses.replace(settings, plane_bounce=False)
        return settings

    def bounce_map(self, size, settings: RenderSettings, camera: OrbitCamera | None = None) -> np.ndarray:
        """The one-bounce light the object adds to the plane in the composite, (H, W, 3) exit radiance at
        each pixel's ground point: ``ρ_plane · (1 − A(p)) · L̄``.

        Where the object hides the fraction 1 − A(p) of the cosine-weighted sky (A: the baked contact
        AO), the plane sees the object instead; taking the object as a diffuse emitter of radiance L̄,
        that part of the hemisphere adds the irradiance π L̄ (1 − A), and the Lambertian plane reflects
        ρ/π of it (the "ambient occlusion with bleeding" approximation). With ``settings.plane_bounce``
        (the default) this is the term the renderer draws into the ``with`` pass
        (:meth:`render.Renderer.plane_bounce_at`, L̄(x) per plane point, sun included; the CPU twin of the
        shader, float32 where the pass is float16); without it, the compositor's own term that
        :meth:`passes` adds (L̄ uniform, :meth:`bounce_radiance`). Zero outside the baked square (A = 1),
        with no object, with AO off, or with ``Compositor(bounce=False)``."""
        w, h = (int(v) for v in size)
        if not (self.bounce and settings.ao and settings.ibl and self.mesh is not None and self.bake is not None):
            return np.zeros((h, w, 3), np.float32)
        if settings.plane_bounce:
            gx, gz, down = _plane_hits(camera or self.scene.render_camera(), (w, h))
            half = self.scene.plane_half_size
            on = down & (np.abs(gx) <= half) & (np.abs(gz) <= half)
            out = np.zeros((h, w, 3))
            points = np.stack([gx[on], np.zeros(int(on.sum())), gz[on]], -1)
            out[on] = self.with_object.plane_bounce_at(points, settings) * settings.env_scale
            return out.astype(np.float32)
        return self._uniform_bounce_map((w, h), settings, camera)

    def _added_bounce(self, size, settings: RenderSettings, camera: OrbitCamera | None = None) -> np.ndarray:
        """The bounce :meth:`passes` adds to the ``with`` pass on the CPU: none when the renderer draws it."""
        w, h = (int(v) for v in size)
        if settings.plane_bounce:
            return np.zeros((h, w, 3), np.float32)
        return self.bounce_map(size, settings, camera)

    def _uniform_bounce_map(self, size, settings: RenderSettings, camera: OrbitCamera | None = None) -> np.ndarray:
        w, h = (int(v) for v in size)
        gx, gz, down = _plane_hits(camera or self.scene.render_camera(), (w, h))
        ao = self.bake.plane_ao.astype(np.float64)
        r = ao.shape[0]
        extent = float(self.bake.plane_extent)
        inside = down & (np.abs(gx) <= extent) & (np.abs(gz) <= extent)
        inside &= (np.abs(gx) <= self.scene.plane_half_size) & (np.abs(gz) <= self.scene.plane_half_size)
        # bilinear in the texture, texel centres at -extent + (i + 0.5) 2 extent / R (as GL samples it)
        fx = np.clip((gx + extent) / (2 * extent) * r - 0.5, 0, r - 1)
        fz = np.clip((gz + extent) / (2 * extent) * r - 0.5, 0, r - 1)
        x0, z0 = np.floor(fx).astype(int), np.floor(fz).astype(int)
        x1, z1 = np.minimum(x0 + 1, r - 1), np.minimum(z0 + 1, r - 1)
        ax, az = fx - x0, fz - z0
        a = ((ao[z0, x0] * (1 - ax) + ao[z0, x1] * ax) * (1 - az) + (ao[z1, x0] * (1 - ax) + ao[z1, x1] * ax) * az)
        occluded = np.where(inside, 1.0 - a, 0.0)
        rho = np.asarray(self.scene.plane_albedo if self.scene.plane_albedo is not None else (0.5,) * 3)
        return (occluded[..., None] * rho * self.bounce_radiance(settings)).astype(np.float32)

    # -- passes ---------------------------------------------------------------------

    def passes(self, size, settings: RenderSettings, camera: OrbitCamera | None = None):
        """``(with (H, W, 4), without (H, W, 4))`` linear float32, no skybox. The plane part of ``with``
        includes the light the object bounces onto it (:meth:`bounce_map`, unless ``bounce=False``)."""
        cam = camera or self.scene.render_camera()
        self._prepare(settings)
        with_pass = self.with_object.render_hdr(cam, size, self.with_settings(settings), background=False)
        flat = dataclasses.replace(settings, dynamic_env=False)
        without_pass = self.without_object.render_hdr(cam, size, flat, objects=False, background=False)
        if not settings.plane_bounce:  # else the renderer drew it (or, bounce=False, nothing)
            bounce = self.bounce_map(size, settings, cam)
            with_pass[..., :3] += (1.0 - np.clip(with_pass[..., 3:], 0.0, 1.0)) * bounce
        return with_pass, without_pass

    def composite_linear(self, plate: np.ndarray, settings: RenderSettings, camera: OrbitCamera | None = None):
        h, w = plate.shape[:2]
        if self.mesh is None:
            # No object: nothing to add. The passes would give exactly this too (same draw twice);
            # skipping them saves two renders.
            return plate.astype(np.float32).copy(), np.zeros((h, w), np.float32)
        with_pass, without_pass = self.passes((w, h), settings, camera)
        return differential_composite(plate, with_pass, without_pass)

    def composite_texture(self, plate_texture: moderngl.Texture, settings: RenderSettings,
                          camera: OrbitCamera | None = None) -> moderngl.Texture:
        """The composite computed on the GPU (``shaders/composite.glsl``, the formula of
        :func:`differential_composite`), without reading anything back: for the preview.

        ``plate_texture``: the plate as a float texture (:meth:`upload` with ``slot="plate"``); returns an
        RGBA32F texture of its size (alpha: coverage), valid until the next call."""
        size = tuple(plate_texture.size)
        if self.mesh is None:
            return plate_texture
        cam = camera or self.scene.render_camera()
        self._prepare(settings)
        with_tex = self.with_object.render_hdr_texture(cam, size, self.with_settings(settings), background=False)
        flat = dataclasses.replace(settings, dynamic_env=False)
        without_tex = self.without_object.render_hdr_texture(cam, size, flat, objects=False, background=False)
        bounce_key = (size, tuple(cam.target), settings.sh_order, settings.ao, self.scene.plane_albedo,
                      settings.local_ground, settings.local_ground_shadows, settings.sun_shadows,
                      settings.plane_bounce, settings.prt, settings.ibl, settings.env_scale)
        if self._bounce_key != bounce_key:  # CPU, once per object position (cheap: rays and one lookup)
            bounce = self._added_bounce(size, settings, cam)
            self.upload(bounce, slot="bounce")
            self._bounce_key = bounce_key
        bounce_tex = self._upload[("bounce", size[0], size[1])]
        target = self._gpu.get(size)
        if target is None:
            tex = self.ctx.texture(size, 4, dtype="f4")
            target = self._gpu[size] = (tex, self.ctx.framebuffer([tex]))
        prog = load_program(self.ctx, "composite")
        if self._vao is None:
            self._vao = self.ctx.vertex_array(prog, [])
        target[1].use()
        self.ctx.disable(moderngl.DEPTH_TEST | moderngl.BLEND | moderngl.CULL_FACE)
        for unit, (name, tex) in enumerate((("u_plate", plate_texture), ("u_with", with_tex),
                                            ("u_without", without_tex), ("u_bounce", bounce_tex))):
            tex.use(unit)
            prog[name].value = unit
        self._vao.render(moderngl.TRIANGLES, vertices=3)
        return target[0]

    def post_process(self, linear: np.ndarray, alpha: np.ndarray, post: PostSettings, *, dt: float = 0.0):
        """Run the post chain on a linear frame (uploaded as RGBA32F); returns (uint8 image, texture)."""
        tex = self.upload(linear, alpha)
        h, w = linear.shape[:2]
        chain = self._post_chain((w, h))
        chain.run(tex, post, dt=dt)
        return chain.read_output(), tex

    def upload(self, linear: np.ndarray, alpha: np.ndarray | None = None, *, slot: str = "frame") -> moderngl.Texture:
        """``linear`` (H, W, 3) and ``alpha`` (H, W) (default 0) into an RGBA32F texture kept per size and
        ``slot`` (``"frame"``: a composite for the post chain, ``"plate"``, ``"bounce"``: inputs of the GPU path)."""
        h, w = linear.shape[:2]
        if alpha is None:
            alpha = np.zeros((h, w), np.float32)
        tex = self._upload.get((slot, w, h))
        if tex is None:
            tex = self._upload[(slot, w, h)] = self.ctx.texture((w, h), 4, dtype="f4")
        rgba = np.concatenate([linear, alpha[..., None]], -1)[::-1]  # GL rows bottom-up
        tex.write(np.ascontiguousarray(rgba, np.float32).tobytes())
        return tex

    def _post_chain(self, size) -> PostChain:
        chain = self._posts.get(tuple(size))
        if chain is None:
            chain = self._posts[tuple(size)] = PostChain(self.ctx, tuple(size))
        return chain

    def release(self) -> None:
        park_framebuffer(self.ctx)
        for chain in self._posts.values():
            chain.release()
        self._posts.clear()
        for tex in self._upload.values():
            tex.release()
        self._upload.clear()
        for tex, fbo in self._gpu.values():
            fbo.release()
            tex.release()
        self._gpu.clear()
        if self._vao is not None:
            self._vao.release()
            self._vao = None
        self.with_object.release()
        self.without_object.release()


def composite(ctx: moderngl.Context, environment: Environment, scene: CompositeScene, *,
              plate: np.ndarray | None = None, probe_image: np.ndarray | None = None, mapping: str = "equirect",
              mesh: Mesh | None = None, bake: AOBake | None = None,
              settings: RenderSettings = RenderSettings(supersample=2), post: PostSettings = PostSettings(),
              robust: str = "huber", lighting=None) -> CompositeResult:
    """Render ``mesh`` into the plate by differential rendering; the whole pipeline of one frame.

    ``plate``: a linear photograph taken with ``scene.camera`` (size ``scene.size``), or None to cut it
    from ``probe_image`` (``mapping``) along the scene's camera rays (:func:`plate_from_probe`).
    ``environment`` is the same probe on the GPU (:meth:`Environment.from_probe`). The plane's albedo
    is ``scene.plane_albedo`` or fitted from the plate. ``bake``: the object's AO bake (contact
    shadows; its transfer under ``settings.prt``). ``lighting``: a fitted diffuse model
    (:class:`fitting.LightingFit`, e.g. ``fitting.load_lighting("light.json")``) lights the object and
    the plane instead of the probe's SH (:meth:`render.Renderer.set_diffuse_lighting`); the local ground,
    PRT and the renderer's plane bounce need the probe's radiance, so the settings turn them off (the
    compositor's own bounce, from the model, stays), and the bake should have the ground occluding.
    """
    if lighting is not None:
        if settings.prt:
            raise InputError("PRT needs the probe's SH radiance; it does not combine with a lighting model")
        settings = dataclasses.replace(settings, local_ground=False, plane_bounce=False)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    w, h = (int(v) for v in scene.size)
    if plate is None:
        if probe_image is None:
            raise InputError("give a background plate or the probe image to cut the plate from")
        plate = plate_from_probe(probe_image, mapping, scene.camera, (w, h))
    plate = np.asarray(plate, np.float32)
    if plate.shape != (h, w, 3):
        raise InputError(f"the plate is {plate.shape[1]}x{plate.shape[0]}; the scene is {w}x{h}: "
                         "give --size equal to the plate's size (or leave it out)")
    check_finite("plate", plate)
    plate = np.maximum(plate, 0.0)
    timings["plate"] = (time.perf_counter() - t0) * 1e3
    with Compositor(ctx, environment, scene, mesh=mesh, bake=bake, lighting=lighting) as comp:
        fit = None
        t0 = time.perf_counter()
        if scene.plane_albedo is None:
            fit = comp.fit_plane_albedo(plate, settings, robust=robust)
        timings["albedo_fit"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        linear, alpha = comp.composite_linear(plate, settings)
        timings["passes"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        image, _ = comp.post_process(linear, alpha, post)
        timings["post"] = (time.perf_counter() - t0) * 1e3
        albedo = np.asarray(comp.scene.plane_albedo, np.float64)
    return CompositeResult(image, linear, plate, alpha, albedo, fit, timings)


# --------------------------------------------------------------------------- preview hook


class CompositePreview(Releasable):
    """Stands in for a :class:`Renderer` in :func:`render.preview.run_preview`: each frame is the
    composite over the plate, with the object movable on the plane.

    The preview's own mouse drag orbits *its* camera, which a composite must ignore (the plate was
    taken from one place), so this reads the window's input itself: arrow keys move the object by
    ``step`` world units along the camera's ground axes, a left-button drag moves it with the cursor
    (0.01 units per pixel). Needs ``render_hdr_texture``, ``timer``, ``_post_chain`` and ``release``:
    the members the preview loop calls.
    """

    def __init__(self, compositor: Compositor, *, probe_image=None, mapping: str = "equirect", plate=None,
                 step: float = 0.05):
        self.compositor = compositor
        self.ctx = compositor.ctx
        self.timer = StageTimer(self.ctx, "wall")
        self.probe_image = probe_image
        self.mapping = mapping
        self.photo = plate
        self.step = float(step)
        self._plates: dict[tuple, np.ndarray] = {}
        self._drag: tuple[float, float] | None = None
        self._plate_size = None
        self.window = None  # the glfw window whose keys and mouse move the object (set by preview_factory)

    @property
    def scene(self) -> CompositeScene:
        return self.compositor.scene

    def plate(self, size) -> np.ndarray:
        key = tuple(size)
        if key not in self._plates:
            if self.photo is not None:
                self._plates[key] = resize_plate(self.photo, key)
            else:
                self._plates[key] = plate_from_probe(self.probe_image, self.mapping, self.scene.camera, key)
        return self._plates[key]

    def move(self, right: float, forward: float) -> None:
        """Move the object ``right``/``forward`` world units along the camera's ground axes."""
        az = math.radians(self.scene.camera.azimuth)
        # The orbit camera looks along −(sin az, ·, cos az): forward on the ground, right = forward × up.
        fwd = np.array([-math.sin(az), -math.cos(az)])
        rgt = np.array([math.cos(az), -math.sin(az)])
        d = right * rgt + forward * fwd
        self.compositor.scene = self.scene.moved(float(d[0]), float(d[1]))

    def poll_input(self) -> None:
        try:
            import glfw
        except ImportError:  # pragma: no cover - glfw is a dependency of the preview
            return
        window = self.window
        if not window:
            return
        keys = ((glfw.KEY_LEFT, -1, 0), (glfw.KEY_RIGHT, 1, 0), (glfw.KEY_UP, 0, 1), (glfw.KEY_DOWN, 0, -1))
        for key, r, f in keys:
            if glfw.get_key(window, key) == glfw.PRESS:
                self.move(r * self.step, f * self.step)
        if glfw.get_mouse_button(window, glfw.MOUSE_BUTTON_LEFT) == glfw.PRESS:
            x, y = glfw.get_cursor_pos(window)
            if self._drag is not None:
                self.move((x - self._drag[0]) * 0.01, -(y - self._drag[1]) * 0.01)
            self._drag = (x, y)
        else:
            self._drag = None

    def render_hdr_texture(self, camera, size, settings: RenderSettings = RenderSettings()) -> moderngl.Texture:
        self.poll_input()
        w, h = (int(v) for v in size)
        if self._plate_size != (w, h):  # upload the plate once per window size
            self.compositor.upload(self.plate((w, h)), slot="plate")
            self._plate_size = (w, h)
        plate_tex = self.compositor._upload[("plate", w, h)]
        with self.timer.stage("composite"):
            tex = self.compositor.composite_texture(plate_tex, settings)
        return tex

    def _post_chain(self, size) -> PostChain:
        chain = self.compositor._post_chain(size)
        chain.timer = self.timer
        return chain

    def release(self) -> None:
        self.compositor.release()


def preview_factory(probe_image, mapping: str, scene: CompositeScene, *, mesh=None, ao_directions: int = 64,
                    plate=None, settings: RenderSettings = RenderSettings(), cube_size: int = 128,
                    cache=True, robust: str = "huber", progress=None, lighting=None):
    """``factory(ctx) -> (CompositePreview, [environment])`` for :func:`render.preview.run_preview`:
    loads the probe, bakes AO, fits the plane albedo to the plate (cut from the probe when ``plate`` is
    None) and returns the composite stand-in. The preview's ``--composite`` option calls this."""
    say = progress or (lambda msg: None)

    def factory(ctx):
        from .ao import AOSettings, bake_ao, ground_occludes

        say("loading the probe onto the GPU (cube map, prefiltered mips, SH)")
        env = Environment.from_probe(ctx, probe_image, mapping, cube_size=cube_size)
        bake = None
        if mesh is not None and ao_directions > 0:
            say(f"baking AO from {ao_directions} directions")
            bake = bake_ao(ctx, mesh, AOSettings(directions=ao_directions, ground=ground_occludes(True, settings.local_ground)),
                           cache=cache)
        comp = Compositor(ctx, env, scene, mesh=mesh, bake=bake, lighting=lighting)
        view = CompositePreview(comp, probe_image=probe_image, mapping=mapping, plate=plate)
        view.window = _current_window()  # the factory runs inside the preview's window context
        if scene.plane_albedo is None:
            fit = comp.fit_plane_albedo(view.plate(scene.size), settings, robust=robust)
            say(f"plane albedo {np.round(fit.albedo, 3).tolist()} from {fit.pixels} plate pixels")
        return view, [env]

    return factory


def _current_window():
    """The glfw window whose context is current (None headless, where glfw is not initialised)."""
    import warnings

    try:
        import glfw

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # glfw warns when it was never initialised
            return glfw.get_current_context() or None
    except Exception:  # glfw missing, or set to raise on errors
        return None
