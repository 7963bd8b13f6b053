"""Memory and energy of model stages, as the field's benchmarks record them (optimum-benchmark,
Triton's Model Analyzer): each value with the source it was read from, or unavailable with the
reason.

Peak memory is read around a model stage's build and warm-up, one stage at a time: on a GPU
the CUDA caching allocator's peak (`torch.cuda.max_memory_allocated`) less what was allocated
before, on a CPU the growth of the process's peak resident set (`VmHWM`, reset through
`/proc/self/clear_refs` to the resident set and read at once as the base). Energy per run is a
counter read around a back-to-back block of runs (`profiler.harness.run_for`): NVML's board
energy on a GPU, the Jetson's INA3221 power rails through sysfs (sampled and integrated), RAPL
package energy on a CPU host where it is readable. Energy counts the whole device (its idle
power included) over the block, divided by the runs. Every read goes through a root directory
so tests can fake a machine.
"""

from __future__ import annotations

import contextlib
import glob
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch

from profiler.device import DeviceInfo, Unavailable, jetson_model, nvml_session

ENERGY_WINDOW_S = 1.0
"""Each energy block runs at least this long (NVML's and RAPL's counters move in ms steps)."""
ENERGY_MIN_RUNS = 3
RAIL_PERIOD_S = 0.01
"""How often the Jetson's rails are sampled (the INA3221 averages over ~1 ms)."""
_RAPL = "/sys/class/powercap"
_INA3221 = "/sys/bus/i2c/drivers/ina3221/*/hwmon/hwmon*"


@dataclass(frozen=True)
class Reading:
    """A value with its source, or None with the reason it is unavailable."""

    value: float | None
    source: str | None = None
    unavailable: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"value": self.value, "source": self.source, "unavailable": self.unavailable}


def _read(root: str | os.PathLike[str], path: str) -> str:
    return (Path(root) / path.lstrip("/")).read_text(encoding="utf-8", errors="replace")


def _status_kb(root: str | os.PathLike[str], key: str) -> int:
    for line in _read(root, "/proc/self/status").splitlines():
        if line.startswith(f"{key}:"):
            return int(line.split()[1])
    raise OSError(f"/proc/self/status has no {key}")


