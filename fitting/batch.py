"""Dataset-scale fits: every probe or bracket of a dataset, resumable, on one machine or a Dask cluster.

``python -m fitting batch light INPUTS... --out DIR --mapping equirect [fit options]`` and
``python -m fitting batch calibrate INPUTS... --out DIR [calibrate options]``; in Python,
:func:`run`. INPUTS are files, folders (searched recursively) or globs. For ``light`` each HDR
file (``.hdr .pic .exr .pfm .tif .tiff``) is an item; for ``calibrate`` each folder that holds
images directly is a bracket (its times file or EXIF give the times), and so is a CSV file
with a ``file`` column (paths relative to the CSV) and an exposure-time column.

Outputs, all written whole (:mod:`irradiance._atomic`):

- ``DIR/items/<name>-<id>/``: the single-item command's files (``sh.json`` + ``sh.png``, or
  ``response.json`` + ``response.png`` + ``radiance.exr``) and ``row.json``, the item's row;
  a failed item's folder holds ``row.json`` alone. Each folder appears complete or not at all.
- ``DIR/results.parquet``: one row per item of this run's INPUTS, sorted by ``input``
  (:data:`LIGHT_COLUMNS` / :data:`CALIBRATE_COLUMNS`), rebuilt from the rows at the end (and
  every :data:`CHECKPOINT_S` seconds); ``DIR/report.md`` and ``DIR/report.png``.

An item is skipped when its folder's row has the same content hash (SHA-256 of the file's
bytes; for a bracket, of each file's name, bytes and the times) and the same options hash, and
succeeded (or failed, unless ``retry_failed``). A bad item becomes a failed row with its
message and the batch goes on. The fit of an item does not depend on the engine, the number of
workers or the order: every worker runs one thread (:data:`irradiance._worker.ONE_THREAD_ENV`),
so the result columns are the same bytes whichever way the batch ran (timings aside).

Engines: ``local`` (default) runs ``workers`` processes of :class:`concurrent.futures.ProcessPoolExecutor`
(spawned, each keeping its compiled JAX functions warm for every item it fits); ``dask`` submits
the items to a ``dask.distributed`` scheduler (``scheduler``: its address, or a ``Client`` or
``LocalCluster``), whose workers must see the same paths (a shared filesystem).
"""

from __future__ import annotations

import csv
import dataclasses
import glob
import hashlib
import json
import math
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Sequence

import numpy as np

from irradiance import InputError

__all__ = ["run", "BatchResult", "discover", "LIGHT_COLUMNS", "CALIBRATE_COLUMNS", "RESULT_COLUMNS"]

TASKS = ("light", "calibrate")
HDR_SUFFIXES = (".hdr", ".pic", ".exr", ".pfm", ".tif", ".tiff")
#: Seconds between rewrites of ``results.parquet`` during a run (the rows themselves are written at once).
CHECKPOINT_S = 30.0
#: Exit status of a batch with failed items: this plus the number failed (at most 99 counted).
FAILED_STATUS_BASE = 100
_FORMAT = "sonda batch v1"

#: Columns of ``results.parquet`` for ``batch light`` (name, pyarrow type name).
LIGHT_COLUMNS = [
    ("input", "string"), ("hash", "string"), ("options_hash", "string"), ("status", "string"),
    ("message", "string"), ("width", "int64"), ("height", "int64"), ("model", "string"), ("order", "int64"),
    ("lights", "int64"), ("error_mean", "float64"), ("error_max", "float64"), ("meets_tolerance", "bool"),
    ("parameters", "int64"), ("light_directions", "list<float64>"), ("light_irradiance", "list<float64>"),
    ("read_s", "float64"), ("fit_s", "float64"), ("reference_s", "float64"), ("write_s", "float64"),
    ("total_s", "float64"), ("worker", "string"),
]
#: Columns of ``results.parquet`` for ``batch calibrate``.
CALIBRATE_COLUMNS = [
    ("input", "string"), ("hash", "string"), ("options_hash", "string"), ("status", "string"),
    ("message", "string"), ("width", "int64"), ("height", "int64"), ("exposures", "int64"),
    ("bit_depth", "int64"), ("model", "string"), ("smoothness", "float64"), ("channels", "string"),
    ("pixels_used", "int64"), ("self_consistency", "list<float64>"),
    ("self_consistency_weighted", "list<float64>"), ("fit_residual", "list<float64>"),
    ("merge_code_range", "list<int64>"), ("curve", "list<list<float64>>"),
    ("read_s", "float64"), ("fit_s", "float64"), ("write_s", "float64"), ("total_s", "float64"),
    ("worker", "string"),
]
_TIMING_COLUMNS = {"read_s", "fit_s", "reference_s", "write_s", "total_s", "worker"}
#: The columns that hold results (everything but timings and the worker's name): the same bytes
#: whatever the engine, the number of workers or the order.
RESULT_COLUMNS = {task: [name for name, _ in cols if name not in _TIMING_COLUMNS]
                  for task, cols in (("light", LIGHT_COLUMNS), ("calibrate", CALIBRATE_COLUMNS))}


