"""``python -m fitting``: the command-line front of the fitting package.

Subcommands live in their own modules (``_cli_*.py``): ``calibrate`` and
``merge`` (``_cli_response``), ``light`` (``_cli_light``). A user mistake prints
one ``error: …`` line on stderr and exits with status 2 (``irradiance._cli``).
"""

from __future__ import annotations

import argparse
import sys

from irradiance import _cli

_SUBCOMMAND_MODULES: list[str] = [
    "fitting._cli_response",
    "fitting._cli_light",
    "fitting._cli_prior",
    "fitting._cli_lighting_prior",
    "fitting._cli_batch",
]


def build_parser() -> argparse.ArgumentParser:
    return _cli.build_parser("python -m fitting", "Calibrate cameras, merge brackets and fit SH lighting (sonda).", _SUBCOMMAND_MODULES)


def main(argv: list[str] | None = None) -> int:
    return _cli.run(build_parser().parse_args(argv))


def calibrate_entry() -> int:
    """Console script ``sonda-calibrate``: ``python -m fitting calibrate``."""
    return main(["calibrate", *sys.argv[1:]])
