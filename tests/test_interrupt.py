"""Interruption and concurrency with real processes (#15): SIGKILL or SIGINT at any moment of a
``calibrate`` leaves the complete old outputs or the complete new ones; a second writer of the same
folder is refused; a write that runs out of room says so and leaves nothing behind."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

import irradiance
from irradiance import InputError, atomic_directory

DATA = Path(__file__).resolve().parents[1] / "data"
OUTPUTS = ("radiance.exr", "response.json", "response.png")
OLD_OPTIONS = ("--smoothness", "0.5")


@pytest.fixture(scope="module")
def bracket(tmp_path_factory):
    """Three Memorial exposures two stops apart (#6, 8, 10), with their times."""
    folder = tmp_path_factory.mktemp("bracket")
    names = [f"memorial00{61 + i}.png" for i in (6, 8, 10)]
    times = dict(zip((f"memorial00{61 + i}.png" for i in range(16)), 2.0 ** (5 - np.arange(16.0))))
    for n in names:
        shutil.copy(DATA / "memorial" / n, folder / n)
    (folder / "times.csv").write_text("file,time\n" + "".join(f"{n},{times[n]}\n" for n in names))
    return folder


#: ``python -m fitting`` under a file-size limit, set by the child itself (no fork from this process):
#: what a full disk does to the EXR (EFBIG rather than ENOSPC); SIGXFSZ ignored so the write fails
SMALL_FILES = ("import resource, runpy, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
               "resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000)); sys.argv[0] = 'fitting'; "
               "runpy.run_module('fitting', run_name='__main__', alter_sys=True)")


def _start(bracket, out, *extra, small_files=False):
    launch = ["-c", SMALL_FILES] if small_files else ["-m", "fitting"]
    cmd = [sys.executable, *launch, "calibrate", str(bracket), "--out", str(out), "--force", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, JAX_PLATFORMS="cpu"))


def _signature(folder: Path) -> dict:
    """What each output holds (timings aside): the JSON's curve, the EXR's pixels, the PNG's pixels."""
    sig = {}
    for name in sorted(p.name for p in folder.iterdir() if not p.name.startswith(".")):
        path = folder / name
        if name.endswith(".json"):
            doc = json.loads(path.read_text())
            sig[name] = np.asarray(doc["g"], np.float64).tobytes()
        elif name.endswith(".exr"):
            sig[name] = irradiance.read_hdr(path).tobytes()
        else:
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            assert image is not None, f"{path} is not a readable PNG"
            sig[name] = image.tobytes()
    return sig


@pytest.fixture(scope="module")
def references(bracket, tmp_path_factory):
    """Complete old (λ = 0.5) and new (default) output folders, and the new run's wall time."""
    root = tmp_path_factory.mktemp("refs")
    proc = _start(bracket, root / "old", *OLD_OPTIONS)
    assert proc.wait(timeout=300) == 0, proc.stderr.read()
    t0 = time.perf_counter()
    proc = _start(bracket, root / "new")
    assert proc.wait(timeout=300) == 0, proc.stderr.read()
    elapsed = time.perf_counter() - t0
    old, new = _signature(root / "old"), _signature(root / "new")
    assert sorted(old) == sorted(new) == sorted(OUTPUTS)
    assert all(old[k] != new[k] for k in OUTPUTS)  # every file tells the two runs apart
    return root / "old", old, new, elapsed


def _which(sig, old, new) -> str:
    if sig == old:
        return "old"
    if sig == new:
        return "new"
    mixed = {k: ("old" if v == old.get(k) else "new" if v == new.get(k) else "corrupt") for k, v in sig.items()}
    return f"mixed {mixed}"


