"""``python -m fitting``: see :mod:`fitting.cli`."""

import sys

try:
    from irradiance._cli import install_interrupt_handler

    install_interrupt_handler()
    from .cli import main

    code = main()
except KeyboardInterrupt:  # Ctrl-C while the modules load, before the command's own handler
    print("error: interrupted", file=sys.stderr)
    code = 130
sys.exit(code)
