"""Every reader under mutation fuzzing (tests/fuzzing.py): a finite result or an InputError naming the file.

The suite runs ``SONDA_FUZZ_EXAMPLES`` examples per reader (default 25); the regression corpus in
``tests/data/fuzz_corpus/`` (inputs that once broke the contract) is replayed every time.
"""

from __future__ import annotations

import os
import tempfile
import uuid
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

import fitting
import irradiance
from fuzzing import mutations
from irradiance import InputError

DATA = Path(__file__).resolve().parents[1] / "data"
CORPUS = Path(__file__).resolve().parent / "data" / "fuzz_corpus"
EXAMPLES = int(os.environ.get("SONDA_FUZZ_EXAMPLES", "25"))
WORK = Path(tempfile.mkdtemp(prefix="sonda-fuzz-"))


def _real_crop(size=24):
    return irradiance.read_hdr(DATA / "probes" / "pisa.hdr")[:size, :size * 2]


def _derived(name: str, make) -> Path:
    """A seed in another format made from a real file (the crop of a real probe or exposure)."""
    path = WORK / name
    if not path.exists():
        make(path)
    return path


def _seed_pfm():
    return _derived("seed.pfm", lambda p: irradiance.write_hdr(p, _real_crop()))


def _seed_tif():
    return _derived("seed.tif", lambda p: irradiance.write_hdr(p, _real_crop()))


def _seed_exr_float():
    return _derived("seed_float.exr", lambda p: irradiance.write_hdr(p, _real_crop(), pixel_type="float"))


def _seed_png16():
    def make(p):
        codes = cv2.imread(str(DATA / "memorial" / "memorial0068.png"), cv2.IMREAD_UNCHANGED)[:48, :64]
        assert cv2.imwrite(str(p), codes.astype(np.uint16) * 257)
    return _derived("seed16.png", make)


def _seed_response():
    return _derived("response.json", lambda p: irradiance.load_dorf()[7].save(p))


def _check_image(a):
    a = np.asarray(a)
    assert a.ndim == 3 and np.all(np.isfinite(a))


def _read_hdr(p):
    _check_image(irradiance.read_hdr(p))


def _load_one(p):
    stack = irradiance.load_stack([p], times=[1.0])
    assert stack.images.shape[0] == 1


def _load_raw(p):
    stack = irradiance.load_stack([p], times=[1.0])
    assert np.all(np.isfinite(stack.images))


def _response(p):
    r = irradiance.Response.load(p)
    assert np.all(np.isfinite(r.log_exposure))


def _times(p):
    values = irradiance.loading.read_times_file(p)
    assert all(np.isfinite(v) and v > 0 for v in values)


def _mesh(p):
    from render.mesh import load_mesh

    m = load_mesh(p)
    assert np.all(np.isfinite(m.positions)) and np.all(np.isfinite(m.normals)) and len(m.faces) > 0


def _prior(p):
    prior = fitting.ResponsePrior.load(p)
    assert np.all(np.isfinite(prior.mean))


# name: (seed path factory, suffix, reader)
READERS = {
    "rgbe": (lambda: DATA / "probes" / "pisa.hdr", ".hdr", _read_hdr),
    "exr_half": (lambda: DATA / "exr" / "Single_Channel.exr", ".exr", _read_hdr),
    "exr_float": (_seed_exr_float, ".exr", _read_hdr),
    "pfm": (_seed_pfm, ".pfm", _read_hdr),
    "tiff_float": (_seed_tif, ".tif", _read_hdr),
    "png8": (lambda: DATA / "memorial" / "memorial0068.png", ".png", _load_one),
    "png16": (_seed_png16, ".png", _load_one),
    "jpeg_exif": (lambda: DATA / "ldr_brackets" / "stlouis_arch" / "StLouisArchMultExpEV-4.72.jpeg", ".jpeg",
                  _load_one),
    "dng": (lambda: DATA / "raw" / "colorchart.dng", ".dng", _load_raw),
    "response_json": (_seed_response, ".json", _response),
    "times_csv": (lambda: DATA / "memorial" / "exposures.csv", ".csv", _times),
    "times_txt": (lambda: DATA / "memorial" / "shutter_times.txt", ".txt", _times),
    "obj": (lambda: DATA / "meshes" / "teapot.obj", ".obj", _mesh),
    "ply": (lambda: DATA / "meshes" / "bun_zipper_res2.ply", ".ply", _mesh),
    "prior_npz": (lambda: Path(fitting._prior.BUNDLED), ".npz", _prior),
}
# slow decoders get fewer examples in the suite (RAW: rawpy's demosaic of a 4 MB DNG, ~0.3 s each)
SHARE = {"dng": 0.2, "jpeg_exif": 0.5, "ply": 0.5, "prior_npz": 0.5}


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
def test_fuzz_corpus_regressions(case):
    """Inputs that once escaped the contract: each raises InputError naming the file now."""
    reader = READERS[case.parent.name][2]
    with pytest.raises(InputError) as info:
        reader(case)
    assert case.name in str(info.value)


# --------------------------------------------------------------------------- command lines
def _options(parser, command):
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices[command]
    return sorted(s for a in sub._actions for s in a.option_strings if s.startswith("--") and s != "--help")


_VALUES = ["", "-1", "0", "nan", "inf", "1e400", "abc", "3x", "1,2", "999999999", "0.5,0.5,0.5",
           "/nonexistent/in.hdr", "/nonexistent/out", "dorf", "none", "auto", "emor", "64x48"]
# commands that only ever run on inputs that exist: with the paths above none of them can start a long job
CLI_COMMANDS = [("fitting", c) for c in ("calibrate", "merge", "light", "learn-prior")] + \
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
