"""Experiment ``reliability`` (#15): every reader under a long fuzzing run, the resource bounds, and interruption.

**Fuzzing.** Each reader of :data:`experiments._fuzz.READERS` gets :data:`INPUTS_PER_READER` damaged
copies of its seeds (:func:`experiments._fuzz.mutate`), and each command line
:data:`CLI_INPUTS_PER_COMMAND` random argument lists. Case ``i`` of a reader is drawn from its own
generator, ``default_rng([SEED, reader, i])``, so a case can be replayed alone whatever the chunking.
Cases run in worker processes (two at a time, one reader chunk each), which announce each case before
running it and its outcome after: a worker that dies mid-case is a **crash** of that case and one that
stays silent for :data:`HANG_S` is a **hang**; either way it is replaced and the run goes on from the
next case. A case that answers but takes more than :data:`SLOW_S` breaks the contract too. The outcome
of a case is ``ok`` (a finite result that passes the reader's checks), ``refused`` (an
:class:`~irradiance.InputError` naming the file) or a violation (``unnamed``: an InputError that does
not name the file; ``error``: any other exception; ``slow``; ``hang``; ``crash``). Violations are kept
under ``fuzz_failures/READER/`` beside the report. *Coverage* is the share of the statements of the
reader's own source files (writers included, so a lower bound) that the seeds alone run, and that the
seeds and the first :data:`COVERAGE_CASES` fuzzed cases run together (coverage.py). *Peak RSS* is the largest resident size
of any worker of that reader (imports and JAX included).

**Resource bounds.** Inputs that declare sizes far beyond the limits of :mod:`irradiance._limits`
(``SONDA_MAX_PIXELS``, ``SONDA_MAX_STACK_BYTES``, ``SONDA_MAX_TRIANGLES``): each must be refused with
the size and the limit in the message, before allocating (peak Python allocation, tracemalloc).

**Interruption and concurrency.** The suite's tests that kill, interrupt or race real processes
(``tests/test_interrupt.py``, ``tests/test_atomic.py``, the batch's in ``tests/test_batch.py``, the
determinism tests), run here and tabulated from their JUnit report.

``--quick``: 300 inputs per reader and 200 per command line, no interruption section (a smoke run of
the harness; ``tests/test_fuzz.py`` tests the harness itself: a crash and a hang are recorded and the
run goes on).
"""

from __future__ import annotations

import collections
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from . import _fuzz
from ._common import SEED, Result, log_progress, markdown_table, new_figure, save_figure, write_report

NAME = "reliability"
INPUTS_PER_READER = 100_000
CLI_INPUTS_PER_COMMAND = 12_500
QUICK_INPUTS, QUICK_CLI_INPUTS = 300, 200
#: cases per worker process (a fresh process bounds what a leak could grow to)
CHUNK = 25_000
COVERAGE_CASES = 2_000
SLOW_S = 2.0
HANG_S = 10.0
#: of a reader's first cases, every other one uses its large real sample when it also has a small cut of it
REAL_SAMPLE_CASES = 600
#: ... and this share of them when the real sample is quick to decode (under 5 ms)
REAL_SAMPLE_SHARE = 0.25
QUICK_REAL = {"rgbe", "exr_half", "png8", "obj", "ply"}
VIOLATIONS = ("unnamed", "error", "slow", "hang", "crash")
CLI_COMMANDS = [("fitting", c) for c in ("calibrate", "merge", "light", "learn-prior", "batch light",
                                        "batch calibrate")] + [("render", c) for c in ("still", "composite")]
CLI_VALUES = ["", "-1", "0", "nan", "inf", "1e400", "abc", "3x", "1,2", "999999999", "0.5,0.5,0.5",
              "/nonexistent/in.hdr", "/nonexistent/out", "dorf", "none", "auto", "emor", "64x48", "light",
              "calibrate", "--", "-", "\x00", "é", "../", "*.hdr"]
#: test-only readers (``SONDA_FUZZ_SELFTEST=1``): they prove that the parent detects a crash and a hang
SELFTEST = {"_selftest_crash": 7, "_selftest_hang": 11}


# =========================================================================== the worker
#: untimed random argument lists each command-line worker runs before its first case
WARM_UP_ARGUMENT_LISTS = 64


def _case_seed(reader_index: int, i: int) -> np.random.Generator:
    return np.random.default_rng([SEED, reader_index, i])


