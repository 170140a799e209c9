"""``python -m render``: see :mod:`render.cli`."""

if __name__ == "__main__":
    from irradiance._cli import module_main

    module_main("render")
