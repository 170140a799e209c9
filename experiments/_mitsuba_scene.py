"""sonda's bunny-on-a-plane scene as a Mitsuba 3 scene: the path-traced reference of the renderer.

One :class:`SceneDescription` (mesh resting on y = 0, ground-plane square, diffuse albedos, an
equirect probe, an :class:`render.OrbitCamera`, image size) is turned into

* a Mitsuba 3 scene (``scalar_rgb`` variant, the CPU variant that works everywhere; the ``llvm_*``
  variants abort with LLVM 15 on AVX-512 processors): ``perspective`` sensor with the same
  vertical field of view and pose (``look_at`` from the orbit camera's eye to its target, +Y up), an
  ``hdrfilm`` with a box reconstruction filter (sonda box-filters its supersamples), the mesh with
  its own vertex normals (both renderers interpolate them), a ``rectangle`` rotated so its normal
  is +Y and scaled to the plane's half size, ``diffuse`` BSDFs, and an ``envmap`` emitter given the
  probe as is. Mitsuba's envmap maps pixel (i, j) of an H × W image to
  d = (sin θ sin φ, cos θ, −sin θ cos φ), θ = π (i + ½)/H, φ = 2π (j + ½)/W, which is sonda's
  lat-long convention (DESIGN.md), so no rotation is needed; ``tests/test_ground_truth.py`` checks
  it by rendering the bare environment through the camera and comparing with the probe looked up
  along :meth:`render.OrbitCamera.ray_directions`.
* the same scene in sonda's renderer (:func:`sonda_renderer`).

Mitsuba is optional (``pip install -e '.[experiments]'``): :func:`import_mitsuba` returns None
when it is missing. Renders are cached on disk (``$SONDA_CACHE/mitsuba``) keyed by the scene and
the sampling parameters, so ``ground_truth`` and ``ao`` share one reference.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

MITSUBA_VARIANT = "scalar_rgb"
_CACHE_VERSION = 2


def import_mitsuba(threads: int | None = None):
    """The ``mitsuba`` module with the ``scalar_rgb`` variant set, or None when Mitsuba is not installed.

    ``threads``: render threads (default: ``$SONDA_MITSUBA_THREADS`` or 2, this machine's cores).
    """
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError:
        return None
    mi.set_variant(MITSUBA_VARIANT)
    mi.set_log_level(mi.LogLevel.Warn)
    n = threads if threads is not None else int(os.environ.get("SONDA_MITSUBA_THREADS", "2"))
    dr.set_thread_count(max(1, n))
    return mi


@dataclasses.dataclass(frozen=True, eq=False)
class SceneDescription:
    """What both renderers draw: ``mesh`` (render.Mesh in world space, resting on y = 0) of diffuse
    ``object_albedo``, the square ``|x|, |z| ≤ plane_half_size`` of y = 0 of diffuse ``plane_albedo``,
    the equirect ``probe`` (H, W, 3) linear radiance times ``env_scale``, seen by ``camera``
    (render.OrbitCamera) at ``size`` = (width, height) pixels. ``name`` labels the probe."""

    mesh: object
    probe: np.ndarray
    camera: object
    size: tuple[int, int] = (256, 256)
    object_albedo: tuple[float, float, float] = (0.5, 0.5, 0.5)
    plane_albedo: tuple[float, float, float] = (0.5, 0.5, 0.5)
    plane_half_size: float = 3.0
    env_scale: float = 1.0
    name: str = "probe"

    def digest(self) -> str:
        """SHA-256 of everything that changes the image (the cache key's scene part)."""
        h = hashlib.sha256()
        h.update(self.mesh.digest().encode())
        h.update(np.ascontiguousarray(self.probe, np.float32).tobytes())
        cam = self.camera
        h.update(json.dumps([list(map(float, cam.eye)), list(map(float, cam.target)), float(cam.fov),
                             list(self.size), list(self.object_albedo), list(self.plane_albedo),
                             self.plane_half_size, self.env_scale]).encode())
        return h.hexdigest()


# ----------------------------------------------------------------------------- Mitsuba scene
def _mesh_shape(mi, mesh, albedo):
    bsdf = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": list(map(float, albedo))}})
    props = mi.Properties()
    props["bsdf"] = bsdf
    shape = mi.Mesh(mesh.name, mesh.vertex_count, int(mesh.faces.shape[0]), props=props, has_vertex_normals=True)
    params = mi.traverse(shape)
    params["vertex_positions"] = np.ascontiguousarray(mesh.positions, np.float32).ravel()
    params["vertex_normals"] = np.ascontiguousarray(mesh.normals, np.float32).ravel()
    params["faces"] = np.ascontiguousarray(mesh.faces, np.uint32).ravel()
    params.update()
    return shape


def plane_to_world(half_size: float) -> np.ndarray:
    """Mitsuba's ``rectangle`` is [−1, 1]² in z = 0 with normal +Z: rotate −90° about X (+Z → +Y,
    +Y → −Z) and scale by the half size, giving the square |x|, |z| ≤ half_size of y = 0, normal +Y."""
    s = float(half_size)
    return np.array([[s, 0, 0, 0], [0, 0, 1, 0], [0, -s, 0, 0], [0, 0, 0, 1]], np.float64)


def sensor_dict(mi, camera, size, *, spp: int = 64, seed: int = 0) -> dict:
    """A perspective sensor matching ``camera`` (render.OrbitCamera): vertical fov, eye, target, +Y up."""
    w, h = (int(v) for v in size)
    return {
        "type": "perspective",
        "fov_axis": "y",
        "fov": float(camera.fov),
        "near_clip": float(camera.near),
        "far_clip": float(camera.far),
        "to_world": mi.ScalarTransform4f().look_at(origin=[float(v) for v in camera.eye],
                                                   target=[float(v) for v in camera.target], up=[0.0, 1.0, 0.0]),
        "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
        "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"},
                 "pixel_format": "rgb", "component_format": "float32"},
    }


