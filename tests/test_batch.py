"""``python -m fitting batch``: every item fitted once, bad items recorded, resumable, engine-independent.

Real processes throughout: the local engine's spawned workers, a Dask ``LocalCluster``, and CLI runs
killed with SIGKILL/SIGINT or losing a worker halfway.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

import irradiance
from fitting import batch
from irradiance import InputError, Response, camera
from irradiance._worker import ONE_THREAD_ENV

PROBES = ["quarry_01_1k", "venice_sunset_1k", "royal_esplanade_1k", "pedestrian_overpass_1k"]
LIGHT_OPTIONS = {"lights": "auto", "max_order": 8}


@pytest.fixture(scope="module")
def probes(tmp_path_factory, data_dir):
    """12 lat-long probes of 64 × 128 (4 sample probes × 3 rotations and exposures) and one truncated file."""
    folder = tmp_path_factory.mktemp("probes")
    for name in PROBES:
        image = irradiance.read_hdr(data_dir / "equirect" / f"{name}.hdr")
        small = image.reshape(64, 8, 128, 8, 3).mean((1, 3))
        for k in range(3):
            irradiance.write_hdr(folder / f"{name}_{k}.hdr", np.roll(small, 21 * k, axis=1) * 2.0 ** k)
    data = (folder / "quarry_01_1k_0.hdr").read_bytes()
    (folder / "sub").mkdir()
    (folder / "sub" / "truncated.hdr").write_bytes(data[: len(data) // 3])
    return folder


@pytest.fixture(scope="module")
def reference(probes, tmp_path_factory):
    """An uninterrupted run with the local engine and 2 workers."""
    out = tmp_path_factory.mktemp("reference")
    result = batch.run("light", [str(probes)], out, LIGHT_OPTIONS, workers=2, progress=False)
    return out, result


def _results(out: Path, task: str = "light"):
    return pq.read_table(out / "results.parquet").select(batch.RESULT_COLUMNS[task])


def _cli(args, **kwargs):
    return subprocess.run([sys.executable, "-m", "fitting", "batch", *args], capture_output=True, text=True,
                          timeout=600, **kwargs)


def test_every_item_is_a_row_and_a_bad_one_is_a_failed_row(reference, probes):
    out, result = reference
    assert (result.fitted, result.skipped, result.failed) == (12, 0, 1)
    assert result.exit_status == batch.FAILED_STATUS_BASE + 1
    table = pq.read_table(out / "results.parquet")
    rows = table.to_pylist()
    assert [r["input"] for r in rows] == sorted(r["input"] for r in rows)
    failed = [r for r in rows if r["status"] == "failed"]
    assert [Path(r["input"]).name for r in failed] == ["truncated.hdr"]
    assert "corrupt or truncated RGBE" in failed[0]["message"] and "truncated.hdr" in failed[0]["message"]
    ok = [r for r in rows if r["status"] == "ok"]
    assert all(r["width"] == 128 and r["height"] == 64 and r["error_mean"] > 0 and r["fit_s"] > 0 for r in ok)
    assert all(len(r["light_directions"]) == 3 * r["lights"] for r in ok)
    # Each item folder holds the single-item files and its row; the failed one its row alone.
    for r in rows:
        folder = out / "items" / batch.Item(r["input"], (r["input"],)).folder_name()
        names = sorted(p.name for p in folder.iterdir())
        assert names == (["row.json", "sh.json", "sh.png"] if r["status"] == "ok" else ["row.json"])
        assert json.loads((folder / "row.json").read_text())["hash"] == r["hash"]
        # hashed by the worker on a fresh run, the same SHA-256 a rerun compares in the parent
        assert r["hash"] == batch.content_hash(batch.Item(r["input"], (r["input"],)))
    report = (out / "report.md").read_text()
    assert "13 items: 12 ok, 1 failed" in report and "truncated.hdr" in report
    assert cv2.imread(str(out / "report.png")) is not None


def test_a_batch_item_is_the_single_item_command(reference, probes, tmp_path):
    out, _ = reference
    probe = probes / "venice_sunset_1k_1.hdr"
    proc = subprocess.run([sys.executable, "-m", "fitting", "light", str(probe), "--mapping", "equirect",
                           "--lights", "auto", "--max-order", "8", "--out", str(tmp_path / "sh.json")],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    folder = out / "items" / batch.Item(str(probe), (str(probe),)).folder_name()
    assert (folder / "sh.json").read_bytes() == (tmp_path / "sh.json").read_bytes()
    assert (folder / "sh.png").read_bytes() == (tmp_path / "sh.png").read_bytes()


def test_a_rerun_fits_only_what_changed(reference, probes, tmp_path):
    import shutil

    source = tmp_path / "probes"
    shutil.copytree(probes, source)
    out = tmp_path / "out"
    first = batch.run("light", [str(source)], out, LIGHT_OPTIONS, workers=2, progress=False)
    assert (first.fitted, first.failed) == (12, 1)
    again = batch.run("light", [str(source)], out, LIGHT_OPTIONS, workers=2, progress=False)
    assert (again.fitted, again.skipped) == (0, 13)
    # A changed file is fitted again; the failed one only with retry_failed; new options redo everything.
    image = irradiance.read_hdr(source / "quarry_01_1k_2.hdr")
    irradiance.write_hdr(source / "quarry_01_1k_2.hdr", image * 0.5, overwrite=True)
    changed = batch.run("light", [str(source)], out, LIGHT_OPTIONS, workers=1, progress=False)
    assert (changed.fitted, changed.skipped, changed.failed) == (1, 12, 1)
    retried = batch.run("light", [str(source)], out, LIGHT_OPTIONS, workers=1, progress=False, retry_failed=True)
    assert (retried.fitted, retried.skipped, retried.failed) == (0, 12, 1)
    assert retried.rows == sorted(retried.rows, key=lambda r: r["input"])
    table = pq.read_table(out / "results.parquet").to_pylist()
    halved = next(r for r in table if r["input"].endswith("quarry_01_1k_2.hdr"))
    before = next(r for r in first.rows if r["input"].endswith("quarry_01_1k_2.hdr"))
    assert halved["hash"] != before["hash"] and halved["error_mean"] == pytest.approx(before["error_mean"], rel=1e-3)
    other = batch.run("light", [str(source / "venice_sunset_1k_0.hdr")], out, {**LIGHT_OPTIONS, "max_order": 6},
                      workers=1, progress=False)
    assert (other.fitted, other.skipped) == (1, 0)
    assert [r["input"] for r in pq.read_table(out / "results.parquet").to_pylist()] == [
        str(source / "venice_sunset_1k_0.hdr")]   # the table covers this run's inputs


def test_results_do_not_depend_on_the_engine_or_the_workers(reference, probes, tmp_path):
    from distributed import LocalCluster

    out, _ = reference
    expected = _results(out)
    one = batch.run("light", [str(probes)], tmp_path / "one", LIGHT_OPTIONS, workers=1, progress=False)
    assert one.fitted == 12
    assert _results(tmp_path / "one").equals(expected)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      env=dict(ONE_THREAD_ENV)) as cluster:
        lines = []
        dask = batch.run("light", [str(probes)], tmp_path / "dask", LIGHT_OPTIONS, engine="dask",
                         scheduler=cluster.scheduler_address, progress=False, log=lines.append)
    assert dask.fitted == 12 and dask.failed == 1
    assert any(line.startswith("Dask dashboard: http") for line in lines)
    assert _results(tmp_path / "dask").equals(expected)
    workers = {r["worker"] for r in pq.read_table(tmp_path / "dask" / "results.parquet").to_pylist() if r["worker"]}
    assert len(workers) == 2   # both Dask workers took items


def test_the_dask_engine_starts_its_own_cluster_without_profiler_or_work_stealing(reference, probes, tmp_path):
    """Without a scheduler the dask engine starts a ``LocalCluster`` of ``workers`` processes: its workers run
    without Dask's statistical profiler and its scheduler without work stealing (DASK_CLUSTER_CONFIG), the
    rows are the local engine's, and the cluster is gone when the run returns."""
    import dask

    engine = batch._DaskEngine(None, 1)
    try:
        scheduler = engine.client.cluster.scheduler
        assert "stealing" not in scheduler.extensions
        profiling = engine.client.run(lambda: dask.config.get("distributed.worker.profile.enabled"))
        assert list(profiling.values()) == [False]
        # as_completed: each future once, as it finishes, and a tick (None) for each second with none done
        quick, slow = engine.client.submit(int, pure=False), engine.client.submit(time.sleep, 1.5, pure=False)
        quick.result()
        got = list(engine.as_completed([slow, quick]))
        assert got[0] is quick and got[-1] is slow and got.count(None) >= 1
        assert [g for g in got if g is not None] == [quick, slow]
    finally:
        engine.close(wait=True)
    assert engine.client.status == "closed"

    out, _ = reference
    inputs = [str(probes / f"{name}_0.hdr") for name in PROBES[:2]]
    own = batch.run("light", inputs, tmp_path / "own", LIGHT_OPTIONS, engine="dask", workers=1, progress=False)
    assert (own.fitted, own.failed) == (2, 0)
    expected = [r for r in _results(out).to_pylist() if r["input"] in inputs]
    assert _results(tmp_path / "own").to_pylist() == expected


