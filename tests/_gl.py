"""The one place render tests get an OpenGL context: headless EGL (Mesa llvmpipe works).

Import both fixtures into a test module: ``from _gl import gl_context, gl_module_context``
(pytest puts ``tests/`` on ``sys.path``). One context per module (``gl_module_context``);
``gl_context`` asserts that no GL error is pending before and after each test. The
module fixture releases the programs it compiled and the context.
"""

from __future__ import annotations

import pytest

from render.context import headless_context, release_programs


@pytest.fixture(scope="module")
def gl_module_context():
    ctx = headless_context()
    yield ctx
    release_programs(ctx)
    ctx.release()


@pytest.fixture
def gl_context(gl_module_context):
    ctx = gl_module_context
    # An in-process CLI run releases its own EGL context and leaves none current:
    # make the module's context current again for every test.
    ctx.__enter__()
    error = ctx.error  # reading the flag clears it: read it once
    assert error == "GL_NO_ERROR", f"a GL error was pending before the test: {error}"
    yield ctx
    error = ctx.error
    assert error == "GL_NO_ERROR", f"the test left a GL error pending: {error}"


@pytest.fixture(autouse=False)
def sonda_cache(tmp_path, monkeypatch):
    """Point the bake cache at a temporary folder."""
    folder = tmp_path / "cache"
    monkeypatch.setenv("SONDA_CACHE", str(folder))
    return folder