def scene_dict(mi, desc: SceneDescription, *, max_depth: int = 5, spp: int = 64, seed: int = 0,
               objects: bool = True, plane: bool = True) -> dict:
    """The Mitsuba scene dictionary of ``desc``: ``path`` integrator of ``max_depth`` (1: emitters seen
    directly; 2: direct lighting with shadows, no interreflection; ≥ 3: interreflection)."""
    probe = np.ascontiguousarray(np.asarray(desc.probe, np.float32)[..., :3])
    d = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(max_depth), "hide_emitters": False},
        "sensor": sensor_dict(mi, desc.camera, desc.size, spp=spp, seed=seed),
        "env": {"type": "envmap", "bitmap": mi.Bitmap(probe), "scale": float(desc.env_scale)},
    }
    if objects:
        d["object"] = _mesh_shape(mi, desc.mesh, desc.object_albedo)
    if plane:
        d["plane"] = {"type": "rectangle", "to_world": mi.ScalarTransform4f(plane_to_world(desc.plane_half_size).tolist()),
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb",
                                                                  "value": list(map(float, desc.plane_albedo))}}}
    return d


def mitsuba_cache_dir() -> Path:
    from render.ao import cache_dir

    return cache_dir() / "mitsuba"


@dataclasses.dataclass
class Reference:
    """A Mitsuba render: ``image`` (H, W, 3) float32, the mean of ``halves`` (2, H, W, 3) rendered with
    independent seeds at spp/2 each (their difference estimates the Monte Carlo error),
    ``seconds`` the wall time of both, ``cpu_seconds`` their CPU time (all threads of this process:
    robust to a shared machine's load), ``spp`` in total, ``max_depth``, ``threads``."""

    image: np.ndarray
    halves: np.ndarray
    seconds: float
    cpu_seconds: float
    spp: int
    max_depth: int
    threads: int

    def noise_sigma(self) -> np.ndarray:
        """Per-pixel standard error of ``image`` (H, W, 3): |a − b|/2 for halves a, b.

        Each half has variance 2σ² (half the samples), so a − b has variance 4σ² and |a − b|/2
        is an (unbiased in square) one-sample estimate of σ, the error of their mean."""
        return np.abs(self.halves[0] - self.halves[1]) * 0.5


