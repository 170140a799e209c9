"""The experiments runner and the quick stability run (issue 7).

``python -m experiments stability --quick`` is part of the test suite: it runs
in-process into a temporary folder, and no case may FAIL (NaN, a traceback
instead of a clear error, a wrong answer, a hang).
"""

from __future__ import annotations

import sys
import types

import pytest

from experiments import __main__ as runner
from experiments import _common, stability


def test_quick_stability_has_no_failure(tmp_path):
    result = stability.run(tmp_path, quick=True)
    md = (tmp_path / "stability.md").read_text()
    png = (tmp_path / "stability.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    failures = [(r[1], r[4]) for r in result.rows if r[3] == "FAIL"]
    assert failures == []
    outcomes = {r[3] for r in result.rows}
    assert outcomes <= {"ok", "clear-error"}
    # the report holds the table, the machine and the command that reproduces it
    assert "| group | case | expected behaviour | outcome | detail |" in md
    assert "python -m experiments stability --quick" in md
    assert "cpu:" in md and "jax:" in md
    # every quick case is a row of the table
    quick_cases = [c.name for c in stability.cases() if c.quick]
    assert [r[1] for r in result.rows] == quick_cases
    for name in quick_cases:
        assert f"| {name} |" in md.replace("\\|", "|")


def test_classify_outcomes():
    ok_case = stability.Case("c", "finite", "ok", lambda: None)
    err_case = stability.Case("c", "clear error", "error", lambda: None)
    from irradiance import InputError

    assert stability.classify(ok_case, "ok", ("fine", 0.1), 1)[0] == "ok"
    assert stability.classify(err_case, "ok", ("fine", 0.1), 1)[0] == "FAIL"  # accepted a bad input
    assert stability.classify(err_case, "raised", InputError("times must be positive"), 1)[:2] == (
        "clear-error", "InputError: times must be positive")
    assert stability.classify(ok_case, "raised", InputError("no"), 1)[0] == "FAIL"  # refused a valid input
    assert stability.classify(ok_case, "raised", stability.Fail("3 NaN"), 1) == ("FAIL", "3 NaN", None)
    try:
        raise ZeroDivisionError("division by zero")
    except ZeroDivisionError as exc:
        outcome, detail, _ = stability.classify(err_case, "raised", exc, 1)
    assert outcome == "FAIL" and detail.startswith("ZeroDivisionError: division by zero (at test_experiments.py:")
    assert stability.classify(ok_case, "hang", None, 2.5)[:2] == ("FAIL", "hang: no answer within 2.5 s")


def test_watchdog_reports_a_hang_and_moves_on():
    import threading

    release = threading.Event()
    status, value = _common.call_with_timeout(lambda: release.wait(5), 0.2)
    release.set()
    assert (status, value) == ("hang", None)
    assert _common.call_with_timeout(lambda: 41 + 1, 5) == ("ok", 42)
    status, exc = _common.call_with_timeout(lambda: 1 / 0, 5)
    assert status == "raised" and isinstance(exc, ZeroDivisionError)


def test_time_call_warms_up_and_takes_the_median():
    calls = []
    seconds, result = _common.time_call(lambda: calls.append(1) or len(calls), repeats=3, warmup=2)
    assert len(calls) == 5 and result == 5 and seconds >= 0


def test_markdown_table_formats_cells():
    table = _common.markdown_table(["a", "b"], [(1, 0.000123456), (None, "x|y"), (2.5, float("nan"))])
    assert table.splitlines() == ["| a | b |", "| --- | --- |", "| 1 | 1.23e-04 |", "| – | x\\|y |",
                                  "| 2.5 | NaN |"]


def test_runner_skips_missing_and_optional_modules(tmp_path, monkeypatch, capsys):
    # a registered experiment whose module does not exist yet is skipped with a note
    monkeypatch.setitem(runner.EXPERIMENTS, "not_written_yet", "placeholder")
    assert runner.run_one("not_written_yet", tmp_path, True) == "skipped"
    # an experiment that raises Skip (an optional dependency is absent) is skipped with its reason
    fake = types.ModuleType("experiments.fake_optional")

    def needs_mitsuba(out, *, quick=False):
        raise _common.Skip("mitsuba is not installed (pip install -e '.[experiments]')")

    fake.run = needs_mitsuba
    monkeypatch.setitem(sys.modules, "experiments.fake_optional", fake)
    assert runner.run_one("fake_optional", tmp_path, True) == "skipped"
    # one that fails is reported, and the run goes on
    broken = types.ModuleType("experiments.fake_broken")

    def boom(out, *, quick=False):
        raise RuntimeError("boom")

    broken.run = boom
    monkeypatch.setitem(sys.modules, "experiments.fake_broken", broken)
    assert runner.run_one("fake_broken", tmp_path, True) == "failed"
    out = capsys.readouterr().out
    assert "skip not_written_yet: experiments/not_written_yet.py does not exist yet" in out
    assert "skip fake_optional: mitsuba is not installed" in out
    assert "FAILED fake_broken" in out


def test_runner_rejects_an_unknown_experiment(capsys):
    with pytest.raises(SystemExit) as info:
        runner.main(["no_such_experiment"])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_every_registered_experiment_is_listed():
    assert list(runner.EXPERIMENTS) == ["response", "merge", "self_consistency", "lighting", "lighting_models", "lighting_prior", "ao",
                                        "render_targets", "texture_formats", "stability", "ground_truth",
                                        "materials", "response_prior",
                                        "learned_response", "response_limits", "reliability"]
