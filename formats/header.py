"""The one artifact header: what every file the toolkit writes starts its metadata with.

Kind and schema version say how to read the file; creation time, toolkit version and the
machine (no hostname: artifacts are shared) say where it came from.
"""

from __future__ import annotations

import platform
import sys
from datetime import datetime, timezone
from functools import cache
from importlib import metadata
from typing import Any

import numpy as np
import pyarrow as pa

TOOLKIT = "turbo-toolkit"


def toolkit_version() -> str:
    """The installed toolkit's version ("unknown" when run from a tree that is not installed)."""
    try:
        return metadata.version(TOOLKIT)
    except metadata.PackageNotFoundError:
        return "unknown"


@cache
def _platform() -> dict[str, str]:
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "python": platform.python_version(),
    }


def machine() -> dict[str, Any]:
    """The writing machine without its name, and the library versions that shaped the file.

    torch is listed only when the writer already imported it: a header never imports it.
    """
    libraries = {"numpy": np.__version__, "pyarrow": pa.__version__}
    torch = sys.modules.get("torch")
    if torch is not None:
        libraries["torch"] = str(getattr(torch, "__version__", "unknown"))
    return {**_platform(), "libraries": libraries}


def header(kind: str, schema_version: str) -> dict[str, Any]:
    """The fields every artifact's metadata (or manifest) starts with."""
    return {
        "schema_version": schema_version,
        "kind": kind,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "toolkit": {"name": TOOLKIT, "version": toolkit_version()},
        "machine": machine(),
    }
