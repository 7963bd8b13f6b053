"""Target devices: which precise kind of machine a profile describes, and the state it was in.

A profile's numbers hold for one kind of machine in one state, so the class is derived from
what the machine reports (the CUDA device name, NVML's PCI identity, the Jetson module model in
`/proc/device-tree/model`) by the tables below, never from what the user typed. `--device X` on
a machine that is not X is refused unless forced, and a forced profile says so.

Device classes: `orin-agx`, `orin-nx`, `orin-nano`, `h100-pcie`, `h100-sxm`, `h100-nvl`, `cuda`
(any other CUDA GPU) and `cpu`. The family names `orin` and `h100` accept any member and record
the precise class found. `cuda` accepts any CUDA device and also records the precise class.
"""

from __future__ import annotations

import contextlib
import functools
import glob
import os
import platform
import re
import shutil
import subprocess
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Protocol

JETSON_CLASSES = ("orin-agx", "orin-nx", "orin-nano")
H100_CLASSES = ("h100-pcie", "h100-sxm", "h100-nvl")
DEVICE_CLASSES = ("cpu", "cuda", *JETSON_CLASSES, *H100_CLASSES)
#: Family names a user may request; each resolves to the precise member found.
FAMILIES = {"orin": JETSON_CLASSES, "h100": H100_CLASSES}

#: Jetson module model (`/proc/device-tree/model`) -> class; the first match wins.
JETSON_MODELS = (
    (re.compile(r"\bAGX Orin\b", re.I), "orin-agx"),
    (re.compile(r"\bOrin NX\b", re.I), "orin-nx"),
    (re.compile(r"\bOrin Nano\b", re.I), "orin-nano"),
)
#: CUDA/NVML device name -> class; the first match wins. SXM5 boards report HBM3 memory
#: ("NVIDIA H100 80GB HBM3"); PCIe and NVL cards say so in their names.
GPU_NAMES = (
    (re.compile(r"\bH100\b.*\bNVL\b", re.I), "h100-nvl"),
    (re.compile(r"\bH100\b.*\bPCIe\b", re.I), "h100-pcie"),
    (re.compile(r"\bH100\b.*\b(SXM\d?|HBM3)\b", re.I), "h100-sxm"),
)
#: PCI device ids (NVML `pciDeviceId >> 16`) of H100 boards, for names the table misses.
H100_PCI_IDS = {0x2330: "h100-sxm", 0x2331: "h100-pcie", 0x2321: "h100-nvl"}
#: The CUDA name of a Jetson's integrated GPU ("Orin", "Orin (nvgpu)").
_JETSON_GPU = re.compile(r"\bOrin\b", re.I)


class DeviceError(ValueError):
    """A device that is unknown, not present, or not the kind of machine requested."""


def classify(cuda_name: str, *, jetson_model: str | None = None, pci_id: int | None = None) -> str:
    """The precise class of a CUDA device from what the machine reports (pure)."""
    if _JETSON_GPU.search(cuda_name):
        for pattern, cls in JETSON_MODELS:
            if jetson_model is not None and pattern.search(jetson_model):
                return cls
        return "cuda"
    for pattern, cls in GPU_NAMES:
        if pattern.search(cuda_name):
            return cls
    return H100_PCI_IDS.get(pci_id, "cuda") if pci_id is not None else "cuda"


def accepts(requested_class: str, found: str) -> bool:
    """Whether a request (a class, a family, or `cuda`) is satisfied by the class found."""
    if requested_class == "cuda":
        return found != "cpu"
    return found in FAMILIES.get(requested_class, (requested_class,))


class CudaProbe(Protocol):
    """The CUDA devices as torch sees them (injectable, so tests need no GPU)."""

    version: str | None

    def count(self) -> int: ...

    def name(self, index: int) -> str: ...

    def uuid(self, index: int) -> str | None: ...


class TorchCuda:
    """The real CUDA probe (imports torch on first use)."""

    @property
    def version(self) -> str | None:
        import torch

        return torch.version.cuda

    def count(self) -> int:
        import torch

        return torch.cuda.device_count() if torch.cuda.is_available() else 0

    def name(self, index: int) -> str:
        import torch

        return torch.cuda.get_device_name(index)

    def uuid(self, index: int) -> str | None:
        import torch

        uuid = getattr(torch.cuda.get_device_properties(index), "uuid", None)
        return None if uuid is None else f"GPU-{uuid}"


