import sys

import pytest
import torch

from train.perf import autocast, resolve_precision, tune_allocator


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt is Linux-only")
def test_allocator_tuning_applies_on_linux():
    # applied once per process, idempotent
    assert tune_allocator() is True
    assert tune_allocator() is True


def test_autocast_runs_matmuls_in_bf16_only_when_asked():
    a, b = torch.ones(4, 4), torch.ones(4, 4)
    with autocast("bf16", "cpu"):
        assert (a @ b).dtype == torch.bfloat16
    with autocast("fp32", torch.device("cpu")):
        assert (a @ b).dtype == torch.float32


@pytest.mark.parametrize("native", [True, False])
def test_auto_precision_is_bf16_only_where_the_cpu_multiplies_bf16(monkeypatch, native):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: native)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    assert resolve_precision("auto", "cpu") == ("bf16" if native else "fp32")
    assert resolve_precision("fp32", "cpu") == "fp32"  # an explicit choice is kept
    assert resolve_precision("bf16", "cpu") == "bf16"
    a = torch.ones(4, 4)
    with autocast("auto", "cpu"):
        assert (a @ a).dtype == (torch.bfloat16 if native else torch.float32)
