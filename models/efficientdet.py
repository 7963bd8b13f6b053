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
    num_classes: int = 90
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


def build_detector(config: DetectorConfig, *, checkpoint: str | None = None) -> Detector:
    """Build with random weights, or load a `.pth` state dict / Lightning `.ckpt`."""
    info: CheckpointInfo | None = None
    state: dict[str, torch.Tensor] | None = None
    if checkpoint is not None:
        state, info = read_checkpoint(Path(checkpoint))
        if info.base_model and info.base_model != config.name:
            raise CheckpointError(
                f"checkpoint {checkpoint} is for {info.base_model}, not {config.name}"
            )
        config = replace(config, num_classes=info.num_classes)
    normalization = config.normalization or (info and info.normalization) or "imagenet"
    config = replace(config, normalization=normalization)
    if normalization not in NORMALIZATIONS:
        raise CheckpointError(
            f"model {config.name}: normalization {normalization!r} is not one of "
            f"{', '.join(NORMALIZATIONS)}"
        )
    effdet_config = effdet.get_efficientdet_config(config.name)
    effdet_config.image_size = (config.input_size, config.input_size)
    effdet_config.num_classes = config.num_classes
    net = effdet.EfficientDet(effdet_config, pretrained_backbone=False)
    if state is not None:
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
    bench = effdet.DetBenchPredict(net).eval()
    return Detector(bench=bench, config=config, checkpoint=info)


def _register_all() -> None:
    for name, params in efficientdet_model_param_dict.items():
        size: Any = params.get("image_size", (512, 512))
        register_model(DetectorConfig(name=name, input_size=int(size[0])), build_detector)


_register_all()