@dataclass(frozen=True)
class DeviceInfo:
    """Who the device is: recorded in the profile and its resume fingerprint."""

    requested: str
    #: The class the profile claims: the class found, or the requested one when forced.
    device_class: str
    #: The class derived from what the machine reports.
    detected_class: str
    forced: bool
    torch_device: str
    #: The raw CUDA device name (the CPU model for `cpu`).
    name: str
    #: `/proc/device-tree/model` (Jetson), else None.
    model: str | None
    cuda: str | None
    driver: str | None
    #: NVML's identity of the GPU (`{"name", "board_part_number", "pci_device_id"}`), or None.
    nvml: dict[str, Any] | None = None

    @property
    def is_cuda(self) -> bool:
        return self.torch_device.startswith("cuda")

    @property
    def class_warning(self) -> str | None:
        """One line when a forced request does not match the device actually found."""
        if not self.forced:
            return None
        return (
            f"--device {self.requested} forced on {self.torch_device} {self.name!r} (detected "
            f"class {self.detected_class!r}); the profile says class {self.device_class!r}, "
            "forced"
        )

    def sync(self) -> Callable[[], None] | None:
        """What the harness calls before reading the clock (None: nothing to wait for)."""
        if not self.is_cuda:
            return None
        import torch

        device = torch.device(self.torch_device)
        return lambda: torch.cuda.synchronize(device)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["class"] = out.pop("device_class")
        return out


def _read(root: str | os.PathLike[str], path: str) -> str:
    """A text file under `root` (the real machine at "/", a fake tree in tests)."""
    return (Path(root) / path.lstrip("/")).read_text(encoding="utf-8", errors="replace")


def jetson_model(root: str | os.PathLike[str] = "/") -> str | None:
    """The module model from the device tree (NUL-terminated), None when not a Jetson."""
    try:
        return _read(root, "/proc/device-tree/model").rstrip("\x00\n ") or None
    except OSError:
        return None


def cpu_model(root: str | os.PathLike[str] = "/") -> str:
    try:
        for line in _read(root, "/proc/cpuinfo").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_nvml() -> Any:
    """The NVML binding (nvidia-ml-py's `pynvml`), or None when it is not installed."""
    try:
        import pynvml  # type: ignore[import-not-found,unused-ignore]
    except ImportError:
        return None
    return pynvml


class _Unavailable(Exception):
    """A state field (or a whole source) that cannot be read; the message is the reason."""


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


class _Nvml:
    """An initialised NVML session on one GPU; every failure becomes an `_Unavailable`."""

    def __init__(self, module: Any, index: int, uuid: Callable[[], str | None]) -> None:
        self.module, self.index, self.uuid = module, index, uuid
        self.handle: Any = None

    def __enter__(self) -> _Nvml:
        if self.module is None:
            raise _Unavailable("no NVML binding (nvidia-ml-py is not installed)")
        try:
            self.module.nvmlInit()
        except self.module.NVMLError as exc:
            raise _Unavailable(f"no NVML: {exc} (not an NVIDIA driver machine)") from None
        try:
            self.handle = self._handle()
        except _Unavailable:
            self.__exit__()
            raise
        return self

    def __exit__(self, *_: object) -> None:
        with contextlib.suppress(self.module.NVMLError):
            self.module.nvmlShutdown()

    def _handle(self) -> Any:
        m = self.module
        uuid = self.uuid()  # torch's index need not be NVML's (CUDA_VISIBLE_DEVICES)
        if uuid is not None:
            try:
                return m.nvmlDeviceGetHandleByUUID(uuid)
            except m.NVMLError:
                pass  # e.g. a MIG instance's UUID: fall back to the index
        return self.call("nvmlDeviceGetHandleByIndex", self.index, device=False)

    def call(self, function: str, *args: Any, device: bool = True) -> Any:
        """`pynvml.<function>(handle, *args)`; an NVMLError becomes the field's reason."""
        try:
            fn = getattr(self.module, function)
            return fn(self.handle, *args) if device else fn(*args)
        except self.module.NVMLError as exc:
            raise _Unavailable(f"NVML {function}: {exc}") from None


Unavailable = _Unavailable
"""What `nvml_session` (and a state field) raises when it cannot read; the message says why."""


