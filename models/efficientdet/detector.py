"""Building EfficientDets (effdet's network and predict bench) and `predict`, the one way a
uint8 image batch becomes detections; inference stages only adapt it (device copy, sync)."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

warnings.filterwarnings("ignore", "`torch.jit.script` is deprecated", FutureWarning)
import effdet  # noqa: E402  (after the filter: effdet scripts functions at import)
import torch  # noqa: E402

from models.checkpoints import CheckpointError, check_fits  # noqa: E402
from models.efficientdet import DetectorConfig, check_normalization  # noqa: E402
from models.efficientdet.checkpoints import CheckpointInfo, read_checkpoint  # noqa: E402

#: What the network is handed: float32 NCHW in torch's default (contiguous) memory format.
#: A permuted HWC array keeps HWC strides, i.e. channels_last, which changes which kernels
#: cuDNN picks; the copy to NCHW is made on the device, on the uint8 tensor, before
#: normalisation.
INPUT_DTYPE = torch.float32
INPUT_MEMORY_FORMAT = "contiguous (NCHW)"


@dataclass
class Detector:
    """A built detector: effdet's predict bench (network + anchors, decoding and NMS) and the
    normalisation it expects, as uint8-scale tensors on the bench's device."""

    bench: torch.nn.Module
    config: DetectorConfig
    checkpoint: CheckpointInfo | None
    mean: torch.Tensor = field(init=False)
    std: torch.Tensor = field(init=False)

    def __post_init__(self) -> None:
        shape = (1, 3, 1, 1)
        self.mean = torch.tensor([255 * m for m in self.config.mean]).view(shape)
        self.std = torch.tensor([255 * s for s in self.config.norm_std]).view(shape)

    def parameters(self) -> Iterator[torch.nn.Parameter]:
        """The network's parameters (the bench holds no others)."""
        return self.bench.parameters()

    def to(self, device: torch.device) -> Detector:
        """Move the bench and the normalisation to `device` (in place)."""
        self.bench.to(device).eval()
        self.mean, self.std = self.mean.to(device), self.std.to(device)
        return self


def predict(detector: Detector, images: npt.NDArray[np.uint8] | torch.Tensor) -> torch.Tensor:
    """Detections of uint8 RGB images (HWC, or NHWC for a batch) already on the detector's
    device: (N, 100, 6) rows of [x1, y1, x2, y2, score, class] in model-input pixels."""
    with torch.inference_mode():
        t = torch.as_tensor(images)
        t = t.unsqueeze(0) if t.ndim == 3 else t
        t = t.permute(0, 3, 1, 2).contiguous()
        t = t.to(INPUT_DTYPE).sub_(detector.mean).div_(detector.std)
        out: torch.Tensor = detector.bench(t)
        return out


def _net(config: DetectorConfig) -> torch.nn.Module:
    effdet_config = effdet.get_efficientdet_config(config.name)
    effdet_config.image_size = (config.input_size, config.input_size)
    effdet_config.num_classes = config.num_classes
    return effdet.EfficientDet(effdet_config, pretrained_backbone=False)


def _resolve_normalization(config: DetectorConfig, info: CheckpointInfo | None) -> DetectorConfig:
    normalization = config.normalization or (info and info.normalization) or "imagenet"
    try:
        check_normalization(normalization)
    except ValueError as exc:
        raise CheckpointError(f"model {config.name}: {exc}") from None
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
    check_fits(state, net, checkpoint, config.name)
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
