"""scripts/check_aarch64_wheels.py: which file an aarch64 machine gets, on fabricated listings."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest
from packaging.requirements import Requirement
from packaging.tags import Tag

ROOT = Path(__file__).resolve().parents[1]


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "check_aarch64_wheels", ROOT / "scripts" / "check_aarch64_wheels.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


check = _load()
File = check.File


@pytest.mark.parametrize(
    ("tag", "python", "fits"),
    [
        (Tag("cp310", "cp310", "manylinux_2_17_aarch64"), "3.10", True),
        (Tag("cp310", "cp310", "manylinux2014_aarch64"), "3.10", True),
        (Tag("cp312", "cp312", "musllinux_1_2_aarch64"), "3.12", True),
        (Tag("cp310", "cp310", "manylinux_2_17_aarch64"), "3.11", False),  # other CPython
        (Tag("cp310", "cp310", "manylinux_2_17_x86_64"), "3.10", False),  # other machine
        (Tag("cp310", "cp310", "linux_aarch64"), "3.10", False),  # not a portable tag
        (Tag("cp310", "cp310", "macosx_11_0_arm64"), "3.10", False),
        (Tag("cp39", "abi3", "manylinux_2_28_aarch64"), "3.12", True),  # stable ABI: newer ok
        (Tag("cp312", "abi3", "manylinux_2_28_aarch64"), "3.10", False),  # ... older not
        (Tag("py3", "none", "any"), "3.10", True),
        (Tag("py2", "none", "any"), "3.10", False),
        (Tag("py311", "none", "any"), "3.10", False),
        (Tag("pp310", "pypy310_pp73", "manylinux_2_17_aarch64"), "3.10", False),
    ],
)
def test_tag_fits(tag: Tag, python: str, fits: bool) -> None:
    assert check.tag_fits(tag, python) is fits


def test_native_wheel_is_preferred_over_pure_and_source() -> None:
    files = [
        File("demo-1.0.tar.gz"),
        File("demo-1.0-py3-none-any.whl"),
        File("demo-1.0-cp310-cp310-manylinux_2_17_aarch64.manylinux2014_aarch64.whl"),
        File("demo-1.0-cp310-cp310-manylinux_2_17_x86_64.whl"),
    ]
    found = check.verdict(files, "1.0", "3.10")
    assert (found.kind, found.detail) == ("wheel", "manylinux2014_aarch64")
    assert check.verdict(files, "1.0", "3.11").kind == "pure"


def test_only_the_pinned_release_counts() -> None:
    files = [
        File("demo-2.0-cp310-cp310-manylinux_2_17_aarch64.whl"),
        File("demo-1.0-cp310-cp310-manylinux_2_17_x86_64.whl"),
        File("demo-1.0.tar.gz"),
    ]
    found = check.verdict(files, "1.0", "3.10")
    assert found.kind == "source"
    assert check.verdict(files, "3.0", "3.10").kind == "none"


def test_yanked_files_and_requires_python_are_respected() -> None:
    files = [
        File("demo-1.0-py3-none-any.whl", requires_python=">=3.11"),
        File("demo-1.0-cp310-cp310-manylinux_2_17_aarch64.whl", yanked=True),
    ]
    assert check.verdict(files, "1.0", "3.10").kind == "none"
    assert check.verdict(files, "1.0", "3.12").kind == "pure"


def test_pins_follow_environment_markers() -> None:
    text = (
        "# comment\n"
        'numpy==2.2.6; python_version < "3.11"\n'
        'numpy==2.4.6; python_version >= "3.11"\n'
        'nvidia-nccl==2.30.7; platform_machine == "x86_64"\n'
        "Tomli==2.5.0\n"
    )
    assert check.read_pins(text, "3.10") == {"numpy": "2.2.6", "tomli": "2.5.0"}
    assert check.read_pins(text, "3.12") == {"numpy": "2.4.6", "tomli": "2.5.0"}


def test_table_marks_source_builds_and_markers() -> None:
    roles = {
        "base": [Requirement("demo"), Requirement("tomli; python_version < '3.11'")],
    }
    pins = {
        "3.10": {"demo": "1.0", "tomli": "2.5.0"},
        "3.12": {"demo": "1.0", "tomli": "2.5.0"},
    }
    files = {
        "demo": [File("demo-1.0-cp310-cp310-manylinux_2_28_aarch64.whl"), File("demo-1.0.tar.gz")],
        "tomli": [File("tomli-2.5.0-py3-none-any.whl")],
    }
    lines = check.table(roles, pins, files, ["3.10", "3.12"])
    assert lines[2] == (
        "| base | demo | 1.0 (manylinux_2_28_aarch64) "
        "| **source** 1.0 (sdist only: pip builds it) |"
    )
    assert lines[3] == "| base | tomli | 2.5.0 (any) | not needed |"


def test_roles_leave_out_the_self_referencing_all_extra() -> None:
    pyproject = {
        "project": {
            "name": "turbo-toolkit",
            "dependencies": ["numpy>=1.26"],
            "optional-dependencies": {
                "compile": ["pulp>=3,<4"],
                "all": ["turbo-toolkit[compile]"],
            },
        }
    }
    roles = check.read_roles(pyproject)
    assert list(roles) == ["base", "compile"]
    assert [r.name for r in roles["compile"]] == ["pulp"]
