"""Ambient occlusion: direction count and bake method → per-vertex error and bake time; AO vs PRT vs Mitsuba.

Part 1, the bake (the bunny of data/meshes/bunny.obj on the plane y = 0, which occludes every
direction below the horizon for the mesh's vertices, as ``render.ao`` does):

* GPU: ``render.ao.bake_ao`` (orthographic depth maps along N Fibonacci directions, shadow-map test
  with a 1.5-texel bias) at N = 16 … 512 and depth-map resolutions 128 … 512;
* ray cast: the same N directions (``render.ao.sphere_directions``, same seed), visibility by exact
  ray–triangle tests through Mitsuba 3's scene intersector (``Scene.ray_test``, scalar variant: one
  Python call per ray). trimesh's ray module (``RayMeshIntersector``, rtree candidates + NumPy
  Möller–Trumbore) was the first choice; it gives the same answers but runs ~1 ms per ray here,
  100× slower, so it is timed on a sample only.
* reference: the ray cast with ``reference_directions`` directions (a different lattice rotation):
  AO = Σ V_j c_j / Σ c_j with c_j = max(n·ω_j, 0) for the vertices, and for the plane's contact-shadow
  texels (normal +Y, occluded by the bunny only). Its own error is estimated from a half-size
  lattice of another rotation.
* error: mean and max |AO − AO_ref| over the vertices (AO ∈ [0, 1]), the same over the plane texels,
  and the relative L2 error of the order-2 transfer vectors; bake time is wall clock on this machine.

Part 2, the image: plain AO vs shadowed transfer (PRT) at each direction count against the Mitsuba
references of ``experiments.ground_truth`` (path-traced, and direct lighting only), object and plane
separately, on 4×4 blocks (so that the reference's noise is small; see ground_truth.md), with the
ground occluding (the renderer as it is) and with the ground in the probe (the analysis variant of
ground_truth). Mitsuba renders are shared with ground_truth through the disk cache.

Writes experiments/results/ao.md and ao.png. Entry point: :func:`run`.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from ._common import Result, Skip, log_progress, markdown_table, new_figure, save_figure, write_report
from . import _mitsuba_scene as ms
from . import ground_truth as gt

NAME = "ao"


@dataclasses.dataclass(frozen=True)
class Config:
    gpu_directions: tuple[int, ...] = (16, 32, 64, 128, 256, 512)
    gpu_resolutions: tuple[int, ...] = (128, 256, 512)
    resolution_directions: int = 256
    ray_directions: tuple[int, ...] = (16, 64, 256)
    reference_directions: int = 2048
    plane_resolution: int = 32
    image_directions: tuple[int, ...] = (16, 64, 256)
    trimesh_rays: int = 2000
    repeats: int = 3          # bake timings: the fastest of this many (a shared machine's noise only adds)
    image: gt.Config = gt.FULL


FULL = Config()
QUICK = Config(gpu_directions=(16, 64), gpu_resolutions=(128, 256), resolution_directions=64, ray_directions=(16,),
               reference_directions=256, plane_resolution=8, image_directions=(16, 64), trimesh_rays=200,
               repeats=1, image=gt.QUICK)


# ----------------------------------------------------------------------------- ray-cast bake
class RayCaster:
    """Exact visibility through Mitsuba 3's intersector for the mesh alone (the ground is handled by
    the caller: it blocks ω_y < 0 for the mesh's vertices)."""

    def __init__(self, mesh):
        self.mi = ms.import_mitsuba()
        self.scene = self.mi.load_dict({"type": "scene", "object": ms._mesh_shape(self.mi, mesh, (0.5, 0.5, 0.5))})

    def visible(self, origins: np.ndarray, dirs: np.ndarray, skip: np.ndarray | None = None) -> np.ndarray:
        """(P, N) bool: the ray from origin p along ω_j leaves the mesh. ``skip`` (P, N): pairs not cast
        (their cosine weight is 0 or the ground blocks them), reported as not visible."""
        mi = self.mi
        test, ray, point, vector = self.scene.ray_test, mi.Ray3f, mi.Point3f, mi.Vector3f
        out = np.zeros((origins.shape[0], dirs.shape[0]), bool)
        dl = [vector(*d) for d in dirs.tolist()]
        for i, o in enumerate(origins.tolist()):
            po = point(*o)
            row = out[i]
            todo = range(len(dl)) if skip is None else np.flatnonzero(~skip[i])
            for j in todo:
                row[j] = not test(ray(po, dl[j]))
        return out