# --------------------------------------------------------------------------------------------- items
@dataclasses.dataclass(frozen=True)
class Item:
    """One unit of work: ``input`` (the path, as the table names it), its ``files`` and, for a
    bracket listed by a CSV, the ``times_file``."""

    input: str
    files: tuple
    times_file: str | None = None

    def folder_name(self) -> str:
        stem = Path(self.input).stem if Path(self.input).suffix else Path(self.input).name
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in stem)[:60] or "item"
        return f"{safe}-{hashlib.sha256(self.input.encode()).hexdigest()[:10]}"


def _expand(inputs: Sequence[str]) -> list[Path]:
    paths: list[Path] = []
    for text in inputs:
        text = str(text)
        if glob.has_magic(text):
            found = sorted(glob.glob(text, recursive=True))
            if not found:
                raise InputError(f"{text} matches no file; check the pattern")
            paths.extend(Path(p) for p in found)
        else:
            p = Path(text)
            if not p.exists():
                raise InputError(f"{p} does not exist; give files, folders or globs")
            paths.append(p)
    return paths


def _bracket_files(folder: Path) -> list[Path]:
    from irradiance.loading import LDR_EXTENSIONS, RAW_EXTENSIONS

    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in LDR_EXTENSIONS + RAW_EXTENSIONS)


def _csv_bracket(path: Path) -> Item:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read bracket list {path}: {exc}") from None
    rows = [r for r in csv.reader(line for line in text.splitlines() if line.strip() and not line.startswith("#"))]
    header = [h.strip().lower() for h in rows[0]] if rows else []
    if "file" not in header:
        raise InputError(f"bracket list {path}: the header needs a 'file' column and an exposure-time column")
    col = header.index("file")
    files = tuple(str((path.parent / r[col].strip()).resolve()) if not Path(r[col].strip()).is_absolute()
                  else r[col].strip() for r in rows[1:] if len(r) > col)
    return Item(input=str(path), files=files, times_file=str(path))


def discover(task: str, inputs: Sequence[str]) -> list[Item]:
    """The items of ``inputs`` for ``task``, sorted by input path, duplicates removed."""
    if task not in TASKS:
        raise InputError(f"unknown batch task {task!r}; use one of {', '.join(TASKS)}")
    items: dict[str, Item] = {}
    for p in _expand(inputs):
        if task == "light":
            files = [p] if p.is_file() else sorted(q for q in p.rglob("*") if q.is_file()
                                                   and q.suffix.lower() in HDR_SUFFIXES)
            for f in files:
                items.setdefault(str(f), Item(input=str(f), files=(str(f),)))
        elif p.is_file():
            if p.suffix.lower() != ".csv":
                raise InputError(f"{p}: batch calibrate takes bracket folders or CSV lists (file, exposure time) "
                                 "of a bracket's images; give its folder")
            items.setdefault(str(p), _csv_bracket(p))
        else:
            folders = [p] + sorted(q for q in p.rglob("*") if q.is_dir())
            for folder in folders:
                files = _bracket_files(folder)
                if files:
                    items.setdefault(str(folder), Item(input=str(folder), files=tuple(str(f) for f in files)))
    if not items:
        what = "HDR probes (" + " ".join(HDR_SUFFIXES) + ")" if task == "light" else "bracket folders or CSV lists"
        raise InputError(f"no {what} found in {' '.join(map(str, inputs))}")
    return [items[k] for k in sorted(items)]


