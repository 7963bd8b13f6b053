"""Reading weights for any model family: a weights-only `torch.load` (never unpickling
arbitrary objects) with one-line errors, and the check that a state dict fits a built module
key by key and shape by shape, before anything is measured. Light: torch loads on first read."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from formats.digest import file_sha256

if TYPE_CHECKING:
    import torch


class CheckpointError(ValueError):
    """Weights that cannot be read or do not fit their model (one line)."""


@dataclass(frozen=True)
class WeightsFile:
    """What a profile records about a plain state dict that was loaded."""

    path: str
    sha256: str


_ANSI_ESCAPE = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
#: torch's weights-only unpickler puts the reason after this marker, amid advice on unsafe loading.
_UNPICKLER_MARKER = "WeightsUnpickler error:"


def load_reason(exc: BaseException) -> str:
    """The one useful line of a `torch.load` failure, without terminal escape codes."""
    text = _ANSI_ESCAPE.sub("", str(exc))
    _, marker, after = text.partition(_UNPICKLER_MARKER)
    lines = [line.strip() for line in (after if marker else text).splitlines()]
    reason = next((line for line in lines if line), type(exc).__name__)
    if marker:
        # "Unsupported global: GLOBAL x.Y was not an allowed global by default. Please use ...":
        # the first sentence says what is wrong; the rest is advice on allowlisting it.
        reason = reason.split(". ")[0].rstrip(".")
    return reason


def read_weights(path: Path) -> dict[str, Any]:
    """The dict a weights file holds (`torch.load(weights_only=True)` on the CPU)."""
    import torch

    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle.UnpicklingError, RuntimeError (zip), EOFError, ...
        raise CheckpointError(f"checkpoint {path} cannot be read: {load_reason(exc)}") from None
    if not isinstance(raw, dict):
        raise CheckpointError(f"checkpoint {path} holds no state dict")
    return raw


def check_tensors(state: Mapping[Any, Any], path: str | Path) -> None:
    """CheckpointError unless every entry of `state` is a tensor under a string key."""
    import torch

    bad = next(
        (k for k, v in state.items() if not (isinstance(k, str) and isinstance(v, torch.Tensor))),
        None,
    )
    if bad is not None:
        raise CheckpointError(
            f"checkpoint {path}: state dict entry {bad!r} is a {type(state[bad]).__name__}, "
            "not a tensor"
        )


def check_fits(
    state: Mapping[str, Any], module: torch.nn.Module, path: str | Path, model: str
) -> None:
    """CheckpointError unless `state` has exactly `module`'s keys, each of its shape."""
    own = module.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k in state if k in own and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"checkpoint {path} does not fit {model}: "
            f"{len(missing)} missing keys (e.g. {missing[:1]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:1]}), "
            f"{len(wrong)} of another shape (e.g. {wrong[:1]})"
        )


def load_state_dict(module: torch.nn.Module, path: str | Path, model: str) -> WeightsFile:
    """Load a plain state dict (optionally under `state_dict`) into `module` if it fits."""
    path = Path(path)
    raw = read_weights(path)
    state = raw.get("state_dict", raw)
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} holds no state dict (a {type(state).__name__})")
    check_tensors(state, path)
    check_fits(state, module, path, model)
    module.load_state_dict(state)
    return WeightsFile(path=str(path), sha256=file_sha256(path))
