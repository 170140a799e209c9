"""Accuracy against a path tracer: sonda's renderer at each setting vs Mitsuba 3 on the same scene.

The scene (``experiments._mitsuba_scene``): the Stanford bunny (data/meshes/bunny.obj, normalised to
a unit box, resting on y = 0) of diffuse albedo 0.5 on the ground square |x|, |z| ≤ 3 of albedo 0.5,
under each equirect probe of data/equirect (full radiance, scale 1), seen by sonda's default still
camera (orbit azimuth 30°, elevation 15°, distance 2.4, vertical fov 40°, target (0, 0.4, 0)).

* Reference: Mitsuba 3 ``path`` integrator, ``max_depth`` 5 (four bounces: interreflection between
  the bunny and the plane), two independent halves whose difference gives the Monte Carlo error;
  plus ``max_depth`` 2 (direct lighting with exact shadows, no interreflection), the quantity sonda's
  SH × AO and shadowed transfer approximate, to separate their error from the missing bounce.
* sonda: ``render.Renderer.render_hdr`` (linear RGBA16F, before the post chain) at SH order 2/4/8,
  AO off/on at 16/64/256 bake directions, bent normals, shadowed transfer (PRT, order 2), each with
  the renderer's default "local ground" (:mod:`render.ground`: the object lit by SH of the probe whose
  directions meeting the plane carry the plane's radiance, AO/transfer baked without the ground) and
  with the old model (AO baked with the ground occluding, the probe's own SH; the old default is
  "SH2 + AO 64 (old default)"), plus analysis rows that are not renderer features: the bake without
  the ground's occlusion under the probe's own SH, and the same bake with the probe's lower hemisphere
  replaced by the plane's unshadowed radiance (:func:`ground_proxy_probe`, the emulation that led to
  the local ground). The local-ground rows draw the probe's sun (where it has one) as a disk light with a
  soft shadow map (``RenderSettings.sun_shadows``, :mod:`render.sun`, :mod:`render.shadow`; the default),
  and "no sun shadows" rows leave it in the SH; the default also looks the SH irradiance up along the
  bake's bent normals (``RenderSettings.bent_normals``) and adds the bunny's bounce onto the plane
  (``RenderSettings.plane_bounce``); "SH2 + AO 64, local ground + sun (previous default)" has no bent
  normals.
* Error: the mean over pixels of |ΣI − ΣR| / ΣR (RGB sums), on the object (sonda's coverage alpha = 1)
  and on the plane (plane coverage minus the object), both eroded by one pixel so antialiased edges
  do not count; also on 4 × 4 blocks (sums over the masked pixels of each block), where the
  reference's noise is 4× smaller, so the error left is the renderer's bias. The signed mean shows
  the direction (negative: sonda too dark).
* Time: sonda's frame (scene pass, ``ctx.finish()`` before and after, median of 9 after 12 warm-up
  frames, llvmpipe here:
  GPU time is CPU time) and GL_TIME_ELAPSED; Mitsuba's wall time on the same 2 cores.

Writes experiments/results/ground_truth.md and .png. Entry point: :func:`run`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import time
from pathlib import Path

import numpy as np

from ._common import Result, Skip, log_progress, markdown_table, new_figure, save_figure, write_report
from . import _mitsuba_scene as ms

NAME = "ground_truth"


@dataclasses.dataclass(frozen=True)
class Config:
    size: tuple[int, int] = (256, 256)
    spp: int = 256             # path (max_depth 5)
    spp_direct: int = 128      # direct (max_depth 2)
    probes: tuple[str, ...] = ("pedestrian_overpass_1k", "quarry_01_1k", "royal_esplanade_1k", "venice_sunset_1k")
    ao_directions: tuple[int, ...] = (16, 64, 256)
    ao_resolution: int = 256
    frames: int = 9
    max_depth: int = 5


FULL = Config()
QUICK = Config(size=(64, 64), spp=32, spp_direct=16, probes=("venice_sunset_1k",), ao_directions=(16, 64),
               ao_resolution=128, frames=2)

DEFAULT_DIRECTIONS = 64  # `python -m render still`'s --ao default
#: Frames drawn before timing. After a setting's first frame (shader compile, the cached bakes) llvmpipe
#: keeps the next ~7 frames slow (measured, venice, default: 20-29 ms CPU, then a steady 14.5 ms; the
#: cause is inside llvmpipe), which one warm-up frame missed: the plane bounce then looked 5-13 ms
#: dearer per frame than its steady +0.6 ms.
WARMUP_FRAMES = 12


def _example_probe(cfg: Config) -> str:
    """The probe the plot shows: quarry (a low sun, a long sharp shadow) when it is in the run."""
    return "quarry_01_1k" if "quarry_01_1k" in cfg.probes else cfg.probes[-1]


@dataclasses.dataclass(frozen=True)
class Setting:
    label: str
    sh_order: int
    bake: str | None          # key into the bakes dict, or None (no AO)
    prt: bool = False
    bent: bool = False
    supersample: int = 1
    analysis: bool = False    # not a renderer feature: an emulation for the analysis
    env: str = "probe"        # "probe", or "proxy": ground_proxy_probe (lower hemisphere := the plane)
    local_ground: bool = False  # RenderSettings.local_ground (render.ground), with a ground=False bake
    plane_shadows: bool = True  # RenderSettings.local_ground_shadows
    bleeding: bool = True       # RenderSettings.local_ground_bleeding
    sun: bool = False           # RenderSettings.sun_shadows (render.sun, render.shadow)
    bounce: bool = True         # RenderSettings.plane_bounce (the object's light bounced onto the plane)


def settings_for(cfg: Config) -> list[Setting]:
    """The rows. "local ground" (the renderer's default since render.ground): the object is lit by SH of
    the probe with the plane in its lower hemisphere, AO/transfer baked without the ground (``nog``
    bakes); the other rows are the old model (AO baked with the ground occluding, the probe's own SH)."""
    d = DEFAULT_DIRECTIONS if DEFAULT_DIRECTIONS in cfg.ao_directions else cfg.ao_directions[-1]
    lg = dict(local_ground=True, sun=True)
    dflt = dict(bent=True, **lg)   # the default: bent normals, local ground, the sun's shadow map, plane bounce
    bn = " + bent normals"
    out = [Setting(f"SH2 + AO {n}{bn}, local ground + sun" + (" (default)" if n == d else ""), 2, f"nog{n}", **dflt)
           for n in cfg.ao_directions]
    out += [Setting(f"SH2 + AO {d}, local ground + sun (previous default)", 2, f"nog{d}", **lg),
            Setting(f"SH2 + AO {d}{bn}, local ground + sun, no plane bounce", 2, f"nog{d}", bounce=False, **dflt),
            Setting(f"SH2 + AO {d}{bn}, local ground, no sun shadows", 2, f"nog{d}", bent=True, local_ground=True),
            Setting(f"SH2 + AO {d}{bn}, local ground + sun, unshadowed plane", 2, f"nog{d}", plane_shadows=False,
                    **dflt),
            Setting(f"SH2 + AO {d}{bn}, local ground + sun, shadows without bleeding", 2, f"nog{d}", bleeding=False,
                    **dflt),
            Setting("SH2, no AO, local ground + sun", 2, None, **lg),
            Setting(f"SH8 + AO {d}{bn}, local ground + sun", 8, f"nog{d}", **dflt),
            Setting(f"SH2 + AO {d}{bn}, local ground + sun, supersample 2", 2, f"nog{d}", supersample=2, **dflt)]
    out += [Setting(f"PRT {n}, local ground + sun", 2, f"nog{n}", prt=True, **lg) for n in cfg.ao_directions[-2:]]
    out += [Setting(f"PRT {d}, local ground + sun, no plane bounce", 2, f"nog{d}", prt=True, bounce=False, **lg),
            Setting(f"PRT {d}, local ground, no sun shadows", 2, f"nog{d}", prt=True, local_ground=True),
            Setting(f"PRT {d}, local ground + sun, unshadowed plane", 2, f"nog{d}", prt=True, plane_shadows=False, **lg),
            Setting(f"PRT {d}, local ground + sun, shadows without bleeding", 2, f"nog{d}", prt=True, bleeding=False,
                    **lg)]
    # the old model and the analysis rows as they were measured (no plane bounce: it came later)
    old = dict(bounce=False)
    out += [Setting("SH2, no AO", 2, None, **old), Setting("SH4, no AO", 4, None, **old),
            Setting("SH8, no AO", 8, None, **old)]
    out += [Setting(f"SH2 + AO {n}" + (" (old default)" if n == d else ""), 2, f"ao{n}", **old)
            for n in cfg.ao_directions]
    out += [Setting(f"SH2 + AO {d}, supersample 2", 2, f"ao{d}", supersample=2, **old),
            Setting(f"SH8 + AO {d}", 8, f"ao{d}", **old),
            Setting(f"SH2 + AO {d} + bent normals", 2, f"ao{d}", bent=True, **old)]
    out += [Setting(f"PRT (order-2 transfer) {n}", 2, f"ao{n}", prt=True, **old) for n in cfg.ao_directions[-2:]]
    out += [Setting(f"SH2 + AO {d}, ground not occluding", 2, f"nog{d}", analysis=True, **old),
            Setting(f"SH2 + AO {d}, ground in the probe", 2, f"nog{d}", analysis=True, env="proxy", **old),
            Setting(f"PRT {d}, ground in the probe", 2, f"nog{d}", prt=True, analysis=True, env="proxy", **old)]
    return out


def block_relative_error(image, reference, mask, block: int = 4) -> float:
    """Mean over b×b blocks (at least half covered by ``mask``) of |Σ_block I − Σ_block R| / Σ_block R,
    sums over the masked pixels and the RGB channels: the per-pixel noise of R averages down by b."""
    h, w = mask.shape
    hb, wb = h // block, w // block

    def sums(a):
        a = np.asarray(a, np.float64)[: hb * block, : wb * block]
        return a.reshape(hb, block, wb, block).sum(axis=(1, 3))

    m = mask[: hb * block, : wb * block].astype(np.float64)
    i = sums(np.asarray(image, np.float64)[..., :3].sum(-1) * mask)
    r = sums(np.asarray(reference, np.float64)[..., :3].sum(-1) * mask)
    c = sums(m)
    keep = (c >= block * block / 2) & (r > 0)
    if not keep.any():
        return float("nan")
    return float(np.mean(np.abs(i[keep] - r[keep]) / r[keep]))


def noise_floor(ref: "ms.Reference", mask, block: int | None = None) -> float:
    """The mean relative error a perfect renderer would score against ``ref`` because of its Monte Carlo
    noise: E|N(0, σ)| = σ √(2/π) per pixel (σ from the two halves), over the mask; on b×b blocks σ of
    the block sum is √(Σ σ²)."""
    sig = ref.noise_sigma().sum(-1)  # σ of the RGB sum, bounded above by the sum of per-channel σ
    r = ref.image.sum(-1)
    if block is None:
        return float(np.mean(sig[mask] / np.maximum(r[mask], 1e-12)) * math.sqrt(2 / math.pi))
    h, w = mask.shape
    hb, wb = h // block, w // block

    def sums(a):
        return a[: hb * block, : wb * block].reshape(hb, block, wb, block).sum(axis=(1, 3))

    m = mask.astype(np.float64)
    s2 = sums((sig * m) ** 2)
    rs = sums(r * m)
    c = sums(m)
    keep = (c >= block * block / 2) & (rs > 0)
    return float(np.mean(np.sqrt(s2[keep]) / rs[keep]) * math.sqrt(2 / math.pi))


def ground_proxy_probe(probe: np.ndarray, plane_albedo) -> np.ndarray:
    """The probe with its lower hemisphere replaced by the ground plane's radiance (an analysis input,
    not a renderer feature).

    SH × AO with the ground occluding scales the *whole-sphere* irradiance E(n) by a visibility
    fraction that counts the hidden lower hemisphere, so it darkens by the probe's (dim) photographed
    ground and adds nothing for the light the real plane bounces back. Here the plane is put into
    the environment instead: below the horizon every direction gets the plane's unshadowed radiance
    L_p = ρ_p E_up/π, E_up = Σ_{ω_y>0} L(ω) ω_y Ω(ω) the brute-force irradiance of +Y over the probe's
    pixels (Ω their solid angles), and the bake must then *not* occlude by the ground
    (``AOSettings(ground=False)``): AO and transfer see the bunny's self-occlusion only."""
    from irradiance import probe as probe_mod

    h, w = probe.shape[:2]
    d = probe_mod.directions(h, w, "equirect")
    omega = probe_mod.solid_angle(h, w, "equirect")
    up = np.maximum(d[..., 1], 0.0)
    e_up = (np.asarray(probe, np.float64)[..., :3] * (up * omega)[..., None]).reshape(-1, 3).sum(0)
    lp = np.asarray(plane_albedo, np.float64) * e_up / np.pi
    out = np.array(probe[..., :3], np.float32, copy=True)
    out[d[..., 1] < 0] = lp.astype(np.float32)
    return out


def _frame_ms(ctx, renderer, camera, size, settings, frames: int) -> tuple[float, float, float, np.ndarray]:
    """(median wall ms of the scene pass with ctx.finish around it, median CPU ms of this process over the
    same span (llvmpipe's threads included), median GL_TIME_ELAPSED ms, HDR image)."""
    from render.renderer import read_texture

    for _ in range(WARMUP_FRAMES):  # shader compile, targets, and llvmpipe's lazily compiled variants
        renderer.timer.begin_frame()
        tex = renderer.render_hdr_texture(camera, size, settings)
        ctx.finish()
    wall, cpu, gpu = [], [], []
    for _ in range(frames):
        renderer.timer.begin_frame()
        ctx.finish()
        t0, c0 = time.perf_counter(), time.process_time()
        tex = renderer.render_hdr_texture(camera, size, settings)
        ctx.finish()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        g = renderer.timer.gpu_ms
        gpu.append(sum(v for v in g.values() if v == v))
    return statistics.median(wall), statistics.median(cpu), statistics.median(gpu), read_texture(tex)


def _tonemap(img, scale):
    x = np.clip(np.asarray(img, np.float64)[..., :3] * scale, 0, None)
    x = x / (1 + x)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).clip(0, 1)


_LOAD = [0.0]


def run(out: Path, *, quick: bool = False) -> Result:
    start = time.perf_counter()
    _LOAD[0] = os.getloadavg()[0]
    cfg = QUICK if quick else FULL
    mi = ms.import_mitsuba()
    if mi is None:
        raise Skip("Mitsuba 3 is not installed (pip install -e '.[experiments]', i.e. mitsuba==3.9.1)")
    import irradiance
    from irradiance import read_hdr
    from render import OrbitCamera, RenderSettings, load_mesh
    from render.ao import AOSettings, bake_ao
    from render.context import RenderError, headless_context, release_programs

    try:
        ctx = headless_context()
    except RenderError as exc:
        raise Skip(f"no OpenGL 3.3 context: {exc}") from None
    mesh = load_mesh(irradiance.sample_data("meshes", "bunny.obj"))
    camera = OrbitCamera(azimuth=30.0, elevation=15.0, distance=2.4, fov=40.0)
    settings = settings_for(cfg)
    rows = []  # (probe, setting label, region, mre, block mre, signed, mre vs direct, block vs direct, wall, gpu)
    bake_rows = []
    shadow_ms = []  # ms of the sun's depth pass (redrawn when the object or the light moves), per sunny probe
    bounce_ms = []  # ms to compute the plane bounce's L̄(x) grid of one object position (default setting), per probe
    ground_ms = []  # ms to compute the ground-aware SH of one object position (default setting), per probe
    refs, examples = {}, {}
    example_probe = _example_probe(cfg)
    suns = {}  # probe -> render.sun.Sun or None
    try:
        # --- bakes (probe-independent): GPU depth-map AO at each direction count, with/without ground
        bakes, bake_ms = {}, {}
        d_default = DEFAULT_DIRECTIONS if DEFAULT_DIRECTIONS in cfg.ao_directions else cfg.ao_directions[-1]
        bake_ao(ctx, mesh, AOSettings(directions=4, resolution=cfg.ao_resolution), cache=False)  # shader compile
        for n in cfg.ao_directions:
            t0 = time.perf_counter()
            bakes[f"ao{n}"] = bake_ao(ctx, mesh, AOSettings(directions=n, resolution=cfg.ao_resolution), cache=False)
            bake_ms[n] = (time.perf_counter() - t0) * 1e3
            bake_rows.append((n, cfg.ao_resolution, bake_ms[n]))
            log_progress(NAME, f"baked AO from {n} directions in {bake_ms[n] / 1e3:.1f} s")
            bakes[f"nog{n}"] = bake_ao(ctx, mesh, AOSettings(directions=n, resolution=cfg.ao_resolution, ground=False),
                                       cache=False)
        for probe_name in cfg.probes:
            image = read_hdr(irradiance.sample_data("equirect", probe_name + ".hdr"))[..., :3]
            desc = ms.SceneDescription(mesh, image, camera, cfg.size, name=probe_name)
            log_progress(NAME, f"{probe_name}: Mitsuba path {cfg.spp} spp, direct {cfg.spp_direct} spp at "
                               f"{cfg.size[0]}x{cfg.size[1]}")
            ref = ms.render_mitsuba(desc, spp=cfg.spp, max_depth=cfg.max_depth)
            direct = ms.render_mitsuba(desc, spp=cfg.spp_direct, max_depth=2)
            refs[probe_name] = (ref, direct)
            log_progress(NAME, f"{probe_name}: path {ref.seconds:.1f} s, direct {direct.seconds:.1f} s (as rendered)")
            scenes = {"probe": ms.sonda_renderer(ctx, desc, ao=None)}
            suns[probe_name] = scenes["probe"][1].sun
            if any(s.env == "proxy" for s in settings):
                proxy = dataclasses.replace(desc, probe=ground_proxy_probe(image, desc.plane_albedo))
                scenes["proxy"] = ms.sonda_renderer(ctx, proxy, ao=None)
            try:
                masks = None
                for s in settings:
                    renderer, env, obj = scenes[s.env]
                    bake = bakes[s.bake] if s.bake else None
                    obj.set_ao(bake)
                    # the plane's contact shadows: the ground-occluding bake (identical plane part: `ground`
                    # only changes the vertices' visibility), or none without AO
                    plane_bake = (bakes["ao" + s.bake[3:]] if s.bake.startswith("nog") else bake) if s.bake else None
                    if renderer.plane.ao is not plane_bake:
                        renderer.plane.set_ao(plane_bake)
                    rs = RenderSettings(sh_order=s.sh_order, ao=bake is not None, prt=s.prt, bent_normals=s.bent,
                                        supersample=s.supersample, local_ground=s.local_ground,
                                        local_ground_shadows=s.plane_shadows, local_ground_bleeding=s.bleeding,
                                        sun_shadows=s.sun, plane_bounce=s.bounce)
                    assert renderer.uses_local_ground(obj, rs) == s.local_ground
                    wall, cpu, gpu, hdr = _frame_ms(ctx, renderer, camera, cfg.size, rs, cfg.frames)
                    if masks is None:
                        masks = ms.region_masks(hdr[..., 3], camera, cfg.size, desc.plane_half_size)
                    for region, m in masks.items():
                        mre, signed = ms.relative_error(hdr, ref.image, m)
                        mre_d, signed_d = ms.relative_error(hdr, direct.image, m)
                        rows.append(dict(probe=probe_name, setting=s.label, region=region, mre=mre,
                                         block=block_relative_error(hdr, ref.image, m), signed=signed,
                                         mre_direct=mre_d, block_direct=block_relative_error(hdr, direct.image, m),
                                         signed_direct=signed_d, wall_ms=wall, cpu_ms=cpu, gpu_ms=gpu,
                                         analysis=s.analysis))
                    if probe_name == example_probe and ("(default)" in s.label or "(previous default)" in s.label
                                                        or s.label == f"PRT {d_default}, local ground + sun"):
                        examples[s.label] = hdr
                    if "(default)" in s.label:
                        # the ground-aware SH is computed on the CPU when the object (or the light) moves,
                        # not per frame: time a fresh computation (cache emptied), median of 3
                        times = []
                        for _ in range(3):
                            renderer._ground_sh.clear()
                            t0 = time.perf_counter()
                            renderer.object_lighting(obj, rs)
                            times.append((time.perf_counter() - t0) * 1e3)
                        ground_ms.append(statistics.median(times))
                        times = []
                        for _ in range(3):
                            if renderer._bounce is not None:  # a stale key: recomputed, its texture replaced
                                renderer._bounce = (None,) + renderer._bounce[1:]
                            t0 = time.perf_counter()
                            renderer.plane_bounce(rs)
                            times.append((time.perf_counter() - t0) * 1e3)
                        bounce_ms.append(statistics.median(times))
                        if renderer.active_sun(rs) is not None:
                            # the sun's depth pass, redrawn only when the object or the light moves: time it
                            shadow, casters, times = renderer.shadow_map(rs), renderer._casters(), []
                            for _ in range(5):
                                ctx.finish()
                                t0 = time.perf_counter()
                                shadow.render(casters, renderer.active_sun(rs).direction)
                                ctx.finish()
                                times.append((time.perf_counter() - t0) * 1e3)
                            shadow_ms.append(statistics.median(times))
                refs[probe_name] = (ref, direct, masks)
            finally:
                for renderer, env, _ in scenes.values():
                    renderer.release()
                    env.release()
            log_progress(NAME, f"{probe_name}: sonda settings done")
    finally:
        release_programs(ctx)
        ctx.release()

    return _report(out, cfg, quick, settings, rows, bake_rows, refs, examples, camera, time.perf_counter() - start,
                   ground_ms, suns, shadow_ms, bounce_ms)


def _mean_over_probes(rows, setting, region, key):
    vals = [r[key] for r in rows if r["setting"] == setting and r["region"] == region]
    return float(np.mean(vals)), float(np.max(vals)) if key != "signed" else float(np.min(vals))


def _report(out, cfg, quick, settings, rows, bake_rows, refs, examples, camera, elapsed, ground_ms, suns, shadow_ms,
            bounce_ms):
    probes = cfg.probes
    path_s = np.mean([refs[p][0].seconds for p in probes])
    path_cpu = np.mean([refs[p][0].cpu_seconds for p in probes])
    direct_s = np.mean([refs[p][1].seconds for p in probes])
    floors = {region: np.mean([noise_floor(refs[p][0], refs[p][2][region]) for p in probes])
              for region in ("object", "plane")}
    floors_b = {region: np.mean([noise_floor(refs[p][0], refs[p][2][region], 4) for p in probes])
                for region in ("object", "plane")}
    floors_d = {region: np.mean([noise_floor(refs[p][1], refs[p][2][region], 4) for p in probes])
                for region in ("object", "plane")}

    def agg(setting, region, key, how=np.mean):
        return float(how([r[key] for r in rows if r["setting"] == setting and r["region"] == region]))

    table = []
    for s in settings:
        wall = agg(s.label, "object", "wall_ms", np.median)
        cpu = agg(s.label, "object", "cpu_ms", np.median)
        table.append([s.label + (" †" if s.analysis else ""),
                      agg(s.label, "object", "mre"), agg(s.label, "object", "block"), agg(s.label, "object", "signed"),
                      agg(s.label, "plane", "mre"), agg(s.label, "plane", "block"), agg(s.label, "plane", "signed"),
                      agg(s.label, "object", "block_direct"), agg(s.label, "plane", "block_direct"),
                      agg(s.label, "object", "signed_direct"), wall, cpu, agg(s.label, "object", "gpu_ms", np.median), path_s * 1e3 / wall,
                      path_cpu * 1e3 / max(cpu, 1e-6)])
    headers = ["setting", "object MRE", "object MRE 4×4", "object bias", "plane MRE", "plane MRE 4×4", "plane bias",
               "object 4×4 vs direct", "plane 4×4 vs direct", "object bias vs direct", "frame ms (wall)", "frame ms (CPU)",
               "frame ms (GL timer)", "speed-up (wall)", "speed-up (CPU)"]
    default = next(s for s in settings if "(default)" in s.label)
    old = next(s for s in settings if "(old default)" in s.label)
    prev = next(s for s in settings if "(previous default)" in s.label)
    nosun = _no_sun(settings, default)
    per_probe = []
    prt = next((s for s in settings if s.prt and not s.analysis and s.bake == default.bake and s.sun and s.bounce
                and s.plane_shadows and s.bleeding), None)
    proxy_ao = next((s for s in settings if s.env == "proxy" and not s.prt), None)
    proxy_prt = next((s for s in settings if s.env == "proxy" and s.prt), None)
    for p in probes:
        get = {(r["setting"], r["region"]): r for r in rows if r["probe"] == p}
        o, pl = get[(default.label, "object")], get[(default.label, "plane")]
        cell = lambda st, region, key="block": get[(st.label, region)][key] if st else None  # noqa: E731
        ref, direct, masks = refs[p]
        sun = suns.get(p)
        sun_text = (f"{math.degrees(math.asin(sun.direction[1])):.0f}° high, {sun.share:.2f}, "
                    f"{math.degrees(sun.angular_radius):.2f}°") if sun is not None else "none"
        per_probe.append([p, sun_text, o["block"], o["signed"], o["signed_direct"], pl["block"], pl["signed"],
                          cell(prev, "object"), cell(prev, "plane"),
                          cell(prt, "object"), cell(prt, "object", "signed"), cell(prt, "plane"),
                          cell(old, "object"), cell(old, "object", "signed"), cell(old, "plane"),
                          cell(proxy_ao, "object"), cell(proxy_prt, "object"),
                          noise_floor(ref, masks["object"]), noise_floor(ref, masks["object"], 4),
                          ref.seconds, ref.cpu_seconds, o["cpu_ms"], ref.cpu_seconds * 1e3 / max(o["cpu_ms"], 1e-6)])
    per_probe_headers = ["probe", "sun (elevation, share of E facing it, angular radius)", "default: object 4×4",
                         "object bias", "object bias vs direct", "plane 4×4", "plane bias",
                         f"{prev.label}: object 4×4", "plane 4×4",
                         f"{prt.label if prt else 'PRT'}: object 4×4", "object bias", "plane 4×4",
                         "old default: object 4×4", "object bias", "plane 4×4",
                         "AO, ground in probe †: object 4×4", "PRT, ground in probe †: object 4×4",
                         "MC floor (pixel)", "MC floor (4×4)", "Mitsuba path s (wall)", "Mitsuba path s (CPU)",
                         "sonda default ms (CPU)", "speed-up (CPU)"]
    # interreflection: path vs direct, on the reference itself
    bounce = []
    for p in probes:
        ref, direct, masks = refs[p]
        for region in ("object", "plane"):
            m = masks[region]
            bounce.append([p, region, ms.relative_error(direct.image, ref.image, m)[1]])
    bounce_obj = np.mean([b[2] for b in bounce if b[1] == "object"])
    bounce_pl = np.mean([b[2] for b in bounce if b[1] == "plane"])

    d_row = table[settings.index(default)]
    o_row = table[settings.index(old)]
    v_row = table[settings.index(prev)]
    n_row = table[settings.index(nosun)]
    b_row = table[settings.index(_bounce_pairs(settings)[0][1])]
    target_acc = d_row[2] <= 0.05 and d_row[5] <= 0.05
    target_speed = min(d_row[-1], d_row[-2]) >= 1000
    best = min(table, key=lambda t: max(t[2], t[5]))
    proxy_row = next(t for s, t in zip(settings, table) if s.env == "proxy" and not s.prt)
    proxy_prt = next(t for s, t in zip(settings, table) if s.env == "proxy" and s.prt)
    prt_row = table[settings.index(prt)] if prt is not None else None
    findings = (
        f"sonda's default ({default.label.replace(' (default)', '')}: the probe's sun, where it has one, drawn as a "
        f"disk light with a soft shadow map on the bunny and the plane, the rest of the probe as SH with the plane's "
        f"radiance in its lower hemisphere, AO baked without the ground) is {d_row[2] * 100:.1f} % (object) and "
        f"{d_row[5] * 100:.1f} % (plane) from the path-traced image (mean relative error on 4×4 blocks, "
        f"mean over {len(probes)} probes; bias {d_row[3] * 100:+.1f} % / {d_row[6] * 100:+.1f} %), "
        f"{'meeting' if target_acc else 'missing'} the 5 % target, and {d_row[-2]:.0f}× (wall) / {d_row[-1]:.0f}× (CPU "
        f"time) faster than Mitsuba's {cfg.spp}-spp render ({'meeting' if target_speed else 'missing'} the 1000× "
        f"target). Without bent normals (the previous default) it scores {v_row[2] * 100:.1f} % / "
        f"{v_row[5] * 100:.1f} %; without the plane bounce {b_row[2] * 100:.1f} % / {b_row[5] * 100:.1f} % "
        f"(plane bias {b_row[6] * 100:+.1f} %); without the sun's shadow map "
        f"{n_row[2] * 100:.1f} % / {n_row[5] * 100:.1f} %. The old default ({old.label.replace(' (old default)', '')}, ground occluding in the AO) scores "
        f"{o_row[2] * 100:.1f} % / {o_row[5] * 100:.1f} % (object bias {o_row[3] * 100:+.1f} %); the analysis emulation "
        f"it replaces (ground in the probe †) {proxy_row[2] * 100:.1f} % / {proxy_row[5] * 100:.1f} %"
        + (f"; {prt.label}: {prt_row[2] * 100:.1f} % / {prt_row[5] * 100:.1f} % (bias {prt_row[3] * 100:+.1f} % / "
           f"{prt_row[6] * 100:+.1f} %) at {prt_row[-1]:.0f}× (CPU), "
           f"{'meeting' if max(prt_row[2], prt_row[5]) <= 0.05 else 'missing'} the 5 % target and "
           f"{'meeting' if prt_row[-1] >= 1000 else 'missing'} the 1000× one"
           if prt_row else "")
        + f". Best setting: {best[0]} ({best[2] * 100:.1f} % / {best[5] * 100:.1f} %).")

    setup = f"""
- Scene: data/meshes/bunny.obj (normalised to a unit box, on y = 0), diffuse albedo 0.5; ground square
  |x|, |z| ≤ 3 of albedo 0.5; probes {', '.join(probes)} (data/equirect, 1024×512 RGBE, scale 1, the same
  float32 image given to Mitsuba's `envmap` and to `render.Environment.from_probe`).
- Camera: orbit azimuth 30°, elevation 15°, distance 2.4, vertical fov 40°, target (0, 0.4, 0);
  {cfg.size[0]}×{cfg.size[1]} pixels.
- Reference: Mitsuba {_mitsuba_version()} `scalar_rgb`, `path` integrator, max_depth {cfg.max_depth}, {cfg.spp} spp
  (two independent halves; their difference estimates the per-pixel error σ), box pixel filter; and
  max_depth 2 (direct lighting, exact shadows, no interreflection) at {cfg.spp_direct} spp. Threads: {refs[probes[0]][0].threads}.
- MC error of the reference (the error a perfect renderer would score): per pixel {floors['object'] * 100:.1f} %
  (object), {floors['plane'] * 100:.1f} % (plane); on 4×4 blocks {floors_b['object'] * 100:.2f} % / {floors_b['plane'] * 100:.2f} %
  (direct reference on 4×4: {floors_d['object'] * 100:.2f} % / {floors_d['plane'] * 100:.2f} %). The 4×4 columns are therefore
  the renderer's bias; the per-pixel columns add the reference's noise to it.
- sonda: `Renderer.render_hdr` (linear RGBA16F before the post chain), probe cube 128², SH from the
  1024×512 probe; AO baked on the GPU (`render.ao.bake_ao`, depth maps {cfg.ao_resolution}²),
  {', '.join(map(str, cfg.ao_directions))} directions, with the ground occluding (old rows) and without it
  (`AOSettings(ground=False)`, the "local ground" rows). Bake times (one-off, not in the frame time):
  {', '.join(f'{n} dirs {ms_ / 1e3:.1f} s' for n, _, ms_ in bake_rows)}.
- "+ sun" (`RenderSettings(sun_shadows=True)`, the default since `render.shadow`): where the probe has a
  dominant compact light (`render.sun.extract_sun`: the disk of 2° round the brightest pixel, minus the
  median of the ring 2°–4° round it, is the light; the disk is refilled with that median, so probe =
  remainder + sun pixel by pixel; dominant when above the horizon and ≥ 10 % of the irradiance of the
  normal facing it) the bunny and the plane get it as a directional light E_sun max(n·l, 0) V(p) with V
  a soft shadow map (`render.shadow`: orthographic depth map 1024² fitted to the bunny, PCSS-style
  blocker search and a percentage-closer filter of radius (z_r − z_b) tan a, a the sun's angular radius
  from the second moment of its pixels; 8 search and 24 filter taps per pixel, in the frame time); the
  depth pass is redrawn only when the object or the light moves, like the local ground's SH (not in the
  frame time: {np.median(shadow_ms) if shadow_ms else float('nan'):.1f} ms, median over the sunny probes); the diffuse SH, the local
  ground and the plane's SH term are those of the remainder, and the plane radiance the local ground
  feeds the bunny carries the sun with that shadow. Sun per probe: the per-probe table. Sky and
  reflections keep the whole probe.
- "local ground" (`RenderSettings(local_ground=True)`, the default since `render.ground`): the object is
  lit by SH coefficients of the environment in which every direction that meets the plane square, seen
  from the object's centre, carries the plane's radiance ρ_p E_up/π times its contact-shadow AO at the
  hit point, refilled by the light the bunny bounces into its own shadow, ρ_p (1 − A) L̄ (L̄ the bunny's
  mean exit radiance towards the ground, one fixed-point step) — projected from the cut 128² cube map
  with exact texel solid angles; "unshadowed plane" leaves the AO out (`local_ground_shadows=False`),
  "shadows without bleeding" the refill (`local_ground_bleeding=False`). Sky and plane are drawn as before. Computing those
  coefficients is CPU work done when the object moves, not per frame: {np.median(ground_ms) if ground_ms else float('nan'):.0f} ms
  (median over probes; excluded from the frame time).
- "plane bounce" (`RenderSettings(plane_bounce=True)`, the default since `Renderer.plane_bounce`): the plane
  gets the light the bunny bounces onto it, ρ_p (1 − A_p(x)) L̄(x), A_p the plane's baked contact AO (the part
  of x's cosine-weighted sky the bunny hides), L̄(x) the bunny's exit radiance as drawn (SH × AO or
  transfer, plus the shadowed sun) averaged over its vertices with the point-to-patch form factor seen
  from x, on the bake's 64² grid; computed on the CPU when the object or the light moves ({np.median(bounce_ms) if bounce_ms else float('nan'):.0f} ms,
  median over probes; not in the frame time). "no plane bounce" rows leave it out; the old-model and †
  rows are drawn without it, as they were measured.
- Error: mean over pixels of |ΣI − ΣR|/ΣR (RGB sums); object = sonda's coverage alpha = 1, plane = the
  plane's coverage minus any object coverage, both eroded by 1 pixel. "4×4": the same on 4×4 blocks
  of masked pixel sums. Bias: the signed mean (negative = sonda darker). "vs direct": against the
  max_depth-2 reference.
- Time: sonda's scene pass, wall clock with `ctx.finish()` before and after, median of {cfg.frames} frames after {WARMUP_FRAMES} warm-up frames
  (llvmpipe: GPU work runs on these CPU cores); "GL timer" is GL_TIME_ELAPSED (llvmpipe measures only
  part of the work); "CPU" is this process's CPU time over the same span (llvmpipe's threads
  included). Mitsuba: wall and CPU time of the {cfg.spp}-spp path render including scene load
  (mean {path_s:.1f} s wall, {path_cpu:.1f} s CPU; direct {direct_s:.1f} s wall), measured when the reference
  was rendered (cached under $SONDA_CACHE/mitsuba afterwards). The machine is shared: load average
  {_LOAD[0]:.1f} at the start of the run, {os.getloadavg()[0]:.1f} at the end (2 cores), so wall times are
  inflated by other work; CPU-time ratios are the steadier measure.
- † analysis rows, not renderer features: "ground not occluding" bakes AO with `ground=False` (the
  probe's lower hemisphere, i.e. the photographed ground, stands in for the plane's bounce); "ground in
  the probe" uses that bake with a probe whose lower hemisphere is the plane's unshadowed radiance
  ρ_p E_up/π (E_up the probe's brute-force irradiance of +Y), for the object only
  (`ground_proxy_probe`): the emulation that the "local ground" rows now do in the renderer (which
  differs in cutting at the plane's edge rather than at y = 0, in the contact shadows, and in E_up
  from SH order 2).
"""
    prt_note = ""
    old_prt = next((s for s in settings if s.prt and not s.analysis and s.bake == old.bake), None)
    if old_prt is not None:
        prt_ = old_prt
        sd = {r["probe"]: r["signed_direct"] for r in rows if r["setting"] == prt_.label and r["region"] == "object"}
        hi, lo = max(sd, key=sd.get), min(sd, key=sd.get)
        prt_note = (f"- Per probe, {prt_.label}'s object bias against direct lighting runs from {sd[lo] * 100:+.0f} % "
                    f"({lo}) to {sd[hi] * 100:+.0f} % ({hi}): the mean over probes hides opposite signs. Order 2 "
                    "represents both the sun and each vertex's visibility × cosine (with its sharp horizon cut) "
                    "by 9 smooth coefficients, and the error of their product integral grows with the sun's "
                    "share of the light: royal_esplanade's sun stands 83° high (over-lit: the blurred transfer "
                    "of side-facing vertices still sees the zenith), quarry's 10° above the horizon, inside the "
                    "blurred horizon cut (under-lit); the two overcast/sunset probes sit between.")
    per_default = {r["probe"]: r["block"] for r in rows if r["setting"] == default.label and r["region"] == "object"}
    per_plane = {r["probe"]: r["block"] for r in rows if r["setting"] == default.label and r["region"] == "plane"}
    within = [p for p in probes if per_default[p] <= 0.05]
    both = [p for p in within if per_plane[p] <= 0.05]
    prt_note += ("\n- Per probe, the default's object error: "
                 + ", ".join(f"{p} {per_default[p] * 100:.1f} % (plane {per_plane[p] * 100:.1f} %)" for p in probes)
                 + f". Within 5 % on the object: {', '.join(within) if within else 'none'}; on both object and "
                 f"plane: {', '.join(both) if both else 'none'}.")
    # equal error: Mitsuba's per-pixel MC error falls as 1/√spp; the spp at which it equals a setting's error
    def equal_error(row):
        e = max(row[1], 1e-6)
        spp_eq = cfg.spp * (floors["object"] / e) ** 2
        cpu_eq = path_cpu * spp_eq / cfg.spp
        return e, spp_eq, cpu_eq, cpu_eq * 1e3 / max(row[11], 1e-6)

    e1, spp1, cpu1, r1 = equal_error(d_row)
    e2, spp2, cpu2, r2 = equal_error(best)
    equal = (f"- At equal error: Mitsuba's per-pixel MC error on the object is {floors['object'] * 100:.1f} % at {cfg.spp} spp "
             f"({path_cpu:.0f} s CPU); falling as 1/√spp it equals sonda's default per-pixel error ({e1 * 100:.0f} %) "
             f"at ~{max(spp1, 1):.1f} spp (~{cpu1:.2f} s CPU, {r1:.0f}× sonda's frame) and the best setting's "
             f"({best[0]}, {e2 * 100:.1f} %) at ~{spp2:.0f} spp (~{cpu2:.1f} s CPU, {r2:.0f}× its frame). The 1000× of the "
             f"target holds against a converged reference, not against a path tracer stopped at sonda's error "
             f"(whose error is noise, not bias).")
    sections = [
        ("Settings (mean over probes)", markdown_table(headers, table)),
        ("Per probe (default, PRT, old default and the ground-in-the-probe rows)",
         markdown_table(per_probe_headers, per_probe)),
        ("Interreflection in the reference (direct vs path, signed mean relative difference)",
         markdown_table(["probe", "region", "direct − path (relative)"], bounce)),
        ("Analysis", _analysis(table, settings, default, old, bounce_obj, bounce_pl, cfg, path_s, rows, suns)
         + "\n" + prt_note
         + "\n" + equal),
    ]
    sections.insert(2, ("The sun's shadow map, per probe (4×4 MRE, object / plane)",
                        _pair_table(rows, probes, suns, _sun_pairs(settings), plane_bias=False)))
    sections.insert(3, ("The plane bounce, per probe (4×4 MRE, object / plane, and the plane's bias)",
                        _pair_table(rows, probes, suns, _bounce_pairs(settings))))
    md = write_report(out, NAME, title="Accuracy against a path tracer (Mitsuba 3)", setup=setup, sections=sections,
                      findings=findings, quick=quick, gl=True, elapsed_s=elapsed)
    plot = _plot(out, cfg, settings, table, refs, examples, path_cpu, floors_b)
    return Result(NAME, md, plot, findings, rows)


def _no_sun(settings, default):
    """The default without the sun's shadow map (everything else equal)."""
    return next(x for x in settings if x.local_ground and not x.sun and not x.prt and x.bake == default.bake
                and x.bounce == default.bounce and x.bent == default.bent and x.plane_shadows and x.bleeding)


def _sun_pairs(settings):
    """(with sun, without) pairs of otherwise equal local-ground settings: the default and the default without
    the sun's shadow map, and shadowed transfer at the default direction count."""
    default = next(x for x in settings if "(default)" in x.label)
    pairs = [(default, _no_sun(settings, default))]
    prt = [x for x in settings if x.prt and x.local_ground and x.bake == default.bake and x.plane_shadows and x.bleeding
           and x.bounce]
    prt_sun, prt_off = next((x for x in prt if x.sun), None), next((x for x in prt if not x.sun), None)
    if prt_sun is not None and prt_off is not None:
        pairs.append((prt_sun, prt_off))
    return pairs


def _bounce_pairs(settings):
    """(with the plane bounce, without) pairs: the default and shadowed transfer + sun at its direction count."""
    default = next(x for x in settings if "(default)" in x.label)
    pairs = []
    for on in [default] + [x for x in settings if x.prt and x.local_ground and x.sun and x.bounce
                           and x.bake == default.bake and x.plane_shadows and x.bleeding]:
        off = next((x for x in settings if not x.bounce and x.analysis == on.analysis
                    and dataclasses.replace(x, label=on.label, bounce=True) == on), None)
        if off is not None:
            pairs.append((on, off))
    return pairs


def _pair_table(rows, probes, suns, pairs, key="block", *, plane_bias: bool = True):
    """Per probe: each pair's 4×4 MRE object / plane (and, with ``plane_bias``, the plane's bias)."""
    get = {(r["probe"], r["setting"], r["region"]): r for r in rows}
    headers = ["probe", "sun"]
    for a, b in pairs:
        headers += [a.label, b.label]
    out = []
    for p in probes:
        cells = [p, "yes" if suns.get(p) is not None else "none"]
        for a, b in pairs:
            for x in (a, b):
                o, pl = get[(p, x.label, "object")], get[(p, x.label, "plane")]
                bias = f" (plane bias {pl['signed'] * 100:+.1f} %)" if plane_bias else ""
                cells.append(f"{o[key]:.3f} / {pl[key]:.3f}{bias}")
        out.append(cells)
    return markdown_table(headers, out)


def _analysis(table, settings, default, old, bounce_obj, bounce_pl, cfg, path_s, rows, suns):
    by = {s.label: t for s, t in zip(settings, table)}
    d, o = by[default.label], by[old.label]
    prev = _no_sun(settings, default)
    v = by[prev.label]
    no_ao = by["SH2, no AO"]
    pct = lambda v: f"{v * 100:.1f} %"  # noqa: E731
    sgn = lambda v: f"{v * 100:+.1f} %"  # noqa: E731
    lines = [
        f"- The old model's two errors on the object. (1) No interreflection: the path-traced object is "
        f"{-bounce_obj * 100:.0f} % brighter than the direct-lighting one (max_depth 2), the plane {-bounce_pl * 100:.0f} %: "
        f"with albedo 0.5 the plane below sends back about half of its irradiance. (2) Against direct lighting "
        f"itself, SH × AO with the ground occluding is {pct(o[7])} off (bias {sgn(o[9])}): AO scales the "
        f"*whole-sphere* irradiance E(n), which includes the probe's photographed ground below the horizon, by the "
        f"visible fraction, while the plane really hides that dim lower half and the brighter sky stays. Against the "
        f"path tracer: {pct(o[2])} object, {pct(o[5])} plane (bias {sgn(o[3])} / {sgn(o[6])}).",
        f"- The local ground ({prev.label}) fixes both at once "
        f"for the object: the lower hemisphere is the plane's radiance (its first bounce), and the AO no longer counts "
        f"the ground: {pct(o[2])} → {pct(v[2])} on the object (bias {sgn(o[3])} → {sgn(v[3])}); the plane "
        f"{pct(o[5])} → {pct(v[5])} (the same contact shadow, plus the plane bounce, below). Against direct lighting "
        f"the object is {sgn(v[9])} too bright, as it should be: it includes the plane's bounce that max_depth 2 "
        f"leaves out.",
        f"- AO off (SH2, old) scores {pct(no_ao[2])} on the object (bias {sgn(no_ao[3])}): the probe's lower "
        f"hemisphere (a photographed ground) stands in, by luck of its brightness, for the plane's bounce.",
        f"- SH order barely matters for a diffuse object (order 2 → 8: {pct(by['SH2, no AO'][2])} → "
        f"{pct(by['SH8, no AO'][2])} object): the clamped-cosine kernel attenuates l > 2 (Ramamoorthi & Hanrahan 2001). "
        f"AO direction count barely matters either (local ground, {cfg.ao_directions[0]} → {cfg.ao_directions[-1]}: "
        f"{pct(by[settings[0].label][2])} → {pct(by[settings[len(cfg.ao_directions) - 1].label][2])}): the error is the "
        f"model, not the bake's sampling (see ao.md).",
    ]
    prev_default = next((s for s in settings if "(previous default)" in s.label), None)
    if prev_default is not None:
        pv = by[prev_default.label]
        per = {r["probe"]: r["block"] for r in rows if r["region"] == "object"
               and r["setting"] == prev_default.label}
        per_d = {r["probe"]: r["block"] for r in rows if r["region"] == "object" and r["setting"] == default.label}
        lines.append(f"- Bent normals (the default now; {prev_default.label.replace(' (previous default)', '')} "
                     f"without them): the irradiance is looked up along each vertex's mean unoccluded direction "
                     f"(Landis 2002) instead of its normal: object {pct(pv[2])} → {pct(d[2])} (bias {sgn(pv[3])} → "
                     f"{sgn(d[3])}; per probe "
                     + ", ".join(f"{p} {pct(per[p])} → {pct(per_d[p])}" for p in cfg.probes)
                     + f"), plane {pct(pv[5])} → {pct(d[5])}, at no cost per frame (the bake stores it).")
    lg_unshadowed = next((s for s in settings if s.local_ground and not s.plane_shadows and not s.prt), None)
    lg_dark = next((s for s in settings if s.local_ground and not s.bleeding and not s.prt), None)
    if lg_unshadowed is not None and lg_dark is not None:
        u, k = by[lg_unshadowed.label], by[lg_dark.label]
        lines.append(f"- The plane's radiance the object sees: unshadowed {pct(u[2])} object (bias {sgn(u[3])}); "
                     f"darkened by its contact shadow alone {pct(k[2])} (bias {sgn(k[3])}); shadowed and refilled "
                     f"by the bunny's own bounce (default) {pct(d[2])} (bias {sgn(d[3])}). Physically the plane "
                     "under and beside the bunny is in its shadow, and the bunny's bounce partly relights it (in "
                     "the path tracer both happen); seen from the object's centre the shadow is mapped with "
                     "parallax (each vertex sees the plane from its own position), so each is an approximation.")
    prt_rows = [s for s in settings if s.prt and not s.analysis and not s.local_ground]
    if prt_rows:
        p = by[prt_rows[-1].label]
        lines.append(f"- Shadowed transfer, old model ({prt_rows[-1].label}): {pct(p[2])} object, {pct(p[5])} plane; "
                     f"against direct lighting {pct(p[7])} (bias {sgn(p[9])}). Transfer gets the light's direction "
                     "right (the plane's error drops most), but order 2 (9 coefficients) cannot hold the sharp cut "
                     "the horizon makes in V(ω)·cos, nor a sun's shadow.")
    for s in [s for s in settings if s.prt and s.local_ground]:
        t = by[s.label]
        lines.append(f"- {s.label}: {pct(t[2])} object (bias {sgn(t[3])}), {pct(t[5])} plane.")
    for s in [s for s in settings if s.env == "proxy"]:
        t = by[s.label]
        lines.append(f"- {s.label} † (the emulation the local ground replaces): {pct(t[2])} object "
                     f"(bias {sgn(t[3])}), {pct(t[5])} plane.")
    get = {(r["probe"], r["setting"], r["region"]): r["block"] for r in rows}
    sunny = [p for p in cfg.probes if suns.get(p) is not None]
    plain = [p for p in cfg.probes if suns.get(p) is None]
    for a, b in _sun_pairs(settings):
        ta, tb = by[a.label], by[b.label]
        per = ", ".join(f"{p} {pct(get[(p, b.label, 'object')])} / {pct(get[(p, b.label, 'plane')])} → "
                        f"{pct(get[(p, a.label, 'object')])} / {pct(get[(p, a.label, 'plane')])}" for p in sunny)
        same = all(get[(p, a.label, r)] == get[(p, b.label, r)] for p in plain for r in ("object", "plane"))
        lines.append(f"- The sun's shadow map, {a.label.replace(' (default)', '')} against {b.label}: "
                     f"mean {pct(tb[2])} / {pct(tb[5])} → {pct(ta[2])} / {pct(ta[5])} (object / plane); on the probes "
                     f"with a sun ({per})"
                     + (f"; {', '.join(plain)} have no dominant light and render "
                        f"{'bit for bit as without it' if same else 'differently (check!)'}" if plain else "") + ".")
    for a, b in _bounce_pairs(settings):
        ta, tb = by[a.label], by[b.label]
        per = ", ".join(f"{p} {pct(get[(p, b.label, 'plane')])} → {pct(get[(p, a.label, 'plane')])}"
                        for p in cfg.probes)
        same = all(get[(p, a.label, "object")] == get[(p, b.label, "object")] for p in cfg.probes)
        lines.append(f"- The plane bounce, {a.label.replace(' (default)', '')} against {b.label.replace(' (previous default)', '')}: "
                     f"plane {pct(tb[5])} → {pct(ta[5])} (bias {sgn(tb[6])} → {sgn(ta[6])}; per probe {per}); the object "
                     f"{'renders bit for bit as without it' if same else f'{pct(tb[2])} → {pct(ta[2])}'}; "
                     f"frame {tb[11]:.1f} → {ta[11]:.1f} ms CPU ({tb[14]:.0f}× → {ta[14]:.0f}×).")
    lines.append(
        "- What is left: on the sunny probes, the plane's contact shadow from AO where the bunny hides the sky "
        "round a low sun (quarry: the bunny blocks the bright sky near the sun, AO assumes the hidden sky is "
        "average; shadowed transfer gets the direction right, hence PRT's lower plane error), and the "
        "bunny's self-occlusion of the remainder; everywhere the parallax of a single SH environment per object "
        "(the plane's shadowed radiance seen from the centre, not from each vertex) and the plane bounce's own "
        "approximations: one bounce, the bunny as a diffuse emitter whose faces are weighted by the form factor "
        "to each plane point without their self-occlusion, and nothing outside the baked contact square "
        "(|x|, |z| ≤ 1.5, where 1 − A is cut to 0). float16 (the RGBA16F target, 2⁻¹¹ relative) is "
        "negligible at this level.")
    lines.append(
        f"- Speed: the reference costs {path_s:.0f} s wall at {cfg.spp} spp on these 2 shared cores; the CPU-time "
        "ratio is the steadier measure (the plot's dashed lines: Mitsuba's MC error against its CPU time). The "
        "local ground costs nothing per frame (9 or 81 other SH coefficients in the same uniforms). The plane "
        "bounce's per-frame work is one texture fetch per plane pixel (AO and L̄(x) in one RGBA texture) and a "
        "cached CPU key check; its CPU cost per frame in the plane-bounce pairs above: "
        + "; ".join(f"{a.label.replace(' (default)', '')}: {by[a.label][11] - by[b.label][11]:+.1f} ms"
                    for a, b in _bounce_pairs(settings))
        + f" (each setting's frames are timed after {WARMUP_FRAMES} warm-up frames: after a setting's first "
        "frame llvmpipe keeps ~7 more frames slow, which a single warm-up frame had counted as the bounce's cost).")
    return "\n".join(lines)


def _mitsuba_version():
    try:
        import mitsuba

        return mitsuba.__version__
    except ImportError:
        return "?"


def _plot(out, cfg, settings, table, refs, examples, path_cpu, floors_b):
    import matplotlib

    fig, axes = new_figure(2, 1, size=(14, 10.5))
    ax = axes[0, 0]
    for s, t in zip(settings, table):
        marker = "x" if s.analysis else "o"
        ax.scatter(t[11], t[2] * 100, c="C0", marker=marker, s=30)
        ax.scatter(t[11], t[5] * 100, c="C1", marker=marker, s=30)
        ax.annotate(s.label.replace(" (default)", "*"), (t[11], t[2] * 100), fontsize=6, xytext=(3, 2),
                    textcoords="offset points")
    # Mitsuba: its 4×4 MC error vs time, ∝ 1/√t through the measured point
    tt = np.geomspace(path_cpu * 1e3 / 64, path_cpu * 1e3, 20)
    ax.plot(tt, floors_b["object"] * 100 * np.sqrt(path_cpu * 1e3 / tt), "C0--", lw=1,
            label="Mitsuba path: its MC error, object (∝ 1/√t through the measured point)")
    ax.plot(tt, floors_b["plane"] * 100 * np.sqrt(path_cpu * 1e3 / tt), "C1--", lw=1, label="Mitsuba path: MC error, plane")
    ax.scatter([], [], c="C0", label="sonda, object (x: analysis rows †)")
    ax.scatter([], [], c="C1", label="sonda, plane")
    ax.axhline(5, color="gray", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("CPU time per image (ms, log; 2 cores, llvmpipe for sonda)")
    ax.set_ylabel("mean relative error vs path-traced (%, 4×4 blocks)")
    ax.set_title(f"speed vs accuracy, {cfg.size[0]}×{cfg.size[1]}, mean over {len(cfg.probes)} probes")
    ax.legend(fontsize=7)
    # example images, one probe, one tone map; then the default's relative error map
    p = _example_probe(cfg)
    ref, direct, masks = refs[p]
    labels = list(examples)
    imgs = [examples[k] for k in labels] + [direct.image, ref.image]
    names = [f"sonda {k}" for k in labels] + ["Mitsuba direct (depth 2)", f"Mitsuba path {cfg.spp} spp"]
    scale = 0.5 / max(float(np.median(ref.image[masks["plane"]].sum(-1) / 3)), 1e-6)
    tiles = [_tonemap(im, scale) for im in imgs]
    default = next((k for k in labels if "(default)" in k), None)
    if default is not None:
        a = np.asarray(examples[default], np.float64)[..., :3].sum(-1)
        b = np.maximum(ref.image.astype(np.float64).sum(-1), 1e-9)
        rel = np.clip((a - b) / b / 0.8 * 0.5 + 0.5, 0, 1)  # ±80 % → [0, 1]
        rgb = matplotlib.colormaps["RdBu_r"](rel)[..., :3]
        rgb[~(masks["object"] | masks["plane"])] = 0.5
        tiles.append(rgb)
        names.append("(default − path)/path, ±80 %\n(red: sonda brighter)")
    ax2 = axes[1, 0]
    ax2.imshow(np.concatenate(tiles, axis=1))
    ax2.set_xticks([(i + 0.5) * cfg.size[0] for i in range(len(tiles))])
    ax2.set_xticklabels([n.replace(", ", ",\n") for n in names], fontsize=7)
    ax2.set_yticks([])
    ax2.set_title(f"{p}: the same tone map for all images")
    return save_figure(fig, out, NAME)


if __name__ == "__main__":  # same as ``python -m experiments NAME [--quick] [--out DIR]``
    import sys

    from experiments.__main__ import main

    raise SystemExit(main([NAME, *sys.argv[1:]]))
