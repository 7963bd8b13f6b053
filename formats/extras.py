"""Which optional extra provides which imports, and one clear error when a command lacks one.

The base install is the vehicle runtime (numpy, pyarrow, the TUF client). A command that needs
more calls `require` before importing anything heavy, so a missing extra is one line naming
what to install instead of an ImportError traceback from deep inside the command.
"""

from __future__ import annotations

import importlib.util

DISTRIBUTION = "turbo-toolkit"

# Import names, not distribution names: what `import` needs to find (pyproject.toml lists the
# distributions of each extra).
EXTRAS: dict[str, tuple[str, ...]] = {
    "profile": ("torch", "torchvision", "effdet", "timm", "cv2", "PIL", "skimage", "tqdm"),
    "compile": ("pulp", "scipy", "matplotlib", "pandas", "tqdm"),
    "ilp": ("scipy",),
    "eval": ("pycocotools", "ray"),
}


class MissingExtraError(ImportError):
    """A command needs an optional extra that is not installed; the message says what to run."""


def missing(extra: str) -> tuple[str, ...]:
    """The import names of `extra` that cannot be found (empty when the extra is installed)."""
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; known: {', '.join(sorted(EXTRAS))}")
    return tuple(name for name in EXTRAS[extra] if not importable(name))


def require(extra: str, command: str) -> None:
    """Raise MissingExtraError (one line) unless every import of `extra` can be found."""
    absent = missing(extra)
    if absent:
        raise MissingExtraError(
            f"{command} needs the '{extra}' extra (missing: {', '.join(absent)}): "
            f"pip install '{DISTRIBUTION}[{extra}]'"
        )


def importable(name: str) -> bool:
    """Whether `name` can be imported, without importing it (find_spec reads no module code)."""
    try:
        return importlib.util.find_spec(name) is not None
    except ValueError:  # already imported with no __spec__ (e.g. set up by a test): present
        return True
