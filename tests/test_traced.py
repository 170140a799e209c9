"""The trace cache (fitting._traced): exported programs on disk give the jitted results, byte for byte."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from fitting import _traced, lighting
from fitting.sh import to_device

ROOT = Path(__file__).resolve().parent.parent


def _problem():
    rng = np.random.default_rng(5)
    normals = rng.normal(size=(256, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    even = lighting._even_basis(normals, 2)
    sun = np.array([0.3, 0.8, -0.52])
    sun /= np.linalg.norm(sun)
    target = 0.5 + 2.0 * np.maximum(normals @ sun, 0.0)[:, None] * np.array([[1.0, 0.9, 0.8]])
    angles = np.array([[0.7, 2.5], [0.5, 0.5]])          # one light near the truth, one padded slot
    active = np.array([1.0, 0.0])
    return angles, active, normals, even, target


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("SONDA_CACHE", str(tmp_path))
    monkeypatch.setenv("SONDA_TRACE_CACHE", "1")
    monkeypatch.setattr(_traced, "_MEMORY", {})
    monkeypatch.setattr(_traced, "STATS", {"exported": 0, "loaded": 0, "fallback": 0})
    return tmp_path / "traced"


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_exported_refinement_equals_the_jitted_one_and_is_reused(cache_dir):
    with jax.enable_x64(True):
        args = [to_device(a) for a in _problem()]
        direct = lighting._refine_projected(*args)
        first = _traced.call(lighting._refine_projected, *args)
        again = _traced.call(lighting._refine_projected, *args)
    assert _traced.STATS == {"exported": 1, "loaded": 0, "fallback": 0}
    files = list(cache_dir.glob("_refine_projected-*.bin"))
    assert len(files) == 1 and files[0].stat().st_size > 1000
    for a, b, c in zip(_leaves(direct), _leaves(first), _leaves(again)):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    assert bool(np.asarray(first[1]))                       # converged: a real solve, not a stub
    # compiled without LLVM's passes, jitted or exported alike (quick_jit), and still the same bytes
    assert _traced._OPTIONS[_traced._name(lighting._refine_projected)] == {"xla_backend_optimization_level": 0}
    # a new shape is a new program
    with jax.enable_x64(True):
        bigger = _problem()
        _traced.call(lighting._refine_projected, *[to_device(a) for a in
                                                   (bigger[0], bigger[1], np.tile(bigger[2], (2, 1)),
                                                    np.tile(bigger[3], (2, 1)), np.tile(bigger[4], (2, 1)))])
    assert _traced.STATS["exported"] == 2 and len(list(cache_dir.glob("*.bin"))) == 2


def test_a_fresh_process_loads_instead_of_tracing(cache_dir):
    """The second process finds the program on disk: it loads it and exports nothing, with the same bytes."""
    script = (
        "import json, sys, numpy as np, jax\n"
        f"sys.path.insert(0, {str(ROOT / 'tests')!r})\n"
        "from test_traced import _problem\n"
        "from fitting import _traced, lighting\n"
        "from fitting.sh import to_device\n"
        "with jax.enable_x64(True):\n"
        "    out = _traced.call(lighting._refine_projected, *[to_device(a) for a in _problem()])\n"
        "    angles = np.asarray(out[0][0])\n"
        "print(json.dumps({'stats': _traced.STATS, 'angles': angles.tobytes().hex()}))\n"
    )
    env = dict(os.environ, SONDA_CACHE=str(cache_dir.parent), SONDA_TRACE_CACHE="1")
    runs = [json.loads(subprocess.run([sys.executable, "-c", script], env=env, cwd=ROOT, capture_output=True,
                                      text=True, check=True).stdout.strip().splitlines()[-1]) for _ in range(2)]
    assert runs[0]["stats"] == {"exported": 1, "loaded": 0, "fallback": 0}
    assert runs[1]["stats"] == {"exported": 0, "loaded": 1, "fallback": 0}
    assert runs[0]["angles"] == runs[1]["angles"]


def test_a_damaged_file_is_replaced_and_the_switch_turns_it_off(cache_dir, monkeypatch):
    with jax.enable_x64(True):
        args = [to_device(a) for a in _problem()]
        want = _leaves(lighting._refine_projected(*args))
        _traced.call(lighting._refine_projected, *args)
        (path,) = cache_dir.glob("*.bin")
        path.write_bytes(b"not a program")
        monkeypatch.setattr(_traced, "_MEMORY", {})
        got = _leaves(_traced.call(lighting._refine_projected, *args))
        assert _traced.STATS["exported"] == 2 and path.stat().st_size > 1000    # exported again, rewritten
        for a, b in zip(want, got):
            np.testing.assert_array_equal(a, b)
        monkeypatch.setenv("SONDA_TRACE_CACHE", "0")
        monkeypatch.setattr(_traced, "_MEMORY", {})
        before = dict(_traced.STATS)
        off = _leaves(_traced.call(lighting._refine_projected, *args))
        assert _traced.STATS == before                       # the plain jitted call
        for a, b in zip(want, off):
            np.testing.assert_array_equal(a, b)
    assert not list(cache_dir.glob(".tmp-*"))


@pytest.mark.parametrize("nonnegative", [False, True])
def test_sg_refinement_goes_through_the_trace_cache(cache_dir, monkeypatch, nonnegative):
    """fitting._sg.fit_lobes refines through the trace cache (one exported program per lobe bucket: tracing
    one took 0.7–0.9 s in every new process) and fits the same bytes as with the cache off."""
    from fitting import _sg
    from fitting.lighting import normal_grid

    normals = normal_grid(32, 16)
    sun, sky = np.array([0.6, 0.5, -0.62]), np.array([-0.2, 0.95, 0.24])
    sun, sky = sun / np.linalg.norm(sun), sky / np.linalg.norm(sky)
    target = (_sg.exact_irradiance(normals @ sun, 30.0)[:, None] * np.array([5.0, 4.5, 4.0])
              + _sg.exact_irradiance(normals @ sky, 1.5)[:, None] * np.array([0.3, 0.4, 0.6]))
    cached = _sg.fit_lobes(normals, target, 3, nonnegative=nonnegative)
    assert _traced.STATS["exported"] == 2 and _traced.STATS["fallback"] == 0    # buckets of 2 and 4 lobes
    name = "_refine_nonnegative_lobes" if nonnegative else "_refine_lobes"
    assert len(list(cache_dir.glob(f"{name}-*.bin"))) == 2
    monkeypatch.setenv("SONDA_TRACE_CACHE", "0")
    plain = _sg.fit_lobes(normals, target, 3, nonnegative=nonnegative)
    assert len(cached) == 3 and cached[1][3]                  # converged fits, not stubs
    for a, b in zip(cached, plain):
        for x, y in zip(a[:3], b[:3]):
            np.testing.assert_array_equal(x, y)
        assert a[3:] == b[3:]
