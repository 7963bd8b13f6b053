"""scripts/setup.sh on a Jetson: detection, refusals and the venv on the system's PyTorch.

Runs a copy of the script in a scratch repo with a fake root directory and a fake python (a
shell script that answers the torch check from $FAKE_REPORT and logs every call): nothing is
installed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FAKE_PYTHON = r"""#!/usr/bin/env bash
echo "CALL $*" >>"$FAKE_LOG"
if [ "$1" = -c ]; then
    printf '%b' "$FAKE_REPORT"
    exit "${FAKE_RC:-0}"
fi
if [ "$1 $2" = "-m venv" ]; then
    dir=${*: -1}
    mkdir -p "$dir/bin"
    ln -s "$0" "$dir/bin/python"
    system=false
    [[ " $* " == *" --system-site-packages "* ]] && system=true
    echo "include-system-site-packages = $system" >"$dir/pyvenv.cfg"
    exit 0
fi
if [ "$1 $2" = "-m pip" ]; then
    prev=
    for arg in "$@"; do
        [ "$prev" = -c ] && sed 's/^/PIN /' "$arg" >>"$FAKE_LOG"
        prev=$arg
    done
    exit 0
fi
exit 1
"""

JETPACK = "python=3.10.12\ntorch=2.5.0a0+872d972e41.nv24.08\ncuda=12.6\n"
TORCHVISION = "torchvision=0.20.0a0+afc54f7\nnms=yes\n"


class Setup:
    """A scratch repo holding scripts/setup.sh and constraints.txt, and the fake python."""

    def __init__(self, tmp_path: Path) -> None:
        self.repo = tmp_path / "repo"
        (self.repo / "scripts").mkdir(parents=True)
        shutil.copy(ROOT / "scripts" / "setup.sh", self.repo / "scripts" / "setup.sh")
        shutil.copy(ROOT / "constraints.txt", self.repo / "constraints.txt")
        self.root = tmp_path / "root"
        (self.root / "etc").mkdir(parents=True)
        self.bin = tmp_path / "bin"
        self.bin.mkdir()
        self.python = self.bin / "python3"
        self.python.write_text(FAKE_PYTHON)
        self.python.chmod(0o755)
        self.log = tmp_path / "calls.log"
        self.log.touch()

    def tegra(self) -> None:
        (self.root / "etc" / "nv_tegra_release").write_text("# R36 (release), REVISION: 4.0\n")

    def run(
        self, report: str = JETPACK + TORCHVISION, **env: str
    ) -> subprocess.CompletedProcess[str]:
        environ = {
            "PATH": f"{self.bin}{os.pathsep}{os.environ['PATH']}",
            "HOME": os.environ.get("HOME", "/tmp"),
            "TURBO_ROOT": str(self.root),
            "FAKE_LOG": str(self.log),
            "FAKE_REPORT": report,
            **env,
        }
        return subprocess.run(
            ["bash", str(self.repo / "scripts" / "setup.sh")],
            env=environ,
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )

    def calls(self) -> list[str]:
        return [line for line in self.log.read_text().splitlines() if line.startswith("CALL ")]

    def pins(self) -> list[str]:
        return [line[4:] for line in self.log.read_text().splitlines() if line.startswith("PIN ")]


@pytest.fixture
def setup(tmp_path: Path) -> Setup:
    return Setup(tmp_path)


def test_release_file_detects_jetson_and_refuses_without_torch(setup: Setup) -> None:
    setup.tegra()
    result = setup.run(report="python=3.10.12\ntorch=missing\n")
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1
    assert "JetPack's PyTorch is missing" in result.stderr
    assert "README, On a Jetson Orin" in result.stderr
    assert not (setup.repo / ".venv").exists()  # refused before writing anything
    assert [c.split()[1] for c in setup.calls()] == ["-c"]


def test_environment_variable_forces_jetson(setup: Setup) -> None:
    result = setup.run(report="torch=missing\n", TURBO_JETSON="1")
    assert result.returncode == 2
    assert "JetPack's PyTorch is missing" in result.stderr


@pytest.mark.parametrize(
    ("report", "reason"),
    [
        ("torch=2.5.0\ncuda=no\n", "has no CUDA"),
        (JETPACK + "torchvision=missing\n", "torchvision is missing"),
        (JETPACK + "torchvision=0.20.0\nnms=no\n", "has no compiled ops"),
    ],
)
def test_unusable_torch_is_refused_in_one_line(setup: Setup, report: str, reason: str) -> None:
    setup.tegra()
    result = setup.run(report=report)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1
    assert reason in result.stderr
    assert not (setup.repo / ".venv").exists()


def test_python_that_cannot_run_is_refused(setup: Setup) -> None:
    result = setup.run(TURBO_JETSON="1", FAKE_RC="1")
    assert result.returncode == 2
    assert "could not run python3" in result.stderr


def test_jetson_venv_sits_on_the_system_torch(setup: Setup) -> None:
    setup.tegra()
    result = setup.run()
    assert result.returncode == 0, result.stderr
    calls = setup.calls()
    assert "CALL -m venv --system-site-packages .venv" in calls
    pip = [c for c in calls if c.startswith("CALL -m pip install")]
    assert len(pip) == 1
    assert pip[0].endswith("-e .[all,dev]")
    pins = setup.pins()
    assert "torch==2.14.1" not in pins  # the repo's x86 pin is dropped ...
    assert "torch==2.5.0a0+872d972e41.nv24.08" in pins  # ... for JetPack's own build
    assert "torchvision==0.20.0a0+afc54f7" in pins
    assert any(p.startswith("numpy==") for p in pins)
    # The check runs on the system python, then again inside the venv after the install.
    assert calls[-1].startswith("CALL -c")
    versions = "Jetson: python 3.10.12, torch 2.5.0a0+872d972e41.nv24.08 (CUDA 12.6)"
    assert result.stdout.count(versions) == 2


def test_venv_without_system_site_packages_is_refused(setup: Setup) -> None:
    (setup.repo / ".venv").mkdir()
    (setup.repo / ".venv" / "pyvenv.cfg").write_text("include-system-site-packages = false\n")
    result = setup.run(TURBO_JETSON="1")
    assert result.returncode == 2
    assert "without --system-site-packages" in result.stderr


@pytest.mark.parametrize("force", [None, "0"])
def test_other_machines_take_the_default_path(setup: Setup, force: str | None) -> None:
    if force is not None:
        setup.tegra()  # TURBO_JETSON=0 overrides the detection
    env = {"PYTHON": str(setup.python)} | ({"TURBO_JETSON": force} if force else {})
    result = setup.run(**env)
    assert result.returncode == 0, result.stderr
    calls = setup.calls()
    assert calls[0] == "CALL -m venv .venv"
    assert calls[1].endswith("-c constraints.txt -e .[all,dev]")
    assert "torch==2.14.1" in setup.pins()
    # not silent: a line per phase, pip's own lines between them (no -qq)
    assert "-qq" not in calls[1]
    lines = result.stdout.splitlines()
    assert lines[0] == f"setup.sh: creating .venv with {setup.python}"
    assert lines[1].startswith("setup.sh: installing .[all,dev] into .venv with the pins")
    assert lines[-1].startswith("setup.sh: .venv is ready (")


def test_torch_that_fails_to_import_is_one_line(setup: Setup) -> None:
    """JetPack's torch raising OSError at import (a CUDA library not on the library path):
    one line naming it, not a traceback and "could not run"."""
    setup.tegra()
    broken = "python=3.10.12\ntorch=broken:OSError: libcudnn.so.9: cannot open shared object file\n"
    result = setup.run(report=broken)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1
    assert "torch for python3 fails to import (OSError: libcudnn.so.9: cannot open" in result.stderr
    assert not (setup.repo / ".venv").exists()


def test_the_torch_check_reports_a_broken_import(tmp_path: Path) -> None:
    """The check itself, run by a real Python whose `torch` raises OSError when imported."""
    script = (ROOT / "scripts" / "setup.sh").read_text()
    check = script.split("TORCH_CHECK='", 1)[1].split("\n'\n", 1)[0]
    fake = tmp_path / "site" / "torch"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(
        'raise OSError("libcudnn.so.9: cannot open shared object file: No such file")\n'
    )
    done = subprocess.run(
        [sys.executable, "-c", check],
        env={**os.environ, "PYTHONPATH": str(fake.parent)},
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0 and done.stderr == ""
    assert done.stdout.splitlines()[1] == (
        "torch=broken:OSError: libcudnn.so.9: cannot open shared object file: No such file"
    )
