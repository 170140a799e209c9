"""Atomic outputs: complete files or nothing, never an unasked overwrite."""

from __future__ import annotations

import os
import stat

import pytest

from irradiance import InputError, atomic_directory, atomic_output


def test_atomic_output_renames_a_complete_file_with_a_normal_mode(tmp_path):
    target = tmp_path / "out.txt"
    with atomic_output(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".txt"
        tmp.write_text("hello")
        assert not target.exists()  # nothing visible until the writer finishes
    assert target.read_text() == "hello"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_atomic_output_leaves_nothing_when_the_writer_fails(tmp_path):
    target = tmp_path / "out.exr"
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_output(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_atomic_output_refuses_to_overwrite_unless_asked(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(InputError, match="already exists; pass overwrite=True"):
        with atomic_output(target) as tmp:
            tmp.write_text("new")
    assert target.read_text() == "old"
    with atomic_output(target, overwrite=True) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"


def test_atomic_output_names_a_missing_folder(tmp_path):
    with pytest.raises(InputError, match="does not exist; create it first"):
        with atomic_output(tmp_path / "nowhere" / "out.txt"):
            pass


def test_atomic_directory_moves_everything_or_nothing(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(RuntimeError):
        with atomic_directory(out) as staging:
            (staging / "a.txt").write_text("a")
            raise RuntimeError("step 2 failed")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with atomic_directory(out) as staging:
        (staging / "a.txt").write_text("a")
        (staging / "b.txt").write_text("b")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "b.txt"]
    with pytest.raises(InputError, match="a.txt already exists; pass --force"):
        with atomic_directory(out) as staging:
            (staging / "a.txt").write_text("new")
    assert (out / "a.txt").read_text() == "a"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_atomic_output_removes_a_dead_writers_temporary_and_refuses_a_concurrent_one(tmp_path):
    from irradiance._atomic import folder_lock

    out = tmp_path / "radiance.exr"
    with atomic_output(out) as tmp:
        stale_name = tmp.name
        tmp.write_bytes(b"killed before its rename")
    (tmp_path / stale_name).write_bytes(b"left by a SIGKILL")            # a dead writer's temporary
    other = tmp_path / ".radiance.v2.abcdefgh.exr.partial.exr"            # another output's: kept
    other.write_bytes(b"someone else")
    with atomic_output(out, overwrite=True) as tmp:
        tmp.write_bytes(b"new")
    assert out.read_bytes() == b"new" and not (tmp_path / stale_name).exists() and other.exists()
    with folder_lock(out):                                                # another writer holds it
        with pytest.raises(InputError, match="is being written by sonda process"):
            with atomic_output(out, overwrite=True) as tmp:
                tmp.write_bytes(b"second")
    assert out.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, other.name])
