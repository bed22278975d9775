import sys

import pytest

from train.perf import tune_allocator


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt is Linux-only")
def test_allocator_tuning_applies_on_linux():
    # applied once per process, idempotent
    assert tune_allocator() is True
    assert tune_allocator() is True
