"""``python -m fitting``: see :mod:`fitting.cli`."""

from irradiance._cli import module_main

module_main("fitting")
