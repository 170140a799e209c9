"""``python -m render preview``: the interactive window (glfw; runs under Xvfb too)."""

from __future__ import annotations

import sys

from . import _cli_common as common


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("preview", help="interactive window: orbit, zoom, toggle glare/AO/tone map/SH order",
                              description=__doc__.splitlines()[0])
    common.add_scene_arguments(p)
    common.add_post_arguments(p)
    p.add_argument("--size", default="800x600", help="window WIDTHxHEIGHT")
    p.add_argument("--frames", type=int, help="stop after N frames (for tests and benchmarks)")
    p.add_argument("--screenshot", help="save the last frame as PNG (with --frames)")
    p.add_argument("--no-panel", action="store_true",
                   help="no on-screen panel (the keys still toggle the pipeline; the frame time stays top-left)")
    from ._cli_composite import add_preview_composite_arguments

    add_preview_composite_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from irradiance import InputError

    from .preview import run_preview

    size = common.parse_size(args.size)
    if args.frames is not None and args.frames < 1:
        raise InputError(f"--frames {args.frames}: give a positive number of frames")
    if args.screenshot and args.frames is None:
        raise InputError("--screenshot needs --frames N (the screenshot is the last frame)")
    camera = common.camera_from_args(args)
    post = common.post_from_args(args, adaptation=True)
    settings = common.settings_from_args(args)

    say = lambda m: print(m, file=sys.stderr)  # noqa: E731
    if args.composite:
        from ._cli_composite import composite_preview_factory

        factory, _, settings = composite_preview_factory(args, progress=say)
    else:
        def factory(ctx):
            renderer, env = common.build_scene(ctx, args, progress=say)
            return renderer, [env]

    labels = {"probe": args.probe.name}
    if getattr(args, "mesh", None):
        labels["mesh"] = ", ".join(p.name for p in args.mesh)
    summary = run_preview(factory, size=size, settings=settings, post=post, camera=camera,
                          frames=args.frames, screenshot=args.screenshot, panel=not args.no_panel, labels=labels)
    print(f"{summary['frames']} frames, mean {summary['mean_frame_ms']:.1f} ms/frame")
    if args.screenshot:
        print(f"wrote {args.screenshot}")
    return 0
