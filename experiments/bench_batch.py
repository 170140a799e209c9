"""Throughput of ``fitting.batch``: items/s and CPU s per item, by engine and workers, and where the time goes.

Run: ``python -m experiments.bench_batch [--probes 200] [--brackets 50] [--cli 4] [--rounds 3]`` (writes
``experiments/results/bench_batch.md``).

Data, made in a temporary folder: ``--probes`` 1024 × 512 lat-longs from the four sample probes,
each rotated about +Y by a whole number of pixels and scaled by a power of two (a new file, new
content, the same statistics), and ``--brackets`` simulated 3-exposure brackets (±2 EV, 128 × 64,
sRGB curve, half a code of noise) of the same probes. ``batch light`` runs with ``--order auto
--lights auto``; ``batch calibrate`` with the defaults.

Rows: one-at-a-time CLI calls (``python -m fitting light`` per item, ``--cli`` items, a fresh
process each: its start-up, imports and compilation are paid every time; the compilation cache on
disk is warm), the local engine with 1 and 2 workers, Dask with a 1- and a 2-worker ``LocalCluster``
that the command starts and stops itself (``--engine dask --workers N``), and Dask on a standing
cluster of 1 or 2 workers (``--scheduler ADDRESS``: started before, warmed by one batch, kept up, as
``dask scheduler`` and ``dask worker`` run on a real cluster; its workers keep their imports and
compiled programs from command to command; started anew in each round for its two rows and closed
before the other rows run, whose workers it would take CPU from). Throughput is items / wall time of
the whole command (start-up included); CPU per item is the CPU time of the process tree over the
items (with a standing cluster, of its worker processes too). Each engine run starts from an empty
output folder; every row's result columns are checked equal to the first run's. The engine runs are
repeated ``--rounds`` times, round-robin, and each row gives the median and the range: this shared
host's speed drifts by a quarter within minutes (two single passes on 2026-12-23 gave the 2-worker
local light run 9.58 and 7.50 probes/s).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import irradiance
from irradiance import Response, camera

from ._common import _cpu_model

#: the rows of the Dask clusters kept up between commands (:class:`StandingClusters`)
STANDING = "Dask, standing cluster"
#: the host's reference (no engine): two independent 1-worker commands, half the items each, at once
SPLIT = "no engine: two 1-worker commands, half each"
PROBES = ["quarry_01_1k", "venice_sunset_1k", "royal_esplanade_1k", "pedestrian_overpass_1k"]


def make_probes(folder: Path, count: int) -> None:
    rng = np.random.default_rng(0)
    images = [irradiance.read_hdr(irradiance.sample_data("equirect", f"{n}.hdr")) for n in PROBES]
    for i in range(count):
        image = images[i % len(images)]
        shift, stops = int(rng.integers(0, image.shape[1])), int(rng.integers(-2, 3))
        irradiance.write_hdr(folder / f"probe{i:04d}.hdr", np.roll(image, shift, axis=1) * 2.0 ** stops)


def make_brackets(folder: Path, count: int) -> None:
    import cv2

    rng = np.random.default_rng(1)
    images = [irradiance.read_hdr(irradiance.sample_data("equirect", f"{n}.hdr"))[::8, ::8] for n in PROBES]
    for i in range(count):
        radiance = np.roll(images[i % len(images)], int(rng.integers(0, 128)), axis=1)
        times = 2.0 ** np.arange(-2, 3, 2) / float(np.median(radiance)) / 8
        stack = camera.simulate_bracket(radiance, times, Response.srgb(), code_noise=0.5, seed=i)
        sub = folder / f"bracket{i:03d}"
        sub.mkdir()
        for k, image in enumerate(stack.images):
            cv2.imwrite(str(sub / f"shot{k}.png"), image[..., ::-1])
        (sub / "times.txt").write_text("".join(f"{float(t)!r}\n" for t in times))


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def timed(command: list[str]) -> tuple[float, float]:
    """Wall and CPU seconds (the whole process tree) of a command that must exit 0."""
    cpu0, t0 = _children_cpu(), time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(command[:6])}… failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return wall, cpu


def timed_together(commands: list[list[str]]) -> tuple[float, float]:
    """Wall and CPU seconds of ``commands`` started at once, until the last exits (each must exit 0)."""
    cpu0, t0 = _children_cpu(), time.perf_counter()
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in commands]
    outputs = [p.communicate() for p in procs]
    wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
    for command, proc, (_, err) in zip(commands, procs, outputs):
        if proc.returncode != 0:
            raise SystemExit(f"{' '.join(command[:6])}… failed ({proc.returncode}):\n{err[-2000:]}")
    return wall, cpu


class StandingClusters:
    """Dask clusters started before the timed commands and kept up between them, as ``dask scheduler`` and
    ``dask worker`` run on a real cluster: one per worker count, each warmed by one batch first, so a timed
    command (``--scheduler ADDRESS``) finds its workers with the fits imported and compiled. Their CPU time is
    read from their processes (they are not children that exit, so ``getrusage`` cannot see it)."""

    def __init__(self, counts):
        import dask
        from distributed import LocalCluster

        from fitting import batch
        from irradiance._worker import ONE_THREAD_ENV, one_thread_environment

        self.clusters = {}
        for n in counts:   # the cluster the dask engine would start itself: one thread, no profiler, no stealing
            with dask.config.set(batch.DASK_CLUSTER_CONFIG), one_thread_environment():
                self.clusters[n] = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                                env=dict(ONE_THREAD_ENV), dashboard_address=":0")

    def address(self, n: int) -> str:
        return self.clusters[n].scheduler_address

    @staticmethod
    def cpu() -> float:
        """CPU seconds so far of the clusters: their worker and nanny processes (every live descendant of
        this process while no timed command runs) and their schedulers (threads of this process, which
        only waits while a command runs)."""
        import psutil

        usage = resource.getrusage(resource.RUSAGE_SELF)
        total = usage.ru_utime + usage.ru_stime
        for child in psutil.Process().children(recursive=True):
            try:
                times = child.cpu_times()
                total += times.user + times.system
            except psutil.NoSuchProcess:
                pass
        return total

    def close(self):
        for cluster in self.clusters.values():
            cluster.close()


def vmap_projection_check(count: int = 8, order: int = 16, repeats: int = 3) -> str:
    """Does fitting probes of one shape together pay? ``jax.vmap`` of the lat-long SH projection over
    ``count`` 1k probes against ``count`` calls, one XLA thread (a worker's setting), in a child process."""
    code = f"""
import time, numpy as np, jax, jax.numpy as jnp, irradiance
from fitting import sh
from irradiance import probe
img = irradiance.read_hdr(irradiance.sample_data("equirect", "quarry_01_1k.hdr")).astype(np.float32)
stack = np.stack([np.roll(img, 13 * k, 1) for k in range({count})])
h, w = img.shape[:2]
phi = 2 * np.pi * (np.arange(w) + 0.5) / w
m = np.arange({order} + 1)
consts = [jnp.asarray(np.asarray(a, np.float32)) for a in (probe.solid_angle(h, w)[:, 0], np.cos(np.outer(np.pi - phi, m)),
          np.sin(np.outer(np.pi - phi, m)), *sh._latlong_tables(h, {order}))]
batched = jax.jit(jax.vmap(lambda im, *c: sh._project_latlong_jit(im, *c, {order}), in_axes=(0,) + (None,) * 5))
seq_t, vm_t = [], []
for _ in range({repeats} + 1):
    t = time.perf_counter(); seq = np.stack([sh._project_latlong(s, {order}) for s in stack]); seq_t.append(time.perf_counter() - t)
    t = time.perf_counter(); vm = np.asarray(batched(jnp.asarray(stack), *consts)); vm_t.append(time.perf_counter() - t)
print(min(seq_t[1:]), min(vm_t[1:]), float(np.abs(vm - seq).max() / np.abs(seq).max()))
"""
    from irradiance._worker import ONE_THREAD_ENV

    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=dict(os.environ, **ONE_THREAD_ENV))
    if proc.returncode != 0:
        return f"vmap check failed: {proc.stderr[-500:]}"
    seq, vm, diff = (float(v) for v in proc.stdout.split())
    return (f"Batched numerics: the order-{order} lat-long SH projection of {count} 1k probes takes {seq * 1000:.0f} ms "
            f"as {count} calls and {vm * 1000:.0f} ms as one `jax.vmap` over the stack (one XLA thread), and the "
            f"vmapped sums differ from the single ones by {diff:.1e} of the largest coefficient: batching does not "
            "pay here (each probe's sums are already large matrix products), and it would make an item's result "
            "depend on which items it was batched with.")


