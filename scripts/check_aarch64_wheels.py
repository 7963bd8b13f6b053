"""Does every dependency of each extra have a Linux aarch64 wheel for each supported Python?

A maintenance script (it asks PyPI; nothing at run time does): for every requirement of the base
install and of each extra in pyproject.toml, at the version constraints.txt pins for that Python
(environment markers evaluated), it lists the release's files through PyPI's JSON simple API
(PEP 691) and prints a Markdown table: which wheel an aarch64 machine would take, or that pip
would build from the source distribution. The table lives in docs/aarch64.md.

.venv/bin/python scripts/check_aarch64_wheels.py [--python 3.10 3.11 3.12] > docs/aarch64.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import re
import urllib.request
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.specifiers import InvalidSpecifier, SpecifierSet
from packaging.tags import Tag
from packaging.utils import (
    InvalidSdistFilename,
    InvalidWheelFilename,
    canonicalize_name,
    parse_sdist_filename,
    parse_wheel_filename,
)
from packaging.version import Version

from formats import toml

ROOT = Path(__file__).resolve().parents[1]
PYTHONS = ("3.10", "3.11", "3.12")
INDEX = "https://pypi.org/simple/{name}/"
# manylinux2014_aarch64, manylinux_2_17_aarch64, musllinux_1_2_aarch64 (linux_aarch64 wheels
# are not accepted by PyPI and not portable, so they do not count).
AARCH64 = re.compile(r"^(manylinux2014|manylinux_\d+_\d+|musllinux_\d+_\d+)_aarch64$")


@dataclass(frozen=True)
class File:
    """One file of a release as the index lists it."""

    filename: str
    requires_python: str | None = None
    yanked: bool = False


@dataclass(frozen=True)
class Verdict:
    """What an aarch64 Linux machine with one Python gets for one pinned requirement."""

    version: str
    kind: str  # "wheel", "pure", "source" or "none"
    detail: str  # the wheel's platform tag, or why there is none


def tag_fits(tag: Tag, python: str) -> bool:
    """Whether a wheel tag installs on CPython `python` ("3.10") on Linux aarch64."""
    if tag.platform != "any" and not AARCH64.match(tag.platform):
        return False
    minor = int(python.split(".")[1])
    interpreter, abi = tag.interpreter, tag.abi
    if interpreter in ("py3", f"py3{minor}"):
        return abi == "none"
    match = re.fullmatch(r"cp3(\d+)", interpreter)
    if not match:
        return False
    built_for = int(match.group(1))
    if abi == "abi3":
        return built_for <= minor
    return built_for == minor and abi in (f"cp3{minor}", "none")


def python_allowed(requires_python: str | None, python: str) -> bool:
    """Whether a file's Requires-Python admits `python` (an unreadable one is ignored)."""
    if not requires_python:
        return True
    try:
        return SpecifierSet(requires_python).contains(f"{python}.0", prereleases=True)
    except InvalidSpecifier:
        return True


def verdict(files: Iterable[File], version: str, python: str) -> Verdict:
    """The best file of release `version` for aarch64 Linux and `python`: wheel > source."""
    wanted = Version(version)
    wheels: list[str] = []
    sdist = False
    for file in files:
        if file.yanked or not python_allowed(file.requires_python, python):
            continue
        if file.filename.endswith(".whl"):
            try:
                _, found, _, tags = parse_wheel_filename(file.filename)
            except InvalidWheelFilename:
                continue
            if found == wanted:
                wheels += [t.platform for t in tags if tag_fits(t, python)]
        else:
            try:
                _, found = parse_sdist_filename(file.filename)
            except InvalidSdistFilename:
                continue
            sdist = sdist or found == wanted
    native = sorted({p for p in wheels if p != "any"})
    if native:
        return Verdict(version, "wheel", native[0])
    if wheels:
        return Verdict(version, "pure", "any")
    if sdist:
        return Verdict(version, "source", "sdist only: pip builds it")
    return Verdict(version, "none", "no file for this Python")