def nvml_session(device: DeviceInfo, *, nvml: Any = None, cuda: CudaProbe | None = None) -> _Nvml:
    """An NVML session on the device's GPU, to enter (`with`); `call(function, *args)` reads
    through it. Raises `Unavailable` with the reason on entry or per call."""
    index = int(device.torch_device.partition(":")[2] or 0)
    probe = cuda if cuda is not None else TorchCuda()
    return _Nvml(nvml if nvml is not None else load_nvml(), index, lambda: probe.uuid(index))


def _nvml_identity(nvml: _Nvml) -> dict[str, Any]:
    def optional(function: str) -> str | None:
        try:
            return _text(nvml.call(function))
        except _Unavailable:
            return None

    return {
        "name": optional("nvmlDeviceGetName"),
        "board_part_number": optional("nvmlDeviceGetBoardPartNumber"),
        "pci_device_id": int(nvml.call("nvmlDeviceGetPciInfo").pciDeviceId) >> 16,
    }


#: What an NVIDIA driver (or a Jetson's GPU, or WSL's GPU bridge) leaves in the file system:
#: without any of these, no CUDA device can exist, and saying so needs no torch.
NVIDIA_TRACES = (
    "/dev/nvidia[0-9]*",
    "/proc/driver/nvidia/gpus/*",
    "/dev/nvgpu",
    "/dev/nvhost-*",
    "/etc/nv_tegra_release",
    "/dev/dxg",
)


def nvidia_trace(root: str | os.PathLike[str] = "/") -> str | None:
    """The first NVIDIA_TRACES path present under `root`, or None (a CPU-only machine)."""
    for pattern in NVIDIA_TRACES:
        found = sorted(glob.glob(str(Path(root) / pattern.lstrip("/"))))
        if found:
            return found[0]
    return None


def check_device(
    requested: str, *, root: str | os.PathLike[str] = "/", traces: bool = True
) -> tuple[str, str]:
    """What can be said of a device spec without torch: (class or family, index); DeviceError
    when the spec is unknown, or (`traces`) names CUDA on a machine with no trace of an
    NVIDIA GPU."""
    cls, _, index = requested.partition(":")
    known = (*DEVICE_CLASSES, *FAMILIES)
    if cls not in known or (index and (cls == "cpu" or not index.isdigit())):
        raise DeviceError(
            f"unknown device {requested!r} (use cpu, cuda[:N], {', '.join(known[2:])}, "
            "optionally with :N)"
        )
    if traces and cls != "cpu" and nvidia_trace(root) is None:
        raise DeviceError(_no_cuda(requested) + " (no NVIDIA driver or device files)")
    return cls, index


def _no_cuda(requested: str) -> str:
    return f"device {requested!r} needs CUDA, and no CUDA device is available here"


def resolve_device(
    requested: str,
    force: bool = False,
    *,
    cuda: CudaProbe | None = None,
    nvml: Any = None,
    root: str | os.PathLike[str] = "/",
) -> DeviceInfo:
    """`cpu`, or `CLASS[:N]` with CLASS `cuda`, a precise class or a family (`orin`, `h100`).

    DeviceError when the spec is unknown, no such CUDA device exists, or the machine is not
    the class requested (unless `force`, which records the requested class as forced). `cuda`
    (default: torch's, after `check_device` found a trace of a GPU), `nvml` (default: pynvml
    if installed) and `root` are injectable.
    """
    cls, index = check_device(requested, root=root, traces=cuda is None)  # a probe is the machine
    if cls == "cpu":
        model = jetson_model(root)  # a CPU profile on a Jetson still says which module
        return DeviceInfo(requested, "cpu", "cpu", False, "cpu", cpu_model(root), model, None, None)
    probe = cuda if cuda is not None else TorchCuda()
    count = probe.count()
    if count == 0:
        raise DeviceError(_no_cuda(requested))
    n = int(index or 0)
    if n >= count:
        raise DeviceError(f"device {requested!r}: only {count} CUDA devices")
    name, model = probe.name(n), jetson_model(root)
    identity: dict[str, Any] | None = None
    driver: str | None = None
    try:
        with _Nvml(nvml if nvml is not None else load_nvml(), n, lambda: probe.uuid(n)) as session:
            identity = _nvml_identity(session)
            driver = _text(session.call("nvmlSystemGetDriverVersion", device=False))
    except _Unavailable:
        pass  # Jetsons have no NVML: the name and the device tree still classify them
    found = classify(
        name, jetson_model=model, pci_id=identity["pci_device_id"] if identity else None
    )
    matches = accepts(cls, found)
    if not matches and not force:
        raise DeviceError(
            f"--device {requested}: cuda:{n} is {name!r}"
            + (f" on {model!r}" if model else "")
            + f", class {found!r}, not {cls!r} (pass --force to profile it as {cls!r})"
        )
    return DeviceInfo(
        requested=requested,
        device_class=found if matches else cls,
        detected_class=found,
        forced=not matches,
        torch_device=f"cuda:{n}",
        name=name,
        model=model,
        cuda=probe.version,
        driver=driver,
        nvml=identity,
    )


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def environment() -> dict[str, Any]:
    """Library versions and the host, recorded in every profile."""
    import cv2
    import torch

    packages = ["torch", "torchvision", "effdet", "timm", "opencv-python-headless", "numpy"]
    return {
        "packages": {p: _version(p) for p in [*packages, "pyarrow", "pillow", "turbo-toolkit"]},
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "opencv_threads": cv2.getNumThreads(),
        "os": platform.platform(),
        "python": platform.python_version(),
        "cudnn": torch.backends.cudnn.version() if torch.cuda.is_available() else None,
    }