def _start_batch(probes, out, workers):
    """``batch light`` over ``probes`` in its own process group, as a terminal would start it."""
    return subprocess.Popen([sys.executable, "-m", "fitting", "batch", "light", str(probes), "--out", str(out),
                             "--mapping", "equirect", "--lights", "auto", "--max-order", "8", "--workers", str(workers)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_for_rows(out, count, timeout=300):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and len(list(out.glob("items/*/row.json"))) < count:
        time.sleep(0.05)


def test_a_run_killed_halfway_is_finished_by_the_next(reference, probes, tmp_path):
    out = tmp_path / "out"
    proc = _start_batch(probes, out, workers=1)
    _wait_for_rows(out, 4)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    done = len(list(out.glob("items/*/row.json")))
    assert 4 <= done < 13
    # Nothing half-written: every item folder is complete (its row names all its files).
    for row_file in out.glob("items/*/row.json"):
        row = json.loads(row_file.read_text())
        if row["status"] == "ok":
            assert json.loads((row_file.parent / "sh.json").read_text())["order"] == row["order"]
    finished = _cli(["light", str(probes), "--out", str(out), "--mapping", "equirect", "--lights", "auto",
                     "--max-order", "8", "--workers", "2"])
    assert finished.returncode == batch.FAILED_STATUS_BASE + 1, finished.stderr
    assert "13 items: 12 ok" in finished.stdout
    assert f"{done} done before" in finished.stdout
    assert _results(out).equals(_results(reference[0]))


def test_ctrl_c_finishes_the_items_in_flight_and_writes_the_table(probes, tmp_path):
    out = tmp_path / "out"
    proc = _start_batch(probes, out, workers=1)
    _wait_for_rows(out, 2)
    os.killpg(proc.pid, signal.SIGINT)   # what a terminal's Ctrl-C does: the whole process group
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert 2 <= len(rows) < 13
    assert len(rows) == len(list(out.glob("items/*/row.json")))   # every finished item is in the table
    assert not list(out.glob("items/.*staging*"))


def test_a_killed_worker_loses_nothing(probes, tmp_path):
    out = tmp_path / "out"
    proc = _start_batch(probes, out, workers=2)
    _wait_for_rows(out, 2)
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
    workers = [int(c) for c in children if b"from multiprocessing.spawn import spawn_main"
               in Path(f"/proc/{c}/cmdline").read_bytes().replace(b"\0", b" ")]
    assert len(workers) == 2
    os.kill(workers[0], signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == batch.FAILED_STATUS_BASE + 1, stderr
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert len(rows) == 13 and sum(r["status"] == "ok" for r in rows) == 12


def test_two_batches_into_one_folder_one_is_refused(probes, tmp_path):
    from irradiance._atomic import folder_lock

    out = tmp_path / "out"
    out.mkdir()
    with folder_lock(out):
        proc = _cli(["light", str(probes / "quarry_01_1k_0.hdr"), "--out", str(out), "--mapping", "equirect"])
    assert proc.returncode == 2
    assert "is being written by sonda process" in proc.stderr and len(proc.stderr.splitlines()) == 1


@pytest.fixture(scope="module")
def brackets(tmp_path_factory, data_dir):
    """Three simulated 3-exposure brackets (±2 EV), one listed by a CSV, and a one-exposure folder."""
    root = tmp_path_factory.mktemp("brackets")
    radiance = irradiance.read_hdr(data_dir / "equirect" / "royal_esplanade_1k.hdr")[::8, ::8]
    times = 2.0 ** np.arange(-2, 3, 2) / float(np.median(radiance)) / 8
    for b in range(3):
        folder = root / f"bracket{b}"
        folder.mkdir()
        stack = camera.simulate_bracket(np.roll(radiance, 10 * b, 1), times, Response.srgb(), code_noise=0.5, seed=b)
        for i, image in enumerate(stack.images):
            cv2.imwrite(str(folder / f"shot{i}.png"), image[..., ::-1])
        (folder / "times.txt").write_text("".join(f"{float(t)!r}\n" for t in times))
    (root / "single").mkdir()
    cv2.imwrite(str(root / "single" / "shot0.png"), stack.images[0][..., ::-1])
    (root / "single" / "times.txt").write_text("0.01\n")
    (root / "lists").mkdir()
    (root / "lists" / "bracket0.csv").write_text(
        "file,exposure_time_s\n" + "".join(f"../bracket0/shot{i}.png,{float(t)!r}\n" for i, t in enumerate(times)))
    return root


def test_batch_calibrate(brackets, tmp_path):
    proc = _cli(["calibrate", str(brackets), str(brackets / "lists" / "bracket0.csv"), "--out", str(tmp_path / "out"),
                 "--workers", "2"])
    assert proc.returncode == batch.FAILED_STATUS_BASE + 1, proc.stderr
    assert "5 items: 4 ok" in proc.stdout
    rows = {Path(r["input"]).name: r for r in pq.read_table(tmp_path / "out" / "results.parquet").to_pylist()}
    assert set(rows) == {"bracket0", "bracket1", "bracket2", "bracket0.csv", "single"}
    assert "at least 2" in rows["single"]["message"] and rows["single"]["status"] == "failed"
    for name in ("bracket0", "bracket1", "bracket2", "bracket0.csv"):
        r = rows[name]
        assert r["status"] == "ok" and r["exposures"] == 3 and r["channels"] == "RGB" and r["model"] == "debevec"
        assert len(r["curve"]) == 3 and all(len(g) == 256 for g in r["curve"])
        assert all(0 < s < 0.1 for s in r["self_consistency"])
        folder = tmp_path / "out" / "items" / batch.Item(r["input"], ()).folder_name()
        response = Response.load(folder / "response.json")
        np.testing.assert_array_equal(response.log_exposure.T, np.asarray(r["curve"]))
        assert irradiance.read_hdr(folder / "radiance.exr").shape == (64, 128, 3)
    # The same bracket by folder and by CSV list: the same curve.
    assert rows["bracket0"]["curve"] == rows["bracket0.csv"]["curve"]


def test_user_mistakes(probes, tmp_path):
    with pytest.raises(InputError, match="matches no file"):
        batch.run("light", [str(tmp_path / "*.hdr")], tmp_path / "out", progress=False)
    with pytest.raises(InputError, match="no HDR probes"):
        batch.run("light", [str(tmp_path)], tmp_path / "out", progress=False)
    with pytest.raises(InputError, match="unknown light option"):
        batch.run("light", [str(probes)], tmp_path / "out", {"oder": 2}, progress=False)
    with pytest.raises(InputError, match="engine 'spark'"):
        batch.run("light", [str(probes)], tmp_path / "out", engine="spark", progress=False)
    with pytest.raises(InputError, match="bracket folders or CSV"):
        batch.run("calibrate", [str(probes / "quarry_01_1k_0.hdr")], tmp_path / "out", progress=False)
    proc = _cli(["light", str(probes), "--out", str(tmp_path / "o"), "--mapping", "equirect", "--scheduler", "x:1"])
    assert proc.returncode == 2 and proc.stderr.strip() == "error: --scheduler applies to --engine dask only"
    proc = _cli(["light", str(probes), "--out", str(tmp_path / "o"), "--mapping", "equirect", "--workers", "0"])
    assert proc.returncode == 2 and "--workers" in proc.stderr and len(proc.stderr.splitlines()) == 1


def _worker_threads(_):
    """The environment a batch worker process *started* with (``/proc/self/environ``: what OpenBLAS read
    when NumPy was imported, before the pool's initializer could set anything)."""
    import os
    import time

    time.sleep(0.3)  # busy: the next task finds no idle worker, so the pool starts the second one
    start = dict(item.split("=", 1) for item in Path("/proc/self/environ").read_text().split("\0") if "=" in item)
    return os.getpid(), start.get("XLA_FLAGS"), start.get("OPENBLAS_NUM_THREADS")


def test_every_local_worker_runs_one_thread():
    """A spawn pool starts its workers one at a time, as tasks find none idle: each of them, not only the
    first, must start under the one-thread environment (the second once inherited the parent's threads
    and ran 70 % slower per item), and the parent's environment is restored after the engine."""
    import os

    from fitting.batch import _LocalEngine
    from irradiance._worker import ONE_THREAD_ENV

    before = os.environ.get("XLA_FLAGS")
    engine = _LocalEngine(2)
    seen: set = set()
    try:
        deadline = time.monotonic() + 60.0
        # the second worker takes a second or two to start: until it has taken tasks too
        while len({pid for pid, _, _ in seen}) < 2 and time.monotonic() < deadline:
            seen |= {f.result() for f in [engine.pool.submit(_worker_threads, i) for i in range(4)]}
    finally:
        engine.close()
    assert len({pid for pid, _, _ in seen}) == 2
    assert {(flags, blas) for _, flags, blas in seen} == {(ONE_THREAD_ENV["XLA_FLAGS"], "1")}
    assert os.environ.get("XLA_FLAGS") == before


_ALLOCATOR_CODE = """
import ctypes, sys
import numpy as np
from irradiance._worker import tune_allocator

class MallInfo2(ctypes.Structure):  # glibc >= 2.33, <malloc.h>
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
tuned = tune_allocator() if sys.argv[1] == "tuned" else None
np.ones(1 << 20).sum()  # 8 MiB, freed at once: a temporary of a 1k-probe fit
held = np.ones(1 << 20)  # the next one: mapped afresh, or the freed memory reused?
print(tuned, libc.mallinfo2().hblkhd >> 20)
"""


def test_tune_allocator_reuses_freed_arrays_under_dasks_trim_threshold():
    """Dask's nanny starts workers with ``MALLOC_TRIM_THRESHOLD_=65536``, which turns glibc's dynamic mmap
    threshold off: every large temporary is then a fresh ``mmap``, faulted in page by page and unmapped
    again (a fit took 0.20 s instead of 0.12 s). After :func:`tune_allocator` a second 8 MiB array
    reuses the heap memory the first one freed instead of a new mapping (``mallinfo2().hblkhd``: the
    bytes held in mmapped blocks)."""
    env = dict(os.environ, MALLOC_TRIM_THRESHOLD_="65536")
    mapped = {}
    for mode in ("plain", "tuned"):
        proc = subprocess.run([sys.executable, "-c", _ALLOCATOR_CODE, mode], capture_output=True, text=True, env=env)
        assert proc.returncode == 0, proc.stderr
        tuned, mapped[mode] = proc.stdout.split()
        assert tuned == ("True" if mode == "tuned" else "None")
    assert (int(mapped["plain"]), int(mapped["tuned"])) == (8, 0)


_WORKER_EXIT_CODE = """
import atexit, sys
from irradiance._worker import init_worker

init_worker(ignore_interrupt=False)
atexit.register(lambda: sys.stdout.write("the library's exit handler ran; "))  # as JAX's, registered later


class Teardown:
    def __del__(self):
        sys.stdout.write("the module teardown ran")


kept = Teardown()
sys.stdout.write("buffered output; ")
"""


def test_a_worker_ends_after_the_exit_handlers_without_the_teardown():
    """A batch worker's interpreter teardown (about 0.4 s of JAX's objects, which the command waited for at
    its end) is skipped: the libraries' own exit handlers still run, and its buffered output is written
    before it ends with status 0; what a module's teardown would run does not."""
    proc = subprocess.run([sys.executable, "-c", _WORKER_EXIT_CODE], capture_output=True, text=True, timeout=60)
    assert (proc.returncode, proc.stdout, proc.stderr) == (0, "buffered output; the library's exit handler ran; ", "")


def test_the_batch_parent_process_imports_no_jax():
    """``fitting`` imports its submodules on first use: a batch's parent process (hashing, scheduling,
    the table) and ``python -m fitting --help`` start without JAX, while every public name still resolves."""
    code = ("import sys, fitting, fitting.batch; assert 'jax' not in sys.modules, 'jax imported'; "
            "names = [getattr(fitting, n) for n in fitting.__all__]; assert set(fitting.__all__) <= set(dir(fitting)); "
            "print(len(names), fitting.lighting.__name__, fitting.fit_lighting.__module__)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    count, module, defined_in = proc.stdout.split()
    assert int(count) == len(__import__("fitting").__all__) > 30
    assert (module, defined_in) == ("fitting.lighting", "fitting.lighting")
    with pytest.raises(AttributeError, match="has no attribute 'nonesuch'"):
        __import__("fitting").nonesuch


def test_the_batch_command_sets_up_no_jax_in_its_parent(tmp_path):
    """The parent only hands out items: importing JAX to set up a compilation cache it never uses cost
    0.5–0.8 s before the first worker started. An empty input folder stops the run after that set-up."""
    (tmp_path / "empty").mkdir()
    script = ("import sys\nfrom fitting.cli import main\n"
              f"code = main(['batch', 'calibrate', {str(tmp_path / 'empty')!r}, '--out', {str(tmp_path / 'out')!r}])\n"
              "print(code, 'jax' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.stdout.split() == ["2", "False"], proc.stdout + proc.stderr
    assert "no" in proc.stderr.lower() and "error:" in proc.stderr
