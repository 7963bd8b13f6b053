"""Device classes come from what the machine reports; a wrong --device is refused unless
forced; the device state records every field or the reason it could not."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from profiler.device import (
    DEVICE_CLASSES,
    STATE_FIELDS,
    DeviceError,
    accepts,
    classify,
    device_state,
    resolve_device,
)

AGX = "NVIDIA Jetson AGX Orin Developer Kit"
NX = "NVIDIA Jetson Orin NX Engineering Reference Developer Kit"
NANO = "NVIDIA Jetson Orin Nano Developer Kit"


@pytest.mark.parametrize(
    ("name", "model", "pci_id", "cls"),
    [
        ("NVIDIA H100 80GB HBM3", None, None, "h100-sxm"),
        ("NVIDIA H100 80GB HBM3 MIG 1g.10gb", None, None, "h100-sxm"),
        ("NVIDIA H100 SXM5 64GB", None, None, "h100-sxm"),
        ("NVIDIA H100 PCIe", None, None, "h100-pcie"),
        ("NVIDIA H100 NVL", None, None, "h100-nvl"),
        ("NVIDIA H100", None, 0x2331, "h100-pcie"),  # the PCI id settles a bare name
        ("NVIDIA H100", None, None, "cuda"),
        ("NVIDIA H200", None, None, "cuda"),
        ("NVIDIA GH200 480GB", None, None, "cuda"),
        ("NVIDIA A100-SXM4-80GB", None, 0x20B2, "cuda"),
        ("Orin", AGX, None, "orin-agx"),
        ("Orin (nvgpu)", "Jetson AGX Orin", None, "orin-agx"),
        ("Orin", NX, None, "orin-nx"),
        ("Orin", NANO, None, "orin-nano"),
        ("Orin", "NVIDIA Jetson Orin Nano Super Developer Kit", None, "orin-nano"),
        ("Orin", None, None, "cuda"),  # which Orin cannot be told without the device tree
    ],
)
def test_classification_is_a_function_of_what_the_machine_reports(name, model, pci_id, cls):
    assert classify(name, jetson_model=model, pci_id=pci_id) == cls
    assert cls in DEVICE_CLASSES


def test_families_accept_their_members_only() -> None:
    assert accepts("orin", "orin-nx") and accepts("h100", "h100-nvl")
    assert not accepts("orin", "h100-sxm") and not accepts("h100", "cuda")
    assert accepts("cuda", "h100-pcie") and accepts("h100-pcie", "h100-pcie")
    assert not accepts("h100-pcie", "h100-sxm")


@dataclass
class FakeCuda:
    names: tuple[str, ...]
    version: str | None = "12.8"

    def count(self) -> int:
        return len(self.names)

    def name(self, index: int) -> str:
        return self.names[index]

    def uuid(self, index: int) -> str | None:
        return f"GPU-{index}"


class NVMLError(Exception):
    def __init__(self, message: str = "Not Supported") -> None:
        super().__init__(message)


def fake_nvml(*, fail: tuple[str, ...] = (), init_error: bool = False, pci: int = 0x2330) -> Any:
    """A pynvml stand-in: answers every query, or raises NVMLError for those in `fail`."""

    def answer(function: str, value: Any):
        def call(*_args: Any) -> Any:
            if function in fail:
                raise NVMLError()
            return value

        return call

    def init() -> None:
        if init_error:
            raise NVMLError("Driver Not Loaded")

    answers = {
        "nvmlShutdown": None,
        "nvmlDeviceGetHandleByUUID": "handle",
        "nvmlDeviceGetHandleByIndex": "handle",
        "nvmlDeviceGetName": b"NVIDIA H100 80GB HBM3",
        "nvmlDeviceGetBoardPartNumber": "692-2G520-0200-000",
        "nvmlDeviceGetPciInfo": SimpleNamespace(pciDeviceId=(pci << 16) | 0x10DE),
        "nvmlSystemGetDriverVersion": "570.124.06",
        "nvmlDeviceGetClockInfo": 1980,
        "nvmlDeviceGetMaxClockInfo": 1980,
        "nvmlDeviceGetEnforcedPowerLimit": 700000,
        "nvmlDeviceGetMigMode": (0, 0),
        "nvmlDeviceGetEccMode": (1, 1),
        "nvmlDeviceGetTemperature": 41,
        "nvmlDeviceGetPersistenceMode": 1,
    }
    return SimpleNamespace(
        NVMLError=NVMLError,
        NVML_CLOCK_SM=1,
        NVML_CLOCK_MEM=2,
        NVML_TEMPERATURE_GPU=0,
        nvmlInit=init,
        **{name: answer(name, value) for name, value in answers.items()},
    )


def write_tree(root: Path, files: dict[str, str]) -> Path:
    for path, text in files.items():
        target = root / path.lstrip("/")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)
    return root


def test_family_name_resolves_to_the_precise_class(tmp_path) -> None:
    info = resolve_device("h100", cuda=FakeCuda(("NVIDIA H100 PCIe",)), nvml=fake_nvml(pci=0x2331))
    assert (info.device_class, info.detected_class, info.forced) == (
        "h100-pcie",
        "h100-pcie",
        False,
    )
    assert info.name == "NVIDIA H100 PCIe" and info.driver == "570.124.06"
    assert info.nvml == {
        "name": "NVIDIA H100 80GB HBM3",
        "board_part_number": "692-2G520-0200-000",
        "pci_device_id": 0x2331,
    }
    assert info.to_dict()["class"] == "h100-pcie" and info.class_warning is None


def test_cuda_records_the_precise_class_found() -> None:
    info = resolve_device("cuda:1", cuda=FakeCuda(("x", "NVIDIA H100 NVL")), nvml=fake_nvml())
    assert info.torch_device == "cuda:1" and info.device_class == "h100-nvl"
    assert info.requested == "cuda:1" and not info.forced


def test_jetson_is_classified_from_the_device_tree_without_nvml(tmp_path) -> None:
    root = write_tree(tmp_path, {"/proc/device-tree/model": NX + "\x00"})
    nvml = fake_nvml(init_error=True)
    info = resolve_device("orin", cuda=FakeCuda(("Orin",)), nvml=nvml, root=root)
    assert info.device_class == "orin-nx" and info.model == NX
    assert info.driver is None and info.nvml is None


@pytest.mark.parametrize(
    ("spec", "names", "needle"),
    [
        ("h100", ("NVIDIA A100-SXM4-80GB",), "class 'cuda', not 'h100'"),
        ("h100-sxm", ("NVIDIA H100 PCIe",), "class 'h100-pcie', not 'h100-sxm'"),
        ("orin-agx", ("NVIDIA H100 NVL",), "class 'h100-nvl', not 'orin-agx'"),
        ("orin", ("Orin",), "class 'cuda', not 'orin'"),  # no device tree: which Orin?
        ("h100", (), "needs CUDA"),
        ("cuda:2", ("a", "b"), "only 2 CUDA devices"),
        ("tpu", ("a",), "unknown device"),
        ("cpu:0", ("a",), "unknown device"),
        ("h100:x", ("a",), "unknown device"),
    ],
)
def test_a_machine_that_is_not_the_device_asked_for_is_refused(tmp_path, spec, names, needle):
    with pytest.raises(DeviceError) as exc:
        resolve_device(spec, cuda=FakeCuda(names), nvml=fake_nvml(init_error=True), root=tmp_path)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_force_profiles_it_as_asked_and_says_so(tmp_path) -> None:
    cuda = FakeCuda(("NVIDIA A100-SXM4-80GB",))
    info = resolve_device("h100-sxm", force=True, cuda=cuda, nvml=None, root=tmp_path)
    assert (info.device_class, info.detected_class, info.forced) == ("h100-sxm", "cuda", True)
    record = info.to_dict()
    assert record["forced"] is True and record["class"] == "h100-sxm"
    warning = info.class_warning
    assert warning is not None and "\n" not in warning and "A100" in warning and "forced" in warning


def test_force_on_a_matching_machine_is_not_recorded_as_forced() -> None:
    info = resolve_device("h100", force=True, cuda=FakeCuda(("NVIDIA H100 NVL",)), nvml=fake_nvml())
    assert info.device_class == "h100-nvl" and not info.forced


def test_cpu_has_no_class_to_check(tmp_path) -> None:
    root = write_tree(tmp_path, {"/proc/cpuinfo": "processor: 0\nmodel name\t: Fake CPU 9000\n"})
    info = resolve_device("cpu", root=root)
    assert (info.device_class, info.name, info.forced) == ("cpu", "Fake CPU 9000", False)


def _state_is_well_formed(state: dict[str, Any]) -> None:
    assert set(state) == {"values", "unavailable"}
    assert set(state["values"]) == set(STATE_FIELDS)
    nulls = {k for k, v in state["values"].items() if v is None}
    assert nulls == set(state["unavailable"])
    assert all(isinstance(r, str) and r and "\n" not in r for r in state["unavailable"].values())


JETSON = {
    "/proc/device-tree/model": AGX + "\x00",
    "/etc/nv_tegra_release": "# R36 (release), REVISION: 3.0, GCID: 36191598, BOARD: generic\n",
    "/var/lib/dpkg/status": (
        "Package: nvidia-l4t-core\nStatus: install ok installed\nVersion: 36.3.0\n\n"
        "Package: nvidia-jetpack\nStatus: install ok installed\nVersion: 6.0+b106\n"
        "Description: NVIDIA Jetpack Meta Package\n more text: here\n"
    ),
    "/var/lib/nvpmodel/status": "pmode:0000 fmode:quiet\n",
    "/etc/nvpmodel.conf": "< POWER_MODEL ID=0 NAME=MAXN >\nCPU_ONLINE CORE_0 1\n"
    "< POWER_MODEL ID=1 NAME=MODE_15W >\n",
    "/sys/class/devfreq/17000000.gpu/cur_freq": "1300500000\n",
    "/sys/class/devfreq/17000000.gpu/min_freq": "1300500000\n",
    "/sys/class/devfreq/17000000.gpu/max_freq": "1300500000\n",
    "/sys/class/devfreq/15340000.vic/max_freq": "729600000\n",
    "/sys/kernel/debug/bpmp/debug/clk/emc/rate": "3199000000\n",
    "/sys/class/thermal/thermal_zone0/type": "cpu-thermal\n",
    "/sys/class/thermal/thermal_zone0/temp": "45500\n",
    "/sys/class/thermal/thermal_zone1/type": "gpu-thermal\n",
    "/sys/class/thermal/thermal_zone1/temp": "44218\n",
    "/sys/class/thermal/thermal_zone2/type": "gpu-thermal\n",
    "/sys/class/thermal/thermal_zone2/temp": "40000\n",
}
for _policy, _cur in (("policy0", 2201600), ("policy4", 2201600)):
    for _file, _value in (
        ("scaling_cur_freq", _cur),
        ("scaling_min_freq", 2201600),
        ("scaling_max_freq", 2201600),
        ("scaling_governor", "schedutil"),
    ):
        JETSON[f"/sys/devices/system/cpu/cpufreq/{_policy}/{_file}"] = f"{_value}\n"


def _jetson(tmp_path: Path, **changes: str | None) -> Path:
    files = {k: v for k, v in {**JETSON, **changes}.items() if v is not None}
    return write_tree(tmp_path, files)


def _orin(root: Path) -> Any:
    return resolve_device(
        "orin", cuda=FakeCuda(("Orin",)), nvml=fake_nvml(init_error=True), root=root
    )


def test_jetson_state_from_a_fake_tree(tmp_path) -> None:
    root = _jetson(tmp_path)
    state = device_state(_orin(root), root=root, nvml=fake_nvml(init_error=True), tool=_no_tool)
    _state_is_well_formed(state)
    v = state["values"]
    assert v["module_model"] == AGX and v["l4t"] == "36.3.0" and v["jetpack"] == "6.0+b106"
    assert v["nvpmodel"] == {"id": 0, "name": "MAXN"}
    assert v["gpu_freq_hz"] == {"cur": 1300500000, "min": 1300500000, "max": 1300500000}
    assert v["emc_freq_hz"] == 3199000000 and v["jetson_clocks"] is True
    assert v["cpu_freq_khz"]["policies"] == 2 and v["cpu_freq_khz"]["pinned"] is True
    assert v["temperatures_c"] == {
        "cpu-thermal": 45.5,
        "gpu-thermal": 44.218,
        "gpu-thermal/thermal_zone2": 40.0,
    }
    assert state["unavailable"]["sm_clock_mhz"].startswith("no NVML: Driver Not Loaded")


def _no_tool(_argv: Any) -> str | None:
    return None


def test_jetson_fields_missing_or_unreadable_have_reasons(tmp_path) -> None:
    root = _jetson(
        tmp_path,
        **{
            "/sys/kernel/debug/bpmp/debug/clk/emc/rate": None,  # debugfs: root only
            "/var/lib/nvpmodel/status": None,
            "/var/lib/dpkg/status": "Package: nvidia-l4t-core\nStatus: install ok installed\n",
            "/sys/class/devfreq/17000000.gpu/min_freq": "306000000\n",
            "/etc/nv_tegra_release": "garbage\n",
        },
    )
    state = device_state(_orin(root), root=root, nvml=None, tool=_no_tool)
    _state_is_well_formed(state)
    why = state["unavailable"]
    assert "emc/rate" in why["emc_freq_hz"] and "nvpmodel -q" in why["nvpmodel"]
    assert "nvidia-jetpack" in why["jetpack"] and "unexpected contents" in why["l4t"]
    assert state["values"]["jetson_clocks"] is False  # the GPU may clock down


def test_nvpmodel_falls_back_to_the_tool(tmp_path) -> None:
    root = _jetson(tmp_path, **{"/var/lib/nvpmodel/status": None})
    seen = []

    def tool(argv):
        seen.append(list(argv))
        return "NV Power Mode: MODE_30W\n2\n"

    state = device_state(_orin(root), root=root, nvml=None, tool=tool)
    assert state["values"]["nvpmodel"] == {"id": 2, "name": "MODE_30W"}
    assert seen == [["nvpmodel", "-q"]]


def test_gpu_state_through_nvml(tmp_path) -> None:
    cuda = FakeCuda(("NVIDIA H100 80GB HBM3",))
    nvml = fake_nvml(fail=("nvmlDeviceGetMaxClockInfo", "nvmlDeviceGetMigMode"))
    info = resolve_device("h100", cuda=cuda, nvml=nvml, root=tmp_path)
    state = device_state(info, root=tmp_path, nvml=nvml, cuda=cuda, tool=_no_tool)
    _state_is_well_formed(state)
    v, why = state["values"], state["unavailable"]
    assert v["driver"] == "570.124.06" and v["sm_clock_mhz"] == 1980 and v["mem_clock_mhz"] == 1980
    assert v["power_limit_w"] == 700.0 and v["ecc_mode"] is True
    assert v["gpu_temperature_c"] == 41 and v["persistence_mode"] is True
    assert why["sm_clock_max_mhz"] == "NVML nvmlDeviceGetMaxClockInfo: Not Supported"
    assert why["mig_mode"] == "NVML nvmlDeviceGetMigMode: Not Supported"
    assert why["l4t"].startswith("not a Jetson")
    assert why["cpu_freq_khz"].startswith("no cpufreq") and why["temperatures_c"]


def test_no_nvml_binding_is_a_reason_not_an_error(tmp_path) -> None:
    cuda = FakeCuda(("NVIDIA H100 PCIe",))
    info = resolve_device("h100-pcie", cuda=cuda, nvml=fake_nvml(init_error=True), root=tmp_path)
    state = device_state(info, root=tmp_path, nvml=fake_nvml(init_error=True), cuda=cuda)
    _state_is_well_formed(state)
    assert all("Driver Not Loaded" in state["unavailable"][k] for k in ("driver", "ecc_mode"))


def test_cpu_device_state_has_no_gpu_fields(tmp_path) -> None:
    state = device_state(resolve_device("cpu", root=tmp_path), root=tmp_path)
    _state_is_well_formed(state)
    assert state["unavailable"]["power_limit_w"] == "device is cpu: no GPU state"
