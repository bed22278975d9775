"""Fixtures of the export tests."""

from __future__ import annotations

import pytest

from export.format.errors import UserError
from viewer.gl import create_context


@pytest.fixture(scope="module")
def opengl():
    """--points and the silhouette calibration render headless: skip, with the reason, without GL 4.3."""
    try:
        create_context(require=430).release()
    except UserError as error:
        pytest.skip(f"no OpenGL 4.3 context: {error}")
