"""``python -m fitting batch light|calibrate INPUTS... --out DIR``: a whole dataset (:mod:`fitting.batch`).

One folder per item under ``DIR/items/``, the table ``DIR/results.parquet`` and ``DIR/report.md``.
Running the same command again fits only what is missing (``--retry-failed``: the failed items
too). Exit status: 0 when every item is fitted, 100 + the number of failed items (at most 199)
otherwise, 130 when interrupted, 2 for a usage error.
"""

from __future__ import annotations

import argparse
import sys

from irradiance import InputError


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: give at least 1")
    return value


def _add_common(p) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUTS", help="files, folders (searched recursively) or globs")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if needed)")
    p.add_argument("--engine", default="local", choices=["local", "dask"],
                   help="local: worker processes on this machine (default); dask: a dask.distributed cluster")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="worker processes (local, or a new Dask LocalCluster); default: the CPU count")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="--engine dask: the scheduler's address (tcp://host:8786); default: a LocalCluster here")
    p.add_argument("--retry-failed", action="store_true", help="redo the items that failed last time")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_parser(subparsers) -> None:
    from ._cli_light import add_fit_options
    from ._cli_response import add_calibrate_options

    batch = subparsers.add_parser("batch", help="fit a whole dataset: resumable, on local workers or Dask",
                                  description=__doc__.split("\n\n")[0])
    tasks = batch.add_subparsers(dest="task", required=True, parser_class=type(batch))
    light = tasks.add_parser("light", help="fit the lighting of every HDR probe in INPUTS (options of `light`)")
    _add_common(light)
    add_fit_options(light)
    # the parent process computes nothing with JAX (its workers enable the compilation cache themselves):
    # importing JAX to configure the cache was 0.5-0.8 s before the first worker started
    light.set_defaults(func=run, compiles=False)
    calibrate = tasks.add_parser("calibrate", help="calibrate every bracket folder (or CSV list) in INPUTS "
                                                   "(options of `calibrate`)")
    _add_common(calibrate)
    add_calibrate_options(calibrate)
    calibrate.set_defaults(func=run, compiles=False)


def run(args: argparse.Namespace) -> int:
    from . import batch
    from ._cli_light import fit_options
    from ._cli_response import calibrate_options

    if args.scheduler is not None and args.engine != "dask":
        raise InputError("--scheduler applies to --engine dask only")
    options = fit_options(args) if args.task == "light" else calibrate_options(args)
    result = batch.run(args.task, args.inputs, args.out, options, engine=args.engine, workers=args.workers,
                       scheduler=args.scheduler, retry_failed=args.retry_failed,
                       progress=not args.no_progress and sys.stderr.isatty())
    ok = len(result.rows) - result.failed
    print(f"{len(result.rows)} items: {ok} ok ({result.fitted} fitted now, {result.skipped} done before), "
          f"{result.failed} failed; {result.seconds:.1f} s; wrote {result.out / 'results.parquet'} and "
          f"{result.out / 'report.md'}")
    for row in result.rows:
        if row["status"] != "ok":
            print(f"  failed: {row['input']}: {row.get('message')}", file=sys.stderr)
    if result.interrupted:
        print("error: interrupted; run the same command again to finish", file=sys.stderr)
    return result.exit_status
