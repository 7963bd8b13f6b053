"""Which optional extra provides which imports, and one clear error when a command lacks one.

The base install is the vehicle runtime (numpy, pyarrow, the TUF client). A command that needs
more calls `require` before importing anything heavy, so a missing extra is one line naming
what to install instead of an ImportError traceback from deep inside the command; and
`load_extra` where it imports them, so an installed package that fails to import (torch
raising OSError for a CUDA library missing on a Jetson) is one line too.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from pathlib import Path

DISTRIBUTION = "turbo-toolkit"

# (import name, distribution): what `import` needs to find, and what pip installs for it
# (pyproject.toml lists the distributions of each extra).
EXTRAS: dict[str, tuple[tuple[str, str], ...]] = {
    "profile": (
        ("torch", "torch"),
        ("torchvision", "torchvision"),
        ("effdet", "effdet"),
        ("timm", "timm"),
        ("cv2", "opencv-python-headless"),
        ("PIL", "pillow"),
        ("skimage", "scikit-image"),
        ("tqdm", "tqdm"),
    ),
    "compile": (
        ("pulp", "pulp"),
        ("scipy", "scipy"),
        ("matplotlib", "matplotlib"),
        ("pandas", "pandas"),
        ("tqdm", "tqdm"),
    ),
    "ilp": (("scipy", "scipy"),),
    "eval": (("pycocotools", "pycocotools"), ("ray", "ray")),
}

CONSTRAINTS = Path(__file__).resolve().parents[1] / "constraints.txt"
"""The repository's pins, beside the packages in a source checkout (absent from a wheel)."""


class MissingExtraError(ImportError):
    """A command needs an optional extra that is not installed (or does not import); the
    message says what to do."""


def missing(extra: str) -> tuple[str, ...]:
    """The distributions of `extra` whose import cannot be found (empty when installed)."""
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; known: {', '.join(sorted(EXTRAS))}")
    return tuple(dist for name, dist in EXTRAS[extra] if not importable(name))


def install_hint(distributions: tuple[str, ...]) -> str:
    """The pip command that installs exactly these, with the repository's pins."""
    return f"pip install -c {_constraints()} {' '.join(distributions)}"


def _constraints() -> str:
    """constraints.txt as the user can type it: relative below the working folder, else
    absolute; the bare name (run from the repository) when this is not a source checkout."""
    if not CONSTRAINTS.is_file():
        return "constraints.txt"
    relative = os.path.relpath(CONSTRAINTS)
    return str(CONSTRAINTS) if relative.startswith("..") else relative


def require(extra: str, command: str) -> None:
    """Raise MissingExtraError (one line) unless every import of `extra` can be found."""
    absent = missing(extra)
    if absent:
        raise MissingExtraError(
            f"{command} needs the '{extra}' extra (missing: {', '.join(absent)}): "
            f"{install_hint(absent)}"
        )


def load_extra(extra: str, command: str, modules: tuple[str, ...]) -> None:
    """`require(extra)`, then import `modules` (the extra's heavy imports the command uses):
    MissingExtraError on one line when one is installed but fails to import."""
    require(extra, command)
    for name in modules:
        try:
            importlib.import_module(name)
        except (ImportError, OSError, RuntimeError) as exc:
            why = " ".join(f"{type(exc).__name__}: {exc}".split())
            raise MissingExtraError(
                f"{command} needs {name}, which is installed but fails to import ({why})"
                + (
                    "; a library it was built against is missing (on a Jetson: JetPack's "
                    "CUDA libraries, README, On a Jetson Orin)"
                    if isinstance(exc, OSError)
                    else ""
                )
            ) from None


def importable(name: str) -> bool:
    """Whether `name` can be imported, without importing it (find_spec reads no module code)."""
    try:
        return importlib.util.find_spec(name) is not None
    except ValueError:  # already imported with no __spec__ (e.g. set up by a test): present
        return True
