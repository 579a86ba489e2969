"""GL fixtures for the render tests, loaded by ``pytest_plugins = ["conftest_gl"]``.

``gl_error_check`` is autouse: it fails (errors) every test that used the ``gl``
context and left an OpenGL error behind (``ctx.error`` is read after each test).
"""

from __future__ import annotations

import pytest
from gl_fixture import PLAIN, SIZE

from runtime import GLContext, Renderer


@pytest.fixture(scope="module")
def gl():
    """A headless EGL context with a 320x240 frame, shared by the module's tests."""
    with GLContext(*SIZE) as g:
        yield g


@pytest.fixture(scope="module")
def renderer(gl):
    """A renderer without ground and shadows (clean silhouettes)."""
    with Renderer(gl, PLAIN) as r:
        yield r


@pytest.fixture(autouse=True)
def gl_error_check(request):
    """Fail the test when it leaves a pending OpenGL error."""
    yield
    if "gl" not in request.fixturenames:
        return
    g = request.getfixturevalue("gl")
    if g.ctx is None:
        return
    err = g.ctx.error
    if err != "GL_NO_ERROR":
        pytest.fail(f"test left an OpenGL error: {err}")