def raycast_bake(caster: RayCaster, mesh, dirs: np.ndarray, plane_points: np.ndarray, *, offset: float = 1e-4):
    """Per-vertex AO and order-2 transfer, plane-texel AO, by ray casting along ``dirs`` (N, 3).

    Same estimators as ``render.ao`` (AO = Σ V c / Σ c; T_k = (4/N) Σ V c Y_k): origins are nudged
    ``offset`` along the normal (mesh units: the unit box) against self-intersection."""
    from render import _adapters

    p = mesh.positions.astype(np.float64)
    n = mesh.normals.astype(np.float64)
    cos = np.maximum(n @ dirs.T, 0.0)                      # (V, N)
    below = (dirs[:, 1] < 0)[None, :] & (p[:, 1:2] >= -1e-6)  # the ground occludes
    vis = caster.visible(p + offset * n, dirs, skip=(cos <= 0) | below)
    w = vis * cos
    ao = w.sum(1) / np.maximum(cos.sum(1), 1e-12)
    transfer = (4.0 / dirs.shape[0]) * (w @ _adapters.sh_basis(dirs, 2))
    cos_p = np.maximum(dirs[:, 1], 0.0)
    vis_p = caster.visible(plane_points + np.array([0.0, offset, 0.0]), dirs,
                           skip=np.broadcast_to(cos_p <= 0, (plane_points.shape[0], dirs.shape[0])))
    plane_ao = (vis_p * cos_p).sum(1) / max(cos_p.sum(), 1e-12)
    return ao, transfer, plane_ao