class PeakMemory:
    """`with PeakMemory(device): build and warm up one stage`; then `reading` holds its peak
    memory in bytes (see the module docstring)."""

    def __init__(self, device: DeviceInfo, *, root: str | os.PathLike[str] = "/") -> None:
        self.device, self.root = device, root
        self.reading = Reading(None, unavailable="not measured")
        self._base = 0
        self._why: str | None = None

    def __enter__(self) -> PeakMemory:
        if self.device.is_cuda:
            dev = torch.device(self.device.torch_device)
            torch.cuda.synchronize(dev)
            self._base = torch.cuda.memory_allocated(dev)
            torch.cuda.reset_peak_memory_stats(dev)
            return self
        try:
            (Path(self.root) / "proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS
            # The base is the reset peak itself: a VmRSS read before the reset misses what is
            # freed in between (a garbage collection), and the growth then reads as 0.
            self._base = _status_kb(self.root, "VmHWM") * 1024
        except (OSError, ValueError) as exc:
            self._why = f"cannot reset the peak resident set (/proc/self/clear_refs): {exc}"
        return self

    def __exit__(self, *_: object) -> None:
        if self.device.is_cuda:
            dev = torch.device(self.device.torch_device)
            torch.cuda.synchronize(dev)
            peak = torch.cuda.max_memory_allocated(dev) - self._base
            source = "torch.cuda.max_memory_allocated over build and warm-up, less allocated before"
            self.reading = Reading(float(peak), source)
            return
        if self._why is not None:
            self.reading = Reading(None, unavailable=self._why)
            return
        try:
            peak = _status_kb(self.root, "VmHWM") * 1024 - self._base
        except (OSError, ValueError) as exc:
            self.reading = Reading(None, unavailable=f"cannot read VmHWM: {exc}")
            return
        source = "peak resident set growth over build and warm-up (/proc/self/status VmHWM)"
        self.reading = Reading(float(max(peak, 0)), source)


class EnergyCounter(Protocol):
    """A cumulative energy reading in joules, and where it comes from."""

    source: str

    def joules(self) -> float: ...

    def close(self) -> None: ...


class _NvmlEnergy:
    def __init__(self, session: Any) -> None:
        self._session = session
        self.source = "NVML nvmlDeviceGetTotalEnergyConsumption (the GPU board)"
        self.joules()  # fails here, not mid-measurement, where the GPU cannot report it

    def joules(self) -> float:
        return float(self._session.call("nvmlDeviceGetTotalEnergyConsumption")) / 1e3

    def close(self) -> None:
        self._session.__exit__()


class _Rapl:
    """RAPL package domains (`intel-rapl:N`, also AMD's through the same powercap driver), the
    counter's wrap-around undone."""

    def __init__(self, root: str | os.PathLike[str], domains: list[Path]) -> None:
        self._domains = domains
        self._range = [int((d / "max_energy_range_uj").read_text()) for d in domains]
        names = [(d / "name").read_text().strip() for d in domains]
        self.source = f"RAPL powercap energy_uj ({', '.join(names)})"
        self._last = [self._raw(d) for d in domains]
        self._total = 0.0

    @staticmethod
    def _raw(domain: Path) -> int:
        return int((domain / "energy_uj").read_text())

    def joules(self) -> float:
        for i, d in enumerate(self._domains):
            now = self._raw(d)
            step = now - self._last[i]
            self._total += (step if step >= 0 else step + self._range[i]) / 1e6
            self._last[i] = now
        return self._total

    def close(self) -> None:
        return None


class _JetsonRails:
    """The Jetson's INA3221 rails: voltage (mV) times current (mA) of every labelled channel,
    sampled every RAIL_PERIOD_S by a thread and integrated (trapezoids)."""

    def __init__(self, channels: list[tuple[str, Path, Path]], period_s: float) -> None:
        self._channels = channels
        self.source = "Jetson INA3221 power rails, sysfs hwmon, summed: " + ", ".join(
            name for name, _, _ in channels
        )
        self._lock = threading.Lock()
        self._total = 0.0
        self._last = (time.monotonic(), self._watts())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, args=(period_s,), daemon=True)
        self._thread.start()

    def _watts(self) -> float:
        return sum(int(v.read_text()) * int(c.read_text()) / 1e6 for _, v, c in self._channels)

    def _sample(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            self._step()

    def _step(self) -> None:
        t, w = time.monotonic(), self._watts()
        with self._lock:
            t0, w0 = self._last
            self._total += (t - t0) * (w + w0) / 2
            self._last = (t, w)

    def joules(self) -> float:
        self._step()
        with self._lock:
            return self._total

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def _rail_channels(root: str | os.PathLike[str]) -> list[tuple[str, Path, Path]]:
    channels = []
    for hwmon in sorted(glob.glob(str(Path(root) / _INA3221.lstrip("/")))):
        for label in sorted(Path(hwmon).glob("in*_label")):
            n = label.name.removeprefix("in").removesuffix("_label")
            volts, amps = Path(hwmon) / f"in{n}_input", Path(hwmon) / f"curr{n}_input"
            name = label.read_text().strip()
            if name and name != "NC" and volts.is_file() and amps.is_file():
                channels.append((name, volts, amps))
    return channels


def energy_counter(
    device: DeviceInfo,
    *,
    root: str | os.PathLike[str] = "/",
    nvml: Any = None,
    cuda: Any = None,
    period_s: float = RAIL_PERIOD_S,
) -> tuple[EnergyCounter | None, str | None]:
    """The platform's energy counter, or None and why there is none: a Jetson's rails, NVML on
    another CUDA GPU, RAPL on a CPU host."""
    if jetson_model(root) is not None:
        try:
            channels = _rail_channels(root)
            if channels:
                return _JetsonRails(channels, period_s), None
            return None, f"no INA3221 rails under {_INA3221}"
        except (OSError, ValueError) as exc:
            return None, f"cannot read the INA3221 rails: {exc}"
    if device.is_cuda:
        session = nvml_session(device, nvml=nvml, cuda=cuda)
        try:
            session.__enter__()
        except Unavailable as exc:
            return None, str(exc)
        try:
            return _NvmlEnergy(session), None
        except Unavailable as exc:
            session.__exit__()
            return None, str(exc)
    domains = [
        Path(d)
        for d in sorted(glob.glob(str(Path(root) / _RAPL.lstrip("/") / "intel-rapl:*")))
        if d.count(":") == 1  # package domains; intel-rapl:N:M are their parts
    ]
    if not domains:
        return None, f"no RAPL package domain under {_RAPL}"
    try:
        return _Rapl(root, domains), None
    except (OSError, ValueError) as exc:
        return None, f"cannot read RAPL ({exc})"


@contextlib.contextmanager
def energy_meter(
    device: DeviceInfo, *, root: str | os.PathLike[str] = "/", **kwargs: Any
) -> Iterator[tuple[EnergyCounter | None, str | None]]:
    """`energy_counter` for the duration of the block (a Jetson's sampling thread stops after)."""
    counter, why = energy_counter(device, root=root, **kwargs)
    try:
        yield counter, why
    finally:
        if counter is not None:
            counter.close()


def energy_per_run(counter: EnergyCounter, block: Callable[[], tuple[int, int]]) -> dict[str, Any]:
    """Joules per run over `block` (which runs the stage and says (runs, elapsed ns))."""
    before = counter.joules()
    runs, elapsed_ns = block()
    used = counter.joules() - before
    return {
        "joules_per_run": used / runs if runs else None,
        "runs": runs,
        "window_s": round(elapsed_ns / 1e9, 4),
        "source": counter.source,
        "unavailable": None,
    }
