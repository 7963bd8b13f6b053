"""Target devices and the environment a profile records.

`orin` and `h100` are device classes that run on CUDA; naming one records the class, so a
profile says which kind of machine its numbers describe.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
from collections.abc import Callable
from dataclasses import asdict, dataclass
from importlib import metadata
from typing import Any

import cv2
import torch

DEVICE_CLASSES = ("cpu", "cuda", "orin", "h100")
#: What the CUDA device name of a named class contains (e.g. "NVIDIA H100 80GB HBM3",
#: "Orin (nvgpu)").
CLASS_NAME_MARKERS = {"h100": "H100", "orin": "Orin"}


class DeviceError(ValueError):
    """A device that is unknown or not present on this machine."""


@dataclass(frozen=True)
class DeviceInfo:
    requested: str
    device_class: str
    torch_device: str
    name: str
    cuda: str | None
    driver: str | None
    #: For a named class (h100, orin): whether the device name says so; None otherwise.
    name_matches_class: bool | None = None

    @property
    def is_cuda(self) -> bool:
        return self.torch_device.startswith("cuda")

    @property
    def class_warning(self) -> str | None:
        """One line when the requested class does not match the device actually found."""
        if self.name_matches_class is not False:
            return None
        return (
            f"--device {self.requested}: {self.torch_device} is {self.name!r}, whose name does "
            f"not contain {CLASS_NAME_MARKERS[self.device_class]!r}; the profile will still "
            f"say class {self.device_class!r}"
        )

    def sync(self) -> Callable[[], None] | None:
        """What the harness calls before reading the clock (None: nothing to wait for)."""
        if not self.is_cuda:
            return None
        device = torch.device(self.torch_device)
        return lambda: torch.cuda.synchronize(device)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["class"] = out.pop("device_class")
        return out


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _driver_version() -> str | None:
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return None
    try:
        out = subprocess.run(
            [exe, "--query-gpu=driver_version", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip().splitlines()[0] if out.stdout.strip() else None


def resolve_device(spec: str) -> DeviceInfo:
    """`cpu`, `cuda`, `cuda:N`, `orin` or `h100` (the last three need CUDA)."""
    cls, _, index = spec.partition(":")
    if cls not in DEVICE_CLASSES or (index and (cls == "cpu" or not index.isdigit())):
        raise DeviceError(f"unknown device {spec!r} (use cpu, cuda, cuda:N, orin or h100)")
    if cls == "cpu":
        return DeviceInfo(spec, "cpu", "cpu", _cpu_model(), None, None)
    if not torch.cuda.is_available():
        raise DeviceError(f"device {spec!r} needs CUDA, and no CUDA device is available here")
    n = int(index or 0)
    if n >= torch.cuda.device_count():
        raise DeviceError(f"device {spec!r}: only {torch.cuda.device_count()} CUDA devices")
    name = torch.cuda.get_device_name(n)
    marker = CLASS_NAME_MARKERS.get(cls)
    return DeviceInfo(
        requested=spec,
        device_class=cls,
        torch_device=f"cuda:{n}",
        name=name,
        cuda=torch.version.cuda,
        driver=_driver_version(),
        name_matches_class=None if marker is None else marker.lower() in name.lower(),
    )


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def environment() -> dict[str, Any]:
    """Library versions and the host, recorded in every profile."""
    packages = ["torch", "torchvision", "effdet", "timm", "opencv-python-headless", "numpy"]
    return {
        "packages": {p: _version(p) for p in [*packages, "pyarrow", "pillow", "turbo-toolkit"]},
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "opencv_threads": cv2.getNumThreads(),
        "os": platform.platform(),
        "python": platform.python_version(),
        "cudnn": torch.backends.cudnn.version() if torch.cuda.is_available() else None,
    }
