"""Render-target size against frame rate and per-stage time, for the full pipeline (the dissertation's table).

For each size (320×240 … 1920×1080) the bunny on a ground plane under a probe is
rendered with the renderer's defaults and everything on: SH order 2 diffuse with
baked AO along bent normals, the local ground, the probe's sun with its soft
shadow map (quarry_01 has one), the object's bounce onto the plane,
GGX-prefiltered specular, contact shadows, supersampling off (k = 1), the post
chain with glare and the Reinhard tone map. After ``--warmup`` frames, ``--frames`` frames are
timed: wall-clock frame time (with ``ctx.finish()``, so it includes all GPU
work) gives fps; each stage is timed with GPU timer queries (GL_TIME_ELAPSED) and,
separately, with wall clock around the stage (``ctx.finish()`` before and after;
on a software rasteriser such as llvmpipe GPU time *is* CPU time; both are
reported, and Mesa answers a context's very first query with "unavailable", NaN here).

Writes ``experiments/results/render_targets.md`` (table + machine info, GL_RENDERER)
and ``render_targets.png``. Usage::

    python experiments/render_targets.py [--frames 5] [--warmup 8] [--sizes 320x240,640x480] [--tag llvmpipe]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time
from pathlib import Path

import numpy as np

SIZES = ((320, 240), (640, 480), (800, 600), (1024, 768), (1280, 720), (1920, 1080))
STAGES = ("scene", "luminance", "adapt", "bright", "downsample", "blur", "combine", "tonemap")
RESULTS = Path(__file__).resolve().parent / "results"


_FILL = "#version 330\nout vec4 f; void main() { f = vec4(0.5); }"
_READ = ("#version 330\nuniform sampler2D s; out vec4 f;\n"
         "void main() { f = texture(s, gl_FragCoord.xy / vec2(textureSize(s, 0))); }")
_VERTEX = ("#version 330\nvoid main() { vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));"
           " gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0); }")


def _loop(n: int) -> float:
    t0 = time.perf_counter()
    total = 0
    for i in range(n):
        total += i
    return time.perf_counter() - t0


def cpu_loop_s() -> float:
    """Seconds a fixed pure-Python loop (3 million additions) takes on each of two processes at once, the
    slower: this shared host's speed drifts by up to 2x within minutes (and llvmpipe renders on both
    cores), so the tables record it beside the load average."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawned: a fork of a process that has started JAX's threads may deadlock
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        return max(pool.map(_loop, [3_000_000] * 2))


def elementary_passes(ctx, size, runs: int = 9) -> dict:
    """What llvmpipe charges for the least a full-screen pass can do at ``size``: write a constant into an
    RGBA16F target (``fill``) and read one bilinear texel of an RGBA16F texture per pixel (``read``). Each
    draw is timed alone, ``ctx.finish()`` after it: llvmpipe drops a full-screen draw that the next one
    covers before it ran, so back-to-back draws would time only the last."""
    import moderngl

    w, h = size
    target = ctx.texture((w, h), 4, dtype="f2")
    source = ctx.texture((w, h), 4, np.full((h, w, 4), 0.5, np.float16).tobytes(), dtype="f2")
    source.filter = (moderngl.LINEAR, moderngl.LINEAR)
    fbo = ctx.framebuffer([target])
    out = {}
    for name, fragment in (("fill", _FILL), ("read", _READ)):
        prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=fragment)
        vao = ctx.vertex_array(prog, [])
        times = []
        for i in range(runs + 3):
            ctx.finish()
            t0 = time.perf_counter()
            fbo.use()
            source.use(0)
            vao.render(moderngl.TRIANGLES, vertices=3)
            ctx.finish()
            if i >= 3:
                times.append((time.perf_counter() - t0) * 1e3)
        out[name] = float(np.median(times))
        vao.release()
        prog.release()
    for obj in (fbo, source, target):
        obj.release()
    return out


