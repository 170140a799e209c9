"""``python -m render``: headless stills and the preview window of the real-time IBL renderer.

Subcommands live in their own modules (``render/_cli_*.py``): ``still``,
``preview``, ``composite`` and ``demo``. To add one, append its module name to
``_SUBCOMMAND_MODULES``. A user mistake (:class:`irradiance.InputError`, which
:class:`render.RenderError` is) prints one ``error: …`` line on stderr and exits
with status 2 (``irradiance._cli``).
"""

from __future__ import annotations

import argparse

from irradiance import _cli

_SUBCOMMAND_MODULES: list[str] = [
    "render._cli_still",
    "render._cli_preview",
    "render._cli_composite",
]


def build_parser() -> argparse.ArgumentParser:
    return _cli.build_parser("python -m render", "Real-time IBL renderer: stills, preview window, composites, the demo (sonda).", _SUBCOMMAND_MODULES)


def main(argv: list[str] | None = None) -> int:
    return _cli.run(build_parser().parse_args(argv))
