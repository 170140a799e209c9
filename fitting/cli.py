"""``python -m fitting``: the command-line front of the fitting package.

Subcommands live in their own modules (``_cli_*.py``); each exposes
``add_parser(subparsers)`` that registers its arguments and sets ``func``.
A user mistake (:class:`irradiance.InputError`) prints one ``error: …`` line on
stderr and exits with status 2, with no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from irradiance import InputError

_SUBCOMMAND_MODULES: list[str] = [
    "fitting._cli_response",
    "fitting._cli_light",
]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own usage errors: same one-line form
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="python -m fitting", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in _SUBCOMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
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


def calibrate_entry() -> int:
    """Console script ``sonda-calibrate``: ``python -m fitting calibrate``."""
    return main(["calibrate", *sys.argv[1:]])