def measure(sizes, frames: int, warmup: int, probe_name: str, mesh_name: str):
    import irradiance
    from irradiance import read_hdr
    from render import Environment, Material, OrbitCamera, PostSettings, Renderer, RenderSettings, load_mesh
    from render.ao import AOSettings, bake_ao
    from render.context import StageTimer, open_headless

    image = read_hdr(irradiance.sample_data("equirect", probe_name))[..., :3]
    mesh = load_mesh(irradiance.sample_data("meshes", mesh_name))
    rows = []
    with open_headless() as ctx:
        info = dict(ctx.info)
        env = Environment.from_probe(ctx, image, "equirect", cube_size=128)
        # ground=False: the renderer's default model (the local ground lights the object from below)
        bake = bake_ao(ctx, mesh, AOSettings(directions=64, ground=False), cache=True)
        renderer = Renderer(ctx, env, timer="gpu")
        renderer.add_object(mesh, Material((0.6, 0.6, 0.6), 0.04, 0.3), ao=bake)
        renderer.set_plane(3.0, 0.5, ao=bake)
        camera = OrbitCamera(azimuth=30, elevation=15, distance=2.4)
        settings = RenderSettings(sh_order=2, ao=True, supersample=1)
        post = PostSettings(glare=True, tonemap=True)
        for w, h in sizes:
            for _ in range(warmup):
                renderer.render(camera, (w, h), settings, post, read_hdr=False)
            frame_ms, gpu = [], {s: [] for s in STAGES}
            for _ in range(frames):
                ctx.finish()
                t0 = time.perf_counter()
                frame = renderer.render(camera, (w, h), settings, post, read_hdr=False)
                ctx.finish()
                frame_ms.append((time.perf_counter() - t0) * 1e3)
                for s in STAGES:
                    gpu[s].append(frame.timings_ms.get(s, float("nan")))
            # the same frames with wall-clock stage timing (serialised)
            renderer.timer = StageTimer(ctx, "wall")
            for post_chain in renderer._posts.values():
                post_chain.timer = renderer.timer
            wall = {s: [] for s in STAGES}
            for _ in range(frames):
                frame = renderer.render(camera, (w, h), settings, post, read_hdr=False)
                for s in STAGES:
                    wall[s].append(frame.timings_ms.get(s, float("nan")))
            renderer.timer = StageTimer(ctx, "gpu")
            for post_chain in renderer._posts.values():
                post_chain.timer = renderer.timer
            row = {"size": f"{w}x{h}", "frame_ms": float(np.median(frame_ms))}
            row["fps"] = 1000.0 / row["frame_ms"]
            for s in STAGES:
                row[f"gpu_{s}"] = float(np.nanmedian(gpu[s])) if np.isfinite(gpu[s]).any() else float("nan")
                row[f"wall_{s}"] = float(np.nanmedian(wall[s]))
            row.update({f"floor_{k}": v for k, v in elementary_passes(ctx, (w, h)).items()})
            rows.append(row)
            print(f"{row['size']:>10s}  {row['frame_ms']:8.1f} ms  {row['fps']:6.2f} fps  "
                  + "  ".join(f"{s} {row[f'wall_{s}']:.1f}" for s in STAGES), flush=True)
        renderer.release()
        env.release()
    return rows, info


