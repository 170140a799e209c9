"""``python -m render still``: one deterministic headless frame to PNG (and the linear scene to EXR)."""

from __future__ import annotations

import sys

import numpy as np

from irradiance import atomic_output, write_hdr
from irradiance._atomic import check_destination

from . import _cli_common as common


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("still", help="render one frame headless (EGL) to a PNG",
                              description=__doc__.splitlines()[0])
    common.add_scene_arguments(p)
    common.add_post_arguments(p)
    p.add_argument("--size", default="640x480", help="output WIDTHxHEIGHT")
    p.add_argument("--supersample", type=int, default=2, metavar="K",
                   help="antialias by rendering at K× and box-filtering down (1: off)")
    p.add_argument("--out", required=True, help="output PNG (8-bit sRGB after the post chain)")
    p.add_argument("--hdr-out", help="also write the linear scene before the post chain (.exr, .hdr, .pfm)")
    p.add_argument("--timings", action="store_true", help="print per-stage GPU times")
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    p.set_defaults(func=run)


def run(args) -> int:
    from PIL import Image

    from .context import open_headless

    size = common.parse_size(args.size)
    check_destination(args.out, overwrite=args.force)
    if args.hdr_out:
        check_destination(args.hdr_out, overwrite=args.force)
    if not str(args.out).lower().endswith(".png"):
        from irradiance import InputError

        raise InputError(f"--out {args.out}: the still is written as PNG; give a .png name")
    camera = common.camera_from_args(args)
    post = common.post_from_args(args)
    with open_headless() as ctx:
        renderer, env = common.build_scene(ctx, args, progress=lambda m: print(m, file=sys.stderr))
        try:
            settings = common.settings_from_args(args, supersample=args.supersample)
            frame = renderer.render(camera, size, settings, post)
        finally:
            renderer.release()
            env.release()
    with atomic_output(args.out, overwrite=args.force) as tmp:
        Image.fromarray(frame.image, "RGB").save(tmp, format="PNG")
    print(f"wrote {args.out} ({size[0]}x{size[1]})")
    if args.hdr_out:
        write_hdr(args.hdr_out, np.ascontiguousarray(frame.hdr[..., :3]), overwrite=args.force)
        print(f"wrote {args.hdr_out} (linear scene before the post chain)")
    if args.timings:
        for name, ms in frame.timings_ms.items():
            print(f"  {name:12s} {ms:9.3f} ms")
    return 0
