"""Device selection."""

from __future__ import annotations

import pytest
import torch

from evpr.core.errors import EvprError
from evpr.learning.model.device import amp_enabled, select_device


def test_cpu_and_auto(monkeypatch):
    assert select_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert select_device("auto") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert select_device("auto") == torch.device("cuda")
    assert select_device("AUTO").type == "cuda"


def test_cuda_requested_without_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(EvprError, match="CUDA is not available"):
        select_device("cuda")
    with pytest.raises(EvprError, match="unknown device"):
        select_device("tpu")


@pytest.mark.parametrize(
    "device, native, requested, expected",
    [
        ("cpu", False, True, False),  # emulated bf16 is slower: ignored
        ("cpu", False, "auto", False),
        ("cpu", True, True, True),
        ("cpu", True, "auto", True),  # AVX512_BF16 / AMX: on by default
        ("cpu", True, False, False),
        ("cuda", False, True, True),
        ("cuda", True, "auto", False),  # CUDA only when asked for
        ("cuda", False, False, False),
    ],
)
def test_amp(monkeypatch, device, native, requested, expected):
    import evpr.learning.model.device as D

    monkeypatch.setattr(D, "cpu_has_native_bf16", lambda: native)
    assert amp_enabled(torch.device(device), requested) is expected


@pytest.mark.parametrize("bad", ["on", 1, None, "true"])
def test_amp_bad_setting(bad):
    with pytest.raises(EvprError, match="amp="):
        amp_enabled(torch.device("cpu"), bad)


def test_native_bf16_probe_is_a_bool():
    from evpr.learning.model.device import cpu_has_native_bf16

    assert isinstance(cpu_has_native_bf16(), bool)