def content_hash(item: Item) -> str:
    """SHA-256 of what the fit reads: each file's name and bytes (and a bracket's times)."""
    from irradiance.loading import TIMES_FILE_NAMES

    digest = hashlib.sha256()
    files = [Path(f) for f in item.files]
    extra = []
    if item.times_file is not None:
        extra = [Path(item.times_file)]
    elif len(files) > 1 or (files and Path(item.input).is_dir()):
        folder = Path(item.input)
        extra = [folder / n for n in TIMES_FILE_NAMES if (folder / n).is_file()]
    for f in files + extra:
        digest.update(f.name.encode() + b"\0")
        with open(f, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
        digest.update(b"\0")
    return digest.hexdigest()


def _unreadable_row(item: Item, opt_hash: str, exc: OSError) -> dict:
    return {"input": item.input, "hash": None, "options_hash": opt_hash, "status": "failed",
            "message": f"cannot read {item.input}: {exc.strerror or exc}"}


def options_hash(task: str, options: dict) -> str:
    """SHA-256 of the task, its options and the sonda version (a prior file by its content)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        sonda = version("sonda")
    except PackageNotFoundError:
        sonda = "unknown"
    canonical = dict(options)
    prior = canonical.get("prior")
    if isinstance(prior, str) and prior.lower() not in ("none", "dorf"):
        canonical["prior"] = "sha256:" + hashlib.sha256(Path(prior).read_bytes()).hexdigest()
    text = json.dumps({"format": _FORMAT, "task": task, "sonda": sonda, "options": canonical}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


# --------------------------------------------------------------------------------------------- one item
def _worker_name() -> str:
    import socket

    return f"{socket.gethostname()}:{os.getpid()}"


def _light_item(item: Item, options: dict, staging: Path, row: dict) -> None:
    from . import _cli_light

    t0 = time.perf_counter()
    path = Path(item.files[0])
    image, mapping = _cli_light.read_probe(path, options)
    t1 = time.perf_counter()
    timings: dict = {}
    document, preview, fit = _cli_light.fit_probe(path, image, mapping, options, timings=timings)
    t2 = time.perf_counter()
    _cli_light.write_outputs(staging / "sh.json", staging / "sh.png", document, preview, overwrite=True)
    t3 = time.perf_counter()
    row.update(
        width=int(image.shape[1]), height=int(image.shape[0]),
        model=fit.family if fit.family != "sh" else ("sh+lights" if fit.lights else "sh"), order=int(fit.order), lights=len(fit.lights),
        error_mean=float(fit.error["mean"]), error_max=float(fit.error["max"]),
        meets_tolerance=bool(fit.error["meets_tolerance"]), parameters=int(fit.parameters),
        light_directions=[float(v) for light in document["lights"] for v in light["direction"]],
        light_irradiance=[float(v) for light in document["lights"] for v in light["irradiance"]],
        read_s=t1 - t0, fit_s=t2 - t1, reference_s=timings.get("reference_s"), write_s=t3 - t2)


def _calibrate_item(item: Item, options: dict, staging: Path, row: dict) -> None:
    from irradiance import load_stack

    from ._cli_response import calibrate_stack

    t0 = time.perf_counter()
    source = item.input if item.times_file is None else list(item.files)
    stack = load_stack(source, times=item.times_file, min_exposures=2)
    t1 = time.perf_counter()
    marks = {}
    response, stack, _, consistency, weighted, merge_info = calibrate_stack(
        stack, options, staging, started=t0, progress=lambda text: marks.setdefault(text, time.perf_counter()))
    t3 = time.perf_counter()
    residuals = response.diagnostics.get("residuals", {})
    channels = list(response.channels)
    row.update(
        width=int(stack.shape[1]), height=int(stack.shape[0]), exposures=int(stack.count),
        bit_depth=int(stack.bit_depth), model=response.model,
        smoothness=None if response.smoothness is None else float(response.smoothness),
        channels="".join(channels), pixels_used=response.diagnostics.get("pixels_used"),
        self_consistency=[consistency[c] for c in channels] if consistency else None,
        self_consistency_weighted=[weighted[c] for c in channels] if weighted else None,
        fit_residual=[residuals.get(c, {}).get("median_abs_stops") for c in channels] if residuals else None,
        merge_code_range=list(merge_info["merge_code_range"]) if merge_info.get("merge_code_range") else None,
        curve=[[float(v) for v in response.log_exposure[:, k]] for k in range(len(channels))],
        read_s=t1 - t0, fit_s=marks.get("writing", t3) - t1, write_s=t3 - marks.get("writing", t3))


_WORKER_READY: list = []


def process_item(task: str, item: Item, options: dict, folder: str, hashes: tuple) -> dict:
    """Fit one item into ``folder`` (written whole, :func:`irradiance.atomic_directory`); its row.

    Never raises for a bad item: a user error (:class:`InputError`, an unreadable file) or a
    failure of the fit becomes ``status = "failed"`` with the message, and the folder then holds
    only ``row.json``. An interruption (KeyboardInterrupt, a kill) leaves the folder as it was.
    ``hashes``: the item's content hash, or None for an item never fitted (hashed here, as the
    file is read anyway), and the options' hash.
    """
    import matplotlib

    matplotlib.use("Agg")
    from irradiance import atomic_directory

    if not _WORKER_READY:  # once per worker process: compiled programs shared through the disk cache
        from irradiance._cli import enable_compilation_cache
        from irradiance._worker import tune_allocator

        enable_compilation_cache()
        tune_allocator()
        _WORKER_READY.append(True)
    started = time.perf_counter()
    digest = hashes[0]
    if digest is None:
        try:
            digest = content_hash(item)
        except OSError as exc:
            return _unreadable_row(item, hashes[1], exc)  # as the parent records it: no folder
    base = {"input": item.input, "hash": digest, "options_hash": hashes[1], "worker": _worker_name()}
    row = dict(base, status="ok", message=None)
    try:
        with atomic_directory(folder, overwrite=True, keep_others=False) as staging:
            (_light_item if task == "light" else _calibrate_item)(item, options, staging, row)
            row["total_s"] = time.perf_counter() - started
            (staging / "row.json").write_text(json.dumps(row, indent=1) + "\n")
        return row
    except (InputError, OSError, ValueError, RuntimeError, ArithmeticError, MemoryError) as exc:
        message = str(exc) if isinstance(exc, InputError) else f"{type(exc).__name__}: {exc}"
        detail = None if isinstance(exc, InputError) else traceback.format_exc(limit=8)
    except Exception as exc:  # a bug in a fit must not stop the dataset: record it with its traceback
        message, detail = f"{type(exc).__name__}: {exc}", traceback.format_exc(limit=8)
    row = dict(base, status="failed", message=message.splitlines()[0] if message else type(message).__name__,
               total_s=time.perf_counter() - started)
    with atomic_directory(folder, overwrite=True, keep_others=False) as staging:
        (staging / "row.json").write_text(json.dumps(dict(row, traceback=detail), indent=1) + "\n")
    return row


# --------------------------------------------------------------------------------------------- engines
#: Dask settings of the ``LocalCluster`` the dask engine starts itself (on a cluster, the environment
#: variables of ``dask worker``, ``DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False``, and of ``dask
#: scheduler``, ``DASK_DISTRIBUTED__SCHEDULER__WORK_STEALING=False``): no statistical profiler (it took a
#: third of the CPU on short items), and no work stealing, which rebalances tasks every 100 ms where the
#: scheduler's own queue already hands each worker one item at a time (2 workers on 2 cores, 80 probes:
#: 10.5 items/s between the first and the last item without it, 9.7 with it, alternating runs).
DASK_CLUSTER_CONFIG = {"distributed.worker.profile.enabled": False, "distributed.scheduler.work-stealing": False}


#: The modules a worker imports as it starts (:func:`irradiance._worker.init_worker`), by task.
WORKER_IMPORTS = {"light": ("fitting._cli_light", "fitting.lighting"),
                  "calibrate": ("fitting._cli_response", "fitting.response")}


class _LocalEngine:
    """Worker processes on this machine (spawned: a fork of a process running JAX threads is unsafe)."""

    def __init__(self, workers: int, task: str | None = None):
        import contextlib

        from irradiance._worker import one_thread_environment

        self.workers = workers
        self.imports = WORKER_IMPORTS.get(task, ())
        self.address = None
        # The one-thread environment stays set while the engine lives: a spawn pool starts its workers
        # one at a time, when a task finds none idle (Python ≥ 3.9), so a worker started after the pool's
        # first task would otherwise inherit the parent's threads (XLA's and OpenBLAS's, sized at import,
        # before the initializer runs): two workers then ran 70 % slower per item than one, oversubscribed
        self._environment = contextlib.ExitStack()
        self._environment.enter_context(one_thread_environment())
        try:
            self._start()
        except BaseException:
            self._environment.close()
            raise

    def _start(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        from irradiance._worker import init_worker

        self.pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=init_worker, initargs=(True, self.imports))
        # The pool starts a worker for each task that finds none idle: one no-op task per worker starts
        # them all now, together, each importing its task's modules before its first item.
        for _ in range(self.workers):
            self.pool.submit(int)

    def submit(self, *args):
        return self.pool.submit(process_item, *args)

    def as_completed(self, futures):
        from concurrent.futures import FIRST_COMPLETED, wait

        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            yield from done
            if not done:
                yield None  # a tick: lets the caller checkpoint while items run

    def lost(self, exc) -> bool:
        from concurrent.futures.process import BrokenProcessPool

        return isinstance(exc, BrokenProcessPool)

    def restart(self):
        self.pool.shutdown(wait=False, cancel_futures=True)
        self._start()

    def close(self, cancel: bool = False, wait: bool = True):
        try:
            self.pool.shutdown(wait=wait, cancel_futures=cancel)
        finally:
            self._environment.close()


class _DaskEngine:
    """Items as tasks of a ``dask.distributed`` scheduler."""

    def __init__(self, scheduler, workers: int | None):
        try:
            from distributed import Client, LocalCluster
        except ImportError:  # pragma: no cover - distributed is a dependency
            raise InputError("--engine dask needs dask.distributed: pip install 'dask[distributed]'") from None
        self._own = []
        self._own_cluster = False
        if scheduler is None:
            from irradiance._worker import ONE_THREAD_ENV, one_thread_environment

            import dask

            # DASK_CLUSTER_CONFIG: no profiler (every worker thread's stack every 10 ms: a third of the CPU
            # on short items, 0.45x the local engine's throughput), no work stealing
            with dask.config.set(DASK_CLUSTER_CONFIG), one_thread_environment():
                cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                                       processes=True, env=dict(ONE_THREAD_ENV), dashboard_address=":0")
            self._own.append(cluster)
            self._own_cluster = True
            scheduler = cluster
        if isinstance(scheduler, Client):
            self.client = scheduler
        else:
            try:
                self.client = Client(scheduler, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {exc}; start it with "
                                 "`dask scheduler` and give its address (tcp://host:8786)") from None
            self._own.insert(0, self.client)
        self.address = getattr(self.client, "dashboard_link", None)

    def submit(self, *args):
        task, item = args[0], args[1]
        key = f"sonda-{task}-{hashlib.sha256((item.input + args[4][1]).encode()).hexdigest()[:16]}"
        return self.client.submit(process_item, *args, key=key, pure=False, retries=0)

    def as_completed(self, futures):
        """The futures as they finish, and None after a second with none (a tick), from a queue their
        done-callbacks fill. ``distributed.wait`` over every pending future, called again after each one
        finished, took the client 1.8 s of CPU over 200 probes where this takes 1.2 s (the rest is its
        start-up), and the run on a 2-worker cluster of a 2-core host 11.2 s where this takes 10.5 s."""
        import queue

        finished = queue.SimpleQueue()
        for future in futures:
            future.add_done_callback(finished.put)
        for _ in range(len(futures)):
            while True:
                try:
                    yield finished.get(timeout=1.0)
                    break
                except queue.Empty:
                    yield None

    def lost(self, exc) -> bool:
        return False  # Dask reschedules the items of a lost worker itself; KilledWorker is a failure

    def restart(self):  # pragma: no cover - never called (lost() is False)
        pass

    def close(self, cancel: bool = False, wait: bool = True):
        """Close the client and the cluster this engine started; with ``wait=False`` in a thread, which the
        interpreter joins at exit, so that the table and the report are written meanwhile (closing a
        2-worker ``LocalCluster`` takes 0.7 s: its nannies stop their workers one by one)."""
        if wait or not self._own_cluster:  # a client of the caller's cluster closes at once (milliseconds)
            for thing in self._own:
                thing.close()
            return
        import threading

        threading.Thread(target=lambda: [thing.close() for thing in self._own], name="sonda-dask-close").start()


# --------------------------------------------------------------------------------------------- table
def _schema(task: str):
    import pyarrow as pa

    types = {"string": pa.string(), "int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_(),
             "list<float64>": pa.list_(pa.float64()), "list<int64>": pa.list_(pa.int64()),
             "list<list<float64>>": pa.list_(pa.list_(pa.float64()))}
    columns = LIGHT_COLUMNS if task == "light" else CALIBRATE_COLUMNS
    return pa.schema([(name, types[kind]) for name, kind in columns])


def _write_table(path: Path, task: str, rows: list[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from irradiance import atomic_output

    schema = _schema(task)
    rows = sorted(rows, key=lambda r: r["input"])
    table = pa.Table.from_pylist([{name: r.get(name) for name in schema.names} for r in rows], schema=schema)
    with atomic_output(path, overwrite=True) as tmp:
        pq.write_table(table, tmp)


def _quantiles(values) -> str:
    values = np.asarray([v for v in values if v is not None and math.isfinite(v)], np.float64)
    if not len(values):
        return "–"
    q = np.quantile(values, [0.0, 0.5, 0.9, 1.0])
    return " / ".join(f"{v:.4g}" for v in q)


def _write_report(out: Path, task: str, rows: list[dict], elapsed: float, engine: str, workers) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from irradiance import atomic_output

    rows = sorted(rows, key=lambda r: r["input"])
    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] != "ok"]
    if task == "light":
        measure, label = [r.get("error_mean") for r in ok], "irradiance error (mean, relative)"
    else:
        measure = [float(np.median(r["self_consistency"])) for r in ok if r.get("self_consistency")]
        label = "self-consistency (median over channels, stops)"
    lines = [f"# sonda batch {task}", "",
             f"{len(rows)} items: {len(ok)} ok, {len(failed)} failed. Last run: {elapsed:.1f} s, engine {engine}"
             f" ({workers} worker{'s' if workers != 1 else ''}).", "",
             "| quantity | min / median / 90 % / max |", "|---|---|",
             f"| {label} | {_quantiles(measure)} |"]
    for name in ("read_s", "fit_s", "reference_s", "write_s", "total_s"):
        if any(r.get(name) is not None for r in ok):
            lines.append(f"| {name} | {_quantiles(r.get(name) for r in ok)} |")
    if task == "light" and ok:
        models: dict = {}
        for r in ok:
            key = f"order {r['order']}" + (f" + {r['lights']} light(s)" if r["lights"] else "")
            models[key] = models.get(key, 0) + 1
        lines += ["", "| model chosen | items |", "|---|---|"] + [f"| {k} | {v} |" for k, v in sorted(models.items())]
    if failed:
        lines += ["", "## Failed", "", "| input | message |", "|---|---|"]
        lines += [f"| {r['input']} | {(r.get('message') or '').replace('|', '/')} |" for r in failed[:200]]
        if len(failed) > 200:
            lines.append(f"| … | {len(failed) - 200} more in results.parquet |")
    lines += ["", "![distribution](report.png)", ""]
    fig = Figure(figsize=(6.4, 3.6), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    values = np.asarray([v for v in measure if v is not None and math.isfinite(v) and v > 0])
    if len(values):
        low, high = values.min(), max(values.max(), values.min() * 1.01)
        if high / low >= 10.0:  # a log axis where the errors span a decade or more
            ax.hist(values, bins=np.geomspace(low, high, 30), color="tab:blue")
            ax.set_xscale("log")
        else:  # within a decade a log axis labels every minor tick, one over the other
            ax.hist(values, bins=np.linspace(low, high, 30), color="tab:blue")
    ax.set_xlabel(label)
    ax.set_ylabel("items")
    ax.set_title(f"{len(ok)} items fitted, {len(failed)} failed")
    # fixed margins rather than tight_layout, which lays the text out once more to measure it (0.14 s of a
    # 0.27 s plot, paid once per batch after the last item, whatever the number of workers)
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.15, top=0.91)
    with atomic_output(out / "report.md", overwrite=True) as tmp_md, \
            atomic_output(out / "report.png", overwrite=True) as tmp_png:
        tmp_md.write_text("\n".join(lines))
        fig.savefig(tmp_png, format="png")


# --------------------------------------------------------------------------------------------- the run
@dataclasses.dataclass
class BatchResult:
    """What a batch did: ``rows`` (one per item, sorted by input), counts, and where it wrote."""

    out: Path
    rows: list
    fitted: int
    skipped: int
    failed: int
    lost: int
    interrupted: bool
    seconds: float

    @property
    def exit_status(self) -> int:
        """0: every item ok; 130: interrupted; else :data:`FAILED_STATUS_BASE` + failed (≤ 99)."""
        if self.interrupted:
            return 130
        if self.failed or self.lost:
            return FAILED_STATUS_BASE + min(self.failed + self.lost, 99)
        return 0


def _read_row(folder: Path) -> dict | None:
    try:
        row = json.loads((folder / "row.json").read_text())
    except (OSError, ValueError):
        return None
    return row if isinstance(row, dict) and "status" in row else None


def default_options(task: str) -> dict:
    """The single-item command's defaults, as :func:`run` takes them."""
    import argparse

    from . import _cli_light, _cli_response

    parser = argparse.ArgumentParser()
    if task == "light":
        _cli_light.add_fit_options(parser)
        return _cli_light.fit_options(parser.parse_args(["--mapping", "equirect"]))
    _cli_response.add_calibrate_options(parser)
    return _cli_response.calibrate_options(parser.parse_args([]))