def _seed_choice(name: str, seeds: list[Path], i: int, rng: np.random.Generator) -> int:
    """Which seed case ``i`` damages: the real sample for its share, the small cuts of it otherwise."""
    if len(seeds) == 1 or _fuzz.READERS[name].real is None:
        return int(rng.integers(len(seeds)))
    if name in QUICK_REAL:
        if rng.random() < REAL_SAMPLE_SHARE:
            return 0
    elif i < REAL_SAMPLE_CASES and i % 2 == 0:
        return 0
    return 1 + int(rng.integers(len(seeds) - 1))


def _cli_argv(options: list[str], rng: np.random.Generator) -> list[str]:
    argv = []
    for _ in range(int(rng.integers(0, 9))):
        pick = rng.random()
        if pick < 0.45:
            argv.append(options[int(rng.integers(len(options)))])
        elif pick < 0.9:
            argv.append(CLI_VALUES[int(rng.integers(len(CLI_VALUES)))])
        else:
            argv.append("".join(chr(int(c)) for c in rng.integers(32, 0x2FF, int(rng.integers(0, 7)))))
    return argv


def _cli_case(package: str, command: str):
    import contextlib
    import importlib
    import io

    cli = importlib.import_module(f"{package}.cli")
    sub = cli.build_parser()
    for word in command.split():      # "batch light": the subcommand's own subcommand
        sub = next(a for a in sub._actions if a.__class__.__name__ == "_SubParsersAction").choices[word]
    options = sorted(s for a in sub._actions for s in a.option_strings if s.startswith("--") and s != "--help")

    def run(rng):
        argv = _cli_argv(options, rng)
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = cli.main([*command.split(), *argv])
            except SystemExit as exit_:
                code = exit_.code
        text = out.getvalue() + err.getvalue()
        if "Traceback" in text or code not in (0, 1, 2) or (code == 2 and "error" not in err.getvalue()):
            return "error", f"argv {argv!r}: exit {code}: {text[-300:]!r}", None
        return ("ok" if code == 0 else "refused"), "", None
    return run


def _file_case(name: str, work: Path, cases_dir: Path):
    reader = _fuzz.READERS[name]
    seeds = reader.seeds(work)
    seed_bytes = [p.read_bytes() for p in seeds]

    def run(rng, i):
        from irradiance import InputError

        which = _seed_choice(name, seeds, i, rng)
        kind, data = _fuzz.mutate(seed_bytes[which], rng)
        path = cases_dir / f"{name}-{i}{reader.suffix}"
        path.write_bytes(data)
        try:
            reader.call(path)
            outcome, detail = "ok", ""
        except InputError as err:
            outcome, detail = ("refused", "") if path.name in str(err) else ("unnamed", str(err)[:300])
        except BaseException as err:  # noqa: BLE001 - the point is to catch what escapes
            if isinstance(err, KeyboardInterrupt):
                raise
            where = traceback.extract_tb(err.__traceback__)[-1]
            outcome = "error"
            detail = f"{type(err).__name__}: {str(err)[:200]} (at {Path(where.filename).name}:{where.lineno})"
        if outcome != "ok" and outcome != "refused":
            return outcome, f"{kind} of {seeds[which].name}: {detail}", data
        path.unlink(missing_ok=True)
        return outcome, "", None
    return run


