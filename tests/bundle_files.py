"""Editing bundle archives in tests: the one way tampered and edited bundles are made."""

from __future__ import annotations

import zipfile
from collections.abc import Callable
from pathlib import Path


def rewrite(src: Path, dst: Path, change: Callable[[dict[str, bytes]], None]) -> Path:
    """Copy the bundle `src` to `dst` after `change` edited its members in place."""
    with zipfile.ZipFile(src) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    change(members)
    with zipfile.ZipFile(dst, "w") as archive:
        for name, blob in members.items():
            archive.writestr(name, blob)
    return dst