def _check_options(task: str, options: dict | None) -> dict:
    import argparse

    from . import _cli_light

    full = default_options(task)
    unknown = set(options or {}) - set(full)
    if unknown:
        raise InputError(f"unknown {task} option(s) {', '.join(sorted(unknown))}; known: {', '.join(sorted(full))}")
    full.update(options or {})
    if task == "light":
        args = argparse.Namespace(**{**full, "order": str(full["order"]), "lights": str(full["lights"])})
        full = _cli_light.fit_options(args)
        if full["mapping"] not in ("equirect", "angular", "mirrorball", "cross"):
            raise InputError(f"mapping {full['mapping']!r}: use equirect, angular, mirrorball or cross")
    else:
        from ._prior import resolve_prior

        resolve_prior(full["prior"])  # a bad prior fails before any item runs
    return full


def run(task: str, inputs: Sequence[str] | str, out, options: dict | None = None, *, engine: str = "local",
        workers: int | None = None, scheduler=None, retry_failed: bool = False, progress: bool = True,
        log=None) -> BatchResult:
    """Fit every item of ``inputs`` into ``out`` (module docstring); returns a :class:`BatchResult`.

    ``options``: the single-item command's options by name (:func:`default_options`; for
    ``light``, ``mapping`` is ``"equirect"`` unless given). ``engine``: ``"local"`` or ``"dask"``;
    ``workers``: processes (local; a new ``LocalCluster``'s size for dask without a scheduler;
    default the CPU count); ``scheduler``: a Dask scheduler address, ``Client`` or cluster.
    A second batch writing the same ``out`` is refused. Ctrl-C stops handing out items, lets the
    ones in flight finish and writes the table of what is done (``interrupted`` is then true).
    """
    from irradiance._atomic import folder_lock

    started = time.perf_counter()
    log = log or (lambda text: print(text, file=sys.stderr))
    if engine not in ("local", "dask"):
        raise InputError(f"engine {engine!r}: use 'local' or 'dask'")
    if workers is not None and (isinstance(workers, bool) or int(workers) != workers or workers < 1):
        raise InputError(f"workers={workers!r} must be a positive integer")
    if scheduler is not None and engine != "dask":
        raise InputError("a scheduler applies to engine 'dask' only")
    options = _check_options(task, options)
    items = discover(task, [inputs] if isinstance(inputs, (str, os.PathLike)) else list(inputs))
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file; give a folder")
    out.mkdir(parents=True, exist_ok=True)
    (out / "items").mkdir(exist_ok=True)
    opt_hash = options_hash(task, options)

    with folder_lock(out):
        rows: dict[str, dict] = {}
        todo = []
        for item in items:
            folder = out / "items" / item.folder_name()
            previous = _read_row(folder)
            if previous is None:
                # never fitted: hashed by its worker, which reads the file anyway (a fresh run of
                # 10,000 panoramas starts fitting at once instead of after reading them all here)
                todo.append((item, str(folder), (None, opt_hash)))
                continue
            try:
                digest = content_hash(item)
            except OSError as exc:
                rows[item.input] = _unreadable_row(item, opt_hash, exc)
                continue
            if (previous.get("hash") == digest and previous.get("options_hash") == opt_hash
                    and (previous["status"] == "ok" or not retry_failed)):
                rows[item.input] = previous
            else:
                todo.append((item, str(folder), (digest, opt_hash)))
        skipped = len(rows)
        counts = {"fitted": 0, "failed": sum(r["status"] != "ok" for r in rows.values()), "lost": 0}
        interrupted = False
        n_workers = workers or os.cpu_count() or 1
        if todo:
            n_workers = min(n_workers, len(todo)) if engine == "local" else n_workers
            runner = _LocalEngine(n_workers, task) if engine == "local" else _DaskEngine(scheduler, workers)
            _import_in_background(WIND_DOWN_IMPORTS)
            if runner.address:
                log(f"Dask dashboard: {runner.address}")
            interrupted = _drive(runner, task, options, todo, rows, counts, out, progress, skipped)
        else:
            log(f"all {len(items)} items are done already (same inputs, same options); nothing to fit")
        final = [rows[i.input] for i in items if i.input in rows]
        _write_table(out / "results.parquet", task, final)
        elapsed = time.perf_counter() - started
        _write_report(out, task, final, elapsed, engine, n_workers)
    failed = sum(r["status"] != "ok" for r in final)
    return BatchResult(out=out, rows=sorted(final, key=lambda r: r["input"]), fitted=counts["fitted"],
                       skipped=skipped, failed=failed, lost=counts["lost"], interrupted=interrupted,
                       seconds=elapsed)