@pytest.mark.parametrize("fraction", [0.2, 0.6, 0.9, 1.05])
def test_sigkill_at_any_moment_leaves_old_or_new_outputs(bracket, references, tmp_path, fraction):
    old_dir, old, new, elapsed = references
    out = tmp_path / "out"
    shutil.copytree(old_dir, out)
    proc = _start(bracket, out)
    time.sleep(fraction * elapsed)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    state = _which(_signature(out), old, new)
    assert state in ("old", "new"), state
    # the next run clears what the killed one left (staging folder, lock file) and completes
    proc = _start(bracket, out)
    assert proc.wait(timeout=300) == 0, proc.stderr.read()
    assert _signature(out) == new
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_sigint_reports_the_interruption_and_keeps_the_old_outputs(bracket, references, tmp_path):
    old_dir, old, new, elapsed = references
    out = tmp_path / "out"
    shutil.copytree(old_dir, out)
    proc = _start(bracket, out)
    # once the work has begun (its staging folder exists): a Ctrl-C during Python's own start-up,
    # while jax loads, ends in Python's KeyboardInterrupt message before any output is touched
    deadline = time.perf_counter() + 120
    while not list(tmp_path.glob(".out.staging.*")) and time.perf_counter() < deadline and proc.poll() is None:
        time.sleep(0.02)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "error: interrupted" in err, err[-2000:]
    assert "Traceback" not in err and "Exception ignored" not in err
    assert _which(_signature(out), old, new) in ("old", "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_two_writers_of_one_folder_one_wins_the_other_is_told(bracket, references, tmp_path):
    _, _, new, _ = references
    out = tmp_path / "out"
    first = _start(bracket, out)
    time.sleep(0.2)
    second = _start(bracket, out)
    codes = (first.wait(timeout=300), second.wait(timeout=300))
    errors = first.stderr.read() + second.stderr.read()
    assert sorted(codes) == [0, 2], errors
    assert "is being written by sonda process" in errors
    assert _signature(out) == new


def test_a_write_that_runs_out_of_room_says_so_and_leaves_nothing(bracket, references, tmp_path):
    old_dir, old, _, _ = references
    out = tmp_path / "out"
    shutil.copytree(old_dir, out)

    proc = _start(bracket, out, small_files=True)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 2, err
    assert "cannot write" in err and "nothing was written" in err and "Traceback" not in err
    assert _signature(out) == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_unwritable_output_folder_is_refused_before_work(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == out else real_access(p, mode))
    with pytest.raises(InputError, match="not writable"):
        with atomic_directory(out):
            raise AssertionError("the block must not run")


# --------------------------------------------------------------------------- single-file outputs
def _readable(path: Path):
    """The file's content as a comparable value, or an AssertionError for a truncated or damaged file."""
    if path.suffix == ".json":
        doc = json.loads(path.read_text())
        return json.dumps({k: v for k, v in doc.items() if "tim" not in k}, sort_keys=True)
    if path.suffix in (".exr", ".hdr"):
        return irradiance.read_hdr(path).tobytes()
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, f"{path} is damaged"
    return image.tobytes()


def _light(tmp):
    return (["fitting", "light", str(DATA / "probes" / "grace.hdr"), "--mapping", "equirect", "--order", "3"],
            ["--order", "2"], [], lambda out: ["--out", str(out / "light.json")], ("light.json", "light.png"))


def _still(tmp):
    return (["render", "still", "--probe", str(DATA / "probes" / "grace.hdr"), "--mapping", "equirect",
             "--size", "96x72", "--ao", "16", "--cube-size", "32"], ["--albedo", "0.3"], [],
            lambda out: ["--out", str(out / "still.png"), "--hdr-out", str(out / "still.exr")],
            ("still.png", "still.exr"))


def _merge(tmp):
    old, new = tmp / "gamma.json", tmp / "dorf.json"
    irradiance.Response.gamma(2.2).save(old)
    irradiance.load_dorf()[80].save(new)
    return (["fitting", "merge", str(DATA / "memorial")], ["--response", str(old)], ["--response", str(new)],
            lambda out: ["--out", str(out / "merged.exr")], ("merged.exr",))


def _composite(tmp):
    return (["render", "composite", "--probe", str(DATA / "equirect" / "pedestrian_overpass_1k.hdr"),
             "--mapping", "equirect", "--view", "0,-15,60", "--size", "120x90", "--ao", "16", "--cube-size", "32"],
            ["--albedo", "0.3"], [],
            lambda out: ["--out", str(out / "comp.png"), "--hdr-out", str(out / "comp.exr")],
            ("comp.png", "comp.exr"))


SINGLE_FILE_COMMANDS = {"light": _light, "still": _still, "merge": _merge, "composite": _composite}


@pytest.mark.parametrize("command", sorted(SINGLE_FILE_COMMANDS))
def test_sigkill_never_leaves_a_truncated_file(command, tmp_path):
    """light, still, merge and composite write files that may sit in different folders: each is renamed
    into place whole, so a kill leaves every output the complete old or the complete new file."""
    (tmp_path / "inputs").mkdir()
    base, old_extra, new_extra, outs, names = SINGLE_FILE_COMMANDS[command](tmp_path / "inputs")
    env = dict(os.environ, SONDA_CACHE=str(tmp_path / "cache"))

    def run(out, extra, wait=True):
        proc = subprocess.Popen([sys.executable, "-m", *base, *extra, *outs(out), "--force"], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if wait:
            assert proc.wait(timeout=300) == 0, proc.stderr.read()
        return proc

    refs = {}
    for label, extra in (("old", old_extra), ("new", new_extra)):
        (tmp_path / label).mkdir()
        t0 = time.perf_counter()
        run(tmp_path / label, extra)
        refs[label] = ({n: _readable(tmp_path / label / n) for n in names}, time.perf_counter() - t0)
    assert all(refs["old"][0][n] != refs["new"][0][n] for n in names)
    for fraction in (0.6, 1.0):
        out = tmp_path / f"out{fraction}"
        shutil.copytree(tmp_path / "old", out)
        proc = run(out, new_extra, wait=False)
        time.sleep(fraction * refs["new"][1])
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        for n in names:
            got = _readable(out / n)
            assert got in (refs["old"][0][n], refs["new"][0][n]), f"{n} is neither the old nor the new file"
        visible = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
        assert visible == sorted(names)
    # (a killed writer may leave its hidden temporary, ".NAME.*.partial.EXT", beside the output)


def test_sigkill_during_demo_leaves_the_old_folder(tmp_path):
    """``render demo`` writes its 14 files through one staging folder: killed halfway (a few files
    staged), the output folder is byte for byte the old one, and nothing unhidden is left beside it."""
    env = dict(os.environ, SONDA_CACHE=str(tmp_path / "cache"))
    out = tmp_path / "demo"
    first = subprocess.run([sys.executable, "-m", "render", "demo", "--quick", "--out", str(out)], env=env,
                           capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr
    old = {p.name: p.read_bytes() for p in out.iterdir()}
    assert len(old) == 14
    proc = subprocess.Popen([sys.executable, "-m", "render", "demo", "--quick", "--size", "128x96", "--force",
                             "--out", str(out)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    staged = []
    while time.monotonic() < deadline and proc.poll() is None:
        staged = [f for d in tmp_path.glob(".demo.staging.*") for f in d.iterdir()]
        if len(staged) >= 3:
            break
        time.sleep(0.02)
    proc.kill()
    proc.wait(timeout=60)
    assert len(staged) >= 3, "the demo finished before it could be killed halfway"
    assert {p.name: p.read_bytes() for p in out.iterdir()} == old
    assert {p.name for p in tmp_path.iterdir() if not p.name.startswith(".")} <= {"cache", "demo"}


# --------------------------------------------------------------------------- real full and read-only disks
LISTING = ("import hashlib, json, os, sys; root = sys.argv[1]; print(json.dumps({os.path.relpath(os.path.join(d, f), "
           "root): hashlib.sha256(open(os.path.join(d, f), 'rb').read()).hexdigest() for d, _, fs in os.walk(root) "
           "for f in fs}))")


def _private_mounts() -> bool:
    """Whether this process may mount a tmpfs in a mount namespace of its own (root, or a container
    with CAP_SYS_ADMIN): the way to give a test a really full and a really read-only disk."""
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k none /mnt"],
                           capture_output=True) if shutil.which("unshare") else None
    return probe is not None and probe.returncode == 0


def _hashes(folder: Path, prefix: str) -> dict:
    import hashlib

    return {f"{prefix}/{p.relative_to(folder)}": hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_really_full_and_a_really_read_only_disk_say_so_and_leave_the_old_outputs(bracket, references,
                                                                                     tmp_path):
    """``calibrate`` onto a tmpfs with room for the old outputs and 64 KiB more (ENOSPC mid-write), then the
    same tmpfs remounted read-only (EROFS): exit status 2 with a clear message, no traceback, and the disk
    holds exactly the old outputs: no staging folder, no lock, no partial file. Without the right to mount
    (not root), the read-only disk is a folder without write permission and the full disk the file-size
    limit of ``test_a_write_that_runs_out_of_room_says_so_and_leaves_nothing``."""
    old_dir, _, _, _ = references
    old = _hashes(old_dir, "out")
    mnt, logs = tmp_path / "disk", tmp_path / "logs"
    mnt.mkdir()
    logs.mkdir()
    calibrate = (f"{sys.executable} -m fitting calibrate {bracket} --out {mnt}/out --force")
    if _private_mounts():
        room = sum(p.stat().st_size for p in old_dir.iterdir()) + (64 << 10)
        script = (f"mount -t tmpfs -o size={room} sonda-test {mnt} && cp -r {old_dir} {mnt}/out || exit 99\n"
                  f"{calibrate} 2> {logs}/full.err; echo $? > {logs}/full.rc\n"
                  f"{sys.executable} -c \"{LISTING}\" {mnt} > {logs}/full.json\n"
                  f"mount -o remount,ro {mnt} || exit 98\n"
                  f"{calibrate} 2> {logs}/ro.err; echo $? > {logs}/ro.rc\n"
                  f"{sys.executable} -c \"{LISTING}\" {mnt} > {logs}/ro.json\n")
        done = subprocess.run(["unshare", "-m", "sh", "-c", script], env=dict(os.environ, JAX_PLATFORMS="cpu"),
                              capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr
        cases = ("full", "ro")
    else:
        if os.geteuid() == 0:
            pytest.skip("root without the right to mount: no way to make a read-only disk here")
        shutil.copytree(old_dir, mnt / "out")
        mnt.chmod(0o555), (mnt / "out").chmod(0o555)
        try:
            proc = subprocess.run(calibrate.split(), env=dict(os.environ, JAX_PLATFORMS="cpu"),
                                  capture_output=True, text=True, timeout=600)
        finally:
            mnt.chmod(0o755), (mnt / "out").chmod(0o755)
        (logs / "ro.err").write_text(proc.stderr)
        (logs / "ro.rc").write_text(str(proc.returncode))
        (logs / "ro.json").write_text(json.dumps(_hashes(mnt / "out", "out")))
        cases = ("ro",)
    for case in cases:
        err = (logs / f"{case}.err").read_text()
        assert (logs / f"{case}.rc").read_text().strip() == "2", (case, err[-2000:])
        assert "Traceback" not in err and err.strip().startswith("error:"), (case, err[-2000:])
        expected = ("cannot write", "no space left") if case == "full" else ("not writable", "read-only")
        assert any(word in err.lower() for word in expected), (case, err)
        assert json.loads((logs / f"{case}.json").read_text()) == old, case


def test_an_interrupt_that_python_wrapped_is_still_an_interruption(capsys):
    """A KeyboardInterrupt raised in a class body's ``__set_name__`` reaches the command as a RuntimeError
    (Python wraps it; seen when Ctrl-C landed while equinox's modules loaded): it is reported as the
    interruption, status 130, while an ordinary RuntimeError still propagates."""
    import argparse

    from irradiance import _cli

    class Interrupting:
        def __set_name__(self, owner, name):
            raise KeyboardInterrupt

    def interrupted(args):
        type("Layer", (), {"field": Interrupting()})

    def broken(args):
        raise RuntimeError("a bug")

    assert _cli.run(argparse.Namespace(func=interrupted)) == 130
    assert capsys.readouterr().err == "error: interrupted\n"
    with pytest.raises(RuntimeError, match="a bug"):
        _cli.run(argparse.Namespace(func=broken))


@pytest.mark.parametrize("caught_by", ["module_main", "the command"])
def test_an_interrupt_that_went_through_exec_still_ends_with_status_130(tmp_path, caught_by):
    """CPython notes a KeyboardInterrupt that passes through ``exec`` of a string as unhandled even when
    it is caught, and after ``python -m`` ends the process by SIGINT (returncode -2) instead of the
    status reported: what one Ctrl-C in six did to ``calibrate`` while dataclasses and scipy's array-API
    shim were being created. The command, under ``python -m`` as a user runs it, ends with 130."""
    package = tmp_path / "interrupted_cmd"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "__main__.py").write_text("from irradiance._cli import module_main\nmodule_main('interrupted_cmd')\n")
    body = {"module_main": "    exec('raise KeyboardInterrupt')\n",
            "the command": ("    try:\n        exec('raise KeyboardInterrupt')\n    except KeyboardInterrupt:\n"
                            "        import sys\n        print('error: interrupted', file=sys.stderr)\n"
                            "        return 130\n")}[caught_by]
    (package / "cli.py").write_text("def main():\n" + body)
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(root)]))
    proc = subprocess.run([sys.executable, "-m", "interrupted_cmd"], capture_output=True, text=True, env=env,
                          cwd=tmp_path, timeout=60)
    assert (proc.returncode, proc.stderr) == (130, "error: interrupted\n")