def worker(name: str, start: int, count: int, work: Path, failures: Path, coverage_out: Path | None,
           seeds_only: bool = False) -> None:
    """Run cases ``start .. start + count − 1`` of ``name``; one line per event on stdout (module doc)."""
    import resource

    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    cover = None
    if coverage_out is not None:
        import coverage

        root = Path(__file__).resolve().parents[1]
        sources = [str(root / s) for s in _fuzz.READERS[name].sources]
        cover = coverage.Coverage(data_file=None, include=sources, branch=False)
        cover.start()
    tmp = Path(tempfile.mkdtemp(prefix="fuzz-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None))
    # command lines run in an empty folder inside an otherwise empty one: "", ".", "../" and globs
    # find nothing to work on
    empty = tmp / "cli" / "empty"
    empty.mkdir(parents=True)
    os.chdir(empty)
    try:
        if name in SELFTEST:
            index, run = SELFTEST[name], None
        elif name.startswith("cli:"):
            package, command = name[4:].split(" ", 1)
            index, run = 1000 + CLI_COMMANDS.index((package, command)), _cli_case(package, command)
        else:
            index = sorted(_fuzz.READERS).index(name)
            file_run = _file_case(name, work, tmp)
            run = None
        # the seeds first, untimed: coverage counts them, and the first timed case then pays no imports
        # or JIT compilation (the first run's "slow" first cases of each chunk were those)
        if name in _fuzz.READERS:
            from irradiance import InputError

            for seed in _fuzz.READERS[name].seeds(work):
                try:
                    _fuzz.READERS[name].call(seed)
                except InputError:
                    pass
        if run is not None and not seeds_only:
            # untimed argument lists first, for the command's imports: one list left `--preview`'s
            # first import (1.3 s alone, 5 s under the run's load) to a timed case of the first run
            for warm in range(WARM_UP_ARGUMENT_LISTS):
                run(_case_seed(index, (1 << 31) - 1 - warm))
        if not seeds_only:
            for i in range(start, start + count):
                print(f"B {i}", flush=True)
                t0 = time.perf_counter()
                rng = _case_seed(index, i)
                if name == "_selftest_crash" and i == 5:
                    os.kill(os.getpid(), signal.SIGSEGV)
                if name == "_selftest_hang" and i == 5:
                    time.sleep(3600)
                if name in SELFTEST:
                    outcome, detail, data = "ok", "", None
                elif run is not None:
                    outcome, detail, data = run(rng)
                else:
                    outcome, detail, data = file_run(rng, i)
                ms = (time.perf_counter() - t0) * 1e3
                if outcome in ("ok", "refused") and ms > SLOW_S * 1e3:
                    outcome, detail = "slow", f"{ms / 1e3:.1f} s"
                if data is not None:
                    folder = failures / name
                    folder.mkdir(parents=True, exist_ok=True)
                    (folder / f"case-{i}{_fuzz.READERS[name].suffix}").write_bytes(data)
                print(f"E {i} {outcome} {ms:.4f} {json.dumps(detail)}", flush=True)
    finally:
        if cover is not None:
            cover.stop()
            report = {}
            for path in cover.get_data().measured_files():
                _, statements, _, missing, _ = cover.analysis2(path)
                report[Path(path).name] = [len(statements), len(statements) - len(missing)]
            coverage_out.write_text(json.dumps(report))
        os.chdir(tempfile.gettempdir())
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    print(f"R {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}", flush=True)


# =========================================================================== the parent
class Tally:
    """What the cases of one reader came to."""

    def __init__(self, name: str):
        self.name = name
        self.counts = collections.Counter()
        self.ms: list[float] = []
        self.violations: list[tuple[int, str, str]] = []
        self.rss_kb = 0
        self.lock = threading.Lock()

    def add(self, i: int, outcome: str, ms: float, detail: str) -> None:
        with self.lock:
            self.counts[outcome] += 1
            if ms == ms:
                self.ms.append(ms)
            if outcome in VIOLATIONS:
                self.violations.append((i, outcome, detail))


def _spawn(name, start, count, work, failures, coverage_out=None, seeds_only=False, env=None):
    cmd = [sys.executable, "-m", "experiments.reliability", "--worker", name, str(start), str(count),
           str(work), str(failures)]
    if coverage_out is not None:
        cmd += ["--coverage", str(coverage_out)]
    if seeds_only:
        cmd.append("--seeds-only")
    root = Path(__file__).resolve().parents[1]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tempfile.gettempdir(),
                            env=dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(root),
                                     **(env or {})))