def main() -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from fitting import batch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--probes", type=int, default=200)
    ap.add_argument("--brackets", type=int, default=50)
    ap.add_argument("--cli", type=int, default=4, help="items timed as one-at-a-time CLI calls")
    ap.add_argument("--rounds", type=int, default=3,
                    help="times each engine run is repeated, round-robin (this host's speed drifts)")
    args = ap.parse_args()

    root = Path(tempfile.mkdtemp(prefix="sonda-bench-batch-"))
    try:
        (root / "probes").mkdir()
        (root / "brackets").mkdir()
        make_probes(root / "probes", args.probes)
        make_brackets(root / "brackets", args.brackets)
        py = [sys.executable, "-m", "fitting"]
        tasks = {
            "light": (root / "probes", args.probes, ["--mapping", "equirect", "--order", "auto", "--lights", "auto"]),
            "calibrate": (root / "brackets", args.brackets, []),
        }
        rows, breakdown = [], []
        for task, (inputs, count, options) in tasks.items():
            singles = sorted(inputs.iterdir())[: args.cli]
            wall = cpu = 0.0
            for k, item in enumerate(singles):
                if task == "light":
                    command = py + ["light", str(item), *options, "--out", str(root / f"single{k}.json")]
                else:
                    command = py + ["calibrate", str(item), "--out", str(root / f"single{k}")]
                w, c = timed(command)
                wall, cpu = wall + w, cpu + c
            rows.append((task, "one CLI call per item", 1, len(singles), len(singles) / wall, cpu / len(singles), "–",
                         None, None, None, None, None))
            reference = None
            standing = None

            def start_standing():
                """The standing clusters, up for their own rows only: idle, their 3 workers, 3 nannies and 2
                schedulers took 6–9 % of a core, which the other rows' 2 workers would have paid for."""
                clusters = StandingClusters((1, 2))
                for n in (1, 2):  # each cluster's warm-up: its workers import and compile the fits once
                    warm = root / f"warm-{task}-{n}"
                    timed(py + ["batch", task, *map(str, sorted(inputs.iterdir())[:2 * n]), "--out", str(warm),
                                *options, "--engine", "dask", "--scheduler", clusters.address(n), "--no-progress"])
                    shutil.rmtree(warm)
                return clusters

            configs = [("local engine", ["--workers", "1"], 1), ("local engine", ["--workers", "2"], 2),
                       ("Dask LocalCluster", ["--engine", "dask", "--workers", "1"], 1),
                       ("Dask LocalCluster", ["--engine", "dask", "--workers", "2"], 2),
                       (STANDING, None, 1), (STANDING, None, 2)]
            # The host's own reference: no engine at all, two independent 1-worker commands on half the items each,
            # started together (what a perfect 2-worker engine would do, start-up paid once per process).
            configs.append((SPLIT, ["--workers", "1"], 2))
            runs = {(label, workers): [] for label, _, workers in configs}
            # Round-robin: a slow spell of the host then hits every configuration alike, and each
            # round's 2-worker run is compared with the 1-worker run next to it.
            for _ in range(max(1, args.rounds)):
                for label, extra, workers in configs:
                    if label == STANDING:
                        standing = standing or start_standing()
                        extra = ["--engine", "dask", "--scheduler", standing.address(workers)]
                    elif standing is not None:
                        standing.close()
                        standing = None
                    out = root / f"out-{task}-{label.split()[0]}-{workers}"
                    began = time.time()
                    if label == SPLIT:
                        files = sorted(inputs.iterdir())
                        halves = [files[: len(files) // 2], files[len(files) // 2:]]
                        outs = [out / "a", out / "b"]
                        w, c = timed_together([py + ["batch", task, *map(str, half), "--out", str(o), *options, *extra,
                                                     "--no-progress"] for half, o in zip(halves, outs)])
                        table = pa.concat_tables([pq.read_table(o / "results.parquet") for o in outs])
                        item_folders = [f for o in outs for f in (o / "items").iterdir()]
                    else:
                        command = py + ["batch", task, str(inputs), "--out", str(out), *options, *extra, "--no-progress"]
                        cluster_cpu = standing.cpu() if label == STANDING else 0.0
                        w, c = timed(command)
                        if label == STANDING:
                            c += standing.cpu() - cluster_cpu
                        table = pq.read_table(out / "results.parquet")
                        item_folders = list((out / "items").iterdir())
                    table = table.sort_by("input")
                    finished = sorted(os.path.getmtime(f / "row.json") for f in item_folders)
                    ramp = (finished[0] - began, began + w - finished[-1],
                            (len(finished) - 1) / max(finished[-1] - finished[0], 1e-9))
                    same = "–"
                    results = table.select(batch.RESULT_COLUMNS[task])
                    if reference is None:
                        reference = results
                        frame = table.to_pylist()
                        for name in ("read_s", "fit_s", "reference_s", "write_s", "total_s"):
                            values = [r[name] for r in frame if r.get(name) is not None]
                            if values:
                                breakdown.append((task, name, float(np.median(values)),
                                                  float(np.sum(values)) / len(frame)))
                    else:
                        same = "yes" if results.equals(reference) else "NO: " + ", ".join(
                            name for name in results.column_names if not results[name].equals(reference[name]))
                    runs[label, workers].append((count / w, c / count, same, *ramp))
                    shutil.rmtree(out)
            if standing is not None:
                standing.close()
                standing = None
            for (label, workers), got in runs.items():
                rates = [g[0] for g in got]
                sames = {g[2] for g in got}
                same = "–" if sames == {"–"} else ("yes" if sames <= {"–", "yes"} else
                                                   "; ".join(x for x in sames if x.startswith("NO")))
                rows.append((task, label, workers, count, float(np.median(rates)), float(np.median([g[1] for g in got])),
                             same, float(np.median([g[3] for g in got])), float(np.median([g[4] for g in got])),
                             (min(rates), max(rates)), rates, [g[5] for g in got]))
    finally:
        shutil.rmtree(root, ignore_errors=True)

    def seconds(value):
        return "–" if value is None else f"{value:.1f}"

    def spread(value):
        return "–" if value is None else f"{value[0]:.2f}–{value[1]:.2f}"

    def steady(value):
        return "–" if not value else f"{np.median(value):.2f}"

    lines = ["| task | how | workers | items | items/s (median) | items/s (range over rounds) | CPU s per item | "
             "cores busy | s to the first item | s after the last | items/s, first to last item "
             "| result columns = 1-worker run |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {t} | {how} | {w} | {n} | {rate:.2f} | {spread(rng)} | {cpu:.2f} | {rate * cpu:.2f} | "
              f"{seconds(first)} | {seconds(last)} | {steady(inner)} | {same} |"
              for t, how, w, n, rate, cpu, same, first, last, rng, _, inner in rows]
    scaling = []
    for task in tasks:
        by = {(how, w): (each, inner) for t, how, w, *_, each, inner in rows if t == task and each}

        def ratios(label, which=0):
            one, two = by.get((label, 1)), by.get((label, 2))
            return [b / a for a, b in zip(one[which], two[which])] if one and two else []

        def said(values):
            return f"{np.median(values):.2f}× (rounds {', '.join(f'{r:.2f}' for r in values)})"

        one, split = by.get(("local engine", 1)), by.get((SPLIT, 2))
        if one and split:
            ceiling = [b / a for a, b in zip(one[0], split[0])]
            engine = ratios("local engine")
            scaling.append(f"- {task}, the host's reference (two independent 1-worker commands on half the items "
                           f"each, against one over all of them, whole commands): {said(ceiling)}"
                           + (f"; the local engine's 2 workers reach {np.median([e / c for e, c in zip(engine, ceiling)]):.0%} of it"
                              if engine else ""))
        if ratios("local engine") and ratios("Dask LocalCluster") and ratios(STANDING):
            scaling.append(f"- {task}, whole commands: local engine {said(ratios('local engine'))}; Dask "
                           f"LocalCluster {said(ratios('Dask LocalCluster'))}; {STANDING} {said(ratios(STANDING))}")
            scaling.append(f"- {task}, first to last item: local engine {said(ratios('local engine', 1))}; Dask "
                           f"LocalCluster {said(ratios('Dask LocalCluster', 1))}; {STANDING} "
                           f"{said(ratios(STANDING, 1))}")
    lines += ["", f"Scaling from 1 to 2 workers, the median over {max(1, args.rounds)} rounds of each round's "
              "2-worker run against its 1-worker run. Whole commands: the start-up and the wind-down (the "
              "columns 's to the first item' and 's after the last') are paid once whatever the number of "
              "workers. First to last item: the rate between the first and the last item finished, without "
              "them:", *scaling, "",
              "Where the time goes (1-worker run, per item: median s, mean s; `reference_s` is the error "
              "evaluation's irradiance sums, part of `fit_s`):", "",
              "| task | stage | median s | mean s |", "|---|---|---|---|"]
    lines += [f"| {t} | {name} | {med:.3f} | {mean:.3f} |" for t, name, med, mean in breakdown]
    lines += ["", vmap_projection_check()]
    table = "\n".join(lines)
    print(table)
    out = Path(__file__).resolve().parent / "results" / "bench_batch.md"
    load = os.getloadavg()[0]
    out.write_text(f"# bench_batch ({time.strftime('%Y-%m-%d %H:%M')}, {args.probes} probes of 1024×512, "
                   f"{args.brackets} brackets of 3 × 128×64, {max(1, args.rounds)} rounds; load average {load:.1f} "
                   f"on {os.cpu_count()} cores of {_cpu_model()})\n\n"
                   + __doc__.split("\n\n", 2)[2] + "\n\n" + table + "\n")


if __name__ == "__main__":
    main()
