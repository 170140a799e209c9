"""The same inputs give the same output bytes across runs and thread counts (#15).

Real processes: ``calibrate`` (response.json apart from its timing fields, radiance.exr, and the
curve) and the ``composite`` that once failed one run in six ("the Huber plane-albedo fit did not
converge"), each run with the assembly's thread pool (SONDA_THREADS=2) and with one thread
(SONDA_THREADS=1, XLA on one core), with a cold and a warm AO cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / "data"
ONE_THREAD = {"SONDA_THREADS": "1", "OMP_NUM_THREADS": "1",
              "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}


def _run(args, env_extra, cwd):
    env = dict(os.environ, **env_extra)
    proc = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=600,
                          env=env, cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _without_timings(doc):
    if isinstance(doc, dict):
        return {k: _without_timings(v) for k, v in doc.items() if not ("time" in k.lower() or "timing" in k.lower())}
    if isinstance(doc, list):
        return [_without_timings(v) for v in doc]
    return doc


@pytest.fixture(scope="module")
def small_bracket(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bracket")
    names = [f"memorial00{61 + i}.png" for i in (5, 7, 9, 11)]
    for n in names:
        shutil.copy(DATA / "memorial" / n, folder / n)
    (folder / "times.csv").write_text("file,time\n" + "".join(
        f"{n},{2.0 ** (5 - (int(n[8:12]) - 61))}\n" for n in names))
    return folder


def test_calibrate_gives_the_same_bytes_across_runs_and_thread_counts(small_bracket, tmp_path):
    outs = []
    for k, extra in enumerate(({}, {}, ONE_THREAD)):
        out = tmp_path / f"run{k}"
        _run(["fitting", "calibrate", str(small_bracket), "--out", str(out), "--prior", "dorf"], extra, tmp_path)
        doc = json.loads((out / "response.json").read_text())
        outs.append((json.dumps(_without_timings(doc), sort_keys=True), _digest(out / "radiance.exr"),
                     np.asarray(doc["g"]).tobytes()))
    assert outs[0] == outs[1], "two identical runs differ"
    assert outs[0] == outs[2], "one thread and the thread pool differ"


def test_composite_converges_and_gives_the_same_bytes_every_run(tmp_path):
    args = ["render", "composite", "--probe", str(DATA / "equirect" / "pedestrian_overpass_1k.hdr"),
            "--mapping", "equirect", "--view", "0,-15,60", "--size", "160x120",
            "--mesh", str(DATA / "meshes" / "bun_zipper_res2.ply"), "--ao", "32", "--cube-size", "64"]
    digests = []
    for k, extra in enumerate(({}, {}, ONE_THREAD)):
        cache = {"SONDA_CACHE": str(tmp_path / ("cache" if k else "cold"))}  # run 0 bakes, the others load
        png, exr = tmp_path / f"c{k}.png", tmp_path / f"c{k}.exr"
        proc = _run([*args, "--out", str(png), "--hdr-out", str(exr)], {**extra, **cache}, tmp_path)
        assert "plane albedo" in proc.stdout
        digests.append((_digest(png), _digest(exr)))
    assert digests[0] == digests[1] == digests[2]