def run_chunk(name: str, start: int, count: int, tally: Tally, work: Path, failures: Path,
              coverage_out: Path | None = None, env=None) -> str:
    """Cases ``start .. start + count − 1`` of ``name`` in workers, replacing a crashed or hung one.

    Returns what the workers printed on stderr (a library that writes to the terminal shows up here).
    """
    stderr_text = []
    next_case, end = start, start + count
    while next_case < end:
        proc = _spawn(name, next_case, end - next_case, work, failures, coverage_out, env=env)
        coverage_out = None            # a replacement worker runs without coverage
        errors = []
        reader = threading.Thread(target=lambda p=proc: errors.append(p.stderr.read()), daemon=True)
        reader.start()
        fd, buffer, current, since = proc.stdout.fileno(), b"", None, time.monotonic()
        finished = hung = False
        while True:
            ready, _, _ = select.select([fd], [], [], 1.0)
            if ready:
                chunk = os.read(fd, 1 << 16)
                if not chunk:
                    break
                buffer += chunk
                *lines, buffer = buffer.split(b"\n")
                for line in lines:
                    tag, _, rest = line.decode().partition(" ")
                    if tag == "B":
                        current, since = int(rest), time.monotonic()
                    elif tag == "E":
                        i, outcome, ms, detail = rest.split(" ", 3)
                        tally.add(int(i), outcome, float(ms), json.loads(detail))
                        next_case, current = int(i) + 1, None
                    elif tag == "R":
                        tally.rss_kb = max(tally.rss_kb, int(rest))
                        finished = True
            if current is not None and time.monotonic() - since > HANG_S:
                proc.kill()
                proc.wait()
                tally.add(current, "hang", float("nan"), f"no answer within {HANG_S:g} s")
                next_case, current, hung = current + 1, None, True
                break
        code = proc.wait()
        reader.join(timeout=5)
        said = b"".join(errors).decode("utf-8", "replace")
        stderr_text.append(said)
        last = said.strip().splitlines()[-1][:200] if said.strip() else "nothing on stderr"
        if current is not None:        # died between announcing a case and answering it
            tally.add(current, "crash", float("nan"), f"worker exit status {code} ({last})")
            next_case = current + 1
        elif not finished and not hung and next_case < end:
            tally.add(next_case, "crash", float("nan"), f"worker exit status {code} before case {next_case} ({last})")
            next_case += 1
    return "".join(stderr_text)


def _coverage(name: str, work: Path, failures: Path, cases: int) -> tuple[float, float]:
    """(share of statements the seeds run, share the seeds and the first ``cases`` fuzzed cases run)."""
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for seeds_only in (True, False):
            path = Path(tmp) / f"cov-{seeds_only}.json"
            if seeds_only:
                proc = _spawn(name, 0, 0, work, failures, path, seeds_only=True)
                proc.communicate(timeout=600)
            else:
                scratch = Tally(name)   # these cases are run again in the main pass
                run_chunk(name, 0, cases, scratch, work, failures, coverage_out=path)
            report = json.loads(path.read_text()) if path.exists() else {}
            total = sum(v[0] for v in report.values())
            out.append(sum(v[1] for v in report.values()) / total if total else float("nan"))
    return out[0], out[1]


def fuzz(names: list[str], inputs: dict[str, int], work: Path, failures: Path, *, coverage_cases: int,
         workers: int = 2) -> tuple[dict[str, Tally], dict[str, tuple[float, float]], dict[str, str]]:
    tallies = {n: Tally(n) for n in names}
    stderr = collections.defaultdict(str)
    tasks = [(n, s, min(CHUNK, inputs[n] - s)) for n in names for s in range(0, inputs[n], CHUNK)]
    started = time.perf_counter()

    def one(task):
        n, s, c = task
        stderr[n] += run_chunk(n, s, c, tallies[n], work, failures)
        log_progress(NAME, f"{n}: cases {s}..{s + c - 1} done ({time.perf_counter() - started:.0f} s)")

    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(one, tasks))
    cover = {}
    for n in names:
        if n in _fuzz.READERS and coverage_cases:
            cover[n] = _coverage(n, work, failures, min(coverage_cases, inputs[n]))
    return tallies, cover, dict(stderr)


# =========================================================================== resource bounds
def _resource_cases(tmp: Path):
    import struct
    import zlib

    import cv2

    import irradiance
    from render.mesh import load_mesh

    def rgbe(path):
        path.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 100000 +X 100000\n" + b"\x02\x02\x00\x08" * 4)
        return lambda: irradiance.read_hdr(path)

    def pfm(path):
        path.write_bytes(b"PF\n100000 100000\n-1.0\n" + b"\x00" * 64)
        return lambda: irradiance.read_hdr(path)

    def png(path):
        def chunk(kind, body):
            return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        ihdr = struct.pack(">IIBBBBB", 100000, 100000, 8, 2, 0, 0, 0)
        path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64))
                         + chunk(b"IEND", b""))
        return lambda: irradiance.load_stack([path], times=[1.0])

    def bracket(path):
        path.mkdir()
        first = path / "frame0000.png"
        cv2.imwrite(str(first), np.zeros((4000, 6000, 3), np.uint8))
        names = [first] + [path / f"frame{i:04d}.png" for i in range(1, 1000)]
        for n in names[1:]:
            os.link(first, n)
        return lambda: irradiance.load_stack(names, times=[1.0 / (i + 1) for i in range(1000)])

    def ply(path):
        path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                        "property float z\nelement face 50000000\nproperty list uchar int vertex_indices\n"
                        "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
        return lambda: load_mesh(path)

    return [("RGBE header of 100000 × 100000 pixels", "huge.hdr", rgbe),
            ("PFM header of 100000 × 100000 pixels", "huge.pfm", pfm),
            ("PNG IHDR of 100000 × 100000 pixels", "huge.png", png),
            ("bracket of 1000 images of 24 MP", "bracket", bracket),
            ("PLY header of 50 M triangles", "huge.ply", ply)]