def write_table(rows, info, args, path: Path) -> None:
    lines = [
        f"# Render-target size vs frame time ({args.tag})",
        "",
        f"- GL_RENDERER: `{info.get('GL_RENDERER')}`; GL_VERSION: `{info.get('GL_VERSION')}`; "
        f"GL_VENDOR: `{info.get('GL_VENDOR')}`",
        f"- CPU: `{platform.processor() or platform.machine()}`, {os.cpu_count()} cores; "
        f"Python {platform.python_version()}; {datetime.date.today().isoformat()}; load average before/after "
        f"the run {args.load_before:.1f} / {os.getloadavg()[0]:.1f}; a fixed CPU loop on both cores took "
        f"{args.cpu_before:.2f} / {cpu_loop_s():.2f} s before/after (a shared machine: other jobs compete for "
        "the cores, so treat the numbers as upper bounds)",
        f"- Scene: {args.mesh} on a ground plane under {args.probe} (cube 128², 6 GGX mips), SH order 2, "
        "baked AO (64 directions, without the ground) along bent normals, the local ground, the probe's sun "
        "with its shadow map (where the probe has one), the plane bounce, specular F0 0.04 roughness 0.3, "
        "glare on (4 levels), Reinhard tone map; "
        f"no supersampling. Median of {args.frames} frames after {args.warmup} warm-up.",
        "- `frame` is wall-clock per frame (scene, post chain and the 8-bit readback), "
        "with `ctx.finish()`; stage columns are wall clock per stage (serialised with `ctx.finish()`), "
        "GPU timer-query (GL_TIME_ELAPSED) times in parentheses; on llvmpipe both are CPU time and agree "
        "within the noise of the shared machine (NaN where the driver reported no result).",
        "- Command: `python experiments/render_targets.py " + " ".join(args.argv) + "`",
        "",
        "| size | frame ms | fps | " + " | ".join(STAGES) + " |",
        "|---|---:|---:|" + "---:|" * len(STAGES),
    ]
    for r in rows:
        cells = []
        for s in STAGES:
            g = r[f"gpu_{s}"]
            cells.append(f"{r[f'wall_{s}']:.1f} ({g:.1f})" if np.isfinite(g) else f"{r[f'wall_{s}']:.1f}")
        lines.append(f"| {r['size']} | {r['frame_ms']:.1f} | {r['fps']:.2f} | " + " | ".join(cells) + " |")
    post_stages = [s for s in STAGES if s != "scene"]
    lines += [
        "",
        "## What a frame cannot go below here",
        "",
        "`post chain` is the sum of the post stages' wall clock above (the dissertation's chain: log-average, "
        "bright pass, four Gaussian glare levels, combine, tone map), `fill` a full-screen pass that writes a "
        "constant into an RGBA16F target and `read` one that reads one bilinear texel of an RGBA16F texture per "
        "pixel: the least a pass costs on this rasteriser (each draw timed alone, `ctx.finish()` after it). "
        "The tone map alone reads the scene and the glare and writes sRGB; the log-average reads every scene "
        "pixel.",
        "",
        "| size | frame ms | post chain ms | fill ms | read ms | 30 fps budget ms | 60 fps budget ms |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        post = sum(r[f"wall_{s}"] for s in post_stages if np.isfinite(r[f"wall_{s}"]))
        lines.append(f"| {r['size']} | {r['frame_ms']:.1f} | {post:.1f} | {r['floor_fill']:.2f} | "
                     f"{r['floor_read']:.2f} | 33.3 | 16.7 |")
    path.write_text("\n".join(lines) + "\n")


def plot(rows, args, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pixels = [int(r["size"].split("x")[0]) * int(r["size"].split("x")[1]) / 1e6 for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    a.plot(pixels, [r["fps"] for r in rows], "o-")
    a.set_xlabel("render target (megapixels)")
    a.set_ylabel("frames per second")
    a.set_title(f"full pipeline, {args.tag}")
    for r, x in zip(rows, pixels):
        a.annotate(r["size"], (x, r["fps"]), fontsize=7)
    bottom = np.zeros(len(rows))
    for s in STAGES:
        v = np.array([r[f"wall_{s}"] for r in rows])
        b.bar(range(len(rows)), v, bottom=bottom, label=s)
        bottom += v
    b.set_xticks(range(len(rows)), [r["size"] for r in rows], rotation=30, fontsize=8)
    b.set_ylabel("ms per stage (wall clock)")
    b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    import sys

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=8)
    parser.add_argument("--sizes", help="comma-separated WxH list (default: the dissertation's six)")
    parser.add_argument("--probe", default="quarry_01_1k.hdr")
    parser.add_argument("--mesh", default="bunny.obj")
    parser.add_argument("--tag", default="llvmpipe", help="suffix for the result files (e.g. the GPU)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--quick", action="store_true",
                        help="two small sizes, one frame each (a smoke run of the whole pipeline)")
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if args.quick:
        sizes, args.frames, args.warmup = ((320, 240), (640, 480)), 1, 1
    elif args.sizes:
        sizes = tuple(tuple(int(v) for v in s.split("x")) for s in args.sizes.split(","))
    else:
        sizes = SIZES
    args.load_before = os.getloadavg()[0]
    args.cpu_before = cpu_loop_s()
    rows, info = measure(sizes, args.frames, args.warmup, args.probe, args.mesh)
    args.out.mkdir(parents=True, exist_ok=True)
    suffix = "" if args.tag == "llvmpipe" else f"_{args.tag}"
    write_table(rows, info, args, args.out / f"render_targets{suffix}.md")
    plot(rows, args, args.out / f"render_targets{suffix}.png")
    print(f"wrote {args.out / f'render_targets{suffix}.md'} and .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