def render_mitsuba(desc: SceneDescription, *, spp: int = 256, max_depth: int = 5, seed: int = 0,
                   threads: int | None = None, cache: bool = True, objects: bool = True,
                   plane: bool = True) -> Reference:
    """Path-trace ``desc`` with Mitsuba 3 (two independent halves of ``spp``/2 samples, seeds ``seed``
    and ``seed + 1``). Cached under :func:`mitsuba_cache_dir` when ``cache`` (the stored wall time is
    the one measured when it was rendered). Raises ImportError when Mitsuba is missing."""
    mi = import_mitsuba(threads)
    if mi is None:
        raise ImportError("mitsuba is not installed: pip install -e '.[experiments]'")
    import drjit as dr

    half = max(1, int(spp) // 2)
    key = hashlib.sha256(json.dumps([desc.digest(), half, max_depth, seed, objects, plane, _CACHE_VERSION,
                                     mi.__version__]).encode()).hexdigest()[:32]
    path = mitsuba_cache_dir() / f"{key}.npz"
    if cache and path.is_file():
        try:
            with np.load(path) as z:
                return Reference(z["image"], z["halves"], float(z["seconds"]), float(z["cpu_seconds"]), int(z["spp"]),
                                 int(z["max_depth"]), int(z["threads"]))
        except (OSError, KeyError, ValueError):
            pass  # damaged entry: render again
    halves = []
    start, cpu_start = time.perf_counter(), time.process_time()
    for s in (seed, seed + 1):
        scene = mi.load_dict(scene_dict(mi, desc, max_depth=max_depth, spp=half, seed=s, objects=objects, plane=plane))
        img = mi.render(scene, spp=half, seed=s)
        halves.append(np.array(img, dtype=np.float32)[..., :3])
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    halves = np.stack(halves)
    ref = Reference(halves.mean(0), halves, seconds, cpu_seconds, 2 * half, int(max_depth), int(dr.thread_count()))
    if cache:
        from irradiance import atomic_output

        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(path, overwrite=True) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, image=ref.image, halves=ref.halves, seconds=ref.seconds,
                                    cpu_seconds=ref.cpu_seconds, spp=ref.spp,
                                    max_depth=ref.max_depth, threads=ref.threads)
    return ref


# ----------------------------------------------------------------------------- sonda side
def sonda_renderer(ctx, desc: SceneDescription, *, cube_size: int = 128, ao=None, timer: str | None = "both"):
    """sonda's :class:`render.Renderer` for ``desc`` (environment from the probe, the mesh as a diffuse
    object with AO bake ``ao``, the ground plane with the same bake's contact shadows). Returns
    ``(renderer, environment)``; release both."""
    from render import Environment, Material, Renderer

    env = Environment.from_probe(ctx, np.asarray(desc.probe, np.float32), "equirect", cube_size=cube_size)
    renderer = Renderer(ctx, env, timer=timer)
    obj = renderer.add_object(desc.mesh, Material.diffuse(desc.object_albedo), ao=ao)
    renderer.set_plane(desc.plane_half_size, desc.plane_albedo, ao=ao)
    return renderer, env, obj


def plane_coverage(camera, size, half_size: float) -> np.ndarray:
    """(H, W) bool: the pixel centre's camera ray meets the square |x|, |z| ≤ half_size of y = 0 (in front)."""
    d = camera.ray_directions(tuple(size))
    eye = np.asarray(camera.eye, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -eye[1] / d[..., 1]
    hit = eye + t[..., None] * d
    return (t > 0) & (np.abs(hit[..., 0]) <= half_size) & (np.abs(hit[..., 2]) <= half_size)


def erode(mask: np.ndarray, pixels: int = 1) -> np.ndarray:
    """Binary erosion by a (2p+1)² square (drops antialiased edge pixels from an error mask)."""
    from scipy import ndimage

    if pixels <= 0:
        return mask.copy()
    return ndimage.binary_erosion(mask, structure=np.ones((2 * pixels + 1,) * 2, bool), border_value=0)


def region_masks(alpha: np.ndarray, camera, size, half_size: float, margin: int = 1) -> dict[str, np.ndarray]:
    """The pixels an error is measured on: ``object`` (sonda's coverage alpha = 1, eroded by ``margin``
    pixels) and ``plane`` (the plane's coverage minus the object's, both edges eroded)."""
    obj = alpha >= 0.999
    any_obj = alpha > 1e-3
    plane = erode(plane_coverage(camera, size, half_size) & ~any_obj, margin)
    return {"object": erode(obj, margin), "plane": plane}


def relative_error(image: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(mean relative error, mean signed relative error) over ``mask``, per pixel on the RGB sum:
    e = |Σ_c I_c − Σ_c R_c| / Σ_c R_c (the relative error of the pixel's luminance-like total;
    the signed one shows a bias: negative = too dark)."""
    i = np.asarray(image, np.float64)[..., :3].sum(-1)[mask]
    r = np.asarray(reference, np.float64)[..., :3].sum(-1)[mask]
    r = np.maximum(r, 1e-12)
    rel = (i - r) / r
    return float(np.mean(np.abs(rel))), float(np.mean(rel))