def _plane_points(extent: float, r: int, bake_resolution: int) -> np.ndarray:
    """r × r texel centres of the bake's plane texture (bake_resolution², every (bake_resolution/r)-th)."""
    stride = max(1, bake_resolution // r)
    c = (-extent + (np.arange(bake_resolution) + 0.5) * 2 * extent / bake_resolution)[stride // 2::stride]
    x, z = np.meshgrid(c, c)
    return np.stack([x, np.zeros_like(x), z], -1).reshape(-1, 3)


def _sample_plane_ao(plane_ao: np.ndarray, extent: float, points: np.ndarray) -> np.ndarray:
    """Nearest texel of a baked (R, R) plane AO texture (row: z, column: x) at plane points."""
    r = plane_ao.shape[0]
    j = np.clip(((points[:, 0] + extent) / (2 * extent) * r).astype(int), 0, r - 1)
    i = np.clip(((points[:, 2] + extent) / (2 * extent) * r).astype(int), 0, r - 1)
    return plane_ao[i, j]


def _trimesh_check(mesh, n_rays: int, seed: int):
    """(seconds per ray, agreement with Mitsuba) of trimesh's RayMeshIntersector on ``n_rays`` random rays."""
    try:
        import trimesh
        from trimesh.ray.ray_triangle import RayMeshIntersector
        import rtree  # noqa: F401  (RayMeshIntersector needs it)
    except ImportError:
        return None, None
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, mesh.vertex_count, n_rays)
    d = rng.normal(size=(n_rays, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = mesh.positions[idx].astype(np.float64) + 1e-4 * mesh.normals[idx]
    tm = trimesh.Trimesh(mesh.positions, mesh.faces, process=False)
    t0 = time.perf_counter()
    hit_t = RayMeshIntersector(tm).intersects_any(o, d)
    per_ray = (time.perf_counter() - t0) / n_rays
    caster = RayCaster(mesh)
    mi = caster.mi
    hit_m = np.array([caster.scene.ray_test(mi.Ray3f(mi.Point3f(*a), mi.Vector3f(*b))) for a, b in zip(o.tolist(), d.tolist())])
    return per_ray, float(np.mean(hit_t == hit_m))


# ----------------------------------------------------------------------------- run
def _timed(fn, repeats: int):
    """((fastest wall s, fastest CPU s), last result) over ``repeats`` calls."""
    walls, cpus, result = [], [], None
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return (min(walls), min(cpus)), result


def run(out: Path, *, quick: bool = False) -> Result:
    start = time.perf_counter()
    cfg = QUICK if quick else FULL
    if ms.import_mitsuba() is None:
        raise Skip("Mitsuba 3 is not installed (pip install -e '.[experiments]'): it is both the ray caster "
                   "and the image reference here")
    import irradiance
    from render import load_mesh
    from render.ao import AOSettings, bake_ao, sphere_directions
    from render.context import RenderError, headless_context, release_programs

    try:
        ctx = headless_context()
    except RenderError as exc:
        raise Skip(f"no OpenGL 3.3 context: {exc}") from None
    mesh = load_mesh(irradiance.sample_data("meshes", "bunny.obj"))
    extent = AOSettings().plane_extent
    plane_pts = _plane_points(extent, cfg.plane_resolution, AOSettings().plane_resolution)
    caster = RayCaster(mesh)

    # reference and its own error (two lattices of other rotations)
    t0 = time.perf_counter()
    ref_dirs = sphere_directions(cfg.reference_directions, seed=101)
    ref_ao, ref_t, ref_plane = raycast_bake(caster, mesh, ref_dirs, plane_pts)
    ref_s = time.perf_counter() - t0
    half_ao, _, half_plane = raycast_bake(caster, mesh, sphere_directions(cfg.reference_directions // 2, seed=202),
                                          plane_pts)
    # error of the half-size lattice; the full one is about half of it for a quasi-random lattice (~1/N)
    ref_err = float(np.mean(np.abs(half_ao - ref_ao)))
    ref_err_plane = float(np.mean(np.abs(half_plane - ref_plane)))
    log_progress(NAME, f"ray-cast reference ({cfg.reference_directions} directions) in {ref_s:.1f} s")

    def errors(ao, transfer, plane_ao_at):
        t_err = float(np.linalg.norm(transfer - ref_t) / np.linalg.norm(ref_t))
        return (float(np.mean(np.abs(ao - ref_ao))), float(np.max(np.abs(ao - ref_ao))),
                float(np.mean(np.abs(plane_ao_at - ref_plane))), t_err)

    bake_rows = []
    try:
        ray_ao = {}
        for n in cfg.ray_directions:
            dirs = sphere_directions(n, seed=0)  # the GPU bake's lattice
            (sec, cpu), (ao, tr, pl) = _timed(lambda: raycast_bake(caster, mesh, dirs, plane_pts), cfg.repeats)
            ray_ao[n] = ao
            bake_rows.append(("ray cast (Mitsuba intersector)", n, None, sec, *errors(ao, tr, pl), 0.0, cpu))
            log_progress(NAME, f"ray-cast bake {n} directions: {sec:.1f} s")
        gpu_rows = [(n, 256) for n in cfg.gpu_directions]
        gpu_rows += [(cfg.resolution_directions, r) for r in cfg.gpu_resolutions
                     if (cfg.resolution_directions, r) not in gpu_rows]
        bake_ao(ctx, mesh, AOSettings(directions=4, resolution=256), cache=False)  # warm-up: shader compile
        for n, res in gpu_rows:
            (sec, cpu), b = _timed(lambda: bake_ao(ctx, mesh, AOSettings(directions=n, resolution=res), cache=False),
                                   cfg.repeats)
            vs_ray = float(np.mean(np.abs(b.vertex_ao - ray_ao[n]))) if n in ray_ao else None
            bake_rows.append(("GPU depth maps", n, res, sec,
                              *errors(b.vertex_ao, b.vertex_transfer, _sample_plane_ao(b.plane_ao, extent, plane_pts)),
                              vs_ray, cpu))
            log_progress(NAME, f"GPU bake {n} directions, {res}² depth maps: {sec:.1f} s")
        trimesh_per_ray, trimesh_agree = _trimesh_check(mesh, cfg.trimesh_rays, seed=7)
        image_rows, image_refs = _image_part(ctx, mesh, cfg)
    finally:
        release_programs(ctx)
        ctx.release()
    return _report(out, cfg, quick, bake_rows, image_rows, ref_s, ref_err, ref_err_plane, trimesh_per_ray,
                   trimesh_agree, mesh, time.perf_counter() - start)


def _image_part(ctx, mesh, cfg):
    """AO vs PRT at each direction count vs the Mitsuba references (path and direct), per probe."""
    import irradiance
    from irradiance import read_hdr
    from render import OrbitCamera, RenderSettings
    from render.ao import AOSettings, bake_ao

    icfg = cfg.image
    camera = OrbitCamera(azimuth=30.0, elevation=15.0, distance=2.4, fov=40.0)
    bakes = {}
    for n in cfg.image_directions:
        for ground in (True, False):
            bakes[(n, ground)] = bake_ao(ctx, mesh, AOSettings(directions=n, resolution=icfg.ao_resolution,
                                                               ground=ground), cache=True)
    rows = []
    for probe_name in icfg.probes:
        image = read_hdr(irradiance.sample_data("equirect", probe_name + ".hdr"))[..., :3]
        desc = ms.SceneDescription(mesh, image, camera, icfg.size, name=probe_name)
        ref = ms.render_mitsuba(desc, spp=icfg.spp, max_depth=icfg.max_depth)
        direct = ms.render_mitsuba(desc, spp=icfg.spp_direct, max_depth=2)
        proxy = dataclasses.replace(desc, probe=gt.ground_proxy_probe(image, desc.plane_albedo))
        for variant, d in (("ground occludes", desc), ("ground in the probe", proxy)):
            renderer, env, obj = ms.sonda_renderer(ctx, d, ao=None)
            try:
                masks = None
                for n in cfg.image_directions:
                    bake = bakes[(n, variant == "ground occludes")]
                    obj.set_ao(bake)
                    renderer.plane.set_ao(bakes[(n, True)])  # contact shadows: the plane part is the same
                    for method, prt in (("AO", False), ("PRT", True)):
                        hdr = renderer.render_hdr(camera, icfg.size, RenderSettings(sh_order=2, ao=True, prt=prt))
                        if masks is None:
                            masks = ms.region_masks(hdr[..., 3], camera, icfg.size, desc.plane_half_size)
                        row = dict(probe=probe_name, variant=variant, method=method, n=n)
                        for region, m in masks.items():
                            row[f"{region}_path"] = gt.block_relative_error(hdr, ref.image, m)
                            row[f"{region}_direct"] = gt.block_relative_error(hdr, direct.image, m)
                            row[f"{region}_bias"] = ms.relative_error(hdr, ref.image, m)[1]
                        rows.append(row)
            finally:
                renderer.release()
                env.release()
        log_progress(NAME, f"{probe_name}: AO vs PRT images done")
    return rows, None


def _report(out, cfg, quick, bake_rows, image_rows, ref_s, ref_err, ref_err_plane, tm_per_ray, tm_agree, mesh,
            elapsed):
    headers = ["method", "directions", "depth map", "bake s (wall)", "vertex AO mean |err|", "vertex AO max |err|",
               "plane AO mean |err|", "transfer rel. L2 err", "vertex AO vs ray cast of the same directions", "bake s (CPU)"]
    table = [list(r) for r in bake_rows]
    img_headers = ["variant", "method", "directions", "object vs path", "object bias", "plane vs path", "plane bias",
                   "object vs direct", "plane vs direct"]
    img_table = []
    keys = []
    for r in image_rows:
        k = (r["variant"], r["method"], r["n"])
        if k not in keys:
            keys.append(k)
    for k in keys:
        sel = [r for r in image_rows if (r["variant"], r["method"], r["n"]) == k]
        mean = lambda key: float(np.mean([r[key] for r in sel]))  # noqa: E731
        img_table.append([*k, mean("object_path"), mean("object_bias"), mean("plane_path"), mean("plane_bias"),
                          mean("object_direct"), mean("plane_direct")])
    gpu = [r for r in bake_rows if r[0].startswith("GPU") and r[2] == 256]
    ray = [r for r in bake_rows if r[0].startswith("ray")]
    g64 = next((r for r in gpu if r[1] == 64), gpu[-1])
    r64 = next((r for r in ray if r[1] == g64[1]), ray[-1]) if ray else None
    occl = {(k[1], k[2]): t for k, t in zip(keys, img_table) if k[0] == "ground occludes"}
    prox = {(k[1], k[2]): t for k, t in zip(keys, img_table) if k[0] == "ground in the probe"}
    n_img = cfg.image_directions[-1]
    shadow_map = (f"the shadow-map test itself differs from an exact ray cast of the same directions by "
                  f"{g64[8]:.4f} mean |ΔAO|, so the error is the directions' sampling; " if g64[8] is not None else "")
    findings = (
        f"The GPU depth-map bake at {g64[1]} directions is {g64[4]:.3f} mean |AO error| per vertex "
        f"({g64[9]:.1f} s CPU on llvmpipe); " + shadow_map
        + (f"the ray cast of the same directions takes {r64[9]:.1f} s CPU against the GPU bake's {g64[9]:.1f} s on "
           f"this software rasteriser; " if r64 and r64[1] == g64[1] else "")
        + f"error falls from {gpu[0][4]:.3f} ({gpu[0][1]} dirs) to {gpu[-1][4]:.3f} ({gpu[-1][1]} dirs): about as 1/N up "
        f"to 64 directions (a quasi-random lattice), then flattening near 0.01, where the shadow-map test's own "
        f"error (the 'vs ray cast' column) and the reference's set the floor. In the image, with the ground "
        f"occluding, PRT {n_img} is "
        f"{occl[('PRT', n_img)][3] * 100:.0f} % and AO {occl[('AO', n_img)][3] * 100:.0f} % from the path-traced "
        f"object (bias {occl[('AO', n_img)][4] * 100:+.0f} %), whatever the direction count: the missing ground "
        f"bounce dominates any sampling error; with the ground in the probe they drop to "
        f"{prox[('AO', n_img)][3] * 100:.1f} % (AO) / {prox[('PRT', n_img)][3] * 100:.1f} % (PRT).")
    tm_line = (f"trimesh's `RayMeshIntersector` (rtree + NumPy) on {cfg.trimesh_rays} random rays from vertices: "
               f"{tm_per_ray * 1e3:.2f} ms per ray, agreeing with Mitsuba's intersector on {tm_agree * 100:.2f} % of "
               f"them; at that rate a {g64[1]}-direction bake ({mesh.vertex_count} vertices) would take "
               f"~{tm_per_ray * mesh.vertex_count * g64[1] / 2:.0f} s, so the ray-cast rows use Mitsuba's."
               if tm_per_ray else "trimesh's ray module needs rtree, which is not installed: not timed.")
    setup = f"""
- Mesh: data/meshes/bunny.obj, {mesh.vertex_count} vertices, normalised to a unit box, resting on y = 0; the ground
  occludes ω_y < 0 for the vertices (as `render.ao` does). Plane texels: {cfg.plane_resolution}² points over
  |x|, |z| ≤ 1.5 (the bake's extent; a subset of the GPU bake's 64² texel centres, read there), normal
  +Y, occluded by the bunny.
- Reference: ray cast (Mitsuba {gt._mitsuba_version()} `Scene.ray_test`, scalar) along {cfg.reference_directions} Fibonacci
  directions (another rotation than the bakes'), {ref_s:.0f} s. Its own error: a {cfg.reference_directions // 2}-direction
  lattice of a third rotation differs from it by {ref_err:.4f} (vertices) / {ref_err_plane:.4f} (plane) mean |ΔAO|, and the
  full lattice's error is smaller still (quasi-Monte Carlo error falls about as 1/N).
- GPU bake: `render.bake_ao` (`AOSettings(directions=N, resolution=R)`, seed 0), after a warm-up bake
  (shader compile), cache off. Times (the fastest of {cfg.repeats} runs, both bakes): wall clock and this process's CPU time (llvmpipe's threads
  included; the steadier measure on this shared machine, load average {os.getloadavg()[0]:.1f} at the end). Ray-cast bake: the same lattice (seed 0), same estimators, origins nudged
  1e-4 along the normal.
- {tm_line}
- Images (part 2): the scene, camera, Mitsuba references and error measure of ground_truth.md
  ({cfg.image.size[0]}×{cfg.image.size[1]}, path {cfg.image.spp} spp and direct {cfg.image.spp_direct} spp, 4×4-block mean relative
  error, bias = signed per-pixel mean), SH order 2, probes {', '.join(cfg.image.probes)} (mean over them).
  "ground in the probe": the probe's lower hemisphere replaced by the plane's radiance and the bake
  without ground occlusion (`ground_truth.ground_proxy_probe`).
"""
    sections = [("Bake: error against the ray-cast reference, and time", markdown_table(headers, table)),
                ("Image: plain AO vs shadowed transfer vs Mitsuba (mean over probes)",
                 markdown_table(img_headers, img_table))]
    md = write_report(out, NAME, title="Ambient occlusion: samples, bake method, AO vs PRT vs path tracing",
                      setup=setup, sections=sections, findings=findings, quick=quick, gl=True, elapsed_s=elapsed)
    plot = _plot(out, bake_rows, keys, img_table, ref_err)
    return Result(NAME, md, plot, findings, bake_rows)


def _direction_ticks(ax, values):
    from matplotlib.ticker import NullFormatter

    ax.set_xticks(list(values))
    ax.set_xticklabels([str(v) for v in values])
    ax.xaxis.set_minor_formatter(NullFormatter())


def _plot(out, bake_rows, keys, img_table, ref_err):
    fig, axes = new_figure(1, 3, size=(16, 4.6))
    ax = axes[0, 0]
    gpu = [r for r in bake_rows if r[0].startswith("GPU") and r[2] == 256]
    ray = [r for r in bake_rows if r[0].startswith("ray")]
    res = [r for r in bake_rows if r[0].startswith("GPU") and r[2] != 256]
    ax.loglog([r[1] for r in gpu], [r[4] for r in gpu], "o-", label="GPU depth maps 256², vertices")
    ax.loglog([r[1] for r in gpu], [r[6] for r in gpu], "s--", label="GPU depth maps 256², plane")
    if ray:
        ax.loglog([r[1] for r in ray], [r[4] for r in ray], "^-", label="ray cast, vertices")
    for r in res:
        ax.scatter(r[1], r[4], marker="x", c="k")
        ax.annotate(f"{r[2]}²", (r[1], r[4]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.axhline(ref_err, color="gray", ls=":", lw=0.8, label="reference's half-lattice difference (its error is below)")
    _direction_ticks(ax, [r[1] for r in gpu])
    ax.set_xlabel("directions")
    ax.set_ylabel("mean |AO − AO_ref|")
    ax.set_title("AO error vs directions")
    ax.legend(fontsize=7)
    ax = axes[0, 1]
    ax.loglog([r[9] for r in gpu], [r[4] for r in gpu], "o-", label="GPU depth maps")
    if ray:
        ax.loglog([r[9] for r in ray], [r[4] for r in ray], "^-", label="ray cast (Mitsuba)")
    for r in gpu + ray:
        ax.annotate(str(r[1]), (r[9], r[4]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("bake CPU time (s; llvmpipe, 2 shared cores)")
    ax.set_ylabel("mean |AO − AO_ref| (vertices)")
    ax.set_title("error vs bake time")
    ax.legend(fontsize=7)
    ax = axes[0, 2]
    for variant, ls in (("ground occludes", "-"), ("ground in the probe", "--")):
        for method, c in (("AO", "C0"), ("PRT", "C1")):
            sel = [(k[2], t) for k, t in zip(keys, img_table) if k[0] == variant and k[1] == method]
            ax.plot([s[0] for s in sel], [s[1][3] * 100 for s in sel], ls, c=c, marker="o", label=f"{method}, {variant}, object")
            ax.plot([s[0] for s in sel], [s[1][5] * 100 for s in sel], ls, c=c, marker="s", alpha=0.5,
                    label=f"{method}, {variant}, plane")
    ax.axhline(5, color="gray", ls=":", lw=0.8)
    ax.set_xscale("log")
    _direction_ticks(ax, sorted({k[2] for k in keys}))
    ax.set_xlabel("bake directions")
    ax.set_ylabel("mean relative error vs path-traced (%, 4×4)")
    ax.set_title("image error vs Mitsuba")
    ax.legend(fontsize=6)
    return save_figure(fig, out, NAME)


if __name__ == "__main__":  # same as ``python -m experiments NAME [--quick] [--out DIR]``
    import sys

    from experiments.__main__ import main

    raise SystemExit(main([NAME, *sys.argv[1:]]))
