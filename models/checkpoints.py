"""Reading detector checkpoints: effdet `.pth` state dicts and the TURBO authors' Lightning
`.ckpt` files, never unpickling arbitrary objects (`weights_only=True`)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

#: The authors' Lightning module holds `self.model = DetBenchTrain(EfficientDet(config))`.
LIGHTNING_NET_PREFIX = "model.model."
LIGHTNING_BENCH_PREFIX = "model."
#: effdet anchors: 3 scales x 3 aspect ratios per location.
ANCHORS_PER_LOCATION = 9
_CLASS_BIAS_KEY = "class_net.predict.conv_pw.bias"


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not look like an EfficientDet."""


@dataclass(frozen=True)
class CheckpointInfo:
    """What a profile records about loaded weights."""

    path: str
    sha256: str
    format: str  # "effdet-state-dict" or "lightning"
    num_classes: int
    base_model: str | None
    normalization: str | None  # None: the model config's own


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _strip(state: dict[str, Any], prefix: str) -> dict[str, Any]:
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def read_checkpoint(path: Path) -> tuple[dict[str, torch.Tensor], CheckpointInfo]:
    """The EfficientDet state dict inside `path` and what kind of file it was."""
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"checkpoint {path} cannot be read: {exc}".splitlines()[0]) from None
    if not isinstance(raw, dict):
        raise CheckpointError(f"checkpoint {path} holds no state dict")
    hparams = raw.get("hyper_parameters") or {}
    state: dict[str, Any]
    if "state_dict" in raw and any(k.startswith(LIGHTNING_NET_PREFIX) for k in raw["state_dict"]):
        fmt = "lightning"
        state = _strip(raw["state_dict"], LIGHTNING_NET_PREFIX)
        # Trained with the mean as divisor (see shared reference notes); selectable downstream.
        normalization: str | None = hparams.get("normalization", "mean-as-std")
    else:
        fmt = "effdet-state-dict"
        state = raw.get("state_dict") or raw.get("model") or raw
        if any(k.startswith("module.") for k in state):
            state = _strip(state, "module.")
        normalization = None
    if _CLASS_BIAS_KEY not in state:
        raise CheckpointError(
            f"checkpoint {path} has no EfficientDet class head ({_CLASS_BIAS_KEY})"
        )
    num_classes = int(
        hparams.get("num_classes") or state[_CLASS_BIAS_KEY].numel() // ANCHORS_PER_LOCATION
    )
    info = CheckpointInfo(
        path=str(path),
        sha256=_sha256(path),
        format=fmt,
        num_classes=num_classes,
        base_model=hparams.get("base_model"),
        normalization=normalization,
    )
    return state, info