#: What the parent needs once the items are done (the table, the report's plot): 0.6 s of imports, which it
#: makes while the workers fit instead of after the last item
WIND_DOWN_IMPORTS = ("pyarrow.parquet", "matplotlib.figure", "matplotlib.backends.backend_agg")


def _import_in_background(names) -> None:
    """Import ``names`` in a thread (Python's import lock makes a later import of them wait for it, never
    load them twice); an import that fails is left for the code that needs it to report."""
    import importlib
    import threading

    def load():
        for name in names:
            try:
                importlib.import_module(name)
            except Exception:  # noqa: BLE001 - reported where the module is used
                pass

    threading.Thread(target=load, name="sonda-batch-imports").start()


def _drive(runner, task, options, todo, rows, counts, out, progress, skipped) -> bool:
    """Submit ``todo``, collect rows as they finish, checkpoint the table; True if interrupted.

    The first Ctrl-C (SIGINT) only asks to stop: no more items are handed out, the ones in flight
    finish and are recorded. A second one stops at once (the items in flight are then lost, and
    redone by the next run).
    """
    import signal
    import threading

    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc=f"batch {task}", unit="item", file=sys.stderr, disable=not progress,
               dynamic_ncols=True, smoothing=0.1)
    attempts = {item.input: 0 for item, _, _ in todo}
    by_future = {}
    stop = {"asked": False}

    def on_interrupt(signum, frame):
        if stop["asked"]:
            raise KeyboardInterrupt
        stop["asked"] = True

    previous_handler = None
    if threading.current_thread() is threading.main_thread():
        previous_handler = signal.signal(signal.SIGINT, on_interrupt)

    def submit(entry):
        item, folder, hashes = entry
        attempts[item.input] += 1
        by_future[runner.submit(task, item, options, folder, hashes)] = entry

    def record(row):
        rows[row["input"]] = row
        counts["fitted" if row["status"] == "ok" else "failed"] += 1
        bar.update()
        bar.set_postfix(done=counts["fitted"] + skipped, failed=counts["failed"], refresh=False)

    def failed_row(entry, message):
        item, _, hashes = entry
        digest = hashes[0]
        if digest is None:  # its worker never got to hash it
            try:
                digest = content_hash(item)
            except OSError:
                pass
        return {"input": item.input, "hash": digest, "options_hash": hashes[1], "status": "failed",
                "message": message}

    last_checkpoint = time.monotonic()
    try:
        for entry in todo:
            submit(entry)
        while by_future and not stop["asked"]:
            lost = None
            for future in runner.as_completed(list(by_future)):
                if future is not None:
                    entry = by_future.pop(future)
                    try:
                        row = future.result()
                    except Exception as exc:  # noqa: BLE001 - the engine's own failures, item by item
                        if runner.lost(exc):
                            lost = entry
                            break
                        row = failed_row(entry, f"{type(exc).__name__}: {exc}".splitlines()[0])
                    record(row)
                if time.monotonic() - last_checkpoint > CHECKPOINT_S:
                    _write_table(out / "results.parquet", task, list(rows.values()))
                    last_checkpoint = time.monotonic()
                if stop["asked"]:
                    break
            if lost is not None:
                # A worker died (killed, out of memory) and took the pool with it: a fresh pool gets
                # every unfinished item; the one whose loss was seen is tried at most twice.
                remaining = [lost] + list(by_future.values())
                by_future.clear()
                runner.restart()
                for entry in remaining:
                    if entry is lost and attempts[entry[0].input] >= 2:
                        record(failed_row(entry, "the worker process died twice while fitting it "
                                                 "(a crash, or out of memory)"))
                        continue
                    if entry is not lost:
                        attempts[entry[0].input] -= 1  # not its fault
                    submit(entry)
        if stop["asked"]:
            bar.write("interrupted: finishing the items in flight, then writing the table "
                      "(Ctrl-C again to stop now)")
            for future in list(by_future):
                future.cancel()
            runner.close(cancel=True)
            for future, entry in list(by_future.items()):
                if future.done() and not future.cancelled():
                    try:
                        record(future.result())
                    except Exception:  # noqa: BLE001 - stopped with the pool: redone next run
                        pass
            return True
        # Every item is in: the workers exit in the background (0.4 s for two) while the table
        # and the report are written; the interpreter joins them at exit.
        runner.close(wait=False)
        return False
    except KeyboardInterrupt:  # the second Ctrl-C: stop now
        runner.close(cancel=True, wait=False)
        return True
    finally:
        bar.close()
        if previous_handler is not None:
            signal.signal(signal.SIGINT, previous_handler)
