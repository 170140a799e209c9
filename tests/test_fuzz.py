"""Every reader under mutation fuzzing (tests/fuzzing.py): a finite result or an InputError naming the file.

The suite runs ``SONDA_FUZZ_EXAMPLES`` examples per reader (default 25); the regression corpus in
``tests/data/fuzz_corpus/`` (inputs that once broke the contract) is replayed every time.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
import uuid
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings

from experiments import _fuzz
from fuzzing import mutations
from irradiance import InputError

CORPUS = Path(__file__).resolve().parent / "data" / "fuzz_corpus"
EXAMPLES = int(os.environ.get("SONDA_FUZZ_EXAMPLES", "25"))
WORK = Path(tempfile.mkdtemp(prefix="sonda-fuzz-"))
atexit.register(shutil.rmtree, WORK, ignore_errors=True)


#: name → (the reader's first seed: its real sample file, or sonda's output for a crop of one; suffix; reader)
READERS = {name: (lambda r=r: r.seeds(WORK)[0], r.suffix, r.call) for name, r in _fuzz.READERS.items()}
# slow decoders get fewer examples in the suite (RAW: rawpy's demosaic of a 4 MB DNG, ~0.3 s each)
SHARE = {"dng": 0.2, "jpeg_exif": 0.5, "ply": 0.5, "prior_npz": 0.5, "lighting_prior_npz": 0.5}


def _hold(reader, data: bytes, suffix: str) -> None:
    """The contract: the reader returns (its own checks pass) or raises InputError naming the file."""
    path = WORK / f"case-{uuid.uuid4().hex[:12]}{suffix}"
    path.write_bytes(data)
    try:
        reader(path)
    except InputError as err:
        assert path.name in str(err), f"the message does not name the file: {err}"
    finally:
        path.unlink(missing_ok=True)


def _fuzz_test(name):
    seed_of, suffix, reader = READERS[name]
    seed = Path(seed_of()).read_bytes()
    budget = max(3, int(EXAMPLES * SHARE.get(name, 1.0)))

    @settings(max_examples=budget, deadline=2000, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(mutations(seed))
    def run(data):
        _hold(reader, data, suffix)

    run()


@pytest.mark.parametrize("name", sorted(READERS))
def test_reader_under_mutation(name):
    _fuzz_test(name)


def _corpus():
    if not CORPUS.is_dir():
        return []
    return sorted(p for p in CORPUS.rglob("*") if p.is_file() and p.name != "README.md")


@pytest.mark.parametrize("case", _corpus(), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_fuzz_corpus_regressions(case, capfd):
    """Inputs that once escaped the contract: each raises InputError naming the file now, quickly, with
    no warning and nothing printed on the terminal on the way."""
    import warnings

    reader = READERS[case.parent.name][2]
    with warnings.catch_warnings(record=True) as warned, pytest.raises(InputError) as info:
        warnings.simplefilter("always")
        reader(case)
    assert case.name in str(info.value)
    assert [str(w.message) for w in warned] == []
    assert capfd.readouterr().err == ""


# --------------------------------------------------------------------------- command lines
def _options(parser, command):
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices[command]
    return sorted(s for a in sub._actions for s in a.option_strings if s.startswith("--") and s != "--help")


_VALUES = ["", "-1", "0", "nan", "inf", "1e400", "abc", "3x", "1,2", "999999999", "0.5,0.5,0.5",
           "/nonexistent/in.hdr", "/nonexistent/out", "dorf", "none", "auto", "emor", "64x48"]
# commands that only ever run on inputs that exist: with the paths above none of them can start a long job
CLI_COMMANDS = [("fitting", c) for c in ("calibrate", "merge", "light", "learn-prior", "learn-lighting-prior")] + \
               [("render", c) for c in ("still", "composite")]


@pytest.mark.parametrize("package,command", CLI_COMMANDS)
def test_command_line_under_random_arguments(package, command, capsys):
    """Any argument list ends in exit status 0, 1 or 2 with an ``error:`` line, never a traceback."""
    import importlib

    from hypothesis import strategies as st

    cli = importlib.import_module(f"{package}.cli")
    options = _options(cli.build_parser(), command)
    token = st.one_of(st.sampled_from(options), st.sampled_from(_VALUES), st.text(max_size=6))

    @settings(max_examples=max(10, EXAMPLES), deadline=2000, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(st.lists(token, max_size=8))
    def run(argv):
        try:
            code = cli.main([command, *argv])
        except SystemExit as exit_:  # argparse's own usage errors
            code = exit_.code
        out, err = capsys.readouterr()
        assert code in (0, 1, 2), (argv, code)
        assert "Traceback" not in err and "Traceback" not in out, (argv, err[-2000:])
        if code == 2:
            assert "error" in err, (argv, err[-500:])

    run()


# --------------------------------------------------------------------------- what libraries print
def test_libraw_lines_go_into_the_message_not_the_terminal(capfd):
    """A truncated DNG: LibRaw prints ``FILE: Unexpected end of file``; sonda's InputError says it instead."""
    seed = _fuzz.READERS["dng"].seeds(WORK)[1].read_bytes()   # the 48 × 64 cut of the real mosaic
    path = WORK / "truncated.dng"
    path.write_bytes(seed[:len(seed) - 1000])
    capfd.readouterr()
    with pytest.raises(InputError, match="Unexpected end of file") as info:
        _fuzz.load_one(path)
    assert "truncated.dng" in str(info.value)
    out, err = capfd.readouterr()
    assert (out, err) == ("", "")