# --- Device state: what the machine was set to while it was measured ---------------------------

#: Jetson fields (null with a reason elsewhere).
JETSON_FIELDS = (
    "module_model",
    "l4t",
    "jetpack",
    "nvpmodel",
    "jetson_clocks",
    "gpu_freq_hz",
    "emc_freq_hz",
)
#: Fields any Linux host reports.
HOST_FIELDS = ("cpu_freq_khz", "temperatures_c")
#: NVIDIA GPU fields from NVML (serial- and UUID-free).
NVML_FIELDS = (
    "driver",
    "sm_clock_mhz",
    "sm_clock_max_mhz",
    "mem_clock_mhz",
    "mem_clock_max_mhz",
    "power_limit_w",
    "mig_mode",
    "ecc_mode",
    "gpu_temperature_c",
    "persistence_mode",
)
STATE_FIELDS = (*JETSON_FIELDS, *HOST_FIELDS, *NVML_FIELDS)
#: devfreq node names of Jetson integrated GPUs (JetPack 5 `17000000.ga10b`, 6 `17000000.gpu`).
_GPU_DEVFREQ = re.compile(r"\.(ga10b|gpu|gv11b|gp10b)$")
_DEVFREQ_FILES = ("cur_freq", "min_freq", "max_freq")
_EMC_RATE = "/sys/kernel/debug/bpmp/debug/clk/emc/rate"

#: Runs a tool (argv) and returns its stdout, or None when it is absent or fails.
ToolRunner = Callable[[Sequence[str]], str | None]


