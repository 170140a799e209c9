"""``python -m render``: headless stills and the preview window of the real-time IBL renderer.

Subcommands live in their own modules (``render/_cli_*.py``); each exposes
``add_parser(subparsers)`` that registers its arguments and sets ``func``. To
add one, append its module name to ``_SUBCOMMAND_MODULES``. A user mistake
(:class:`irradiance.InputError`, which :class:`render.RenderError` is) prints one
``error: …`` line on stderr and exits with status 2, with no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from irradiance import InputError

_SUBCOMMAND_MODULES: list[str] = [
    "render._cli_still",
    "render._cli_preview",
    "render._cli_composite",  # composite, demo (issue 6); skipped while the module does not exist
]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own usage errors: same one-line form
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="python -m render", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in _SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # a subcommand module not written yet (e.g. _cli_composite)
                continue
            raise
        module.add_parser(sub)
    return parser


def run(args: argparse.Namespace) -> int:
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))
