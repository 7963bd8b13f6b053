"""Named device classes are checked against the CUDA device actually found."""

from __future__ import annotations

import pytest
import torch

from profiler import device as device_module
from profiler.device import resolve_device


@pytest.fixture
def fake_cuda(monkeypatch: pytest.MonkeyPatch):
    def install(name: str) -> None:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
        monkeypatch.setattr(torch.cuda, "get_device_name", lambda _n=0: name)
        monkeypatch.setattr(device_module, "_driver_version", lambda: "570.1")

    return install


@pytest.mark.parametrize(
    ("spec", "name", "matches"),
    [
        ("h100", "NVIDIA H100 80GB HBM3", True),
        ("h100", "NVIDIA A100-SXM4-80GB", False),
        ("h100", "NVIDIA H200", False),
        ("orin", "Orin", True),
        ("orin", "NVIDIA H100 PCIe", False),
        ("cuda", "NVIDIA A100-SXM4-80GB", None),
        ("cuda:0", "anything", None),
    ],
)
def test_named_classes_check_the_device_name(fake_cuda, spec, name, matches) -> None:
    fake_cuda(name)
    info = resolve_device(spec)
    assert info.torch_device == "cuda:0" and info.name == name
    assert info.name_matches_class is matches
    assert info.to_dict()["name_matches_class"] is matches
    if matches is False:
        warning = info.class_warning
        assert warning is not None and "\n" not in warning
        assert name in warning and ("'H100'" in warning or "'Orin'" in warning)
    else:
        assert info.class_warning is None


def test_cpu_has_no_class_to_check() -> None:
    info = resolve_device("cpu")
    assert info.name_matches_class is None and info.class_warning is None
