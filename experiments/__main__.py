"""Run the experiments: ``python -m experiments NAME [--quick] [--out DIR]`` or ``python -m experiments all``.

Each registered experiment is a module ``experiments/NAME.py`` with
``run(out: Path, *, quick: bool = False) -> experiments._common.Result``
(see :mod:`experiments._common`). ``all`` runs them in the order of
:data:`EXPERIMENTS`; one whose module does not exist yet, or that raises
:class:`~experiments._common.Skip` (a missing optional dependency), is skipped
with a printed note, and one that fails is reported and the run goes on.
Exit status: 0 when everything ran or was skipped, 1 when an experiment
failed, 2 for a bad command line.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
import traceback
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

#: Registered experiments, in the order ``all`` runs them: name → what it measures.
EXPERIMENTS: dict[str, str] = {
    "response": "response recovery: samples, λ, knots, model, bit depth → curve error vs DoRF truth, time",
    "merge": "merging: weighting × exposures × noise → radiance error, time; OpenCV, colour-hdri",
    "self_consistency": "Memorial self-consistency: weighting × code range → residual; its noise floor",
    "lighting": "SH lighting: order 1–16 × probe → irradiance error vs brute force, ringing, windows, lights",
    "lighting_models": "diffuse lighting families (SH 1/2, ZH3, ambient cube, lights + SH) × probe → error, cost",
    "lighting_prior": "the learned lighting prior, leave-one-probe-out: upper hemisphere, 90° view, masked nadir",
    "ao": "ambient occlusion: samples and bake method → error vs high-sample reference, bake time",
    "render_targets": "renderer: fps and per-stage time against render-target size",
    "texture_formats": "environment in RGBA32F/16F, R11G11B10F, RGBE8, RGBM8, LogLuv: memory, frame time, error",
    "stability": "the extremes: each case's outcome (result and error, or a clear error)",
    "ground_truth": "Mitsuba 3 path-traced references",
    "materials": "a textured glTF and metallic-roughness spheres against Mitsuba 3",
    "response_prior": "learn the bundled DoRF response prior and its β, λ, κ from the even (training) curves",
    "learned_response": "the learned response prior on held-out DoRF curves and Memorial subsets vs every method",
    "response_limits": "what holds sparse brackets back: noise, bit depth, and an oracle that knows every exposure",
    "reliability": "every reader fuzzed (100k inputs each), resource bounds, interruption and concurrency tests",
}

DEFAULT_OUT = Path(__file__).resolve().parent / "results"


def load(name: str):
    """The experiment module ``experiments.NAME``, or None if it does not exist (yet)."""
    module_name = f"experiments.{name}"
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            return None
        raise


def run_one(name: str, out: Path, quick: bool) -> str:
    """Run one experiment; returns ``"ok"``, ``"skipped"`` or ``"failed"`` (and prints why)."""
    from ._common import Skip

    start = time.perf_counter()
    try:
        module = load(name)
        if module is None:
            print(f"skip {name}: experiments/{name}.py does not exist yet", flush=True)
            return "skipped"
        if hasattr(module, "run"):
            result = module.run(out, quick=quick)
        elif hasattr(module, "main"):  # a script with its own argparse main(argv): --out (and --quick)
            try:
                code = module.main(["--out", str(out)] + (["--quick"] if quick else []))
            except SystemExit as exc:
                code = exc.code
            if code == 2 and quick:
                print(f"skip {name}: its main() does not take --quick; run it without", flush=True)
                return "skipped"
            if code not in (0, None):
                print(f"FAILED {name}: main() exited with {code}", flush=True)
                return "failed"
            result = None
        else:
            print(f"skip {name}: experiments/{name}.py has neither run(out, *, quick) nor main(argv)", flush=True)
            return "skipped"
    except Skip as exc:
        print(f"skip {name}: {exc}", flush=True)
        return "skipped"
    except ModuleNotFoundError as exc:  # an optional dependency imported at module level
        print(f"skip {name}: needs the module {exc.name!r} (pip install -e '.[experiments]')", flush=True)
        return "skipped"
    except Exception:  # noqa: BLE001 - one experiment failing must not stop the others
        print(f"FAILED {name} after {time.perf_counter() - start:.1f} s:", flush=True)
        traceback.print_exc()
        return "failed"
    elapsed = time.perf_counter() - start
    summary = getattr(result, "summary", "")
    print(f"ok {name} ({elapsed:.1f} s): {summary}", flush=True)
    for path in (getattr(result, "markdown", None), getattr(result, "plot", None)):
        if path is not None:
            print(f"   wrote {path}", flush=True)
    return "ok"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments",
        description="Run sonda's experiments; each writes DIR/NAME.md (table, set-up, machine) and DIR/NAME.png.",
        epilog="experiments: " + "; ".join(f"{k}: {v}" for k, v in EXPERIMENTS.items()),
    )
    parser.add_argument("name", choices=[*EXPERIMENTS, "all"], help="an experiment, or all of them in order")
    parser.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run, minutes at most)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    args = parser.parse_args(argv)
    names = list(EXPERIMENTS) if args.name == "all" else [args.name]
    status = {name: run_one(name, args.out, args.quick) for name in names}
    if len(names) > 1:
        print("summary: " + ", ".join(f"{k} {v}" for k, v in status.items()), flush=True)
    return 1 if "failed" in status.values() else 0


if __name__ == "__main__":
    sys.exit(main())
