"""Make the lighting prior's training probes: ``data/lighting_probes/*.hdr`` (128 × 64 lat-long RGBE).

    python -m experiments._lighting_probes [--extra DIR] [--out data/lighting_probes] [--force]

Every sample probe of ``data/equirect`` and ``data/probes`` (Funston Beach resampled from its
angular map, the caption outside the disc dropped), plus the ``*_1k.hdr`` lat-longs of ``--extra``
(the Poly Haven HDRIs of ``pmndrs/drei-assets``' ``hdri/`` folder, CC0; ``data/README.md`` lists
them with their commit), each resampled to 128 × 64 by :func:`irradiance.probe.resample` (a
solid-angle box filter that keeps the sun's power). A probe already in the set under the same name
is not taken twice. The small maps are what the bundled :class:`fitting.LightingPrior` is learned
from (``python -m fitting learn-lighting-prior data/lighting_probes``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import irradiance
from irradiance import probe

SIZE = (64, 128)


def _name(path: Path) -> str:
    return path.stem.removesuffix("_1k")


def sources(extra: Path | None) -> list[tuple[str, Path, str]]:
    found: dict[str, tuple[Path, str]] = {}
    for path in sorted(Path(irradiance.sample_data("equirect")).glob("*.hdr")):
        found[_name(path)] = (path, "equirect")
    for path in sorted(Path(irradiance.sample_data("probes")).glob("*.hdr")):
        found[_name(path)] = (path, "angular" if path.stem == "beach_probe" else "equirect")
    if extra is not None:
        for path in sorted(Path(extra).glob("*_1k.hdr")):
            found.setdefault(_name(path), (path, "equirect"))
    return [(name, path, mapping) for name, (path, mapping) in sorted(found.items())]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--extra", type=Path, default=None, help="a folder of further *_1k.hdr lat-longs")
    parser.add_argument("--out", type=Path, default=Path("data/lighting_probes"))
    parser.add_argument("--force", action="store_true", help="replace existing files")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, path, mapping in sources(args.extra):
        image = irradiance.read_hdr(path)[..., :3]
        small = probe.resample(image, mapping, "equirect", SIZE)
        irradiance.write_hdr(args.out / f"{name}.hdr", np.maximum(small, 0.0), overwrite=args.force)
        print(f"{name}: {path} ({mapping}, {image.shape[1]}x{image.shape[0]}) -> {args.out / (name + '.hdr')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
