"""EfficientDet detectors (effdet), registered by their effdet names.

A variant's shape comes from effdet's own config; what the profiler needs to reproduce the
evaluation transform (input size, mean/std, fill colour, interpolation) is data here, and a
checkpoint can change it (class count, the normalisation it was trained with).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

warnings.filterwarnings("ignore", "`torch.jit.script` is deprecated", FutureWarning)
import effdet  # noqa: E402  (after the filter: effdet scripts functions at import)
import torch  # noqa: E402
from effdet.config.model_config import efficientdet_model_param_dict  # noqa: E402

from models.checkpoints import CheckpointError, CheckpointInfo, read_checkpoint  # noqa: E402
from models.registry import register_model  # noqa: E402

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: How a checkpoint expects its uint8 input to be normalised. The TURBO authors' training code
#: divided by the mean where the standard deviation belongs; their checkpoints expect that.
NORMALIZATIONS = ("imagenet", "mean-as-std")


@dataclass(frozen=True)
class DetectorConfig:
    """An EfficientDet variant as the profiler sees it."""

    name: str
    input_size: int
    num_classes: int = 90  # effdet's COCO head
    #: False: loaded weights bring their own class count; True: `num_classes` was chosen (a
    #: catalog's `num_classes`) and loaded weights must have exactly that many classes.
    fixed_num_classes: bool = False
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    interpolation: str = "bilinear"
    #: None: what the checkpoint says, else "imagenet". Resolved when the model is built.
    normalization: str | None = None
    family: str = "efficientdet"

    @property
    def fill_color(self) -> tuple[int, int, int]:
        """effdet's `fill_color='mean'`: the mean colour in uint8."""
        r, g, b = (round(255 * m) for m in self.mean)
        return (r, g, b)

    @property
    def norm_std(self) -> tuple[float, float, float]:
        """The divisor actually applied, per `normalization`."""
        return self.mean if self.normalization == "mean-as-std" else self.std


@dataclass
class Detector:
    """A built detector: effdet's predict bench (network + anchors, decoding and NMS)."""

    bench: torch.nn.Module
    config: DetectorConfig
    checkpoint: CheckpointInfo | None


def _net(config: DetectorConfig) -> torch.nn.Module:
    effdet_config = effdet.get_efficientdet_config(config.name)
    effdet_config.image_size = (config.input_size, config.input_size)
    effdet_config.num_classes = config.num_classes
    return effdet.EfficientDet(effdet_config, pretrained_backbone=False)


def _resolve_normalization(config: DetectorConfig, info: CheckpointInfo | None) -> DetectorConfig:
    normalization = config.normalization or (info and info.normalization) or "imagenet"
    if normalization not in NORMALIZATIONS:
        raise CheckpointError(
            f"model {config.name}: normalization {normalization!r} is not one of "
            f"{', '.join(NORMALIZATIONS)}"
        )
    return replace(config, normalization=normalization)


def load_checkpoint(
    config: DetectorConfig, checkpoint: str | Path
) -> tuple[torch.nn.Module, DetectorConfig, CheckpointInfo]:
    """Read a checkpoint and check that it fits `config`: its base model, its class count
    (which must equal `num_classes` when that is fixed, else replaces it), its normalisation,
    and every tensor's name and shape. Returns the network with the weights loaded, the
    config as resolved, and what a profile records. Raises CheckpointError.

    `build_detector` loads weights through this; `turbo-profile` calls it on every
    `--checkpoint` before it measures anything."""
    state, info = read_checkpoint(Path(checkpoint))
    if info.base_model and info.base_model != config.name:
        raise CheckpointError(
            f"checkpoint {checkpoint} is for {info.base_model}, not {config.name}"
        )
    if config.fixed_num_classes and info.num_classes != config.num_classes:
        raise CheckpointError(
            f"checkpoint {checkpoint} has {info.num_classes} classes, but model "
            f"{config.name} is configured with num_classes = {config.num_classes}"
        )
    config = _resolve_normalization(replace(config, num_classes=info.num_classes), info)
    net = _net(config)
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k in state if k in own and state[k].shape != own[k].shape]
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"checkpoint {checkpoint} does not fit {config.name}: "
            f"{len(missing)} missing keys (e.g. {missing[:1]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:1]}), "
            f"{len(wrong)} of another shape (e.g. {wrong[:1]})"
        )
    net.load_state_dict(state)
    return net, config, info


def build_detector(config: DetectorConfig, *, checkpoint: str | None = None) -> Detector:
    """Build with random weights, or load a `.pth` state dict / Lightning `.ckpt`."""
    info: CheckpointInfo | None = None
    if checkpoint is None:
        config = _resolve_normalization(config, None)
        net = _net(config)
    else:
        net, config, info = load_checkpoint(config, checkpoint)
    bench = effdet.DetBenchPredict(net).eval()
    return Detector(bench=bench, config=config, checkpoint=info)


def _register_all() -> None:
    for name, params in efficientdet_model_param_dict.items():
        size: Any = params.get("image_size", (512, 512))
        register_model(DetectorConfig(name=name, input_size=int(size[0])), build_detector)


_register_all()