def run_tool(argv: Sequence[str]) -> str | None:
    exe = shutil.which(argv[0])
    if exe is None:
        return None
    try:
        out = subprocess.run(
            [exe, *argv[1:]], capture_output=True, text=True, timeout=10, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout


class _State:
    """Collects fields; a field that cannot be read is null and its reason is kept."""

    def __init__(self) -> None:
        self.values: dict[str, Any] = {}
        self.unavailable: dict[str, str] = {}

    def put(self, key: str, read: Callable[[], Any]) -> None:
        try:
            value = read()
        except _Unavailable as exc:
            value, reason = None, str(exc)
        except OSError as exc:
            value, reason = None, f"cannot read {exc.filename}: {exc.strerror or exc}"
        except (ValueError, IndexError, KeyError) as exc:
            value, reason = None, f"unexpected contents: {exc}"
        else:
            reason = "empty" if value is None else ""
        self.values[key] = value
        if value is None:
            self.unavailable[key] = reason

    def none(self, keys: Sequence[str], reason: str) -> None:
        for key in keys:
            self.values[key], self.unavailable[key] = None, reason

    def to_dict(self) -> dict[str, Any]:
        return {"values": self.values, "unavailable": self.unavailable}


def _int(root: str | os.PathLike[str], path: str) -> int:
    return int(_read(root, path).strip())


def _l4t(root: str | os.PathLike[str]) -> str:
    """ "# R36 (release), REVISION: 3.0, ..." -> "36.3.0"."""
    head = _read(root, "/etc/nv_tegra_release").splitlines()[0]
    match = re.search(r"R(\d+)\s*\(release\),\s*REVISION:\s*([\d.]+)", head)
    if match is None:
        raise ValueError(f"/etc/nv_tegra_release: {head!r}")
    return f"{match[1]}.{match[2]}"


def _jetpack(root: str | os.PathLike[str]) -> str:
    """The installed `nvidia-jetpack` package's version, from dpkg's status file."""
    for stanza in _read(root, "/var/lib/dpkg/status").split("\n\n"):
        fields = dict(
            line.split(": ", 1) for line in stanza.splitlines() if ": " in line and line[0] != " "
        )
        if fields.get("Package") == "nvidia-jetpack" and "installed" in fields.get("Status", ""):
            return fields["Version"]
    raise _Unavailable("nvidia-jetpack is not installed (dpkg)")


def _nvpmodel(root: str | os.PathLike[str], tool: ToolRunner) -> dict[str, Any]:
    """The power mode: `/var/lib/nvpmodel/status` named by `/etc/nvpmodel.conf`, else
    `nvpmodel -q`."""
    try:
        status = _read(root, "/var/lib/nvpmodel/status")
        conf = _read(root, "/etc/nvpmodel.conf")
    except OSError:
        out = tool(["nvpmodel", "-q"])
        match = re.search(r"NV Power Mode:\s*(\S+)\s+(\d+)", out or "")
        if match is None:
            raise _Unavailable(
                "no /var/lib/nvpmodel/status or /etc/nvpmodel.conf, and `nvpmodel -q` gave no mode"
            ) from None
        return {"id": int(match[2]), "name": match[1]}
    mode = int(re.search(r"pmode:\s*(\d+)", status)[1])  # type: ignore[index]
    names = dict(re.findall(r"<\s*POWER_MODEL\s+ID=(\d+)\s+NAME=(\S+?)\s*>", conf))
    return {"id": mode, "name": names.get(str(mode))}


def _gpu_devfreq(root: str | os.PathLike[str]) -> str:
    nodes = sorted(glob.glob(str(Path(root) / "sys/class/devfreq/*")))
    for node in nodes:
        if _GPU_DEVFREQ.search(node):
            return "/" + str(Path(node).relative_to(root))
    raise _Unavailable("no GPU devfreq node under /sys/class/devfreq")


def _freqs(root: str | os.PathLike[str], base: str, cur: str, lo: str, hi: str) -> dict[str, int]:
    return {k: _int(root, f"{base}/{f}") for k, f in (("cur", cur), ("min", lo), ("max", hi))}


def _cpufreq_policies(root: str | os.PathLike[str]) -> list[dict[str, Any]]:
    policies = []
    for node in sorted(glob.glob(str(Path(root) / "sys/devices/system/cpu/cpufreq/policy*"))):
        base = "/" + str(Path(node).relative_to(root))
        policy: dict[str, Any] = _freqs(
            root, base, "scaling_cur_freq", "scaling_min_freq", "scaling_max_freq"
        )
        policy["governor"] = _read(root, f"{base}/scaling_governor").strip()
        policies.append(policy)
    if not policies:
        raise _Unavailable("no cpufreq policies under /sys/devices/system/cpu/cpufreq")
    return policies


def _cpu_freq(policies: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-policy readings folded into one record (hosts may have a policy per CPU)."""
    return {
        "policies": len(policies),
        "cur_min": min(p["cur"] for p in policies),
        "cur_max": max(p["cur"] for p in policies),
        "scaling_min": min(p["min"] for p in policies),
        "scaling_max": max(p["max"] for p in policies),
        "governors": sorted({p["governor"] for p in policies}),
        #: Every policy's scaling minimum equals its maximum (clocks pinned, as jetson_clocks).
        "pinned": all(p["min"] == p["max"] for p in policies),
    }


def _temperatures(root: str | os.PathLike[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for node in sorted(glob.glob(str(Path(root) / "sys/class/thermal/thermal_zone*"))):
        base = "/" + str(Path(node).relative_to(root))
        try:
            kind, milli = _read(root, f"{base}/type").strip(), _int(root, f"{base}/temp")
        except (OSError, ValueError):
            continue  # a zone that is off or unreadable says nothing about the others
        out[kind if kind not in out else f"{kind}/{Path(node).name}"] = milli / 1000
    if not out:
        raise _Unavailable("no readable /sys/class/thermal/thermal_zone*")
    return out


def _jetson_clocks(gpu: dict[str, int] | None, cpu: dict[str, Any] | None) -> bool:
    """`jetson_clocks` pins every clock at its maximum: min == max for the GPU's devfreq and
    every CPU policy (its `--show` needs root; this reads the same settings)."""
    if gpu is None or cpu is None:
        raise _Unavailable("needs the GPU devfreq and cpufreq limits")
    return gpu["min"] == gpu["max"] and bool(cpu["pinned"])


def _mhz(nvml: _Nvml, function: str, clock: str) -> int:
    return int(nvml.call(function, getattr(nvml.module, clock)))


def _enabled(nvml: _Nvml, function: str) -> bool:
    """The current half of a (current, pending) NVML mode."""
    return bool(nvml.call(function)[0])


def _nvml_state(state: _State, nvml: _Nvml) -> None:
    m = nvml.module
    state.put("driver", lambda: _text(nvml.call("nvmlSystemGetDriverVersion", device=False)))
    for key, fn, clock in (
        ("sm_clock_mhz", "nvmlDeviceGetClockInfo", "NVML_CLOCK_SM"),
        ("sm_clock_max_mhz", "nvmlDeviceGetMaxClockInfo", "NVML_CLOCK_SM"),
        ("mem_clock_mhz", "nvmlDeviceGetClockInfo", "NVML_CLOCK_MEM"),
        ("mem_clock_max_mhz", "nvmlDeviceGetMaxClockInfo", "NVML_CLOCK_MEM"),
    ):
        state.put(key, functools.partial(_mhz, nvml, fn, clock))
    state.put("power_limit_w", lambda: nvml.call("nvmlDeviceGetEnforcedPowerLimit") / 1000)
    state.put("mig_mode", lambda: _enabled(nvml, "nvmlDeviceGetMigMode"))
    state.put("ecc_mode", lambda: _enabled(nvml, "nvmlDeviceGetEccMode"))
    state.put(
        "gpu_temperature_c",
        lambda: int(nvml.call("nvmlDeviceGetTemperature", m.NVML_TEMPERATURE_GPU)),
    )
    state.put("persistence_mode", lambda: bool(nvml.call("nvmlDeviceGetPersistenceMode")))


def device_state(
    device: DeviceInfo,
    *,
    root: str | os.PathLike[str] = "/",
    nvml: Any = None,
    tool: ToolRunner = run_tool,
    cuda: CudaProbe | None = None,
) -> dict[str, Any]:
    """`{"values": {field: value}, "unavailable": {field: reason}}` for every STATE_FIELDS
    field: a null value always has its reason. Call it at the start and end of a run (clocks
    and temperatures move); it is not part of the identity, so resuming still matches."""
    state = _State()
    model = jetson_model(root)
    state.put("cpu_freq_khz", lambda: _cpu_freq(_cpufreq_policies(root)))
    state.put("temperatures_c", lambda: _temperatures(root))
    if model is None:
        state.none(JETSON_FIELDS, "not a Jetson: no /proc/device-tree/model")
    else:
        state.put("module_model", lambda: model)
        state.put("l4t", lambda: _l4t(root))
        state.put("jetpack", lambda: _jetpack(root))
        state.put("nvpmodel", lambda: _nvpmodel(root, tool))
        state.put("gpu_freq_hz", lambda: _freqs(root, _gpu_devfreq(root), *_DEVFREQ_FILES))
        state.put("emc_freq_hz", lambda: _int(root, _EMC_RATE))
        gpu, cpu = state.values["gpu_freq_hz"], state.values["cpu_freq_khz"]
        state.put("jetson_clocks", lambda: _jetson_clocks(gpu, cpu))
    if not device.is_cuda:
        state.none(NVML_FIELDS, f"device is {device.torch_device}: no GPU state")
        return state.to_dict()
    index = int(device.torch_device.partition(":")[2] or 0)
    probe = cuda if cuda is not None else TorchCuda()
    try:
        module = nvml if nvml is not None else load_nvml()
        with _Nvml(module, index, lambda: probe.uuid(index)) as s:
            _nvml_state(state, s)
    except _Unavailable as exc:
        state.none(NVML_FIELDS, str(exc))
    return state.to_dict()