def resource_bounds(tmp: Path) -> list[tuple]:
    import tracemalloc

    from irradiance import InputError

    rows = []
    for label, filename, make in _resource_cases(tmp):
        call = make(tmp / filename)
        tracemalloc.start()
        t0 = time.perf_counter()
        try:
            call()
            outcome, message = "LOADED (not refused)", ""
        except InputError as err:
            outcome, message = "refused", str(err)
        except Exception as err:  # noqa: BLE001
            outcome, message = f"FAIL: {type(err).__name__}", str(err)
        seconds = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        rows.append((label, outcome, peak, seconds, message[:240].replace("|", "\\|")))
    return rows


# =========================================================================== interruption
INTERRUPTION_TESTS = ["tests/test_interrupt.py", "tests/test_atomic.py", "tests/test_determinism.py",
                      "tests/test_batch.py"]


def interruption(tmp: Path) -> list[tuple]:
    import xml.etree.ElementTree as ET

    root = Path(__file__).resolve().parents[1]
    report = tmp / "junit.xml"
    subprocess.run([sys.executable, "-m", "pytest", *INTERRUPTION_TESTS, "-q", "-p", "no:cacheprovider",
                    "-n", "2", f"--junitxml={report}"], cwd=root, capture_output=True, text=True, timeout=1800)
    rows = []
    for case in ET.parse(report).getroot().iter("testcase"):
        failed = case.find("failure") is not None or case.find("error") is not None
        skipped = case.find("skipped") is not None
        outcome = "FAIL" if failed else "skipped" if skipped else "passed"
        doc = case.get("name")
        rows.append((case.get("classname").rsplit(".", 1)[-1], doc, outcome, float(case.get("time", 0))))
    return rows


# =========================================================================== the report
def _plan(quick: bool) -> dict[str, int]:
    files = {n: QUICK_INPUTS if quick else INPUTS_PER_READER for n in sorted(_fuzz.READERS)}
    commands = {f"cli:{p} {c}": QUICK_CLI_INPUTS if quick else CLI_INPUTS_PER_COMMAND for p, c in CLI_COMMANDS}
    return {**files, **commands}