def read_pins(text: str, python: str) -> dict[str, str]:
    """constraints.txt's `name==version` pins whose markers hold for `python` on aarch64."""
    environment = _environment(python)
    pins: dict[str, str] = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        requirement = Requirement(line)
        if requirement.marker is not None and not requirement.marker.evaluate(environment):
            continue
        exact = [s.version for s in requirement.specifier if s.operator == "=="]
        if exact:
            pins[canonicalize_name(requirement.name)] = exact[0]
    return pins


def read_roles(pyproject: Mapping[str, object]) -> dict[str, list[Requirement]]:
    """The base install and each extra (`all` and self-references left out) as requirements."""
    project = pyproject["project"]
    assert isinstance(project, dict)
    roles = {"base": [Requirement(r) for r in project["dependencies"]]}
    for extra, requirements in project["optional-dependencies"].items():
        own = [Requirement(r) for r in requirements]
        own = [r for r in own if canonicalize_name(r.name) != canonicalize_name(project["name"])]
        if own:
            roles[extra] = own
    return roles


def fetch_files(name: str) -> list[File]:
    """Every file of a project on PyPI (PEP 691 JSON)."""
    request = urllib.request.Request(
        INDEX.format(name=canonicalize_name(name)),
        headers={"Accept": "application/vnd.pypi.simple.v1+json"},
    )
    with urllib.request.urlopen(request, timeout=60) as response:
        listing = json.load(response)
    return [
        File(f["filename"], f.get("requires-python"), bool(f.get("yanked")))
        for f in listing["files"]
    ]


def table(
    roles: Mapping[str, Sequence[Requirement]],
    pins: Mapping[str, Mapping[str, str]],
    files: Mapping[str, Sequence[File]],
    pythons: Sequence[str],
) -> list[str]:
    """The Markdown table: one row per (role, requirement), one column per Python."""
    lines = [
        "| role | package | " + " | ".join(f"Python {p}" for p in pythons) + " |",
        "| --- | --- | " + " | ".join("---" for _ in pythons) + " |",
    ]
    for role, requirements in roles.items():
        for requirement in requirements:
            name = canonicalize_name(requirement.name)
            cells = []
            for python in pythons:
                marker = requirement.marker
                if marker is not None and not marker.evaluate(_environment(python)):
                    cells.append("not needed")
                    continue
                version = pins[python].get(name)
                if version is None:
                    cells.append("not pinned")
                    continue
                found = verdict(files[name], version, python)
                mark = {"wheel": "", "pure": "", "source": "**source** ", "none": "**none** "}
                cells.append(f"{mark[found.kind]}{version} ({found.detail})")
            lines.append(f"| {role} | {requirement.name} | " + " | ".join(cells) + " |")
    return lines


def _environment(python: str) -> dict[str, str]:
    """Marker variables of CPython `python` on Linux aarch64 (the rest from this machine)."""
    environment = {key: str(value) for key, value in default_environment().items()}
    environment.update(
        python_version=python,
        python_full_version=f"{python}.0",
        platform_machine="aarch64",
        sys_platform="linux",
        platform_system="Linux",
        implementation_name="cpython",
        platform_python_implementation="CPython",
    )
    return environment


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--python", nargs="+", default=list(PYTHONS), metavar="X.Y")
    args = parser.parse_args(argv)
    pyproject = toml.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    constraints = (ROOT / "constraints.txt").read_text(encoding="utf-8")
    roles = read_roles(pyproject)
    pins = {python: read_pins(constraints, python) for python in args.python}
    names = sorted({canonicalize_name(r.name) for rs in roles.values() for r in rs})
    files: dict[str, list[File]] = {name: fetch_files(name) for name in names}
    rows = table(roles, pins, files, args.python)
    print(f"Checked against PyPI on {dt.date.today().isoformat()} for Linux aarch64:")
    print()
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
