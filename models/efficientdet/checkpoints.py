"""Reading EfficientDet checkpoints: effdet `.pth` state dicts and the TURBO authors' Lightning
`.ckpt` files, through the generic weights-only reader (models.checkpoints)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from formats.digest import file_sha256
from models.checkpoints import CheckpointError, check_tensors, read_weights

if TYPE_CHECKING:
    import torch

#: The authors' Lightning module holds `self.model = DetBenchTrain(EfficientDet(config))`.
LIGHTNING_NET_PREFIX = "model.model."
LIGHTNING_BENCH_PREFIX = "model."
#: effdet anchors: 3 scales x 3 aspect ratios per location.
ANCHORS_PER_LOCATION = 9
_CLASS_BIAS_KEY = "class_net.predict.conv_pw.bias"


@dataclass(frozen=True)
class CheckpointInfo:
    """What a profile records about loaded weights."""

    path: str
    sha256: str
    format: str  # "effdet-state-dict" or "lightning"
    num_classes: int
    base_model: str | None
    normalization: str | None  # None: the model config's own


def _strip(state: dict[str, Any], prefix: str) -> dict[str, Any]:
    return {
        k[len(prefix) :]: v for k, v in state.items() if isinstance(k, str) and k.startswith(prefix)
    }


def read_checkpoint(path: Path) -> tuple[dict[str, torch.Tensor], CheckpointInfo]:
    """The EfficientDet state dict inside `path` and what kind of file it was."""
    raw = read_weights(path)
    hparams = raw.get("hyper_parameters") or {}
    if not isinstance(hparams, dict):
        raise CheckpointError(
            f"checkpoint {path}: hyper_parameters is a {type(hparams).__name__}, not a dict"
        )
    for key in ("state_dict", "model"):
        if key in raw and not isinstance(raw[key], dict):
            raise CheckpointError(
                f"checkpoint {path}: {key} is a {type(raw[key]).__name__}, not a state dict"
            )
    state: dict[str, Any]
    if "state_dict" in raw and any(
        isinstance(k, str) and k.startswith(LIGHTNING_NET_PREFIX) for k in raw["state_dict"]
    ):
        fmt = "lightning"
        state = _strip(raw["state_dict"], LIGHTNING_NET_PREFIX)
        # Trained with the mean as divisor (see shared reference notes); selectable downstream.
        normalization: str | None = hparams.get("normalization", "mean-as-std")
    else:
        fmt = "effdet-state-dict"
        state = raw.get("state_dict") or raw.get("model") or raw
        if any(isinstance(k, str) and k.startswith("module.") for k in state):
            state = _strip(state, "module.")
        normalization = None
    check_tensors(state, path)
    for key, kind in (("num_classes", int), ("base_model", str), ("normalization", str)):
        value = hparams.get(key)
        if value is not None and (not isinstance(value, kind) or isinstance(value, bool)):
            raise CheckpointError(f"checkpoint {path}: hyper_parameters {key} is {value!r}")
    if _CLASS_BIAS_KEY not in state:
        raise CheckpointError(
            f"checkpoint {path} has no EfficientDet class head ({_CLASS_BIAS_KEY})"
        )
    num_classes = int(
        hparams.get("num_classes") or state[_CLASS_BIAS_KEY].numel() // ANCHORS_PER_LOCATION
    )
    sha256 = file_sha256(path)
    info = CheckpointInfo(
        path=str(path),
        sha256=sha256,
        format=fmt,
        num_classes=num_classes,
        base_model=hparams.get("base_model"),
        normalization=normalization,
    )
    return state, info