def test_library_output_is_shared_by_threads_and_restores_the_terminal(capfd):
    """Descriptors are process-wide: blocks on several threads at once each get their own lines back,
    and once all have left, what is printed reaches the terminal again."""
    import threading

    from irradiance._capture import library_output

    said = {}
    barrier = threading.Barrier(4)

    def block(i):
        with library_output() as s:
            barrier.wait()
            os.write(2, f"line from block {i}\n".encode())
            barrier.wait()
        said[i] = s.text

    threads = [threading.Thread(target=block, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(4):
        assert f"line from block {i}" in said[i]
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "after\n"


# --------------------------------------------------------------------------- the long run's harness
def test_reliability_harness_records_a_crash_and_a_hang_and_goes_on(tmp_path, monkeypatch):
    """``python -m experiments reliability`` runs cases in workers: one that dies mid-case is that case's
    crash, one that stops answering is its hang; either way a new worker takes the next case."""
    from experiments import reliability

    monkeypatch.setattr(reliability, "HANG_S", 3.0)
    env = {"SONDA_FUZZ_SELFTEST": "1"}
    for name, outcome in (("_selftest_crash", "crash"), ("_selftest_hang", "hang")):
        tally = reliability.Tally(name)
        reliability.run_chunk(name, 0, 10, tally, tmp_path, tmp_path / "failures", env=env)
        assert dict(tally.counts) == {"ok": 9, outcome: 1}, (name, tally.counts)
        assert [(i, o) for i, o, _ in tally.violations] == [(5, outcome)]


def test_reliability_harness_runs_a_real_reader_reproducibly(tmp_path):
    """Case i of a reader is the same bytes whatever the chunking: two runs of 40 cases, one chunk of 40
    and two of 20, give the same outcomes; the PNG mutations reach past the CRC check (some decode)."""
    from experiments import reliability

    work = tmp_path / "seeds"
    work.mkdir()
    whole, halves = reliability.Tally("png8"), reliability.Tally("png8")
    reliability.run_chunk("png8", 0, 40, whole, work, tmp_path / "failures")
    reliability.run_chunk("png8", 0, 20, halves, work, tmp_path / "failures")
    reliability.run_chunk("png8", 20, 20, halves, work, tmp_path / "failures")
    assert sum(whole.counts.values()) == 40 and whole.counts == halves.counts
    assert not whole.violations


def test_a_nul_byte_in_an_argument_is_a_clear_error(capsys):
    """Found by the reliability run: ``--out $'\\x00'`` reached os.stat, whose ValueError was a traceback."""
    import fitting.cli

    code = fitting.cli.main(["calibrate", "data/memorial", "--out", "a\x00b"])
    err = capsys.readouterr().err
    assert code == 2 and "--out holds a NUL byte" in err and "Traceback" not in err
