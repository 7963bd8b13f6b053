"""Peak memory and energy of model stages: every value with its source, or unavailable with the
reason, from faked machines (RAPL, a Jetson's INA3221 rails, NVML) and this one."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from profiler.device import DeviceInfo
from profiler.resources import PeakMemory, energy_counter, energy_meter, energy_per_run

CPU = DeviceInfo("cpu", "cpu", "cpu", False, "cpu", "a CPU", None, None, None)
GPU = DeviceInfo("cuda", "cuda", "cuda", False, "cuda:0", "NVIDIA X", None, "12.4", "550")


_GROWTH = """
import numpy as np
from profiler.device import DeviceInfo
from profiler.resources import PeakMemory
with PeakMemory(DeviceInfo("cpu", "cpu", "cpu", False, "cpu", "a CPU", None, None, None)) as peak:
    block = np.ones(64 << 20, dtype=np.uint8)  # 64 MiB, touched
    del block
print(peak.reading.value, peak.reading.source, peak.reading.unavailable, sep="|")
"""


def test_peak_resident_set_growth_is_read_on_this_machine() -> None:
    """In a fresh process: after the suite's earlier tests the allocator reuses resident
    memory they freed (the block then lands in the heap and the peak does not move)."""
    done = subprocess.run([sys.executable, "-c", _GROWTH], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    value, source, unavailable = done.stdout.strip().split("|")
    assert unavailable == "None" and "VmHWM" in source
    assert float(value) >= 60 << 20


def test_peak_memory_without_clear_refs_is_unavailable_with_the_reason(tmp_path: Path) -> None:
    (tmp_path / "proc/self").mkdir(parents=True)
    (tmp_path / "proc/self/status").write_text("VmHWM:\t 100 kB\nVmRSS:\t 90 kB\n")
    (tmp_path / "proc/self/clear_refs").mkdir()  # not writable as a file
    with PeakMemory(CPU, root=tmp_path) as peak:
        pass
    assert peak.reading.value is None and "clear_refs" in str(peak.reading.unavailable)


def _rapl(root: Path, energy_uj: int, max_uj: int = 1000) -> None:
    d = root / "sys/class/powercap/intel-rapl:0"
    d.mkdir(parents=True, exist_ok=True)
    (d / "name").write_text("package-0\n")
    (d / "max_energy_range_uj").write_text(f"{max_uj}\n")
    (d / "energy_uj").write_text(f"{energy_uj}\n")
    sub = root / "sys/class/powercap/intel-rapl:0:0"  # a part of the package: not added
    sub.mkdir(exist_ok=True)
    (sub / "name").write_text("core\n")


def test_rapl_energy_per_run_across_the_counter_wrapping(tmp_path: Path) -> None:
    _rapl(tmp_path, 900)
    counter, why = energy_counter(CPU, root=tmp_path)
    assert counter is not None and why is None and "package-0" in counter.source

    def block() -> tuple[int, int]:
        _rapl(tmp_path, 100)  # wrapped at 1000 uJ: 200 uJ used
        return 4, 2_000_000_000

    record = energy_per_run(counter, block)
    assert record["joules_per_run"] == pytest.approx(200e-6 / 4)
    assert record["runs"] == 4 and record["window_s"] == 2.0 and record["unavailable"] is None


def test_no_counter_says_why(tmp_path: Path) -> None:
    counter, why = energy_counter(CPU, root=tmp_path)
    assert counter is None and "no RAPL" in str(why)
    with energy_meter(CPU, root=tmp_path) as (counter, why):
        assert counter is None and why is not None


def _jetson(root: Path, channels: dict[str, tuple[int, int]]) -> None:
    (root / "proc/device-tree").mkdir(parents=True)
    (root / "proc/device-tree/model").write_text("NVIDIA Jetson AGX Orin Developer Kit\x00")
    hwmon = root / "sys/bus/i2c/drivers/ina3221/1-0040/hwmon/hwmon3"
    hwmon.mkdir(parents=True)
    for n, (name, (mv, ma)) in enumerate(channels.items(), start=1):
        (hwmon / f"in{n}_label").write_text(f"{name}\n")
        (hwmon / f"in{n}_input").write_text(f"{mv}\n")
        (hwmon / f"curr{n}_input").write_text(f"{ma}\n")


def test_jetson_rails_are_sampled_and_integrated(tmp_path: Path) -> None:
    # 5 V x 2 A + 1 V x 1 A = 11 W on the two labelled rails; NC is not a rail.
    _jetson(tmp_path, {"VDD_GPU_SOC": (5000, 2000), "VDD_CPU_CV": (1000, 1000), "NC": (9, 9)})
    with energy_meter(GPU, root=tmp_path, period_s=0.005) as (counter, why):
        assert counter is not None and why is None
        assert "VDD_GPU_SOC, VDD_CPU_CV" in counter.source and "NC" not in counter.source

        def block() -> tuple[int, int]:
            time.sleep(0.2)
            return 2, 200_000_000

        record = energy_per_run(counter, block)
    assert record["joules_per_run"] == pytest.approx(11 * 0.2 / 2, rel=0.2)


def test_a_jetson_without_rails_says_so(tmp_path: Path) -> None:
    _jetson(tmp_path, {})
    counter, why = energy_counter(GPU, root=tmp_path)
    assert counter is None and "INA3221" in str(why)


class FakeNvml:
    """pynvml's surface that NVML energy needs."""

    class NVMLError(Exception):
        pass

    def __init__(self, energy_mj: list[int] | None) -> None:
        self.energy_mj = energy_mj

    def nvmlInit(self) -> None:
        return None

    def nvmlShutdown(self) -> None:
        return None

    def nvmlDeviceGetHandleByIndex(self, index: int) -> str:
        return f"gpu{index}"

    def nvmlDeviceGetTotalEnergyConsumption(self, handle: str) -> int:
        if self.energy_mj is None:
            raise self.NVMLError("Not Supported")
        return self.energy_mj.pop(0)


class NoCuda:
    version = None

    def count(self) -> int:
        return 1

    def name(self, index: int) -> str:
        return "NVIDIA X"

    def uuid(self, index: int) -> str | None:
        return None


def test_nvml_energy_per_run(tmp_path: Path) -> None:
    nvml: Any = FakeNvml([1000, 1000, 4000])
    counter, _ = energy_counter(GPU, root=tmp_path, nvml=nvml, cuda=NoCuda())
    assert counter is not None and "NVML" in counter.source
    record = energy_per_run(counter, lambda: (3, 1_000_000_000))
    assert record["joules_per_run"] == pytest.approx(1.0)
    counter.close()


def test_a_gpu_that_cannot_count_energy_says_why(tmp_path: Path) -> None:
    counter, why = energy_counter(GPU, root=tmp_path, nvml=FakeNvml(None), cuda=NoCuda())
    assert counter is None and "Not Supported" in str(why)