def run(out: Path, *, quick: bool = False) -> Result:
    start_all = time.perf_counter()
    out = Path(out)
    failures = out / "fuzz_failures"
    inputs = _plan(quick)
    with tempfile.TemporaryDirectory(prefix="sonda-reliability-") as tmp:
        work = Path(tmp) / "seeds"
        work.mkdir()
        # derived seeds made once, before the workers share them
        seed_names = {n: ", ".join(p.name for p in r.seeds(work)) for n, r in _fuzz.READERS.items()}
        tallies, cover, stderr = fuzz(list(inputs), inputs, work, failures,
                                      coverage_cases=200 if quick else COVERAGE_CASES)
        resources = resource_bounds(Path(tmp))
        interrupts = [] if quick else interruption(Path(tmp))

    rows = []
    for n, t in tallies.items():
        ms = np.asarray(t.ms) if t.ms else np.asarray([float("nan")])
        bad = sum(t.counts[v] for v in VIOLATIONS)
        seeds = seed_names.get(n, "argument lists")
        cov = cover.get(n, (float("nan"), float("nan")))
        stray = sum(1 for line in stderr.get(n, "").splitlines() if line.strip())
        rows.append((n, seeds, sum(t.counts.values()), t.counts["ok"], t.counts["refused"], bad,
                     ", ".join(f"{v} {t.counts[v]}" for v in VIOLATIONS if t.counts[v]) or "–",
                     float(np.median(ms)), float(np.percentile(ms, 99)), float(np.max(ms)), t.rss_kb / 1024,
                     f"{100 * cov[0]:.0f} → {100 * cov[1]:.0f} %" if cov[0] == cov[0] else "–", stray))
    fuzz_table = markdown_table(
        ["reader", "seeds", "inputs", "ok", "refused (InputError)", "violations", "of which",
         "median ms", "p99 ms", "max ms", "peak RSS (MB)", "coverage: seeds → + fuzzed", "stray stderr lines"],
        rows)
    violation_lines = [f"- `{n}` case {i}: {o}: {d}" for n, t in tallies.items() for i, o, d in t.violations[:20]]
    violation_lines += [f"- `{n}` printed on stderr: {line.strip()[:200]!r}" for n, text in stderr.items()
                        for line in list(dict.fromkeys(l for l in text.splitlines() if l.strip()))[:3]]
    resource_table = markdown_table(["input", "outcome", "peak allocation (MiB)", "time (s)", "message"], resources)
    sections = [("Fuzzing", fuzz_table),
                ("Violations", "\n".join(violation_lines) if violation_lines else "None in this run."),
                ("Resource bounds", resource_table)]
    if interrupts:
        sections.append(("Interruption, concurrency and determinism (the suite's process tests)",
                         markdown_table(["module", "test", "outcome", "time (s)"], interrupts)))

    total = sum(r[2] for r in rows)
    bad_total = sum(r[5] for r in rows)
    smallest = min(r[2] for r in rows if not r[0].startswith("cli:"))
    refused = sum(r[1] == "refused" for r in resources)
    findings = (f"{total:,} fuzzed inputs over {len(rows)} readers and command lines (at least {smallest:,} per "
                f"reader): {bad_total} contract violations. Resource bounds: {refused} of {len(resources)} "
                "oversized inputs refused before allocating.")
    if interrupts:
        passed = sum(r[2] == "passed" for r in interrupts)
        findings += f" Interruption/concurrency/determinism process tests: {passed} of {len(interrupts)} passed."

    fig, axes = new_figure(1, 2, (13, 4.5))
    names = [r[0] for r in rows]
    axes[0, 0].barh(names, [r[7] for r in rows], color="tab:blue", label="median")
    axes[0, 0].barh(names, [r[8] - r[7] for r in rows], left=[r[7] for r in rows], color="tab:orange", label="p99")
    axes[0, 0].set_xscale("log")
    axes[0, 0].set_xlabel("ms per input")
    axes[0, 0].legend()
    axes[0, 0].invert_yaxis()
    shares = np.array([[r[3], r[4], r[5]] for r in rows], float)
    shares /= np.maximum(shares.sum(1, keepdims=True), 1)
    left = np.zeros(len(rows))
    for k, (label, colour) in enumerate((("ok", "tab:green"), ("refused", "tab:blue"), ("violation", "tab:red"))):
        axes[0, 1].barh(names, shares[:, k], left=left, color=colour, label=label)
        left += shares[:, k]
    axes[0, 1].set_xlabel("share of inputs")
    axes[0, 1].legend()
    axes[0, 1].invert_yaxis()
    axes[0, 1].set_yticks([])
    fig.suptitle(f"reliability: {total:,} fuzzed inputs, {bad_total} violations")
    plot = save_figure(fig, out, NAME)
    setup = __doc__.split("\n\n", 1)[1] + (f"\n\nThis run: {inputs[names[0]]:,} inputs per reader, "
                                          f"{inputs['cli:fitting calibrate']:,} per command line, chunks of "
                                          f"{CHUNK:,} cases per worker, two workers.")
    path = write_report(out, NAME, title="Reliability: fuzzed readers, resource bounds, interruption",
                        setup=setup, sections=sections, findings=findings, quick=quick,
                        elapsed_s=time.perf_counter() - start_all)
    return Result(NAME, path, plot, findings, rows)


def _main(argv: list[str]) -> None:
    if argv[:1] != ["--worker"]:
        raise SystemExit("usage: python -m experiments reliability [--quick] (this module's own entry runs workers)")
    name, start, count, work, failures = argv[1], int(argv[2]), int(argv[3]), Path(argv[4]), Path(argv[5])
    coverage_out = Path(argv[argv.index("--coverage") + 1]) if "--coverage" in argv else None
    if name in SELFTEST and os.environ.get("SONDA_FUZZ_SELFTEST") != "1":
        raise SystemExit(f"{name} runs only under SONDA_FUZZ_SELFTEST=1")
    worker(name, start, count, work, failures, coverage_out, seeds_only="--seeds-only" in argv)


if __name__ == "__main__":
    _main(sys.argv[1:])
