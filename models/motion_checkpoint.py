"""Loading motion-model weights: a plain state dict (`torch.load(weights_only=True)`), checked
key by key and shape by shape against the built network before anything is measured."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from formats.digest import file_sha256
from models.efficientdet.checkpoints import CheckpointError, _reason


class MotionCheckpointError(CheckpointError):
    """Motion weights that cannot be read or do not fit the model (one line)."""


@dataclass(frozen=True)
class MotionCheckpoint:
    """What a profile records about loaded motion weights."""

    path: str
    sha256: str


def load_checked_state_dict(net: torch.nn.Module, path: str | Path, model: str) -> MotionCheckpoint:
    """Load `path` into `net` if every key and shape matches, else raise one line."""
    path = Path(path)
    if not path.is_file():
        raise MotionCheckpointError(f"checkpoint {path} does not exist")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle.UnpicklingError, RuntimeError (zip), EOFError, ...
        raise MotionCheckpointError(f"checkpoint {path} cannot be read: {_reason(exc)}") from None
    state = raw.get("state_dict", raw) if isinstance(raw, dict) else None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise MotionCheckpointError(f"checkpoint {path} holds no state dict of tensors")
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k in state if k in own and state[k].shape != own[k].shape]
    if missing or unexpected or wrong:
        raise MotionCheckpointError(
            f"checkpoint {path} does not fit {model}: "
            f"{len(missing)} missing keys (e.g. {missing[:1]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:1]}), "
            f"{len(wrong)} of another shape (e.g. {wrong[:1]})"
        )
    net.load_state_dict(state)
    sha256 = file_sha256(path)
    return MotionCheckpoint(path=str(path), sha256=sha256)
