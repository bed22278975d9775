"""Shared GL fixtures: one headless EGL context per test session; every GL test checks
`ctx.error` before and after it runs, and skips (with the reason) only when no 4.3 context can
be made."""

from __future__ import annotations

import pytest

from export.files import UserError


@pytest.fixture(scope="session")
def _gl_session():
    from viewer.gl import create_context

    try:
        ctx = create_context(require=430)
    except UserError as error:
        pytest.skip(f"no OpenGL 4.3 context: {error}")
    yield ctx
    ctx.release()


@pytest.fixture
def gl_ctx(_gl_session):
    """The session's moderngl context, clean on entry and still error-free on exit."""
    ctx = _gl_session
    assert ctx.error == "GL_NO_ERROR", "a GL error was left over before this test"
    yield ctx
    assert ctx.error == "GL_NO_ERROR", "this test left a GL error"
